"""Searches with Optuna's own ask/tell API (issue 14): the space (``space``), the sweeper's side
(``hydra_plugins/depthbench_search``: hydra/sweeper=search) and a trial job's side (``trial``: pruning).

Optuna is imported only inside these functions, never by a plain run: ``import optuna`` costs about a second.
"""

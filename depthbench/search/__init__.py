"""Searches with Optuna's own ask/tell API (issue 14): the space (``space``), the sweeper's side
(``hydra_plugins/depthbench_search``: hydra/sweeper=search) and a trial job's side (``trial``: pruning).

Optuna is imported only inside their functions, and only by a search: never by a plain run.
"""

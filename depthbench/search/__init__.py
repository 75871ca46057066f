"""Searches with Optuna's own ask/tell API (issue 14), all in this package: the space (``space``), the sweeper's side
(``sweeper``: studies, sampler, ask/launch/tell, the parent's tags; ``hydra_plugins/depthbench_search`` only holds the
class Hydra must find, hydra/sweeper=search) and a trial job's side (``trial``: pruning).

Optuna is imported only inside their functions, and only by a search: never by a plain run.
"""

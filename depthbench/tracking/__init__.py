"""Every MLflow call of depthbench lives in this package, one module per topic:

- ``store``: where runs go, whether the store answers, its experiment, its errors and credentials;
- ``runs``: one job's run (``RunTracker``), and what is added to a run after it ended;
- ``models``: a run's models (logged with torch.export, registered, loaded, traced to their run);
- ``parent``: a sweep's parent run;
- ``heartbeat``: whether a run's process lives, and what ending a stale run writes;
- ``spool``: what a run or a sweep's parent could not write to its store, replayed later;
- ``provenance``: the commit, command and config a run records;
- ``history``: metric histories read back (the report's curves, the benchmark's epoch times);
- ``reader``: a store opened to read runs back (the report's experiment, sweep, runs and artifact files);
- ``fluent``: MLflow's fluent run, for the benchmark's textbook loop only;
- ``access``: users and permissions on a basic-auth server (``python -m depthbench.tracking.server grant``).

``from depthbench import tracking`` and ``tracking.<name>`` reach every public name of these modules but ``access``'s.
"""
from depthbench.tracking.redaction import redact, redact_files
from depthbench.tracking import fluent, history
from depthbench.tracking.heartbeat import (ENDING, REPLACED_BY, STALE_REASON, Heartbeat, end_own_run, end_stale_run,
                                           mark_replaced, revive, running_runs)
from depthbench.tracking.models import (TRUST_HELP, code_carried, load_model, model_origin, ready_model_uri,
                                        register_model)
from depthbench.tracking.parent import (PARENT_ENV, PARENT_TAG, PRUNED_TAG, child_runs, end_parent_run, ended_children,
                                        is_pruned, set_parent, start_parent_run, sweep_outcome, sweep_parents,
                                        sweep_progress)
from depthbench.tracking.spool import Spool, replay, spooled_children
from depthbench.tracking.provenance import PROJECT_ROOT, flatten, git_info, source_tags
from depthbench.tracking.reader import StoreReader
from depthbench.tracking.runs import (DESCRIPTION_TAG, KIND_TAG, LONG_PARAMS, RunTracker, attach, find_finished_run,
                                      finished_run, only_run, search_runs)
from depthbench.tracking.store import (CREDENTIAL_ENV, DB_FILE, EXPERIMENT_KIND, HTTP_DEFAULTS, PARAM_LIMIT,
                                       STORE_ERRORS, auth_error, check_store, ensure_experiment, existing_store,
                                       global_uri, logged_value, resolve_uri, short_retries, sqlite_path, store_error,
                                       user_tags)

__all__ = ["sqlite_path", "logged_value", "resolve_uri", "user_tags", "check_store", "ensure_experiment", "RunTracker",
           "flatten", "source_tags", "git_info", "PARENT_ENV", "PARENT_TAG", "find_finished_run", "set_parent",
           "start_parent_run", "end_parent_run", "child_runs", "register_model", "load_model", "attach", "global_uri",
           "finished_run", "ready_model_uri",
           "EXPERIMENT_KIND", "DESCRIPTION_TAG", "redact", "redact_files", "auth_error", "store_error",
           "CREDENTIAL_ENV", "LONG_PARAMS", "PRUNED_TAG", "is_pruned", "PROJECT_ROOT", "model_origin", "KIND_TAG",
           "Heartbeat", "running_runs", "end_stale_run", "end_own_run", "ENDING", "mark_replaced", "revive",
           "STALE_REASON", "REPLACED_BY", "STORE_ERRORS", "HTTP_DEFAULTS", "PARAM_LIMIT", "search_runs", "only_run",
           "fluent", "history",
           "sweep_progress", "sweep_parents", "ended_children", "StoreReader", "DB_FILE", "existing_store",
           "short_retries", "code_carried", "TRUST_HELP", "sweep_outcome", "Spool", "replay", "spooled_children"]

"""What a Hydra job does around ``runner.run``: overrides as provenance, and errors a user can read."""
from __future__ import annotations

import logging
import sys
from pathlib import Path

from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig

from depthbench.config import checked  # and its resolvers, in a launcher's worker process too (joblib's loky)
from depthbench.errors import DepthbenchError, TrialPruned
from depthbench.tracking.redaction import redact, redact_files

log = logging.getLogger("depthbench")


def run_job(cfg: DictConfig) -> float | None:
    """Runs one job; returns its run's final ``search.metric`` (what hydra/sweeper=search tells Optuna; other sweepers
    ignore it), or None for a failed or pruned job (the sweeper tells Optuna FAIL, or PRUNED when the job's trial says
    it was). A failure is already recorded as a FAILED run by then; here it is reported, and the run (FINISHED,
    FAILED or KILLED) gets Hydra's job log and ``.hydra/`` folder.

    In a sweep the error is logged and the next job goes on (Hydra would otherwise stop the sweep
    and skip ``on_multirun_end``, leaving the parent run open); the sweep callback turns failed
    children into a non-zero exit. A single run exits with status 2 after a one-paragraph message.
    """
    hc = HydraConfig.get()
    multirun = hc.mode == RunMode.MULTIRUN
    out = Path(hc.runtime.output_dir)  # Hydra wrote the overrides (a tracking.uri with a password?) there already
    redact_files([out / ".hydra", *([out.parent / "multirun.yaml"] if multirun else [])])
    runs: list[str] = []  # the job's run, once it exists: FINISHED or not, it gets Hydra's job log
    typed = None
    try:
        # the job's one check, before importing torch and MLflow: a bad value is refused in a second
        typed = checked(cfg)
        from depthbench.runner import run

        result = run(cfg, overrides=list(hc.overrides.task), opened=runs.append, typed=typed)
        runs.append(result["run_id"])  # resume=true that found the run FINISHED opens none
        value = result.get(typed.search.metric)
        return None if value is None else float(value)
    except TrialPruned as e:  # its run is KILLED and tagged search.pruned; the sweeper tells Optuna PRUNED
        log.info("job %s: %s", hc.job.get("num", ""), e)
    except DepthbenchError as e:
        log.error("%s", redact(str(e)))
        if not multirun:
            sys.exit(2)
    except Exception:
        if not multirun:
            raise
        log.exception("job %s failed", hc.job.get("num", ""))
    finally:  # after the error is logged, so that the attached log has it (error.txt has the traceback)
        if runs:
            from depthbench import tracking

            # Hydra's job log (as far as it is written now) and its .hydra/ config
            tracking.attach(tracking.resolve_uri(typed.tracking), runs[-1],
                            [out / f"{hc.job.name}.log", out / ".hydra"],
                            "hydra")
    return None

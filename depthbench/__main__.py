"""``python -m depthbench [group=option ...]`` — one run; add ``-m`` to sweep. ``--help`` lists the groups."""
import os
import sys

import hydra
from omegaconf import DictConfig

import depthbench.config  # noqa: F401  registers the groups' schemas and resolvers before Hydra composes
from depthbench.config_roots import CONF_DIR
from depthbench.errors import DepthbenchError


# an absolute folder: the same under `python -m depthbench` and the `depthbench` command (a pkg:// path would need
# conf/ to be a regular package)
@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="config")
def job(cfg: DictConfig) -> float | None:
    """Returns the run's final ``search.metric`` (``hydra_job.run_job``): what hydra/sweeper=search tells Optuna."""
    from depthbench.hydra_job import run_job  # imported late: --help stays fast

    return run_job(cfg)


def main() -> float | None:
    """The command: a ``tracking.uri=`` with a password in it has the password moved to the environment first, so
    that nothing Hydra or a launcher writes (``.hydra/``, ``multirun.yaml``, its logs, submitit's pickles) holds it;
    then Hydra reads the command line."""
    if any("://" in a and "@" in a for a in [*sys.argv[1:], os.environ.get("MLFLOW_TRACKING_URI", "")]):
        # imported only then: the tracking package brings MLflow's seconds, which --help and a plain run need not wait
        from depthbench.tracking.redaction import command_line_without_credentials

        try:
            sys.argv[1:], moved = command_line_without_credentials(sys.argv[1:])
        except DepthbenchError as e:
            print(f"error: {e}", file=sys.stderr)
            sys.exit(2)
        if moved:
            print(f"warning: {moved}", file=sys.stderr)
    return job()


if __name__ == "__main__":
    main()

"""``python -m depthbench [group=option ...]`` — one run; add ``-m`` to sweep. ``--help`` lists the groups."""
import hydra
from omegaconf import DictConfig

import depthbench.config  # noqa: F401  registers the groups' schemas and resolvers before Hydra composes
from depthbench.config_roots import CONF_DIR


# an absolute folder: the same under `python -m depthbench` and the `depthbench` command (a pkg:// path would need
# conf/ to be a regular package)
@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="config")
def main(cfg: DictConfig) -> float | None:
    """Returns the run's final ``search.metric`` (``hydra_job.run_job``): what hydra/sweeper=search tells Optuna."""
    from depthbench.hydra_job import run_job  # imported late: --help stays fast

    return run_job(cfg)


if __name__ == "__main__":
    main()

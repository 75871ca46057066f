"""Every study of sweeps/ at smoke size: its README command composes every job the sweep will launch and each
passes the rules at full size, one job trains to a FINISHED run that logged the study's values, and
sweeps/README.md's table is the one made from the YAMLs (``python scripts/study_cost.py --readme``: each study's
header and command, as many jobs as it composes). A new study is tested with no edit here."""
import math

import pytest
import torch
from mlflow.tracking import MlflowClient
from omegaconf import OmegaConf, open_dict

from depthbench.config import studies
from depthbench.errors import DepthbenchError
from depthbench.search.space import sweep_lines
from depthbench.sweep.jobs import check_jobs, is_basic, job_overrides
from tests.conftest import TINY, hydra_app
from tests.helpers import depthbench, resnet50_state, runs, vgg19_state

STUDIES = studies.names()
TABLE = studies.read_table(studies.README.read_text())
STALE = "sweeps/README.md's table is not the one the studies make: run python scripts/study_cost.py --readme"


def test_readme_lists_every_study_with_its_header_and_command():
    assert sorted(TABLE) == STUDIES, STALE
    for study, cells in TABLE.items():
        assert (cells["what"], cells["command"]) == (studies.description(study), studies.command(study)), STALE
        assert cells["gpu"].endswith(" PFLOP") and " · " in cells["cpu"], STALE  # study_cost.py's two machines


def test_the_table_is_rewritten_from_the_studies_in_its_order_and_a_study_without_a_header_is_named(tmp_path,
                                                                                                    monkeypatch):
    readme = studies.README.read_text()
    rows = {n: studies.row(n, int(c["jobs"]), c["cpu"], c["gpu"]) for n, c in TABLE.items()}
    assert studies.with_table(readme, rows) == readme  # the table as study_cost.py --readme writes it
    first, *rest = TABLE
    new = rows[first].replace(f"`{first}`", "`zz_new`", 1)
    grown = studies.with_table(readme, {**{n: rows[n] for n in rest}, "zz_new": new})
    assert list(studies.read_table(grown)) == [*rest, "zz_new"]  # a dropped study leaves, a new one comes last
    (tmp_path / "bare.yaml").write_text("# @package _global_\ndefaults: [paper_models, _self_]\n")
    monkeypatch.setattr(studies, "STUDIES_DIR", tmp_path)
    with pytest.raises(DepthbenchError, match=r"bare.yaml does not open with its header.*experiment=bare"):
        studies.description("bare")


@pytest.fixture(scope="module")
def stem_checkpoints(tmp_path_factory):
    """torchvision-format files (random values) for studies that require ImageNet stems: tests never download."""
    folder = tmp_path_factory.mktemp("imagenet")
    torch.save(vgg19_state(), folder / "vgg19-dcbb9e9d.pth")
    torch.save(resnet50_state(), folder / "resnet50-0676ba61.pth")
    return folder


# smoke-size configs already trained in this session (up to the seed), e.g. paper_models_5seeds' is
# paper_models' at TINY's schedule: training it again would test nothing new and cost CI seconds
TRAINED: dict[str, str] = {}


def _smoke_key(cfg) -> str:
    plain = OmegaConf.to_container(cfg, resolve=True)
    plain["trainer"].pop("seed")
    for key in ("tracking", "report"):  # where the run is written (this test's tmp dir), not what it trains
        plain.pop(key)
    return OmegaConf.to_yaml(plain)


def _smoke_job(jobs: list[list[str]]) -> list[str]:
    """The last job, whose swept values are furthest from the defaults (the highest seed, the second
    option), among those training at most 8 images: a subset study's 795 would render minutes of frames."""
    small = [j for j in jobs if all(int(o.split("=")[1]) <= 8 for o in j if o.startswith("subset="))]
    return small[-1]


def search_trials(sweep) -> list[list[str]]:
    """A search's jobs are drawn as it runs: here each study's n_trials are drawn by Optuna's RandomSampler (seed 0)
    over the space the sweeper reads (its params, then the command line, with the sweeper's own parser), each written
    as the sweeper writes a trial's overrides (its values, then the fixed ones and its study's ``per`` values)."""
    import optuna
    from depthbench.search.space import job_overrides as trial_overrides, read
    from depthbench.search.sweeper import studies

    distributions, fixed = read(sweep_lines(sweep))
    jobs = []
    for _, apart in studies(sweep.hydra.sweeper.study_name, sweep.hydra.sweeper.get("per")):
        study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
        for _ in range(sweep.hydra.sweeper.n_trials):
            trial = study.ask(distributions)
            jobs.append(trial_overrides(trial.params, {**fixed, **apart}))
            study.tell(trial, 0.0)
    return jobs


@pytest.mark.parametrize("study", STUDIES)
def test_study_composes_every_job_and_runs_one_at_smoke_size(make_cfg, stem_checkpoints, study):
    from depthbench.runner import run

    if study not in TABLE:  # a new study: its row is generated, never written by hand
        pytest.fail(f"sweeps/README.md has no row for {study}: {STALE}")
    overrides, n_jobs = [f"experiment={study}"], int(TABLE[study]["jobs"])
    sweep = make_cfg(*overrides, tiny=False, hydra_config=True)
    assert sweep.hydra.sweeper.params, "a study sweeps something (hydra.sweeper.params)"
    with hydra_app():
        jobs = job_overrides(sweep) if is_basic(sweep) else search_trials(sweep)
        check_jobs(sweep, jobs)  # every job at full size: its schedule fits its subset, its snapshots fall inside it
    assert len(jobs) == n_jobs, f"sweeps/README.md says {n_jobs} jobs for {study}, the sweep has {len(jobs)}: {STALE}"
    assert len({tuple(sorted(j)) for j in jobs}) == n_jobs  # no job launched twice
    if not is_basic(sweep):
        return  # a search trains at smoke size from the command line: tests/test_search.py (4 trials, one parent)

    job = _smoke_job(jobs)
    # TINY first, so a swept subset keeps its value; a fixed precision and layout skip the precision probe
    # (tests/test_precision.py has it), which would measure each new model config for tens of seconds
    cfg = make_cfg(*job, "trainer.precision=fp32", "model.channels_last=false")
    if TRAINED.setdefault(_smoke_key(cfg), study) != study:
        return  # its jobs compose and pass the rules; at smoke size its job trains what an earlier study's did
    if cfg.model.name == "transfer" and cfg.model.net.pretrained == "imagenet":
        with open_dict(cfg):
            cfg.model.net.checkpoint_dir = str(stem_checkpoints)
    result = run(cfg, job)
    client = MlflowClient(cfg.tracking.uri)
    r = client.get_run(result["run_id"])
    assert r.info.status == "FINISHED"
    assert all(math.isfinite(r.data.metrics[f"test_norm/{m}"]) for m in ("abs_rel", "rmse", "delta1"))
    epochs = cfg.schedule.phases[-1].end
    steps = [m.step for m in client.get_metric_history(r.info.run_id, "train/epoch_loss")]
    assert len(steps) == len(set(steps)) == epochs  # one value per epoch: none missing, none doubled
    for key, value in (o.split("=", 1) for o in job if not o.startswith("experiment=")):
        assert r.data.params[key].lower() == value.lower(), key  # the study's values reached the run
    if cfg.model.name == "transfer":  # tag: ImageNet only when asked for and loaded; random by choice or offline
        assert r.data.tags["backbone_weights"] == ("imagenet" if cfg.model.net.pretrained == "imagenet" else "random")


@pytest.mark.slow
def test_a_study_runs_from_the_command_line_into_its_report(tmp_path, frame_cache):
    """One job of a study that reuses another through its defaults list, launched as a user would: sweeps/ on
    Hydra's search path, command-line values narrow the study's sweep, the report lands in reports/<study>/."""
    out = depthbench(tmp_path, "-m", "experiment=paper_models_5seeds", "model=pure", "trainer.seed=3", *TINY,
                     cache=frame_cache)
    assert out.returncode == 0, out.stderr[-3000:]
    (parent,) = [r for r in runs(tmp_path) if r.data.tags.get("sweep") == "true"]
    (child,) = [r for r in runs(tmp_path) if "mlflow.parentRunId" in r.data.tags]
    assert parent.info.status == child.info.status == "FINISHED" and parent.data.tags["n_children"] == "1"
    assert (child.data.params["model"], child.data.params["trainer.seed"], child.data.params["loss"]) == ("pure", "3",
                                                                                                          "rmse")
    assert "1 runs selected: 1 complete" in (tmp_path / "reports" / "paper_models_5seeds" / "README.md").read_text()

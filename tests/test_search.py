"""Searched schedules (sweeps/experiment/search_schedule.yaml, hydra/sweeper=search: our sweeper on Optuna's ask/tell):
phases that stay contiguous whatever a search draws, the space's syntax, the objective each job returns, a 4-trial
search from the command line into one parent and its report, and a pruned trial stopped early, tagged and told
PRUNED."""
import itertools
import json
import math
import re

import pytest
import yaml
from mlflow.tracking import MlflowClient

from depthbench.config import compose_config
from depthbench.errors import DepthbenchError
from depthbench.metric_names import direction
from depthbench.config.rules import check
from depthbench.schedule import phase_end
from depthbench.search.space import read
from tests.helpers import SEARCH_TINY, depthbench, runs


def test_searched_phases_are_contiguous_non_empty_and_fill_the_budget():
    shares = (1e-6, 0.05, 0.143, 0.333, 0.5, 0.95, 0.999999)
    for budget, first, second in itertools.product((3, 4, 5, 35, 1750), shares, shares):
        e1 = phase_end(budget, 0, first, 2)
        e2 = phase_end(budget, e1, second, 1)
        assert 0 < e1 < e2 < budget, (budget, first, second)  # three phases of one epoch or more
    assert phase_end(35, 0, 0.143, 2) == 5 and phase_end(35, 5, 0.333, 1) == 15  # quick's 5 / 10 / 20
    cfg = compose_config(["schedule=searched", "schedule.snapshot_epochs=[1]"])  # the YAML wires them the same way
    for budget, first, second in ((3, 0.999999, 1e-6), (35, 0.143, 0.333), (1750, 1e-6, 0.999999)):
        cfg.schedule.epochs, cfg.schedule.first, cfg.schedule.second = budget, first, second  # resolved on reading
        e1 = phase_end(budget, 0, first, 2)
        assert [(p.start, p.end) for p in cfg.schedule.phases] == [(0, e1), (e1, phase_end(budget, e1, second, 1)),
                                                                   (phase_end(budget, e1, second, 1), budget)]
        check(cfg)  # and the rules agree


def test_direction_follows_the_metric_and_a_wrong_metric_is_refused():
    assert direction("test_norm/delta1") == "maximize" and direction("test_m/abs_rel") == "minimize"
    cfg = compose_config(["experiment=search_schedule", "search.metric=test_norm/delta1"], return_hydra_config=True)
    assert cfg.hydra.sweeper.direction == "maximize" and cfg.hydra.sweeper.sampler.seed == 0
    with pytest.raises(DepthbenchError, match=r"search.metric=test_norm/abs_rell is not a final metric"):
        check(compose_config(["search.metric=test_norm/abs_rell"]))


def test_the_space_reads_hydra_sweep_syntax_and_the_command_line_wins_per_key():
    from optuna.distributions import CategoricalDistribution, FloatDistribution, IntDistribution

    searched, fixed = read(["schedule.first=interval(0.05, 0.6)", "schedule.phases.0.lr=tag(log, interval(1e-4, 1e-2))",
                            "schedule.phases.0.batch_size=choice(4, 8, 16)", "subset=range(8, 40, 8)",
                            "schedule.second=interval(0.1, 0.9)", "experiment=search_schedule",
                            "schedule.phases.0.batch_size=2", "schedule.second=choice(0.2, 0.4)"])  # the command line
    assert searched == {"schedule.first": FloatDistribution(0.05, 0.6), "schedule.phases.0.lr": FloatDistribution(
        1e-4, 1e-2, log=True), "subset": IntDistribution(8, 32, step=8), "schedule.second": CategoricalDistribution(
        [0.2, 0.4])}  # range's stop is Hydra's: excluded
    assert fixed == {"experiment": "search_schedule", "schedule.phases.0.batch_size": "2"}
    with pytest.raises(DepthbenchError, match=r"search.pruner=median: not an Optuna pruner"):
        check(compose_config(["search.pruner=median"]))
    with pytest.raises(DepthbenchError, match=r"search.pruner.n_warmup_steps=-1: must be ≥ 0"):
        check(compose_config(["experiment=search_schedule", "search.pruner.n_warmup_steps=-1"]))
    cfg = compose_config(["experiment=search_schedule"])
    assert cfg.search.pruner._target_ == "optuna.pruners.MedianPruner" and cfg.search.trial.number is None
    check(cfg)


def test_tpe_gets_the_constant_liar_when_trials_are_in_flight_together():
    """Trials asked in one batch are RUNNING while the next is asked: the constant liar counts them as bad results,
    so TPE does not draw the batch around one region; an explicit constant_liar and other samplers are left alone."""
    import optuna
    from hydra.utils import instantiate
    from depthbench.search.sweeper import in_flight, sampler_config

    tpe = {"_target_": "optuna.samplers.TPESampler", "seed": 0}
    assert sampler_config(tpe, 1) == tpe and sampler_config(None, 1) is None  # one at a time: as configured
    assert sampler_config(tpe, 2) == {**tpe, "constant_liar": True}
    # Optuna's default
    assert sampler_config(None, 2) == {"_target_": "optuna.samplers.TPESampler", "constant_liar": True}
    assert sampler_config({**tpe, "constant_liar": False}, 4)["constant_liar"] is False
    assert sampler_config({"_target_": "optuna.samplers.RandomSampler"},
                          4) == {"_target_": "optuna.samplers.RandomSampler"}
    assert (in_flight(2, None), in_flight(4, 3), in_flight(1, 8)) == (2, 3, 1)
    # what that changes: from one seed, the second ask while the first is RUNNING, with the liar and without (optuna 5
    # makes it TPE's default, optuna 4 does not: the sweeper sets it either way)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    space = {"x": optuna.distributions.FloatDistribution(0, 1)}

    def two_asks(config: dict) -> list[float]:
        sampler = instantiate(config)
        assert isinstance(sampler, optuna.samplers.TPESampler)
        study = optuna.create_study(sampler=sampler)
        for x in (0.125, 0.375, 0.625, 0.875):  # four told trials, the best near x = 0.3
            study.enqueue_trial({"x": x})
            study.tell(study.ask(space), (x - 0.3) ** 2)
        return [study.ask(space).params["x"] for _ in range(2)]

    liar = two_asks(sampler_config({**tpe, "n_startup_trials": 4}, 2))
    plain = two_asks({**tpe, "n_startup_trials": 4, "constant_liar": False})
    assert liar[0] == plain[0] and liar[1] != plain[1]  # the same first draw; the running one changed the second


def test_a_key_the_search_sweeper_does_not_take_is_refused_before_any_store(tmp_path, frame_cache):
    out = depthbench(tmp_path, "-m", "experiment=search_schedule", "+hydra.sweeper.n_trail=4", *SEARCH_TINY,
                     cache=frame_cache)
    assert out.returncode == 2, out.stderr[-3000:]
    text = out.stdout + out.stderr
    assert "hydra.sweeper" in text and "n_trail" in text and "n_trials" in text  # names the key and what it takes
    assert not (tmp_path / "mlflow.db").exists() and not (tmp_path / "mlruns").exists()


@pytest.mark.slow
def test_a_four_trial_search_nests_its_trials_under_one_parent_and_names_the_best(tmp_path, frame_cache):
    """Two batches of two trials on the joblib launcher (each job a worker process reporting to the one journal)."""
    import optuna
    from depthbench.search.trial import storage

    out = depthbench(tmp_path, "-m", "experiment=search_schedule", "hydra.sweeper.n_trials=4", "launcher=joblib",
                     "hydra.launcher.n_jobs=2", "hydra.sweeper.n_jobs=2", *SEARCH_TINY, cache=frame_cache)
    assert out.returncode == 0, out.stderr[-3000:]
    everything = runs(tmp_path)
    (parent,) = [r for r in everything if r.data.tags.get("sweep") == "true"]
    children = [r for r in everything if r.data.tags.get("mlflow.parentRunId") == parent.info.run_id]
    assert len(everything) == 5 and len(children) == 4 and parent.data.tags["n_children"] == "4"
    assert parent.info.status == "FINISHED" and parent.data.tags["search"] == "SearchSweeper"
    assert (parent.data.tags["search_metric"], parent.data.tags["search_direction"]) == ("test_norm/abs_rel",
                                                                                         "minimize")
    assert "schedule.first=interval(0.05, 0.6)" in json.loads(parent.data.tags["search_space"])
    firsts = {}
    for child in children:
        assert child.info.status == "FINISHED" and child.data.params["search.metric"] == "test_norm/abs_rel"
        assert math.isfinite(child.data.metrics["test_norm/abs_rel"])  # the objective, logged
        phases = yaml.safe_load(child.data.params["schedule.phases"].replace("'", '"'))
        assert phases[0]["start"] == 0 and phases[-1]["end"] == 3
        assert all(a["end"] == b["start"] for a, b in zip(phases, phases[1:]))
        firsts[int(child.data.params["search.trial.number"])] = re.search(r"schedule\.first=(\S+)",
                                                                          child.data.tags["overrides"])[1]
    assert sorted(firsts) == [0, 1, 2, 3] and len(set(firsts.values())) == 4  # four trials, four draws
    assert firsts[0] == "0.143"  # trial 0: schedule=searched's own (hand-picked) values
    # Optuna's study, in the journal the jobs reported to: each trial told COMPLETE with the value its run logged
    study = optuna.load_study(study_name="search_schedule", storage=storage(parent.data.tags["search_storage"]))
    logged = {int(c.data.params["search.trial.number"]): c.data.metrics["test_norm/abs_rel"] for c in children}
    assert [t.state.name for t in study.trials] == ["COMPLETE"] * 4
    assert {t.number: t.value for t in study.trials} == pytest.approx(logged, rel=1e-6)
    (results,) = (tmp_path / "multirun").glob("*/*/optimization_results.yaml")
    best = min(children, key=lambda r: r.data.metrics["test_norm/abs_rel"])
    assert yaml.safe_load(results.read_text())["search_schedule"]["best_value"] == pytest.approx(
        best.data.metrics["test_norm/abs_rel"], rel=1e-6)
    report = (tmp_path / "reports" / "search_schedule" / "README.md").read_text()
    assert f"run {best.info.run_name} (`{best.info.run_id}`)" in report.split("**Best trial: #", 1)[1].split("\n")[0]
    trials = report.split("## Search", 1)[1].split("**Best trial", 1)[1]
    assert sum(line.startswith("| ") and "| COMPLETE |" in line for line in trials.splitlines()) == 4
    assert (tmp_path / "reports" / "search_schedule" / "figures" / "search_history.png").stat().st_size > 0


@pytest.mark.slow
def test_a_pruned_trial_stops_early_is_tagged_killed_and_told_pruned(tmp_path, frame_cache):
    """hydra/sweeper=search from the command line, the space there too. Trial 0 (enqueued: the config's lr 1e-3)
    completes; TPE (seed 0) draws lr 1e-2 for trial 1, whose Abs Rel after epoch 1 (≈ 1.0 against ≈ 0.29) is worse
    than the median of the trials before it: the median pruner (n_startup_trials=1, no warm-up) stops it there."""
    import optuna
    from depthbench.search.trial import PRUNED_ATTR, storage

    out = depthbench(tmp_path, "-m", "hydra/sweeper=search", "schedule=searched", "hydra.sweeper.n_trials=2",
                     "hydra.sweeper.enqueue_defaults=true", "schedule.phases.0.lr=choice(1e-3,1e-2)", *SEARCH_TINY,
                     "search.pruner={_target_:optuna.pruners.MedianPruner,n_startup_trials:1,n_warmup_steps:0}",
                     cache=frame_cache)
    assert out.returncode == 0, (out.stdout + out.stderr)[-3000:]  # a pruned trial is not a failure
    (parent,) = [r for r in runs(tmp_path) if r.data.tags.get("sweep") == "true"]
    trial = {int(r.data.params["search.trial.number"]): r for r in runs(tmp_path)
             if r.data.tags.get("mlflow.parentRunId") == parent.info.run_id}
    assert (parent.info.status == "FINISHED" and parent.data.tags["n_children"] == "2"
            and parent.data.tags["n_pruned"] == "1")
    done, pruned = trial[0], trial[1]
    lr = lambda r: yaml.safe_load(r.data.params["schedule.phases"].replace("'", '"'))[0]["lr"]  # noqa: E731
    assert (lr(done), lr(pruned)) == (0.001, 0.01)
    assert done.info.status == "FINISHED" and "search.pruned" not in done.data.tags
    assert pruned.info.status == "KILLED" and "error" not in pruned.data.tags
    assert (pruned.data.tags["search.pruned"], pruned.data.tags["search.pruned_epoch"],
            pruned.data.tags["search.pruned_step"]) == ("true", "1", "2")  # epoch 1 of 4 images at batch 2: step 2
    client = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    steps = lambda r, key: [m.step for m in client.get_metric_history(r.info.run_id, key)]  # noqa: E731
    assert steps(done, "train/epoch_loss") == [2, 4, 5] and steps(pruned, "train/epoch_loss") == [2]  # stopped early
    assert steps(done, "test_norm/abs_rel") == [2, 4, 5] and steps(pruned, "test_norm/abs_rel") == [2]
    assert not list((tmp_path / "checkpoints").glob("*.pt"))  # no checkpoint left to resume a pruned trial from
    study = optuna.load_study(study_name="search", storage=storage(parent.data.tags["search_storage"]))
    assert [t.state.name for t in study.trials] == ["COMPLETE", "PRUNED"]
    told = study.trials[1]
    assert told.user_attrs[PRUNED_ATTR] == {"epoch": 1, "step": 2}
    # Optuna's step: epoch
    assert told.intermediate_values == {1: pytest.approx(pruned.data.metrics["test_norm/abs_rel"])}
    assert told.intermediate_values[1] > study.trials[0].intermediate_values[1] + 0.1  # clearly worse
    report = (tmp_path / "reports" / parent.info.run_name / "README.md").read_text()
    assert "(1 complete, 1 pruned, 0 failed)" in report and "| PRUNED after epoch 1 |" in report
    assert "pruned by the search after epoch 1" in report  # its row among the unfinished runs says why


@pytest.mark.slow
def test_a_trial_the_rules_refuse_fails_alone_and_the_search_goes_on(tmp_path, frame_cache):
    """Its job returns None: the sweeper tells Optuna FAIL, the next trial runs, and the sweep exits 1 naming the
    refused trial."""
    tiny = [o for o in SEARCH_TINY if not o.startswith("schedule.phases.2.batch_size")]
    # no enqueued trial 0: both trials come from the seeded sampler, whose second draws 8 (> subset 4)
    out = depthbench(tmp_path, "-m", "experiment=search_schedule", "hydra.sweeper.n_trials=2", *tiny,
                     "hydra.sweeper.enqueue_defaults=false", "schedule.phases.2.batch_size=choice(4,8)",
                     cache=frame_cache)
    text = out.stdout + out.stderr
    assert out.returncode == 1, text[-3000:]
    assert text.count("has batch_size=8 but the training subset has 4 images") == 1
    assert "1 of the search's 2 trials were refused before a run opened" in text
    (parent,) = [r for r in runs(tmp_path) if r.data.tags.get("sweep") == "true"]
    (child,) = [r for r in runs(tmp_path) if r.data.tags.get("mlflow.parentRunId") == parent.info.run_id]
    assert child.info.status == "FINISHED" and parent.info.status == "FAILED"
    report = (tmp_path / "reports" / "search_schedule" / "README.md").read_text()
    assert "1 of the 2 trials asked left no run" in report and f"(`{child.info.run_id}`)" in report

"""The report over an experiment holding a sweep and two evaluations (a logged model and a folder): every run in its
tables with its own logged numbers, and the published rows beside exactly the measurements that share their test set
and protocol. The sweep test is slow (a real 4-job sweep, then two evaluations); the published table's checks are not.

No test can hold NYU's 654 test frames, so no committed NYU row can match a test run: the report is given, with
--published, a table of rows stated on the tiny synthetic test set (3 frames) beside the committed NYU rows."""
import pandas as pd
import pytest
from mlflow.tracking import MlflowClient

from tests.fake_store import fake_run
from depthbench.errors import DepthbenchError
from depthbench.evaluate.__main__ import main as evaluate_main
from depthbench.report import build
from depthbench.report.__main__ import main as report_main
from depthbench.report.published import PUBLISHED_CSV, SHOWN, load_published
from tests.conftest import TINY, premade_store
from tests.helpers import SMALL, depthbench, small_cfg, wobbled_predictions

PROTOCOLS = {  # gt, crop, resolution, cap, alignment, averaging, metres
    "sweep": ("filled", "none", "output", "10", "none", "per image", "predicted"),
    "bts": ("raw", "bts", "full", "10", "none", "per image", "predicted"),
    "median": ("raw", "eigen", "output", "10", "median", "per image", "predicted"),
    "cap 8": ("filled", "none", "output", "8", "none", "per image", "predicted"),
    "pooled": ("filled", "none", "output", "10", "none", "pooled", "predicted"),
    "unstated": ("filled", "unknown", "output", "10", "none", "per image", "predicted"),
}
FIELDS = ("gt", "crop", "resolution", "cap", "alignment", "averaging", "metres")
VARIANT = {"sweep": "gt_filled-res_output-crop_none-cap_10-align_none",
           "bts": "gt_raw-res_full-crop_bts-cap_10-align_none",
           "median": "gt_raw-res_output-crop_eigen-cap_10-align_median"}


def published_table(path, n_test=3):
    """The committed NYU rows, plus one row per ``PROTOCOLS`` entry on the synthetic test set (and one on a test set
    of another size), each with made-up values that say which row they are."""
    rows = pd.read_csv(PUBLISHED_CSV, dtype=str, keep_default_na=False)
    extra = []
    for k, (name, fields) in enumerate({**PROTOCOLS, "654 frames": PROTOCOLS["sweep"]}.items()):
        values = {m: f"{0.1 + k / 100 + j / 1000:.3f}" for j, m in enumerate(SHOWN)}
        extra.append({"method": f"Method {name}", **values, "split": "synthetic test", "data_source": "synthetic",
                      "n_test": "654" if name == "654 frames" else str(n_test), **dict(zip(FIELDS, fields)),
                      "stage": "", "source": "made up for tests/test_report_evaluations.py"})
    pd.concat([rows, pd.DataFrame(extra)]).to_csv(path, index=False)
    return path


def table_rows(text: str) -> list[list[str]]:
    """The body cells of every markdown table in ``text``."""
    lines = [line for line in text.splitlines() if line.startswith("| ") and not line.startswith("| run |")]
    return [[c.strip() for c in line.strip("|").split("|")] for line in lines]


def blocks(section: str) -> dict[str, str]:
    """Each published row's block of the report (``**Method ...** (protocol)`` up to the next)."""
    return {b.split("**")[0]: b for b in section.split("\n**")[1:]}


@pytest.fixture(scope="module")
def experiment(tmp_path_factory, frame_cache):
    """A 2 losses x 2 seeds sweep of Model 1 (metres throughout, fp32: an evaluation reproduces it), then the model
    of one of its runs and a folder of predictions from elsewhere, each evaluated under every variant."""
    tmp = tmp_path_factory.mktemp("report-evaluations")
    tiny = {o.split("=")[0]: o for o in [*TINY, *SMALL]}  # SMALL's test_size replaces TINY's
    tiny.pop("tracking.log_models")
    sweep = depthbench(tmp, "-m", "model=pure", "loss=rmse,rmsle", "trainer.seed=0,1", "trainer.precision=fp32",
                       "data.depth_norm=none", "tracking.log_models=final", *tiny.values(), cache=frame_cache)
    assert sweep.returncode == 0, sweep.stderr[-3000:]
    uri = premade_store(tmp)
    client = MlflowClient(uri)
    exp_id = client.get_experiment_by_name("depthbench").experiment_id
    trained = {r.info.run_name: r for r in client.search_runs([exp_id]) if r.data.tags.get("sweep") != "true"}
    source = sorted(trained)[-1]
    store = [f"tracking.uri={uri}", f"data.source.cache_dir={frame_cache}"]
    assert evaluate_main([f"runs:/{trained[source].info.run_id}/model", *SMALL, *store]) == 0
    wobbled_predictions(small_cfg(tmp), tmp / "elsewhere")
    assert evaluate_main([str(tmp / "elsewhere"), *SMALL, *store]) == 0
    every = {r.info.run_name: r for r in client.search_runs([exp_id]) if r.data.tags.get("sweep") != "true"}
    assert report_main(["--tracking-uri", uri, "--published", str(published_table(tmp / "published.csv")),
                        "--out", str(tmp / "report")]) == 0
    return {"uri": uri, "trained": trained, "source": source, "runs": every,
            "text": (tmp / "report" / "README.md").read_text()}


@pytest.mark.slow
def test_the_report_shows_the_sweep_and_both_evaluations_with_their_own_numbers(experiment):
    text, runs, source = experiment["text"], experiment["runs"], experiment["source"]
    paper, section = text.split("## Trained and evaluated models, by protocol")
    assert len(runs) == 6 and "4 runs selected: 4 complete" in paper  # the paper's tables: the sweep's runs only
    assert "| pure · rmse | none | 2 |" in paper and "| pure · rmsle | none | 2 |" in paper
    by_protocol, published = section.split("## Published results")
    protocol = ("**Protocol**: data_source `synthetic`, n_test `3`, gt `filled`, crop `none`, resolution `output`, "
                "cap `10`, alignment `none`, averaging `per image`, metres `predicted`")
    assert by_protocol.count("**Protocol**") == 1 and protocol in by_protocol  # all six measured the same way
    rows = {r[0]: r for r in table_rows(by_protocol)}
    assert set(rows) == set(runs)
    model, folder = f"eval-runs-{experiment['trained'][source].info.run_id}-model", "eval-folder-elsewhere"
    assert [rows[n][1] for n in sorted(experiment["trained"])] == ["trained"] * 4
    assert rows[model][1:3] == ["evaluated", f"model of {source}"]
    assert rows[folder][1] == "evaluated" and rows[folder][2].startswith("folder elsewhere (digest ")
    for name, row in rows.items():  # each number is its run's own default-protocol metric
        metrics = runs[name].data.metrics
        assert row[3] == "`test_m/*`" and row[4:10] == [f"{metrics[f'test_m/{k}']:.4f}" for k in SHOWN], name
    assert rows[model][4:10] == rows[source][4:10]  # the logged model reproduces its run
    for k in SHOWN:
        assert runs[model].data.metrics[f"test_m/{k}"] == pytest.approx(runs[source].data.metrics[f"test_m/{k}"],
                                                                        rel=1e-5, abs=1e-7)
    assert rows[folder][4:10] != rows[source][4:10]
    assert float(rows[model][10]) > 0 and rows[folder][10] == rows[source][10] == "–"  # only a model is timed
    assert rows[model][12].startswith(f"{runs[model].data.tags['speed.device']}, fp32") and rows[folder][12] == "–"


@pytest.mark.slow
def test_published_rows_stand_beside_exactly_the_measurements_of_their_protocol(experiment):
    runs = experiment["runs"]
    published = experiment["text"].split("## Published results, beside the numbers measured the same way")[1]
    shown, left_out = published.split("Published rows left out:")
    found = blocks(shown)
    assert set(found) == {"Method sweep", "Method bts", "Method median"}
    evaluations = {n for n, r in runs.items() if r.data.tags.get("depthbench.kind") == "evaluation"}
    for method, block in found.items():
        name = method.split()[1]
        assert "data_source `synthetic`, n_test `3`, " + ", ".join(
            f"{k} `{v}`" for k, v in zip(FIELDS, PROTOCOLS[name])) in block
        (first, *beside) = table_rows(block)
        assert first[:4] == [method, "published", "–", "–"]
        expected = {(n, f"`eval_m/{VARIANT[name]}/*`") for n in evaluations}
        if name == "sweep":  # the training runs too: the protocol they were tested under
            expected |= {(n, "`test_m/*`") for n in experiment["trained"]}
        assert {(r[0], r[3]) for r in beside} == expected, method
        for r in beside:
            prefix = r[3].strip("`*")
            assert r[4:10] == [f"{runs[r[0]].data.metrics[prefix + k]:.4f}" for k in SHOWN], (method, r[0])
    reasons = dict(line[2:].split(": ", 1) for line in left_out.strip().splitlines())
    assert "no run here was measured under its protocol" in reasons["Method cap 8"] and "cap `8`" in reasons[
        "Method cap 8"]
    assert reasons["Method 654 frames"].startswith("no run here was measured on its test set (data `synthetic`, 654")
    assert reasons["Method pooled"].startswith("it pools pixels") and "not stated" in reasons["Method unstated"]
    for nyu in ("BTS (DenseNet-161)", "AdaBins"):
        assert "NYU Depth v2's 654 official test frames" in reasons[nyu]
    assert len(reasons) == 6 + 4  # every committed NYU row and the four made-up rows no run matches


@pytest.mark.slow
def test_a_sweep_report_holds_the_evaluations_of_its_models(experiment, tmp_path):
    """--sweep: the sweep's runs and the evaluation of one of their models; not the folder, which names no run."""
    assert report_main(["--tracking-uri", experiment["uri"], "--sweep", "latest", "--out", str(tmp_path)]) == 0
    text = (tmp_path / "README.md").read_text()
    assert "and 1 evaluation of its models" in text and "4 runs selected: 4 complete" in text
    section = text.split("## Trained and evaluated models, by protocol")[1]
    model = f"eval-runs-{experiment['trained'][experiment['source']].info.run_id}-model"
    assert {r[0] for r in table_rows(section)} == {*experiment["trained"], model}


@pytest.mark.slow
def test_register_picks_the_best_training_run_never_an_evaluation(experiment, tmp_path):
    """The folder's evaluation scores best (the ground truth, wobbled) but has no model: --register skips
    evaluations."""
    runs = experiment["runs"]
    best = min(runs, key=lambda n: runs[n].data.metrics["test_norm/abs_rel"])
    assert best == "eval-folder-elsewhere"
    args = ["--tracking-uri", experiment["uri"], "--out", str(tmp_path)]
    assert report_main([*args, "--register", "depth"]) == 0
    version = MlflowClient(experiment["uri"]).get_model_version_by_alias("depth", "best")
    trained = experiment["trained"]
    assert version.run_id == min(trained.values(), key=lambda r: r.data.metrics["test_norm/abs_rel"]).info.run_id


def test_a_published_table_that_no_measurement_could_match_is_refused(tmp_path):
    """A typo in a protocol field would silently never match: the table is refused, naming the row and the fix."""
    path = published_table(tmp_path / "published.csv")
    assert len(load_published(path)) == 6 + 7
    table = pd.read_csv(path, dtype=str, keep_default_na=False)
    table.loc[6, "crop"], table.loc[7, "cap"] = "BTS", "ten"
    table.to_csv(tmp_path / "typos.csv", index=False)
    with pytest.raises(DepthbenchError, match=r"row 8 \(Method sweep\): crop='BTS' \(one of none, eigen, bts, or "
                                              r"unknown\) \| row 9 \(Method bts\): cap='ten'"):
        load_published(tmp_path / "typos.csv")
    table.drop(columns=["data_source"]).to_csv(tmp_path / "old.csv", index=False)
    with pytest.raises(DepthbenchError, match="lack the columns data_source"):
        load_published(tmp_path / "old.csv")
    uri = premade_store(tmp_path)
    fake_run(uri, snapshots=False, epochs=2, eval_every=1)
    with pytest.raises(DepthbenchError, match="typos.csv"):
        build(uri, tmp_path / "report", published_csv=tmp_path / "typos.csv")
    assert not (tmp_path / "report").exists()  # refused before anything is written
    assert report_main(["--tracking-uri", uri, "--published", str(tmp_path / "nowhere.csv")]) == 2


def test_training_runs_under_two_protocols_are_two_rows_of_table_2(tmp_path):
    """Seeds of one configuration tested under two crops (a sweep over data.eval.crop): two rows, never one mean, and
    no 'comparison' of a model with itself under another protocol."""
    uri = premade_store(tmp_path)
    for seed, abs_rel in ((0, 0.2), (1, 0.22)):
        fake_run(uri, seed=seed, abs_rel=abs_rel, snapshots=False, epochs=2, eval_every=1)
    MlflowClient(uri).set_tag(fake_run(uri, seed=0, abs_rel=0.3, snapshots=False, epochs=2, eval_every=1),
                              "eval.crop", "eigen")
    text = build(uri, tmp_path / "report", n_boot=100).read_text()
    table2 = text.split("## Table 2")[1].split("### The same in metres")[0]
    assert "| pure · rmse · filled gt, crop eigen, output | none | 1 | 0.3000 |" in table2
    assert "| pure · rmse · filled gt, crop none, output | none | 2 | 0.2100 ± 0.0141 |" in table2
    assert "protocol=" not in text.split("## How sure each comparison is")[1].split("## Figures")[0]

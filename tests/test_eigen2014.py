"""Model 0 (model=eigen2014): Eigen, Puhrsch & Fergus 2014's coarse + fine networks.

Its parameter count is checked against a layer table written here from the paper's layer sizes, not
from the code; its stages train what they say; a smoke schedule trains it to a FINISHED run.
"""
import math

import pytest
import torch

from depthbench.errors import DepthbenchError
from depthbench.models import count_parameters
from depthbench.models.summary import layer_table, markdown_table
from depthbench.config.rules import check
from tests.helpers import option, EIGEN2014_FAST

# The paper's layers (Fig. 1): (name, kernel, in, out) for convs, (name, in, out) for fully connected.
# coarse5's map is 8×6 (W×H) in the figure, so fc6 sees 256·6·8 inputs; fc7's 4070 outputs are the 74×55 map.
PUBLISHED_CONVS = [("coarse1", 11, 3, 96), ("coarse2", 5, 96, 256), ("coarse3", 3, 256, 384), ("coarse4", 3, 384, 384),
                   ("coarse5", 3, 384, 256), ("fine1", 9, 3, 63), ("fine3", 5, 64, 64), ("fine4", 5, 64, 1)]
PUBLISHED_FCS = [("coarse6", 256 * 6 * 8, 4096), ("coarse7", 4096, 74 * 55)]
PUBLISHED_MAPS = {"coarse.pool1": (27, 37), "coarse.conv2": (27, 37), "coarse.conv3": (13, 18),
                  "coarse.conv4": (13, 18),
                  "coarse.pool5": (6, 8), "fine1.pool1": (55, 74), "fine.conv4": (55, 74)}  # (H, W) of the figure's W×H
FINE = ("fine1.", "fine.")


def published_count() -> int:
    convs = sum(k * k * cin * cout + cout for _, k, cin, cout in PUBLISHED_CONVS)
    return convs + sum(i * o + o for _, i, o in PUBLISHED_FCS)


def test_parameter_count_is_the_published_layer_tables(capsys):
    model = option("model", "eigen2014")
    n = count_parameters(model)
    with capsys.disabled():
        print(f"\nmodel=eigen2014: {n:,} parameters (published layer sizes: {published_count():,})")
    assert n == published_count() == 70_877_171
    rows = {name: (shape, params) for name, _, shape, params in layer_table(model)}
    assert sum(p for _, p in rows.values()) == n and f"**{n:,}**" in markdown_table(model)
    for name, hw in PUBLISHED_MAPS.items():
        assert rows[name][0][1:] == hw, name
    ours = [p for name, (_, p) in rows.items() if p]
    assert ours == [k * k * cin * cout + cout for _, k, cin, cout in PUBLISHED_CONVS[:5]] + \
        [i * o + o for _, i, o in PUBLISHED_FCS] + [k * k * cin * cout + cout for _, k, cin,
                                                    cout in PUBLISHED_CONVS[5:]]
    # the symmetric reading of coarse5 (padding 1 both ways) makes the map 9×6 and fc6 1,536·4,096 weights larger
    assert count_parameters(option("model", "eigen2014", coarse5_padding=(1, 1))) - n == 256 * 6 * 4096


def _trainable(model) -> set[str]:
    return {k for k, p in model.named_parameters() if p.requires_grad}


def test_stages_train_what_they_say(tmp_path):
    torch.manual_seed(0)
    joint, coarse = option("model", "eigen2014"), option("model", "eigen2014", stage="coarse")
    names = {k for k, _ in joint.named_parameters()}
    assert _trainable(joint) == names
    assert _trainable(coarse) == {k for k in names if k.startswith("coarse.")}
    x = torch.rand(2, 3, 228, 304)
    coarse.eval()
    with torch.no_grad():  # stage=coarse predicts the coarse map itself
        assert torch.allclose(coarse(x), torch.exp(coarse.forward_coarse(coarse.normalize(x))))
    torch.save({"model": coarse.state_dict(), "epochs": 1}, tmp_path / "final.pt")  # as a run's checkpoints/final.pt
    fine = option("model", "eigen2014", stage="fine", coarse_from=str(tmp_path / "final.pt")).train()
    assert _trainable(fine) == {k for k in names if k.startswith(FINE)}
    assert not fine.coarse.training and fine.fine.training  # the frozen coarse net keeps dropout off
    for k, v in coarse.coarse.state_dict().items():
        assert torch.equal(fine.coarse.state_dict()[k], v)
    fine(x).mean().backward()
    assert all(p.grad is None for p in fine.coarse.parameters())
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in fine.fine.parameters())


def test_stage_fine_without_coarse_weights_is_refused_before_a_run(make_cfg, tmp_path):
    with pytest.raises(DepthbenchError, match=r"model.net.stage=fine but model.net.coarse_from is null.*stage=coarse"):
        check(make_cfg(*EIGEN2014_FAST, "model.net.stage=fine"))
    with pytest.raises(DepthbenchError, match=r"model.net.coarse_from=\S*nowhere.pt is not a file"):
        check(make_cfg(*EIGEN2014_FAST, "model.net.stage=fine", f"model.net.coarse_from={tmp_path / 'nowhere.pt'}"))
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    with pytest.raises(DepthbenchError, match="cannot be read"):
        option("model", "eigen2014", stage="fine", coarse_from=str(tmp_path / "junk.pt"))


def test_smoke_schedule_trains_model0_with_silog(make_cfg):
    from mlflow.tracking import MlflowClient

    from depthbench.runner import run
    from depthbench.tracking import resolve_uri

    cfg = make_cfg(*EIGEN2014_FAST)
    assert (cfg.model.name, cfg.model.net.stage, cfg.loss.name, cfg.loss.fn.lam) == ("eigen2014", "joint", "silog", 0.5)
    result = run(cfg)
    assert all(math.isfinite(result[f"test_norm/{m}"]) for m in ("abs_rel", "rmse", "delta1"))
    finished = MlflowClient(resolve_uri(cfg.tracking)).get_run(result["run_id"])
    assert finished.info.status == "FINISHED"
    params = finished.data.params
    assert params["n_parameters"] == params["n_trainable"] == str(published_count())
    assert (params["model"], params["model.net.stage"], params["loss"]) == ("eigen2014", "joint", "silog")


def test_the_metres_table_sets_eigen_et_als_own_numbers_beside_model0_only():
    from depthbench.report import paper, tables
    from tests.helpers import frame, run_row

    runs = frame(run_row("e", model="eigen2014", loss="silog", n_parameters=published_count()), run_row("p"))
    metres = tables.table2(runs, "m").set_index("model")
    published = ["published_abs_rel", "published_rmse", "published_delta1"]
    assert metres.loc["eigen2014", published].tolist() == [0.215, 0.907, 0.611]
    assert metres.loc["pure", published].isna().all()
    # not the paper's Table 2
    assert math.isnan(tables.table2(runs).set_index("model").loc["eigen2014", "paper_abs_rel"])
    assert "654" in paper.PUBLISHED["eigen2014"]["protocol"] and paper.MODEL_NAMES["eigen2014"].startswith("Model 0")


@pytest.mark.slow
def test_the_model0_study_runs_one_seed_and_its_report_has_a_model0_row(tmp_path, frame_cache):
    """The study at smoke size, SILog loss, seed 0: three jobs (Models 1, 2, 0) under one parent, and its report."""
    import os
    import subprocess
    import sys

    from mlflow.tracking import MlflowClient

    from depthbench import tracking
    from tests.conftest import TINY

    env = {k: v for k, v in os.environ.items() if k not in (tracking.PARENT_ENV, "MLFLOW_TRACKING_URI")}
    out = subprocess.run([sys.executable, "-m", "depthbench", "-m", "experiment=model0_vs_paper", "loss=silog",
                          "trainer.seed=0", *TINY, *EIGEN2014_FAST[2:], f"data.source.cache_dir={frame_cache}",
                          f"trainer.cache_dir={frame_cache}"],
                         cwd=tmp_path, env={**env, "TQDM_DISABLE": "1", "MLFLOW_DISABLE_TELEMETRY": "true"},
                         capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    client = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    runs = client.search_runs([client.get_experiment_by_name("depthbench").experiment_id])
    (parent,) = [r for r in runs if r.data.tags.get("sweep") == "true"]
    children = [r for r in runs if r is not parent]
    assert sorted(r.data.params["model"] for r in children) == ["eigen2014", "pure", "transfer"]
    assert {r.info.status for r in children} == {"FINISHED"}
    assert all(r.data.tags.get("mlflow.parentRunId") == parent.info.run_id for r in children)
    text = (tmp_path / "reports" / "model0_vs_paper" / "README.md").read_text()
    assert "## Model 1 vs Model 2 (and Model 0, Eigen et al. 2014)" in text
    assert f"| eigen2014 · silog (Model 0) | 1 | {published_count():,} | – |" in text  # beside Models 1 and 2
    assert "| pure · silog (Model 1) |" in text and "| transfer · silog (Model 2) |" in text
    assert "published Abs Rel | published RMSE | published δ1" in text and "| 0.215 | 0.907 | 0.611 |" in text
    assert "Published Model 0 (Eigen et al. 2014) values: Eigen et al. 2014's own NYU Depth v2 result" in text


@pytest.mark.slow
def test_the_published_two_step_training_is_two_jobs(make_cfg, tmp_path):
    """stage=coarse, then stage=fine from that run's checkpoints/final.pt: the coarse weights arrive frozen."""
    from mlflow.tracking import MlflowClient

    from depthbench.runner import run
    from depthbench.tracking import resolve_uri

    first_cfg = make_cfg(*EIGEN2014_FAST, "model.net.stage=coarse")
    client = MlflowClient(resolve_uri(first_cfg.tracking))
    first = run(first_cfg)["run_id"]
    weights = client.download_artifacts(first, "checkpoints/final.pt", str(tmp_path))
    second = run(make_cfg(*EIGEN2014_FAST, "model.net.stage=fine", f"model.net.coarse_from={weights}"))["run_id"]
    n_fine = sum(k * k * cin * cout + cout for name, k, cin, cout in PUBLISHED_CONVS if name.startswith("fine"))
    params = {r: client.get_run(r).data.params for r in (first, second)}
    assert params[first]["n_trainable"] == str(published_count() - n_fine)  # the coarse network alone
    assert params[second]["n_trainable"] == str(n_fine) == "119437"        # the fine network alone
    assert params[second]["model.net.coarse_from"] == weights
    coarse = torch.load(weights, weights_only=True)["model"]
    (tmp_path / "second").mkdir()
    fine = torch.load(client.download_artifacts(second, "checkpoints/final.pt", str(tmp_path / "second")),
                      weights_only=True)["model"]
    for k, v in fine.items():
        assert torch.equal(v, coarse[k]) == k.startswith("coarse."), k  # coarse unchanged, fine trained

"""The report's tables and statistics as pure functions of in-memory frames, value by value (no store:
fast enough for scripts/mutation.sh to rerun per mutant)."""
import math

import numpy as np
import pandas as pd
import pytest

from depthbench.report import paper, stats, tables
from tests.helpers import PHASES, run_row, frame


def _images(run_id, values, metric="abs_rel", unit="norm"):
    return pd.DataFrame({"run_id": run_id, "epoch": 4, "index": np.arange(len(values)), f"{metric}_{unit}": values})


# -- tables ----------------------------------------------------------------------------------------

def test_complete_needs_finished_and_a_final_metric():
    runs = frame(run_row("a"), run_row("b", status="FAILED"), run_row("c", **{"metric.test_norm/abs_rel": np.nan}))
    assert tables.complete(runs).tolist() == [True, False, False]
    assert not tables.complete(runs.drop(columns="metric.test_norm/abs_rel")).any()


def test_factors_and_labels_follow_what_varies():
    runs = frame(run_row("a", subset=32), run_row("b", subset=8), run_row("c", model="transfer", subset=8))
    assert tables.factors(runs) == ["model", "loss", "subset"]
    assert tables.factors(runs.iloc[:1]) == ["model", "loss"]
    # NaN counts
    assert tables.factors(frame(run_row("a"), run_row("b", precision=None))) == ["model", "loss", "precision"]
    out = tables.labelled(runs)
    assert list(out.index) == ["b", "a", "c"]  # subset 8 before 32: as numbers
    assert out["group"].tolist() == ["pure · rmse · n8", "pure · rmse · n32", "transfer · rmse · n8"]


def test_representatives_are_the_lowest_complete_seed_of_each_configuration():
    runs = frame(run_row("a", seed=2), run_row("b", seed=1), run_row("c", seed=0, status="FAILED"),
                  run_row("d", model="transfer", seed=5))
    assert tables.representatives(runs) == ["b", "d"]


def test_epoch_curve_counts_epochs_and_joins_test_epochs():
    curves = pd.DataFrame([
        ("a", "train/epoch_loss", 8, 0.5), ("a", "train/epoch_loss", 16, 0.4), ("a", "train/epoch_loss", 4, 0.6),
        ("b", "train/epoch_loss", 8, 0.9),
        ("a", "test/epoch", 16, 2.0), ("a", "test_norm/rmse", 16, 0.3), ("a", "test_norm/rmse", 12, 0.35),
    ], columns=["run_id", "key", "step", "value"])
    loss = tables.epoch_curve(curves, "train/epoch_loss")
    assert loss.values.tolist() == [["a", 1, 0.6], ["a", 2, 0.5], ["a", 3, 0.4], ["b", 1, 0.9]]
    rmse = tables.epoch_curve(curves, "test_norm/rmse")
    assert rmse.values.tolist() == [["a", 2, 0.3]] and rmse["epoch"].dtype == int  # step 12 has no test/epoch


def test_table1_lists_our_phases_beside_the_papers():
    t1 = tables.table1(frame(run_row("a"), run_row("b", seed=1)))
    assert t1["phase"].tolist() == [1, 2, 3] and t1["runs"].tolist() == [2, 2, 2]
    assert t1[["start", "end", "lr", "batch_size"]].iloc[:2].values.tolist() == [[0, 2, 1e-3, 4], [2, 4, 1e-4, 8]]
    assert t1.iloc[2][["start", "end", "lr", "batch_size"]].isna().all()  # ours has two phases, the paper three
    assert t1["paper_epochs"].tolist() == ["0–250", "250–750", "750–1750"]
    assert t1["paper_lr"].tolist() == [1e-3, 1e-3, 1e-4] and t1["paper_batch_size"].tolist() == [4, 16, 32]
    four = tables.table1(frame(run_row("a", phases=PHASES * 2)))
    assert len(four) == 4 and four["paper_epochs"].iloc[3] == "" and math.isnan(four["paper_lr"].iloc[3])


def test_stems_are_a_factor_only_when_they_vary_within_a_model():
    # pure (no stems) vs transfer (random stems): one factor, model; the labels stay "model · loss"
    assert tables.factors(frame(run_row("a"), run_row("b", model="transfer", freeze_backbone="True"))) == ["model",
                                                                                                           "loss"]
    runs = frame(*(run_row(f"{w}{f}{s}", model="transfer", seed=s, backbone_weights=w, freeze_backbone=f,
                           abs_rel=0.2 + s / 100)
                    for w in ("imagenet", "random") for f in ("True", "False") for s in (0, 1)))
    t2 = tables.table2(runs).set_index("group")  # four configurations of two seeds each, not one of eight
    assert list(t2.index) == ["transfer · rmse · imagenet stems · frozen=False",
                              "transfer · rmse · imagenet stems · frozen=True",
                              "transfer · rmse · random stems · frozen=False",
                              "transfer · rmse · random stems · frozen=True"]
    assert list(t2["n"]) == [2] * 4 and list(t2["stems"]) == ["imagenet", "imagenet", "random", "random"]


def test_table2_means_stds_and_the_papers_numbers():
    runs = frame(run_row("a", model="transfer", seed=0, abs_rel=0.20, rmse=0.10),
                  run_row("b", model="transfer", seed=3, abs_rel=0.24, rmse=0.12),
                  run_row("c", abs_rel=0.3, rmse=0.2), run_row("d", seed=9, status="FAILED", abs_rel=9.0))
    t2 = tables.table2(runs).set_index("group")
    assert list(t2.index) == ["pure · rmse", "transfer · rmse"]
    tr = t2.loc["transfer · rmse"]
    assert (tr["n"], tr["seeds"], tr["stems"], tr["model"], tr["loss"]) == (2, "0 3", "random", "transfer", "rmse")
    assert tr["abs_rel_mean"] == pytest.approx(0.22) and tr["abs_rel_std"] == pytest.approx(np.std([0.2, 0.24], ddof=1))
    assert tr["rmse_mean"] == pytest.approx(0.11) and tr["delta1_mean"] == pytest.approx(0.22 + 0.5)
    assert tr["paper_abs_rel"] == 0.1594 and tr["diff_abs_rel"] == pytest.approx(0.22 - 0.1594)
    assert tr["paper_rmse"] == 0.1158 and tr["diff_rmse"] == pytest.approx(0.11 - 0.1158)
    pure = t2.loc["pure · rmse"]
    assert pure["n"] == 1 and math.isnan(pure["abs_rel_std"]) and math.isnan(pure["paper_abs_rel"])
    metres = tables.table2(runs, "m").set_index("group")
    assert metres.loc["transfer · rmse", "rmse_mean"] == pytest.approx(0.44) and "paper_rmse" not in metres


def test_model_comparison_in_memory():
    runs = frame(run_row("p0", seed=0, abs_rel=0.3, rmse=0.2), run_row("p1", seed=1, abs_rel=0.32, rmse=0.22),
                  run_row("t0", model="transfer", abs_rel=0.2, rmse=0.1), run_row("z0", loss="silog", abs_rel=0.25))
    # z0 sorts last by id but before t0 by configuration: the finals must follow the ids
    losses = {"p0": [0.9, 0.5, 0.30, 0.20], "p1": [0.8, 0.6, 0.4, 0.30], "t0": [0.5, 0.26, 0.25, 0.24],
              "z0": [3.0, 2.0, 1.0, 1.0]}
    curves = pd.DataFrame([(r, "train/epoch_loss", 8 * (e + 1), v) for r, vs in losses.items() for e,
                           v in enumerate(vs)],
                          columns=["run_id", "key", "step", "value"])
    mc = tables.model_comparison(runs, curves).set_index("group")
    assert list(mc.index) == ["pure · rmse", "transfer · rmse", "pure · silog"]
    threshold = 1.1 * max(np.mean([0.2, 0.3]), 0.24)  # per loss: 1.1 × the worst configuration's mean final loss
    p, t = mc.loc["pure · rmse"], mc.loc["transfer · rmse"]
    assert p["loss_threshold"] == t["loss_threshold"] == pytest.approx(threshold)
    assert p["final_loss"] == pytest.approx(0.25) and t["final_loss"] == pytest.approx(0.24)
    # over the seeds that reached it: p0 at epoch 4, p1 never (its 0.30 stays above 0.275)
    assert p["epochs_to_threshold"] == 4 and t["epochs_to_threshold"] == 2  # 0.26 ≤ 0.275
    assert (p["n"], t["n"], p["parameters"], t["paper_parameters"]) == (2, 1, 711_697, 3_725_717)
    assert p["abs_rel"] == pytest.approx(0.31) and p["rmse"] == pytest.approx(0.21) and p["wall_s"] == 90.0
    s = mc.loc["pure · silog"]
    assert s["loss_threshold"] == pytest.approx(1.1) and s["epochs_to_threshold"] == 3 and s["model"] == "pure"
    assert tables.model_comparison(runs, curves, margin=1.0).loc[1, "epochs_to_threshold"] == 3  # 0.25 at 0.25


def test_incomplete_runs_say_why():
    runs = frame(run_row("a"), run_row("b", status="RUNNING"), run_row("c", status="FAILED", error="boom"),
                  run_row("d", status="FAILED"), run_row("e", **{"metric.test_norm/abs_rel": np.nan}))
    curves = pd.DataFrame([("b", "train/epoch_loss", s, 1.0) for s in (8, 16, 24)],
                          columns=["run_id", "key", "step", "value"])
    bad = tables.incomplete(runs, curves).set_index("run_id")
    assert list(bad.index) == ["b", "c", "d", "e"] and bad.loc["b", "last_epoch"] == 3
    assert "still RUNNING" in bad.loc["b", "reason"] and "kill -9" in bad.loc["b", "reason"]
    assert bad.loc["c", "reason"] == "boom" and bad.loc["d", "reason"] == "no error recorded"
    assert bad.loc["e", "reason"] == "finished without final test metrics" and bad.loc["e", "status"] == "FINISHED"
    assert math.isnan(bad.loc["c", "last_epoch"]) and bad.loc["c", "name"] == "pure-rmse-s0"


# -- statistics ------------------------------------------------------------------------------------

def test_resample_counts_are_draws_with_replacement():
    counts = stats.resample_counts(7, 50, 3)
    assert counts.shape == (50, 7) and (counts.sum(1) == 7).all()
    draws = np.random.default_rng(3).integers(0, 7, size=(50, 7))
    assert np.array_equal(counts, np.stack([np.bincount(d, minlength=7) for d in draws]))


def test_paired_bootstrap_intervals():
    assert stats.paired_bootstrap(np.full(20, 0.01)) == pytest.approx((0.01, 0.01, 0.01))
    diff = np.random.default_rng(0).normal(0.5, 1, 400)
    d, lo, hi = stats.paired_bootstrap(diff, n_boot=4000)
    assert d == pytest.approx(diff.mean()) and lo < d < hi
    se = diff.std(ddof=1) / 20
    assert lo == pytest.approx(d - 1.96 * se, abs=0.3 * se) and hi == pytest.approx(d + 1.96 * se, abs=0.3 * se)
    d50, lo50, hi50 = stats.paired_bootstrap(diff, n_boot=4000, level=0.5)
    assert hi50 - lo50 == pytest.approx(2 * 0.674 * se, rel=0.15)
    batch = stats.paired_bootstrap(np.stack([diff, 2 * diff], axis=1), n_boot=4000)
    assert [b[0] for b in batch] == pytest.approx([d, lo, hi]) and [b[1] for b in batch] == pytest.approx(
        [2 * d, 2 * lo, 2 * hi])
    assert stats.paired_bootstrap(diff, n_boot=4000, seed=1) != (d, lo, hi)


def test_comparisons_pair_images_over_seeds_and_one_factor():
    runs = frame(run_row("a0", seed=0), run_row("a1", seed=1), run_row("b0", loss="rmsle"),
                  run_row("c0", model="transfer", loss="rmsle"), run_row("x", loss="rmsle", status="FAILED"))
    base = np.linspace(0.1, 0.5, 6)
    per_image = pd.concat([_images("a0", base), _images("a1", base + 0.02), _images("b0", base - 0.05),
                           _images("c0", base[:4] + 0.1), _images("x", base + 5)], ignore_index=True)
    c = stats.comparisons(runs, per_image, metrics=("abs_rel",), n_boot=500)
    assert len(c) == 2  # pure·rmse vs transfer·rmsle differs in two factors: no row
    loss = c[c["factor"] == "loss"].iloc[0]
    assert (loss["a"], loss["b"], loss["context"], loss["metric"], loss["unit"]) == (
        "RMSE", "RMSLE", "Model 1 (pure CNN)", "abs_rel", "norm")
    assert (loss["n_images"], loss["runs_a"], loss["runs_b"]) == (6, 2, 1)
    assert loss["diff"] == pytest.approx(-0.06) and loss["lo"] == pytest.approx(-0.06) and loss["significant"]
    assert loss["sentence"] == ("RMSLE vs RMSE on Model 1 (pure CNN): Abs Rel -0.0600 [-0.0600, -0.0600] — "
                                "significant: RMSLE is better (6 test images, 2 vs 1 runs).")
    model = c[c["factor"] == "model"].iloc[0]
    assert (model["a"], model["b"], model["context"], model["n_images"]) == (
        "Model 1 (pure CNN)", "Model 2 (transfer)", "RMSLE", 4)  # the images both have
    assert model["diff"] == pytest.approx(0.15) and model["significant"] and model["sentence"].endswith(
        "— significant: Model 1 (pure CNN) is better (4 test images, 1 vs 1 runs).")
    noisy = per_image.assign(abs_rel_norm=per_image["abs_rel_norm"] + np.where(
        per_image["run_id"] == "b0", np.tile([0.3, -0.3], len(per_image) // 2), 0))
    shaky = stats.comparisons(runs, noisy, metrics=("abs_rel",), n_boot=500)
    shaky = shaky[shaky["factor"] == "loss"].iloc[0]
    assert shaky["lo"] < 0 < shaky["hi"] and not shaky["significant"] and shaky["sentence"].endswith(
        "— not significant (6 test images, 2 vs 1 runs).")


def test_comparisons_skip_pairs_without_two_shared_images_or_the_metric():
    runs = frame(run_row("a"), run_row("b", loss="rmsle"), run_row("c", subset=8))
    per_image = pd.concat([_images("a", [0.1, 0.2]), _images("b", [0.3]), _images("c", [0.4, 0.6])])
    c = stats.comparisons(runs, per_image, metrics=("abs_rel", "rmse"), n_boot=200)
    # rmse vs rmsle shares one image, rmsle vs n8 differs in two factors: only n8 vs n32 is left
    assert c[["factor", "a", "b", "context"]].values.tolist() == [["subset", "subset=8", "subset=32",
                                                                   "Model 1 (pure CNN), RMSE"]]
    assert c["diff"].iloc[0] == pytest.approx(0.15 - 0.5)
    assert stats.comparisons(runs, per_image, metrics=("rmse",), n_boot=200).empty  # no rmse column
    metres = stats.comparisons(runs, _images("a", [0.1, 0.2], unit="m").pipe(
        lambda f: pd.concat([f, _images("c", [0.2, 0.4], unit="m")])), unit="m", metrics=("abs_rel",), n_boot=200)
    assert metres["unit"].tolist() == ["m"] and metres["diff"].abs().iloc[0] == pytest.approx(0.15)


def test_names_of_factor_values():
    assert stats.factor_name("model", "transfer") == paper.MODEL_NAMES["transfer"] and stats.factor_name("model",
                                                                                                         "x") == "x"
    assert stats.factor_name("loss", "silog") == "SILog" and stats.factor_name("loss", "new") == "new"
    assert stats.factor_name("subset", 8) == "subset=8"


# -- edges the mutation run found unpinned ---------------------------------------------------------

def test_runs_missing_a_factor_value_still_form_a_configuration():
    """Older runs log no precision (NaN): they are a configuration of their own, compared and tabled."""
    runs = frame(run_row("a", precision=None, abs_rel=0.3, backbone_weights=None), run_row("b", abs_rel=0.2),
                  run_row("c", schedule=None))
    t2 = tables.table2(runs).set_index("group")
    assert t2["n"].sum() == 3 and t2.loc["pure · rmse · quick · nan", "stems"] == "?"
    assert tables.table1(runs)["runs"].sum() == 3 * 3  # each schedule's rows, the unnamed one included
    assert tables.table1(runs)["schedule"].tolist()[:3] == ["quick"] * 3
    per_image = pd.concat([_images("a", [0.3, 0.4]), _images("b", [0.1, 0.2])])
    c = stats.comparisons(runs, per_image, metrics=("abs_rel",), n_boot=200)
    assert c["factor"].tolist() == ["precision"] and c["diff"].iloc[0] == pytest.approx(0.2)


def test_runs_with_other_stems_are_other_configurations():
    # e.g. pretrained=auto that found ImageNet files on one host and not on another: never averaged together
    runs = frame(run_row("a", model="transfer", backbone_weights="imagenet"), run_row("b", model="transfer", seed=1),
                  run_row("c", model="transfer", seed=2, backbone_weights=None))
    assert tables.table2(runs)["stems"].tolist() == ["imagenet", "random", "?"]


def test_a_nan_seed_makes_its_configurations_numbers_nan():
    runs = frame(run_row("a", abs_rel=0.2), run_row("b", seed=1, abs_rel=0.3, **{"metric.test_norm/rmse": np.nan}))
    (t2,) = tables.table2(runs).itertuples()
    assert t2.abs_rel_mean == pytest.approx(0.25) and math.isnan(t2.rmse_mean) and math.isnan(t2.rmse_std)
    (t3,) = tables.table2(pd.concat([runs, frame(run_row("c", seed=2))])).itertuples()  # two finite seeds and a NaN
    assert math.isnan(t3.rmse_mean) and math.isnan(t3.rmse_std) and t3.abs_rel_std == pytest.approx(np.std([0.2, 0.3,
                                                                                                            0.2],
                                                                                                           ddof=1))
    curves = pd.DataFrame([("a", "train/epoch_loss", 8, 0.5), ("b", "train/epoch_loss", 8, np.nan)],
                          columns=["run_id", "key", "step", "value"])
    (mc,) = tables.model_comparison(runs, curves).itertuples()
    assert math.isnan(mc.rmse) and math.isnan(mc.final_loss) and mc.abs_rel == pytest.approx(0.25)
    runs.loc["b", "metric.test_norm/abs_rel"] = 0.3
    runs.loc["a", "metric.test_norm/rmse"] = np.nan
    assert math.isnan(tables.model_comparison(runs, curves).iloc[0]["rmse"])


def test_model_comparison_rows_keep_the_configuration_order_and_name_their_loss():
    runs = frame(run_row("b", subset=32), run_row("a", subset=8), run_row("z", model="resnet", subset=8))
    curves = pd.DataFrame([(r, "train/epoch_loss", 8, 0.5) for r in ("a", "b", "z")],
                          columns=["run_id", "key", "step", "value"])
    mc = tables.model_comparison(runs, curves)
    assert mc["group"].tolist() == ["pure · rmse · n8", "pure · rmse · n32", "resnet · rmse · n8"]  # 8 before 32
    assert mc["loss"].tolist() == ["rmse"] * 3 and math.isnan(mc["paper_parameters"].iloc[2])
    only = tables.model_comparison(runs.loc[["z"]], curves)
    assert math.isnan(only["paper_parameters"].iloc[0])  # NaN, not None: the markdown tests v == v


def test_the_running_reason_reads_in_full():
    bad = tables.incomplete(frame(run_row("a", status="RUNNING")),
                            pd.DataFrame(columns=["run_id", "key", "step", "value"]))
    assert bad["reason"].tolist() == [
        "still RUNNING: in progress, or its process was killed (kill -9) before it could close"]


def test_the_bootstrap_defaults_to_10000_resamples_and_passes_n_boot_on():
    diff = np.random.default_rng(2).normal(0, 1, 30)
    assert stats.paired_bootstrap(diff) == stats.paired_bootstrap(diff, n_boot=10_000)
    assert stats.paired_bootstrap(diff) != stats.paired_bootstrap(diff, n_boot=10_001)
    runs = frame(run_row("a"), run_row("b", loss="rmsle"))
    per_image = pd.concat([_images("a", np.zeros(30)), _images("b", diff)])
    c = stats.comparisons(runs, per_image, metrics=("abs_rel",), n_boot=300).iloc[0]
    assert (c["diff"], c["lo"], c["hi"]) == pytest.approx(stats.paired_bootstrap(diff, n_boot=300), abs=1e-12)
    default = stats.comparisons(runs, per_image, metrics=("abs_rel",)).iloc[0]
    assert (default["lo"], default["hi"]) == pytest.approx(stats.paired_bootstrap(diff)[1:], abs=1e-12)


def test_float32_differences_are_averaged_in_float64():
    diff = np.random.default_rng(3).uniform(0, 1, 1001).astype(np.float32)
    assert stats.paired_bootstrap(diff)[0] == diff.astype(np.float64).mean()


def test_an_interval_touching_zero_is_not_significant():
    """One image of 20 differs: 36 % of resamples miss it, so one end of the interval is exactly 0."""
    runs = frame(run_row("a"), run_row("b", loss="rmsle"), run_row("c", loss="silog"))
    ups = np.r_[np.zeros(19), 0.1]
    per_image = pd.concat([_images("a", np.zeros(20)), _images("b", ups), _images("c", -ups)])
    c = stats.comparisons(runs, per_image, metrics=("abs_rel",), n_boot=2000).set_index(["a", "b"])
    c = c.loc["RMSE"]
    assert c.loc["RMSLE", "lo"] == 0.0 and c.loc["RMSLE", "hi"] > 0 and not c.loc["RMSLE", "significant"]
    assert c.loc["SILog", "hi"] == 0.0 and c.loc["SILog", "lo"] < 0 and not c.loc["SILog", "significant"]
    assert c["sentence"].str.contains("— not significant").all()


def test_a_metric_missing_for_one_pair_does_not_drop_the_others():
    runs = frame(run_row("a"), run_row("b", loss="rmsle"))
    rmse_a = _images("a", [0.1, 0.2], metric="rmse")
    per_image = pd.concat([_images("a", [0.1, 0.2]).assign(rmse_norm=[0.3, 0.4]),
                           _images("b", [0.2, 0.4]).assign(rmse_norm=np.nan)])
    c = stats.comparisons(runs, per_image, metrics=("rmse", "abs_rel"), n_boot=200)
    assert c["metric"].tolist() == ["abs_rel"] and c["diff"].iloc[0] == pytest.approx(0.15)
    one = pd.concat([_images("a", [0.1, 0.2]).assign(rmse_norm=[0.3, 0.4]),
                     _images("b", [0.2, 0.4]).assign(rmse_norm=[0.5, np.nan])])
    c = stats.comparisons(runs, one, metrics=("rmse", "abs_rel"), n_boot=200)
    assert c["metric"].tolist() == ["abs_rel"] and rmse_a is not None  # one shared rmse image: too few

"""The benchmark's verdicts: each target read against the right peak, and the precision check's power."""
import statistics

import numpy as np
import pytest

from benchmarks.precision_check import paired_summary
from benchmarks.speed import peak_target

NO_AMX = {"matmul_fp32": 86.0, "matmul_bf16": 0.9}  # the 2-core AMD EPYC of reports/bench/README.md
FAST_BF16 = {"matmul_fp32": 100.0, "matmul_bf16": 150.0}


def test_the_bf16_target_divides_bf16_throughput_by_the_bf16_peak():
    # fp32 at 90 GFLOP/s is 60 % of this bf16 peak, but bf16 itself trains at 40 % of it: missed
    line = peak_target("pure", {"fp32": 90.0, "bf16": 60.0}, FAST_BF16)
    assert "40 % of 150.0 — missed" in line and "fp32 trains at 90.0 GFLOP/s, 90 % of the fp32 matmul peak" in line
    assert "— reached" in peak_target("pure", {"fp32": 90.0, "bf16": 75.0}, FAST_BF16)  # 50 %: reached


def test_a_machine_without_fast_bf16_says_the_target_does_not_apply():
    line = peak_target("transfer", {"fp32": 73.0, "bf16": 0.8}, NO_AMX)
    assert "not applicable on this machine" in line and "reached" not in line and "missed" not in line
    assert "85 % of the fp32 matmul peak (86.0)" in line


def test_a_bf16_target_without_a_bf16_row_is_not_measured():
    line = peak_target("transfer", {"fp32": 90.0, "bf16": None}, FAST_BF16)
    assert "not measured" in line and "--bf16-models transfer" in line and "reached" not in line


def test_the_paired_precision_check_sees_a_small_shift_the_seed_spread_hides():
    """Seeds spread the metric by sd 0.07 (as reports/bench/precision.md measured); bf16 adds +0.01 with
    rounding noise sd 0.002 per seed. Paired, 8 seeds see it; unpaired, the spread hides it."""
    rng = np.random.default_rng(0)
    fp32 = list(0.38 + rng.normal(0, 0.07, 8))
    bf16 = [v + 0.01 + e for v, e in zip(fp32, rng.normal(0, 0.002, 8))]
    p = paired_summary(fp32, bf16)
    assert p["n"] == 8 and p["lo"] > 0 and p["delta"] == pytest.approx(0.01, abs=0.003)
    assert p["mdd"] == pytest.approx(1.1528 * p["sd"], rel=1e-3) and p["mdd"] < 0.01
    unpaired_2se = 2 * (statistics.stdev(fp32) ** 2 / 8 + statistics.stdev(bf16) ** 2 / 8) ** 0.5
    assert abs(p["delta"]) < unpaired_2se / 3  # the unpaired criterion |Δ| ≤ 2·SE calls it "the same", by far


def test_the_paired_check_needs_two_seeds_and_equal_lengths():
    with pytest.raises(ValueError):
        paired_summary([0.3], [0.31])
    with pytest.raises(ValueError):
        paired_summary([0.3, 0.2], [0.31])

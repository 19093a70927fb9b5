"""eval.stats: bootstrap intervals of positive quantities, stratified resampling, paired log ratios, decisions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from eval.metrics import mean_interval
from eval.stats import (
    BETTER,
    MIN_N,
    RATIO_CAP,
    TOO_FEW,
    UNDECIDED,
    WORSE,
    Paired,
    Summary,
    bootstrap_interval,
    decide,
    iqm,
    paired,
    strata_groups,
    summarize,
)


def test_a_heavy_tailed_positive_mean_gets_a_positive_interval_where_t_crosses_zero():
    values = [0.1] * 8 + [50.0]  # one hard member holds most of the mean
    _, t_ci, _ = mean_interval(values)
    assert t_ci is not None and t_ci[0] < 0.0  # the old interval ran below zero
    s = summarize(values, n_resamples=999)
    assert s.n == 9 and s.has_interval and 0.0 < s.low <= s.mean <= s.high
    assert s.median == pytest.approx(0.1) and s.iqm == pytest.approx(0.1) and s.max == 50.0
    assert summarize(values, n_resamples=999) == s  # seeded: the same interval every time
    assert "(" in s.cell() and "too few" not in s.cell()


def test_iqm_and_too_few_values():
    assert iqm(np.arange(1.0, 9.0)) == pytest.approx(4.5)  # the middle half of 1..8: 3, 4, 5, 6
    s = summarize([0.03, 0.04, 0.05])
    assert s.n == 3 and not s.has_interval and math.isnan(s.low)
    assert s.cell(noun="seeds") == "0.04 (3 seeds: 0.03 .. 0.05, too few for an interval)"
    assert summarize([]).cell() == "n/a" and summarize([2.0]).cell() == "2"
    assert summarize([1.0, math.nan] * 5).n == 5  # NaN left out
    assert bootstrap_interval(np.ones(MIN_N - 1)) is None
    assert Summary.from_dict(s.to_dict()) == s


def test_strata_pool_singletons_and_keep_the_composition():
    groups = strata_groups(["a", "a", "b", "c", "d", "d"], 6)
    assert [g.tolist() for g in groups] == [[0, 1], [4, 5], [2, 3]]
    assert [g.tolist() for g in strata_groups(["a", "a", "a", "b"], 4)] == [[0, 1, 2, 3]]
    with pytest.raises(ValueError, match="strata has 2 labels for 3 values"):
        strata_groups(["a", "b"], 3)
    # two families of constant values: every stratified resample has the same mean, a plain one does not
    values = [1.0] * 8 + [3.0] * 8
    fam = ["x"] * 8 + ["y"] * 8
    lo, hi = bootstrap_interval(values, fam, n_resamples=999)  # type: ignore[misc]
    assert lo == pytest.approx(2.0) and hi == pytest.approx(2.0)
    lo, hi = bootstrap_interval(values, n_resamples=999)  # type: ignore[misc]
    assert lo < 1.9 and hi > 2.1


def test_bad_bootstrap_input_is_named():
    with pytest.raises(ValueError, match="finite values"):
        bootstrap_interval([1.0, math.nan] * 5)
    with pytest.raises(ValueError, match="level"):
        bootstrap_interval(np.ones(10), level=1.5)
    with pytest.raises(ValueError, match="n_resamples"):
        bootstrap_interval(np.ones(10), n_resamples=5)


def test_paired_log_ratios_decide_better_worse_and_not_distinguishable():
    rng = np.random.default_rng(7)
    b = np.exp(rng.normal(0.0, 1.0, 40))  # members of very different difficulty
    fam = [f"f{i % 4}" for i in range(40)]
    a = 0.5 * b * np.exp(rng.normal(0.0, 0.1, 40))  # A halves the error on every member
    p = paired(a, b, fam, labels=("A", "B"), n_resamples=999)
    assert p.decision == BETTER and p.high < 1.0 and 0.4 < p.ratio < 0.6 and p.wins == 40
    assert p.p_better == 1.0 and p.median_ratio == pytest.approx(math.exp(np.median(np.log(a / b))))
    # the smallest detectable ratio is exp(half-width) of the log-ratio interval
    assert p.detectable == pytest.approx(math.exp((math.log(p.high) - math.log(p.low)) / 2))
    assert paired(b, a, fam, n_resamples=999).decision == WORSE
    c = b * np.exp(rng.normal(0.0, 0.5, 40))  # no systematic difference
    q = paired(c, b, fam, n_resamples=999)
    assert q.decision == UNDECIDED and q.low < 1.0 < q.high
    few = paired(a[:5], b[:5])
    assert few.decision == TOO_FEW and math.isnan(few.low) and "too few" in few.cell()
    assert Paired.from_dict(p.to_dict()) == p


def test_paired_diverged_and_failed_members():
    b = np.linspace(1.0, 2.0, 10)
    a = b.copy()
    a[0] = math.nan  # A could not run there: left out
    broken_a = [False, True] + [False] * 8  # A diverged on member 1: counts as RATIO_CAP times worse
    broken_b = [False] * 9 + [True]
    both = [False] * 10
    p = paired(a, b, names=[f"m{i}" for i in range(10)], broken_a=broken_a, broken_b=broken_b, n_resamples=999)
    assert p.left_out == ("m0",) and p.n == 9 and p.losses == 1 and p.wins == 1 and p.ties == 7
    assert p.ratio == pytest.approx(1.0)  # +ln(cap) and -ln(cap) cancel
    both[2] = True
    p2 = paired(a, b, broken_a=both, broken_b=both)
    assert "2" in p2.left_out  # both diverged: left out
    huge = paired(np.full(8, 1e9), np.ones(8))
    assert huge.ratio == pytest.approx(RATIO_CAP)  # clipped
    with pytest.raises(ValueError, match="same members"):
        paired([1.0, 2.0], [1.0])
    with pytest.raises(ValueError, match="positive errors"):
        paired([-1.0], [1.0])


def test_decide():
    assert decide(0.5, 0.9, 20) == BETTER and decide(1.1, 2.0, 20) == WORSE
    assert decide(0.9, 1.1, 20) == UNDECIDED and decide(0.5, 0.9, MIN_N - 1) == TOO_FEW
    assert decide(math.nan, math.nan, 50) == TOO_FEW

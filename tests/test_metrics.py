"""Metrics on synthetic data with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from eval.metrics import METRICS, aggregate, episode_metrics, mean_interval, resolve_transient, rms, t_quantile

DT = 0.001


def _episode(n: int = 4000, **over):
    """Synthetic episode of n steps at 1 kHz: t = 0.001 .. n*0.001 s."""
    t = DT * np.arange(1, n + 1)
    base = dict(
        t=t,
        ee_error=np.full(n, 0.002),
        q_error=np.zeros((n, 2)),
        phi=np.zeros((n, 2)),
        phi_hat=np.zeros((n, 2)),
        current=np.zeros((n, 2)),
        saturated=np.zeros((n, 2), dtype=bool),
        compute_s=np.full(n, 5e-6),
    )
    base.update(over)
    return base


def test_metric_keys_are_the_documented_ones():
    m = episode_metrics(**_episode())
    assert set(m) == set(METRICS)
    for key, (shape, _, _) in METRICS.items():
        assert np.shape(m[key]) == shape, key
    # the required JSON keys
    for key in (
        "ee_rms_mm",
        "ee_max_mm",
        "q_rms_rad",
        "phi_tilde_rms",
        "current_peak_a",
        "saturation_fraction",
        "compute_us",
    ):
        assert key in m


def test_cartesian_error_before_and_after_transient():
    n = 4000
    ee = np.where(DT * np.arange(1, n + 1) <= 1.0, 0.05, 0.002)  # 50 mm during the first second, 2 mm after
    m = episode_metrics(**_episode(n, ee_error=ee), transient=1.0)
    assert m["ee_rms_mm"] == pytest.approx(2.0)
    assert m["ee_max_mm"] == pytest.approx(2.0)
    assert m["ee_max_mm_total"] == pytest.approx(50.0)
    # whole episode: 1000 samples at 50 mm and 3000 at 2 mm
    assert m["ee_rms_mm_total"] == pytest.approx(math.sqrt((1000 * 50**2 + 3000 * 2**2) / 4000))


def test_sinusoidal_joint_error_rms_is_amplitude_over_root_two():
    n = 4000
    t = DT * np.arange(1, n + 1)
    qe = np.stack([0.01 * np.sin(2 * np.pi * t), -0.03 * np.cos(2 * np.pi * 2 * t)], axis=1)  # whole periods
    m = episode_metrics(**_episode(n, q_error=qe), transient=0.0)
    np.testing.assert_allclose(m["q_rms_rad"], [0.01 / math.sqrt(2), 0.03 / math.sqrt(2)], rtol=1e-9)
    np.testing.assert_allclose(m["q_max_rad"], [0.01, 0.03], rtol=1e-6)


def test_phi_tilde_absolute_relative_and_final_window():
    n = 4000
    t = DT * np.arange(1, n + 1)
    phi = np.stack([3.0 * np.sin(2 * np.pi * t), 2.0 * np.ones(n)], axis=1)
    offset = np.where(t[:, None] > 3.0, 0.01, 0.1) * np.ones((1, 2))  # mismatch drops in the last second
    m = episode_metrics(**_episode(n, phi=phi, phi_hat=phi + offset), transient=1.0, final_window=1.0)
    # after the transient (t > 1 s): 2000 samples at 0.1 and 1000 samples at 0.01
    expect = math.sqrt((2000 * 0.1**2 + 1000 * 0.01**2) / 3000)
    np.testing.assert_allclose(m["phi_tilde_rms"], [expect, expect], rtol=1e-9)
    np.testing.assert_allclose(m["phi_tilde_rel"], [expect / (3 / math.sqrt(2)), expect / 2.0], rtol=1e-6)
    np.testing.assert_allclose(m["phi_tilde_rms_final"], [0.01, 0.01], rtol=1e-9)


def test_model_term_mismatch_uses_reference_or_phi_tilde():
    n = 3000
    t = DT * np.arange(1, n + 1)
    phi = np.stack([np.sin(t), np.cos(t)], axis=1)
    ref = np.full((n, 2), np.nan)
    ref[:, 0] = 5.0  # joint 1: the law's own term has a true counterpart; joint 2: none -> phi_hat - phi
    mt = np.stack([np.full(n, 5.2), np.full(n, 99.0)], axis=1)
    m = episode_metrics(**_episode(n, phi=phi, phi_hat=phi - 0.3), transient=1.0, model_term=mt, model_term_ref=ref)
    np.testing.assert_allclose(m["model_tilde_rms"], [0.2, 0.3], rtol=1e-9)
    m = episode_metrics(**_episode(n, phi=phi), transient=1.0)
    assert all(math.isnan(v) for v in m["model_tilde_rms"])


def test_no_model_estimate_gives_nan_phi_tilde():
    m = episode_metrics(**_episode(phi_hat=np.full((4000, 2), np.nan)), transient=1.0)
    assert all(math.isnan(v) for v in m["phi_tilde_rms"] + m["phi_tilde_rel"] + m["phi_tilde_rms_final"])
    assert math.isfinite(m["ee_rms_mm"])


def test_current_saturation_and_compute_time():
    n = 4000
    cur = np.zeros((n, 2))
    cur[:, 0] = 2.0 * np.sign(np.sin(np.arange(n)))  # |i1| = 2 A almost everywhere
    cur[100, 1] = -3.0
    sat = np.zeros((n, 2), dtype=bool)
    sat[:500, 0] = True
    sat[250:1000, 1] = True  # union of flagged steps: 0..999 -> 1000 of 4000
    cs = np.full(n, 20e-6)
    cs[0] = 1020e-6  # a slow first call
    m = episode_metrics(**_episode(n, current=cur, saturated=sat, compute_s=cs))
    np.testing.assert_allclose(m["current_peak_a"], [2.0, 3.0])
    np.testing.assert_allclose(m["current_rms_a"][1], 3.0 / math.sqrt(n))
    assert m["current_rms_a"][0] == pytest.approx(rms(cur[:, 0]))
    assert m["saturation_fraction"] == pytest.approx(0.25)
    assert m["compute_us"] == pytest.approx(20.0 + 1000.0 / n)


def test_empty_after_transient_window_is_nan_and_warned():
    m = episode_metrics(**_episode(300), transient=1.0)
    assert math.isnan(m["ee_rms_mm"]) and math.isnan(m["ee_max_mm"])
    assert math.isfinite(m["ee_rms_mm_total"])
    with pytest.warns(RuntimeWarning, match="window is empty"):
        resolve_transient(1.0, None, 0.3)


def test_resolve_transient():
    assert resolve_transient("period", 1.5, 10.0) == 1.5
    assert resolve_transient(None, None, 10.0) == 1.0
    assert resolve_transient(0.25, 1.5, 10.0) == 0.25
    with pytest.raises(ValueError, match="transient"):
        resolve_transient("soon", 1.5, 10.0)
    with pytest.raises(ValueError, match="transient"):
        resolve_transient(-1.0, 1.5, 10.0)


def test_mismatched_lengths_raise():
    ep = _episode(100)
    ep["compute_s"] = ep["compute_s"][:50]
    with pytest.raises(ValueError, match="samples"):
        episode_metrics(**ep)


def test_t_quantile_matches_scipy():
    from scipy import stats

    for df in (1, 2, 4, 9, 10, 11, 30):
        assert t_quantile(df) == pytest.approx(stats.t.ppf(0.975, df), rel=1e-8)
    with pytest.raises(ValueError):
        t_quantile(0)


def test_mean_interval_known_answer():
    m, ci, worst = mean_interval([1.0, 2.0, 3.0])
    half = 4.302652730 * 1.0 / math.sqrt(3)  # t(0.975, 2) * s / sqrt(n), s = 1
    assert m == 2.0 and worst == 3.0
    assert ci == pytest.approx((2.0 - half, 2.0 + half))
    m, ci, worst = mean_interval([4.0])
    assert (m, ci, worst) == (4.0, None, 4.0)
    m, ci, worst = mean_interval([np.nan, np.nan])
    assert math.isnan(m) and ci is None and math.isnan(worst)


def test_aggregate_over_seeds_scalar_and_per_joint():
    eps = []
    for _k, v in enumerate([1.0, 2.0, 3.0]):
        m = episode_metrics(
            **_episode(
                2000,
                ee_error=np.full(2000, v * 1e-3),
                q_error=np.tile([v, 10 * v], (2000, 1)),
                phi_hat=np.full((2000, 2), np.nan),
            ),
            transient=0.5,
        )
        eps.append(m)
    agg = aggregate(eps)
    assert agg["mean"]["ee_rms_mm"] == pytest.approx(2.0)
    assert agg["worst"]["ee_rms_mm"] == pytest.approx(3.0)
    half = 4.302652730 / math.sqrt(3)
    assert agg["interval95"]["ee_rms_mm"] == pytest.approx([2.0 - half, 2.0 + half])
    np.testing.assert_allclose(agg["mean"]["q_rms_rad"], [2.0, 20.0])
    np.testing.assert_allclose(agg["worst"]["q_rms_rad"], [3.0, 30.0])
    np.testing.assert_allclose(agg["interval95"]["q_rms_rad"], [[2 - half, 2 + half], [20 - 10 * half, 20 + 10 * half]])
    assert all(math.isnan(v) for v in agg["mean"]["phi_tilde_rms"])
    assert agg["interval95"]["phi_tilde_rms"] is None
    single = aggregate(eps[:1])
    assert single["interval95"]["ee_rms_mm"] is None and single["mean"]["ee_rms_mm"] == pytest.approx(1.0)
    with pytest.raises(ValueError):
        aggregate([])


def test_every_metric_is_documented_with_its_unit():
    import eval.metrics as mod

    for key, (_, unit, text) in METRICS.items():
        assert key in mod.__doc__, f"{key} missing from the module docstring table"
        assert unit and text


def test_current_chatter_known_answer():
    from eval.metrics import current_chatter

    cur = np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 4.0], [0.0, 0.0]])  # changes of norm 5, 0, 5
    assert current_chatter(cur) == pytest.approx(np.sqrt((25 + 0 + 25) / 3))
    mask = np.array([False, False, True, True])  # steps 2 and 3 only: changes 0 and 5
    assert current_chatter(cur, mask) == pytest.approx(np.sqrt(25 / 2))
    assert np.isnan(current_chatter(cur[:1]))
    t = np.arange(1, 5) * 0.1
    m = episode_metrics(
        t,
        np.zeros(4),
        np.zeros((4, 2)),
        np.zeros((4, 2)),
        np.full((4, 2), np.nan),
        cur,
        np.zeros((4, 2), bool),
        np.zeros(4),
        transient=0.25,
    )
    assert m["current_chatter_a"] == pytest.approx(np.sqrt(25 / 2))

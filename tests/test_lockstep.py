"""eval.lockstep: N episodes in one vector env equal N single runs of eval.harness.run_episode (to 1e-12:
metrics relative to their value, traces relative to each signal's largest magnitude)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from eval.harness import run_episode
from eval.lockstep import BatchItem, run_batch

TIMING = ("compute",)


def _scen(**env: object) -> dict:
    return {"base": "paper", "env": {"duration": 0.6, **env}}


def _assert_equal(single, batched, tol: float = 1e-12) -> None:
    assert single.policy == batched.policy and single.seed == batched.seed
    assert single.steps == batched.steps
    assert set(single.metrics) == set(batched.metrics)
    for k, v in single.metrics.items():
        if any(t in k for t in TIMING):
            continue
        w = batched.metrics[k]
        if isinstance(v, (int, float)) and not isinstance(v, bool) and v is not None:
            if math.isnan(v):
                assert math.isnan(w), k
            else:
                assert abs(w - v) <= tol * max(1.0, abs(v)), (k, v, w)
        elif isinstance(v, (list, tuple)):
            np.testing.assert_allclose(np.array(w, dtype=float), np.array(v, dtype=float), rtol=tol, atol=0, err_msg=k)
        else:
            assert w == v, k


def _check(items: list[BatchItem], keep_trace: bool = False) -> list:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        batched = run_batch(items, keep_trace=keep_trace)
        assert len(batched) == len(items)
        for it, b in zip(items, batched):
            s = run_episode(it.policy, it.scenario, it.seed, label=it.label, keep_trace=keep_trace)
            _assert_equal(s, b)
            if keep_trace:
                assert s.trace is not None and b.trace is not None
                for key, arr in s.trace.data.items():
                    if key == "compute_s":
                        continue
                    # to 1e-12 of the signal's scale (a batched matrix product rounds differently from a single one)
                    scale = float(np.nanmax(np.abs(arr))) if np.isfinite(arr).any() else 0.0
                    np.testing.assert_allclose(
                        b.trace.data[key], arr, rtol=0, atol=1e-12 * max(scale, 1e-3), err_msg=key
                    )
    return batched


def test_same_law_other_scenarios_and_seeds_equal_single_runs():
    items = [
        BatchItem("rfac", _scen(), 0),
        BatchItem("rfac", _scen(omega=3.0), 1),
        BatchItem("rfac", _scen(duration=0.4, qd_noise_std=0.01), 2),
        BatchItem("pd", _scen(), 3),
    ]
    out = _check(items, keep_trace=True)
    assert [r.steps for r in out] == [600, 600, 400, 600]


def test_per_env_gains_and_models_equal_single_runs():
    items = [
        BatchItem("rfac:kp=400:kv=20", _scen(), 0),
        BatchItem("rfac:kp=100:kv=10:a=40", _scen(), 1),
        BatchItem("rfac:kp=900:kv=30:a=60", _scen(omega=2.0), 0),
        BatchItem("pd:kp=900:kv=60", _scen(), 0),
        BatchItem("pd", _scen(), 0),
        BatchItem("slotine-li", _scen(), 0),
        BatchItem("slotine-li:kd=100:model=true", _scen(), 1),
        BatchItem("ctc:model=true", _scen(), 0),
        BatchItem("ctc", {"base": "paper", "env": {"duration": 0.6, "arm": {"payload": 0.2}}}, 0),
        BatchItem("regressor", _scen(), 0),
        BatchItem("fat", _scen(), 0),
        BatchItem("tdc", _scen(), 0),
        BatchItem("adrc", _scen(), 0),
        BatchItem("rfac:order=2", _scen(), 0),
    ]
    _check(items)


def test_identification_metrics_are_recorded_in_lockstep():
    items = [BatchItem("rfac", _scen(duration=2.5), 0), BatchItem("regressor", _scen(duration=2.5), 0)]
    out = _check(items, keep_trace=True)
    assert all(np.isfinite(r.metrics["ident_inertial_rel_err"]) for r in out)
    assert np.isfinite(out[0].trace.data["ident_rel_err"]).any()


def test_an_episode_that_ends_early_keeps_its_own_steps():
    items = [
        BatchItem("pd", _scen(max_speed=2.0), 0),
        BatchItem("pd", _scen(), 0),
        BatchItem("regressor", _scen(max_speed=2.0), 0),
    ]
    out = _check(items)
    assert out[0].steps < 600 and out[0].metrics["diverged"] == 1.0
    assert out[1].steps == 600


def test_results_come_back_in_item_order_whatever_the_grouping():
    scen = {"base": "paper", "env": {"duration": 0.2}, "metrics": {"transient": 0.1}}
    items = [BatchItem(p, scen, s) for s, p in enumerate(["pd", "rfac", "pd", "rfac:kp=400", "ctc"])]
    out = run_batch(items)
    assert [(r.policy, r.seed) for r in out] == [(it.policy, it.seed) for it in items]


def test_bad_policy_keyword_names_the_envs():
    with pytest.raises((ValueError, TypeError), match="kp"):
        run_batch([BatchItem("rfac:kp=-1", _scen(duration=0.1), 0), BatchItem("rfac", _scen(duration=0.1), 0)])

"""eval.tuning and eval.policy_files: equal-budget tuning on a tiny suite, tuned files, matched gains."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import pytest

from eval.lockstep import run_episode
from eval.policy_files import load_tuned, write_tuned
from eval.tuning import OBJECTIVES, Constraints, default_point, matched_gains, search_space, tune

SUITE = """
name = "tiny"
description = "two short members for the tests"
seed = 3
base = "paper"
duration = 0.3
transient = 0.1

[[members]]
name = "circle"
overrides = { }

[[members]]
name = "slow-noisy"
overrides = { "env.omega" = 3.0, "env.qd_noise_std" = 0.01 }
"""


@pytest.fixture(scope="module")
def suite_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    p = tmp_path_factory.mktemp("suite") / "tiny.toml"
    p.write_text(SUITE)
    return p


LOOSE = Constraints(chatter_max=10.0, saturation_max=1.0)  # 0.3 s episodes from rest saturate most of the time


def _tune(suite_file: Path, out: Path, **kw: object):
    kw.setdefault("constraints", LOOSE)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return tune("pd", suite_file, 4, out, batch=2, engine="serial", **kw)  # type: ignore[arg-type]


def test_tuner_on_a_tiny_budget_writes_a_tuned_file_compare_accepts(suite_file, tmp_path):
    res = _tune(suite_file, tmp_path / "t1")
    assert len(res.trials) == 4 and [t["trial"] for t in res.trials] == [0, 1, 2, 3]
    lo, hi = search_space("pd")["kp"]["log_uniform"]
    assert all(lo <= t["kw.kp"] <= hi for t in res.trials)
    feasible = [t for t in res.trials if t["feasible"]]
    assert feasible, res.trials
    assert res.value == min(t["ee_rms_mm"] for t in feasible)
    assert res.path is not None and res.path.name == "tuned-pd.toml"
    law, kw = load_tuned(res.path)
    assert law == "pd" and kw == res.best
    # the tuned file is a policy spec: the same episode as the spec string with its keywords
    scen = {"base": "paper", "env": {"duration": 0.2}, "metrics": {"transient": 0.1}}
    a = run_episode(str(res.path), scen, 0, keep_trace=False)
    b = run_episode(f"pd:kp={kw['kp']!r}:kv={kw['kv']!r}", scen, 0, keep_trace=False)
    assert a.metrics["ee_rms_mm"] == b.metrics["ee_rms_mm"]
    # a trial's objective is the mean over the suite's members of that trial's episodes
    t0 = res.trials[0]
    errs = [
        run_episode(f"pd:kp={t0['kw.kp']!r}:kv={t0['kw.kv']!r}:check_stability='off'", m.scenario, m.seed).metrics[
            "ee_rms_mm"
        ]
        for m in __import__("eval.suites", fromlist=["load_suite"]).load_suite(suite_file).members
    ]
    assert t0["ee_rms_mm"] == pytest.approx(float(np.mean(errs)), rel=1e-12)


def test_same_seed_same_trials_and_constraints_bind(suite_file, tmp_path):
    a = _tune(suite_file, tmp_path / "a")
    b = _tune(suite_file, tmp_path / "b")
    assert [t["kw.kp"] for t in a.trials] == [t["kw.kp"] for t in b.trials]
    c = _tune(suite_file, tmp_path / "c", seed=1)
    assert [t["kw.kp"] for t in c.trials] != [t["kw.kp"] for t in a.trials]
    none = _tune(suite_file, tmp_path / "none", constraints=Constraints(chatter_max=1e-9))
    assert none.best is None and math.isnan(none.value) and none.path is None
    assert not (tmp_path / "none" / "tuned-pd.toml").exists()


def test_trial_zero_is_the_defaults_so_tuning_never_loses_to_them(suite_file, tmp_path):
    from eval.suites import load_suite

    members = load_suite(suite_file).members
    for law in ("rfac", "slotine-li"):  # a derived default (rfac's a) and a per-joint one (Slotine-Li's kd)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = tune(law, suite_file, 10, tmp_path / law, batch=5, engine="serial", constraints=LOOSE)
        t0 = res.trials[0]
        assert t0["trial"] == 0 and t0["defaults"] and t0["keywords"] == {}
        errs = [run_episode(law, m.scenario, m.seed).metrics["ee_rms_mm"] for m in members]  # the law as shipped
        assert t0["objective"] == pytest.approx(float(np.mean(errs)), rel=1e-12)
        assert t0["feasible"] and res.value <= t0["objective"]  # never worse than the defaults
        assert not any(t["defaults"] for t in res.trials[1:])
    assert default_point("rfac") == ({"order": 1, "kp": 100.0, "kv": 10.0, "a": 80.0}, True)
    point, exact = default_point("slotine-li")
    assert not exact and point["kd"] == pytest.approx(float(np.sqrt(200.0 * 150.0)), rel=1e-5)


def test_a_robust_objective(suite_file, tmp_path):
    res = _tune(suite_file, tmp_path / "p90", objective="max")
    from eval.suites import load_suite

    members = load_suite(suite_file).members
    t1 = res.trials[1]
    kw = ":".join(f"{k}={v!r}" for k, v in t1["keywords"].items())
    errs = [run_episode(f"pd:{kw}:check_stability='off'", m.scenario, m.seed).metrics["ee_rms_mm"] for m in members]
    assert t1["objective"] == pytest.approx(max(errs), rel=1e-12) and t1["ee_rms_mm"] == pytest.approx(np.mean(errs))
    assert res.value == min(t["objective"] for t in res.trials if t["feasible"])
    assert set(OBJECTIVES) == {"mean", "p90", "max", "gmean"}
    with pytest.raises(ValueError, match="unknown objective 'median'; valid: mean, p90, max, gmean"):
        tune("pd", suite_file, 4, tmp_path / "bad", objective="median")


def test_bad_tuning_input_is_named(suite_file, tmp_path):
    with pytest.raises(ValueError, match="unknown controller 'pid'"):
        tune("pid", suite_file, 4, tmp_path)
    with pytest.raises(ValueError, match="budget must be an integer >= 1"):
        tune("pd", suite_file, 0, tmp_path)
    with pytest.raises(ValueError, match="chatter_max"):
        Constraints(chatter_max=-1.0)


def test_matched_gains_follow_the_documented_mapping():
    assert matched_gains("ctc", 20.0, 0.7) == {"kp": 400.0, "kv": 28.0}
    assert matched_gains("rfac", 10.0, 0.5) == {"kp": 100.0, "kv": 10.0}  # the paper's gains
    pd = matched_gains("pd", 20.0, 1.0)
    sl = matched_gains("slotine-li", 20.0)
    m = np.array(pd["kp"]) / 400.0  # the inertia diagonal the mapping used [kg m^2]
    assert np.all((m > 0.05) & (m < 1.0))
    np.testing.assert_allclose(pd["kv"], 40.0 * m)
    np.testing.assert_allclose(sl["kd"], 20.0 * m)
    assert sl["lam"] == 20.0 and matched_gains("adrc", 15.0) == {"omega_c": 15.0}
    with pytest.raises(ValueError, match="only zeta = 1"):
        matched_gains("slotine-li", 20.0, 0.7)
    with pytest.raises(ValueError, match="omega"):
        matched_gains("pd", -1.0)


def test_tuned_file_round_trip_and_errors(tmp_path):
    p = write_tuned(tmp_path / "t.toml", "rfac", {"order": 2, "kp": 400.5, "kv": [20.0, 30.0]}, {"suite": "tune"})
    assert load_tuned(p) == ("rfac", {"order": 2, "kp": 400.5, "kv": [20.0, 30.0]})
    bad = tmp_path / "bad.toml"
    bad.write_text('policy = "nope"\n[keywords]\n')
    with pytest.raises(ValueError, match="unknown controller .nope."):
        load_tuned(bad)
    bad.write_text('policy = "pd"\nextra = 1\n')
    with pytest.raises(ValueError, match="unknown key"):
        load_tuned(bad)
    bad.write_text("policy = [")
    with pytest.raises(ValueError, match="bad.toml"):
        load_tuned(bad)


def test_a_missing_extra_is_named_before_any_work(monkeypatch, suite_file, tmp_path):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "optuna" else real(name, *a))
    with pytest.raises(ValueError, match=r'optuna not installed: pip install -e "\.\[sweep\]"'):
        tune("pd", suite_file, 4, tmp_path / "x")
    assert not (tmp_path / "x").exists()


def test_a_suite_given_as_data_tunes_too(tmp_path):
    import tomllib

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = tune("pd", tomllib.loads(SUITE), 2, tmp_path / "d", batch=2, engine="serial", constraints=LOOSE)
    assert len(res.trials) == 2 and res.path is not None

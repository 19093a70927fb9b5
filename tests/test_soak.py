"""The soak test (eval.soak, rfac-bench soak): window statistics, the criteria, the run, its files and the report."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from eval.cli import main
from eval.report import load_run, render
from eval.soak import SCHEMA, SoakCase, SoakCriteria, SoakResult, judge, soak, window_stats

TAU_MAX = np.array([10.0, 7.5])


def _trace(n=4000, dt=0.001, ee=None, tau=None, model=None, sat=None):
    t = dt * np.arange(1, n + 1)
    return {
        "t": t,
        "ee_error": np.full(n, 1e-3) if ee is None else ee,
        "tau_cmd": np.ones((n, 2)) if tau is None else tau,
        "model_term": np.full((n, 2), np.nan) if model is None else model,
        "action": np.zeros((n, 2)),
        "saturated": np.zeros((n, 2), bool) if sat is None else sat,
        "q": np.zeros((n, 2)),
        "qd": np.zeros((n, 2)),
    }


def _case(windows, expected=None):
    return SoakCase("x", "s", 0, windows, expected or len(windows), steps=1, expected_steps=1)


def test_window_statistics_by_hand():
    n = 4000  # 4 s at 1 kHz, windows of 1 s
    t = 0.001 * np.arange(1, n + 1)
    ee = np.where(t <= 1.0, 3e-3, 1e-3)
    tau = np.zeros((n, 2))
    tau[500] = [-25.0, 3.0]  # first window: 2.5 x the limit on joint 1
    tau[2500] = [1.0, 15.0]  # third window: 2 x on joint 2
    sat = np.zeros((n, 2), bool)
    sat[:250, 1] = True
    model = np.zeros((n, 2))
    model[3999] = [np.nan, 0.0]
    w = window_stats(_trace(n, ee=ee, tau=tau, model=model, sat=sat), TAU_MAX, 4.0, 1.0)
    assert [x.steps for x in w] == [1000] * 4  # t = k * dt with rounding: every step in exactly one window
    np.testing.assert_allclose([x.ee_rms_mm for x in w], [3.0, 1.0, 1.0, 1.0])
    assert w[0].tau_peak == [25.0, 3.0] and w[0].tau_ratio == [2.5, 0.4]
    assert w[2].tau_ratio == [0.1, 2.0]
    np.testing.assert_allclose([x.saturated for x in w], [0.25, 0, 0, 0])
    assert [x.nonfinite for x in w] == [0, 0, 0, 1]  # a NaN model term counts for a law that has one
    # without a model term (pd) the NaN column is not counted and the model peak is NaN
    w = window_stats(_trace(n), TAU_MAX, 4.0, 1.0)
    assert all(x.nonfinite == 0 and all(math.isnan(v) for v in x.model_ratio) for x in w)
    # a window length that does not divide the duration: the last window is shorter
    w = window_stats(_trace(n), TAU_MAX, 4.0, 1.5)
    assert [(x.start, x.end, x.steps) for x in w] == [(0.0, 1.5, 1500), (1.5, 3.0, 1500), (3.0, 4.0, 1000)]


def test_criteria_flag_growth_windup_and_non_finite_values():
    crit = SoakCriteria()
    n = 6000  # 6 windows of 1 s
    t = 0.001 * np.arange(1, n + 1)
    steady = window_stats(_trace(n, ee=np.where(t <= 1, 0.05, 0.01)), TAU_MAX, 6.0, 1.0)
    assert judge(_case(steady), crit).passed
    # a slow drift: +5 % per window after the first (the regressor law on the fast circle before the fix)
    drift = window_stats(_trace(n, ee=0.01 * 1.05 ** np.floor(t - 1e-9) + 0.04 * (t <= 1)), TAU_MAX, 6.0, 1.0)
    c = judge(_case(drift), crit)
    assert not c.passed and not c.error_stable and c.bounded and c.finite
    assert any("the error grows" in r for r in c.reasons)
    # worse at the end than during the starting transient: no recovery
    worse = window_stats(_trace(n, ee=np.where(t <= 1, 0.01, 0.02)), TAU_MAX, 6.0, 1.0)
    c = judge(_case(worse), crit)
    assert not c.error_stable and any("no recovery" in r for r in c.reasons)
    # noise of +-15 % between single windows without a trend passes
    noisy = window_stats(
        _trace(n, ee=0.01 * (1 + 0.15 * (np.floor(t - 1e-9) % 2)) + 0.04 * (t <= 1)), TAU_MAX, 6.0, 1.0
    )
    assert judge(_case(noisy), crit).passed
    # windup of the model term, a runaway command, a growing command
    model = np.zeros((n, 2))
    model[4500, 1] = 101 * 7.5
    c = judge(_case(window_stats(_trace(n, model=model), TAU_MAX, 6.0, 1.0)), crit)
    assert not c.bounded and any("model_term" in r for r in c.reasons)
    tau = np.ones((n, 2))
    tau[10, 0] = 1001 * 10.0
    c = judge(_case(window_stats(_trace(n, tau=tau), TAU_MAX, 6.0, 1.0)), crit)
    assert not c.bounded and any("tau_cmd" in r for r in c.reasons)
    c = judge(_case(window_stats(_trace(n, tau=np.ones((n, 2)) * t[:, None]), TAU_MAX, 6.0, 1.0)), crit)
    assert not c.bounded and any("peak command grows" in r for r in c.reasons)
    # non-finite values and an episode cut short
    tau = np.ones((n, 2))
    tau[3000, 0] = np.inf
    c = judge(_case(window_stats(_trace(n, tau=tau), TAU_MAX, 6.0, 1.0)), crit)
    assert not c.finite and not c.passed and c.verdict.startswith("non-finite")
    short = window_stats(_trace(2500), TAU_MAX, 6.0, 1.0)
    c = judge(SoakCase("x", "s", 0, short, 6, steps=2500, expected_steps=6000, diverged=True), crit)
    assert not c.finite and any("diverged" in r for r in c.reasons)
    with pytest.raises(ValueError, match="growth_tol"):
        SoakCriteria(growth_tol=-1.0)


def test_tiny_soak_flags_a_deliberately_wound_up_setting(tmp_path):
    """Two controllers, one scenario, 1.5 s in windows of 0.5 s: rfac passes; rfac without its back-calculation
    integrates the saturation deficit (docs/controllers.md: 508 mm RMS on 10 s) and fails as unbounded and growing."""
    res = soak(["rfac", "rfac:anti_windup=false"], ["paper"], duration=1.5, window=0.5, out=tmp_path, jobs=1)
    assert [(c.policy, c.scenario) for c in res.cases] == [("rfac", "paper"), ("rfac:anti_windup=false", "paper")]
    ok, bad = res.cases
    assert ok.passed and ok.verdict == "ok" and len(ok.windows) == 3
    assert ok.windows[0].saturated > 0 and ok.windows[-1].saturated == 0  # the saturating transient, then none
    assert not bad.passed and not bad.bounded and not bad.error_stable and bad.finite
    assert bad.windows[-1].ee_rms_mm > 2 * bad.windows[0].ee_rms_mm
    assert not res.passed and res.failures == [bad]
    # files: soak.json (round trip) and soak.md
    data = json.loads((tmp_path / "soak.json").read_text())
    assert data["schema"] == SCHEMA and data["passed"] is False
    assert data["cases"][1]["verdict"] == "unbounded, error grows"
    back = SoakResult.from_dict(data)
    assert back.to_dict() == res.to_dict()
    md = (tmp_path / "soak.md").read_text()
    assert "| `rfac` | `paper` |" in md and "unbounded, error grows" in md
    assert "rfac:anti_windup=false" in res.format_table()
    # rfac-bench report renders it as a soak run
    run = load_run(tmp_path)
    assert run.kind == "soak" and run.name == "soak"
    assert render("soak", [run]) == res.to_markdown()


def test_soak_records_construction_time_stability_problems(tmp_path):
    res = soak(["rfac:order=2:a=80"], ["paper"], duration=0.5, window=0.5, jobs=1)
    (case,) = res.cases
    assert case.stability_problems and "1.087" in case.stability_problems[0]
    assert "(stability warning)" in res.to_markdown()


def test_default_policies_are_those_of_compare():
    from eval import cli
    from eval import soak as soak_module

    assert soak_module.DEFAULT_RUNS_DIR == cli.DEFAULT_RUNS_DIR
    assert soak_module.default_policies() == cli._default_policies()


def test_soak_command_line(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(
        ["soak", "--policies", "pd,rfac", "--scenarios", "paper", "--duration", "1", "--window", "0.5"]
        + ["--out", str(out), "--quiet", "--jobs", "2"]
    )
    assert code == 0
    text = capsys.readouterr().out
    assert "2 of 2 cases passed" in text and (out / "soak.json").is_file()
    assert main(["soak", "--policies", "pd", "--duration", "1", "--window", "2", "--out", str(out)]) == 2
    assert main(["soak", "--policies", "nosuch", "--duration", "1", "--out", str(out)]) == 2
    assert "output folder" not in capsys.readouterr().out  # bad usage is found before anything runs
    again = ["soak", "--policies", "rfac:anti_windup=false", "--scenarios", "paper", "--duration", "1.5"]
    assert main([*again, "--window", "0.5", "--out", str(out), "--quiet"]) == 2  # an earlier soak's folder
    assert "already holds a run" in capsys.readouterr().err
    code = main([*again, "--window", "0.5", "--out", str(tmp_path / "run2"), "--quiet", "--json", "-"])
    assert code == 1
    assert json.loads(capsys.readouterr().out)["passed"] is False

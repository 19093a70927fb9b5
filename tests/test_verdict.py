"""eval.verdict: the three-way table on a held-out suite, Pareto fronts of tuning trials, the CLI's held-out check."""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import numpy as np
import pytest

from eval import cli
from eval.harness import run_episode
from eval.suites import load_suite
from eval.tuning import Constraints, matched_gains, tune_all
from eval.verdict import interval, pareto_fronts, verdict

TUNE = """
name = "tiny-tune"
seed = 3
base = "paper"
duration = 0.3
transient = 0.1

[[members]]
name = "circle"
overrides = { }
"""
TEST = """
name = "tiny-test"
seed = 4
base = "paper"
duration = 0.3
transient = 0.1

[[members]]
name = "slow"
overrides = { "env.omega" = 2.0 }

[[members]]
name = "slow-noisy"
overrides = { "env.omega" = 1.5, "env.qd_noise_std" = 0.01 }
"""


@pytest.fixture(scope="module")
def tuned(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("verdict")
    (d / "tune.toml").write_text(TUNE)
    (d / "test.toml").write_text(TEST)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tune_all(
            ["pd", "rfac"],
            d / "tune.toml",
            4,
            d / "tuned",
            batch=2,
            engine="serial",
            constraints=Constraints(chatter_max=10.0, saturation_max=1.0),
        )
    return {"dir": d, "tuned": d / "tuned", "tune": d / "tune.toml", "test": d / "test.toml"}


def test_interval_known_answer():
    m, lo, hi = interval([1.0, 2.0, 3.0])
    assert m == 2.0 and lo == pytest.approx(2.0 - 4.302652729911275 * 1.0 / math.sqrt(3))
    assert all(math.isnan(v) for v in interval([5.0])[1:])  # no interval from one value


def test_three_way_table_on_the_held_out_suite(tuned):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = verdict(tuned["tuned"], tuned["test"], tuned["dir"] / "v", laws=["pd", "rfac"], engine="serial")
    got = {(r["law"], r["gains"]): r for r in res.rows}
    assert set(got) == {(law, g) for law in ("pd", "rfac") for g in ("paper", "matched", "tuned")}
    assert all(r["members"] == 2 for r in res.rows)
    # the paper-gains cell is the mean of the members' single runs
    members = load_suite(tuned["test"]).members
    errs = [run_episode("rfac", m.scenario, m.seed).metrics["ee_rms_mm"] for m in members]
    assert got[("rfac", "paper")]["ee_rms_mm"] == pytest.approx(float(np.mean(errs)), rel=1e-12)
    assert got[("rfac", "matched")]["keywords"] == matched_gains("rfac", 20.0, 1.0)
    tuned_kw = json.loads((tuned["tuned"] / "tune.json").read_text())["laws"]["pd"]["best"]
    assert got[("pd", "tuned")]["keywords"] == tuned_kw
    text = (tuned["dir"] / "v" / "verdict.md").read_text()
    assert "`rfac`" in text and "95 %" in text


def test_pareto_fronts_of_the_trials(tuned):
    summary = pareto_fronts(tuned["tuned"] / "trials.csv", tuned["dir"] / "p")
    assert set(summary["fronts"]) <= {"pd", "rfac"} and summary["fronts"]
    for pts in summary["fronts"].values():  # a front: error falls as effort grows
        errs = [p["ee_rms_mm"] for p in pts]
        assert errs == sorted(errs, reverse=True)
    for f in ("pareto.md", "pareto-chatter.png", "pareto-peak.png"):
        assert (tuned["dir"] / "p" / f).is_file()


def test_cli_verdict_refuses_a_suite_the_tuning_saw(tuned, capsys):
    code = cli.main(
        [
            "verdict",
            "--tuned",
            str(tuned["tuned"]),
            "--suite",
            str(tuned["tune"]),
            "--out",
            str(tuned["dir"] / "same"),
            "--engine",
            "serial",
            "--no-progress",
        ]
    )
    assert code == 2
    assert "never saw" in capsys.readouterr().err
    code = cli.main(["tune", "pid", "--out", str(tuned["dir"] / "x")])
    assert code == 2 and "unknown controller 'pid'" in capsys.readouterr().err

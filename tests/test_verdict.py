"""eval.verdict: every gain point on a held-out suite, paired comparisons, effort held on the test suite, Pareto
fronts of tuning trials, the CLI's held-out check."""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import numpy as np
import pytest

from eval import cli
from eval.lockstep import run_episode
from eval.stats import BETTER, TOO_FEW, UNDECIDED, WORSE
from eval.suites import load_suite
from eval.tuning import Constraints, matched_gains, tune_all
from eval.verdict import VerdictResult, pareto_fronts, saturation_quantile, verdict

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

[[families]]
name = "slow"
count = 5
fixed = { "env.trajectory" = "circle" }
ranges = { "env.omega" = { uniform = [1.0, 2.0] } }

[[families]]
name = "noisy"
count = 4
fixed = { "env.trajectory" = "circle" }
ranges = { "env.omega" = { uniform = [1.0, 2.0] }, "env.qd_noise_std" = { uniform = [0.005, 0.02] } }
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


@pytest.fixture(scope="module")
def held_out(tuned: dict[str, Path]) -> VerdictResult:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return verdict(
            tuned["tuned"],
            tuned["test"],
            tuned["dir"] / "v",
            laws=["pd", "rfac"],
            engine="serial",
            effort_trials=2,
            n_resamples=999,
        )


def test_every_gain_point_on_the_held_out_suite(tuned, held_out):
    res = held_out
    got = {(r["law"], r["gains"]): r for r in res.rows}
    assert {(law, g) for law in ("pd", "rfac") for g in ("paper", "matched", "tuned")} <= set(got)
    assert all(r["members"] == 9 and r["ran"] == 9 for r in res.rows)
    # the paper-gains cell is the mean of the members' single runs; its interval is positive and contains it
    members = load_suite(tuned["test"]).members
    errs = [run_episode("rfac", m.scenario, m.seed).metrics["ee_rms_mm"] for m in members]
    paper = got[("rfac", "paper")]
    assert paper["ee_rms_mm"] == pytest.approx(float(np.mean(errs)), rel=1e-12)
    assert paper["per_member"]["ee_rms_mm"] == pytest.approx(errs, rel=1e-12)
    assert 0 < paper["ee_rms_mm_low"] <= paper["ee_rms_mm"] <= paper["ee_rms_mm_high"]
    assert paper["ee_rms"]["median"] == pytest.approx(float(np.median(errs)))
    assert got[("rfac", "matched")]["keywords"] == matched_gains("rfac", 20.0, 1.0)
    tuned_kw = json.loads((tuned["tuned"] / "tune.json").read_text())["laws"]["pd"]["best"]
    assert got[("pd", "tuned")]["keywords"] == tuned_kw
    text = (tuned["dir"] / "v" / "verdict.md").read_text()
    assert "`rfac`" in text and "bootstrap" in text and "Student" not in text
    assert VerdictResult.from_json(json.loads((tuned["dir"] / "v" / "verdict.json").read_text())).markdown() == text


def test_paired_comparisons_per_family_and_overall(held_out):
    res = held_out
    assert res.reference == "rfac" and res.families == ["slow", "noisy"]
    fams = {(p["gains"], p["family"]) for p in res.pairs if {p["a"], p["b"]} == {"rfac", "pd"}}
    assert {("paper", "all"), ("paper", "slow"), ("paper", "noisy"), ("tuned", "all")} <= fams
    for p in res.pairs:
        assert p["decision"] in (BETTER, WORSE, UNDECIDED, TOO_FEW)
        if p["family"] == "all":  # 9 members: enough for an interval, which holds the ratio
            assert p["n"] == 9 and 0 < p["low"] <= p["ratio"] <= p["high"]
        else:  # 5 and 4 members: too few to decide, no interval
            assert p["decision"] == TOO_FEW and math.isnan(p["low"])
    a = res._pair("rfac", "pd", "paper")
    b = res._pair("pd", "rfac", "paper")
    assert a is not None and b is not None
    assert a.ratio == pytest.approx(1.0 / b.ratio) and a.wins == b.losses and a.low == pytest.approx(1 / b.high)
    # the ratio is the geometric mean of the per-member ratios
    r = {(x["law"], x["gains"]): x for x in res.rows}
    ratios = np.array(r[("rfac", "paper")]["per_member"]["ee_rms_mm"]) / np.array(
        r[("pd", "paper")]["per_member"]["ee_rms_mm"]
    )
    assert a.ratio == pytest.approx(float(np.exp(np.mean(np.log(ratios)))))
    for table in (res.paired_table(), res.families_table(), res.matrix()):
        assert table.startswith(("`rfac`", "Per family", "Every pair")) and "|---|" in table


def test_effort_held_on_the_test_suite(tuned, held_out):
    res = held_out
    for law in ("pd", "rfac"):
        e = res.effort[law]
        assert 1 <= len(e["candidates"]) <= 2
        assert (
            e["candidates"][0]["keywords"]
            == json.loads((tuned["tuned"] / "tune.json").read_text())["laws"][law]["best"]
        )
        chosen = e["chosen"]
        assert chosen is not None and chosen["test"]["within"]  # the tiny tuning's loose limits
        ok = [c for c in e["candidates"] if c["test"]["within"]]
        assert chosen["test"]["objective"] == min(c["test"]["objective"] for c in ok)
        row = next(r for r in res.rows if r["law"] == law and r["gains"] == "effort")
        assert row["keywords"] == chosen["keywords"]
    assert "within the limits on test" in res.effort_table()
    # the tiny tuning suite has one member: its largest saturated fraction estimates the median member's
    assert saturation_quantile(1) == 0.5 and saturation_quantile(8) == pytest.approx(8 / 9)
    assert res.limits["saturation_quantile"] == 0.5


def test_robustness_margins_are_embedded_and_bad_input_refused_before_work(tuned, monkeypatch, tmp_path):
    import eval.robustness

    monkeypatch.setattr(eval.robustness, "margins_markdown", lambda path: "| law | margin |\n|---|---|\n| pd | 1 |\n")
    (tmp_path / "rob").mkdir()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = verdict(
            tuned["tuned"],
            tuned["test"],
            tmp_path / "v",
            laws=["pd"],
            engine="serial",
            effort_trials=0,
            robustness=tmp_path / "rob",
            n_resamples=999,
        )
    assert "| pd | 1 |" in res.markdown() and not any(r["gains"] == "effort" for r in res.rows)
    with pytest.raises(ValueError, match="robustness folder .* does not exist"):
        verdict(tuned["tuned"], tuned["test"], tmp_path / "w", laws=["pd"], robustness=tmp_path / "nope")
    with pytest.raises(ValueError, match="reference 'ctc' is not among"):
        verdict(tuned["tuned"], tuned["test"], tmp_path / "w", laws=["pd"], reference="ctc")
    with pytest.raises(ValueError, match="effort_trials"):
        verdict(tuned["tuned"], tuned["test"], tmp_path / "w", laws=["pd"], effort_trials=-1)
    assert not (tmp_path / "w").exists()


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
    common = ["verdict", "--tuned", str(tuned["tuned"]), "--suite", str(tuned["test"]), "--engine", "serial"]
    code = cli.main([*common, "--laws", "pd", "--reference", "rfac", "--out", str(tuned["dir"] / "r")])
    assert code == 2 and "--reference 'rfac' is not among" in capsys.readouterr().err
    code = cli.main([*common, "--robustness", str(tuned["dir"] / "none"), "--out", str(tuned["dir"] / "r")])
    assert code == 2 and "does not exist" in capsys.readouterr().err
    assert not (tuned["dir"] / "r").exists()
    code = cli.main(["tune", "pid", "--out", str(tuned["dir"] / "x")])
    assert code == 2 and "unknown controller 'pid'" in capsys.readouterr().err


def test_report_renders_every_verdict_table(tuned, held_out):
    from eval.report import ReportError, load_run, render

    run = load_run(tuned["dir"] / "v")
    assert render("three-way", [run]) == held_out.three_way()
    assert render("paired", [run]) == held_out.paired_table()
    assert render("families", [run]) == held_out.families_table()
    assert render("matrix", [run]) == held_out.matrix()
    assert render("effort", [run]) == held_out.effort_table()
    with pytest.raises(ReportError, match="embeds no robustness margins"):
        render("robustness", [run])

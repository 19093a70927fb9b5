"""eval.training.baselines: residual RL against tuned baselines on held-out suites (tiny budgets)."""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import pytest

from eval.lockstep import run_episode
from eval.policy_files import write_tuned
from eval.suites import load_suite
from eval.training.baselines import baseline_table, best_tuned_law, residual_verdict, safety_table, seen_table


def _suite(name, seed, members):
    return {
        "name": name,
        "seed": seed,
        "base": "paper",
        "duration": 0.3,
        "transient": 0.1,
        "torque_margin": 5.0,
        "members": [{"name": n, "overrides": o} for n, o in members],
    }


TRAIN = _suite("tiny-train", 0, [("paper", {}), ("slow", {"env.omega": 3.0}), ("noisy", {"env.qd_noise_std": 0.01})])
TEST = _suite(
    "tiny-test", 1, [("small", {"env.omega": 2.0, "env.circle_radius": 0.08, "env.circle_center": [0.3, 0.05]})]
)
LIMITS = _suite("tiny-limits", 2, [("fast", {"env.omega": 6.5})])
FAST = {"learning_starts": 30, "batch_size": 32, "buffer_size": 2000, "policy_kwargs.net_arch": [16, 16]}


def _tuned(tmp_path: Path) -> Path:
    d = tmp_path / "tune"
    d.mkdir()
    write_tuned(d / "tuned-rfac.toml", "rfac", {"kp": 400.0, "kv": 40.0}, {"suite": "tiny-train"})
    write_tuned(d / "tuned-ctc.toml", "ctc", {"kp": 400.0, "kv": 40.0}, {"suite": "tiny-train"})
    write_tuned(d / "tuned-pd.toml", "pd", {"kp": 300.0, "kv": 20.0}, {"suite": "tiny-train"})
    laws = {
        "rfac": {"ee_rms_mm": 0.5, "tuned": "tuned-rfac.toml"},
        "ctc": {"ee_rms_mm": 0.7, "tuned": "tuned-ctc.toml"},
        "pd": {"ee_rms_mm": 0.2, "tuned": "tuned-pd.toml"},  # the "best" law on the tuning suite
    }
    info = {"suite": "tiny-train", "suite_digest": load_suite(TRAIN).digest(), "laws": laws}
    (d / "tune.json").write_text(json.dumps(info))
    return d


def test_residual_verdict_end_to_end_on_tiny_suites(tmp_path):
    tuned = _tuned(tmp_path)
    assert best_tuned_law(tuned)[0] == "pd"
    out = tmp_path / "verdict"
    kw = dict(
        suite=TRAIN,
        test_suite=TEST,
        limits_suite=LIMITS,
        seeds=[0, 1],
        timesteps=60,
        validation=1,
        hyperparams=FAST,
        eval_freq=30,
        engine="serial",
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = residual_verdict(tuned, out, **kw)
    data = json.loads((out / "verdict.json").read_text())
    assert data["schema"] == "rfac-bench-residual-verdict/1" and res.data == data
    assert set(data["baselines"]) == {"rfac (paper gains)", "rfac (tuned)", "ctc oracle (tuned)", "best tuned: pd"}
    assert set(data["learners"]) == {"hybrid", "scratch-100hz", "scratch-1khz"}
    # a baseline is the harness's number on the test member
    m = load_suite(TEST).members[0]
    ref = run_episode(str(tuned / "tuned-rfac.toml"), m.scenario, seed=m.seed, keep_trace=False).metrics
    assert data["baselines"]["rfac (tuned)"]["ee_rms_mm"]["mean"] == pytest.approx(ref["ee_rms_mm"], rel=1e-12)
    # learners: one run per seed, the mean over the seeds of each run's test mean
    hyb = data["learners"]["hybrid"]
    per_seed = [s["ee_rms_mm"] for s in hyb["seeds"]]
    assert len(per_seed) == 2 and hyb["aggregate"]["ee_rms_mm"]["mean"] == pytest.approx(sum(per_seed) / 2)
    cfg = json.loads((out / "runs" / "scratch-1khz" / "seed-0" / "config.json").read_text())
    assert cfg["residual"]["rate"] == 1000.0 and cfg["hyperparams"]["model"]["gamma"] == pytest.approx(0.98**0.1)
    assert cfg["timesteps"] == 60 and cfg["suite"]["validation"] == data["validation"]
    # the seeds of each learner are aggregated with their test-suite means (seeds.json's "test" row)
    seeds = json.loads((out / "runs" / "hybrid" / "seeds.json").read_text())
    agg = seeds["aggregate"]["test.ee_rms_mm"]
    assert agg["n"] == 2 and agg["mean"] == pytest.approx(sum(per_seed) / 2)
    assert "| test |" in (out / "runs" / "hybrid" / "seeds.md").read_text()
    t = data["target"]
    assert t["per_seed_pct"] == pytest.approx(
        [100 * (1 - x / data["baselines"]["rfac (tuned)"]["ee_rms_mm"]["mean"]) for x in per_seed]
    )
    assert t["met"] == (t["reduction_pct"] >= 30 and t["hybrid_chatter_a"] <= t["base_chatter_a"])
    # safety: every seed, guards on and off, on every member of the test and limits suites
    members = data["safety"]["members"]
    assert len(members) == 2 * 2 * 2
    assert {(x["suite"], x["member"]) for x in members} == {("tiny-test", "small"), ("tiny-limits", "fast")}
    for x in members:
        assert x["ok"] == (x["hybrid_max_mm"] <= 1.1 * x["base_max_mm"] * (1 + 1e-12))
    assert "Target" in baseline_table(data) and "within +10 %" in safety_table(data)
    # one training seed (--seeds 0): the table says the seeds are too few instead of failing on a missing interval
    import copy

    one = copy.deepcopy(data)
    one["learners"]["hybrid"]["seeds"] = one["learners"]["hybrid"]["seeds"][:1]
    one["target"]["per_seed_pct"] = one["target"]["per_seed_pct"][:1]
    one["target"]["paired"] = (one["target"].get("paired") or [])[:1]
    text = baseline_table(one)
    assert "Target" in text and "too few" in text
    # the training suite itself: the validation member apart from the two trained on
    seen = data["seen"]
    assert set(seen["train"]) == {"rfac (tuned)", "hybrid seed 0", "hybrid seed 1"}
    assert (
        seen["validation"]["rfac (tuned)"]["ee_rms_mm"]["n"] == 1
        and seen["train"]["rfac (tuned)"]["ee_rms_mm"]["n"] == 2
    )
    v = load_suite(TRAIN).member(data["validation"][0])
    ref_v = run_episode(str(tuned / "tuned-rfac.toml"), v.scenario, seed=v.seed, keep_trace=False).metrics
    assert seen["validation"]["rfac (tuned)"]["ee_rms_mm"]["mean"] == pytest.approx(ref_v["ee_rms_mm"], rel=1e-12)
    assert (out / "verdict.md").read_text() == res.markdown()
    # the report renders its tables from the folder
    from eval.report import load_run, render

    run = load_run(out)
    assert run.kind == "residual-verdict" and math.isfinite(data["target"]["reduction_pct"])
    assert render("residual-safety", [run]) == safety_table(data)
    assert render("residual-seen", [run]) == seen_table(data) and "validation members" in seen_table(data)
    # repeating the command resumes every run: nothing is trained again and the numbers are the same
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        again = residual_verdict(tuned, out, **kw)
    assert again.data["learners"]["hybrid"]["seeds"][0]["ee_rms_mm"] == per_seed[0]


def test_residual_verdict_refuses_bad_input_before_training(tmp_path):
    tuned = _tuned(tmp_path)
    out = tmp_path / "v"
    kw = dict(suite=TRAIN, test_suite=TEST, limits_suite=LIMITS, seeds=[0], timesteps=60, engine="serial")
    with pytest.raises(ValueError, match="tune.json"):
        residual_verdict(tmp_path / "nowhere", out, **kw)
    with pytest.raises(ValueError, match="tuned-tdc.toml"):
        residual_verdict(tuned, out, base="tdc", **kw)
    with pytest.raises(ValueError, match="overlap"):
        residual_verdict(tuned, out, **{**kw, "limits_suite": _suite("near", 3, [("p", {"env.omega": 4.1})])})
    with pytest.raises(ValueError, match="learner 'hybrid'.*unknown sac hyperparameter"):
        residual_verdict(tuned, out, hyperparams={"nope": 1}, **kw)
    with pytest.raises(ValueError, match="unknown learner"):
        residual_verdict(tuned, out, learners=["hybrid", "magic"], **kw)
    assert not (out / "runs").exists()


def test_cli_residual_verdict_bad_input_exits_2(tmp_path, capsys):
    from eval.cli import main

    assert main(["residual-verdict", "--tuned", str(tmp_path / "nowhere"), "--out", str(tmp_path / "v")]) == 2
    assert "tune.json" in capsys.readouterr().err
    tuned = _tuned(tmp_path)
    args = ["residual-verdict", "--tuned", str(tuned), "--out", str(tmp_path / "v"), "--hp", "nope=1"]
    assert main([*args, "--jobs", "0"]) == 2 and "--jobs must be" in capsys.readouterr().err
    assert main(args) == 2  # the shipped suites, but tune.json was tuned on another suite
    assert "tuned on another suite" in capsys.readouterr().err
    assert not (tmp_path / "v" / "runs").exists()


def test_cli_residual_verdict_learners_are_checked(tmp_path, capsys):
    from eval.cli import main

    args = ["residual-verdict", "--tuned", str(_tuned(tmp_path)), "--out", str(tmp_path / "v")]
    assert main([*args, "--learners", "scratch-100hz"]) == 2
    assert "must include 'hybrid'" in capsys.readouterr().err

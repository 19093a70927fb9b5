"""eval.training.scoring: per-member scores of policies on a suite, their summary, the safety check, the table."""

from __future__ import annotations

import math
import subprocess
import sys
from typing import Any

import pytest

from eval.lockstep import run_episode
from eval.suites import load_suite
from eval.training.scoring import SCORE_METRICS, markdown_table, safety_check, score_policies, summarise

#: Two short members (1 s episodes scored after 0.5 s).
TINY: dict[str, Any] = {
    "name": "tiny",
    "seed": 3,
    "base": "paper",
    "duration": 1.0,  # s
    "transient": 0.5,  # s
    "members": [
        {"name": "circle", "overrides": {}},
        {"name": "slow-noisy", "overrides": {"env.omega": 3.0, "env.qd_noise_std": 0.01}},  # rad/s, rad/s
    ],
}


@pytest.fixture(scope="module")
def rows() -> list[dict[str, Any]]:
    return score_policies({"pd": "pd", "rfac": "rfac"}, TINY)


def test_rows_for_every_pair_equal_run_episode_on_the_member(rows):
    suite = load_suite(TINY)
    assert [(r["policy"], r["member"]) for r in rows] == [
        (p, m) for p in ("pd", "rfac") for m in ("circle", "slow-noisy")
    ]
    for r in rows:
        member = suite.member(r["member"])
        assert r["family"] == member.family and r["seed"] == member.seed and r["diverged"] is False
        assert set(r) == {"policy", "member", "family", "seed", "diverged", *SCORE_METRICS}
        for m in SCORE_METRICS[:-1]:
            assert isinstance(r[m], float) and math.isfinite(r[m]), (r["policy"], r["member"], m)
        assert math.isnan(r["residual_bound_fraction"])  # plain controllers have no residual
        ep = run_episode(r["policy"], member.scenario, seed=member.seed, label=r["policy"], keep_trace=False)
        for m in SCORE_METRICS[:-1]:
            assert r[m] == ep.metrics[m]  # the same numbers as the harness run directly
    # the max is the after-transient one (not the whole episode's, which includes the start from rest)
    ep = run_episode("pd", suite.member("circle").scenario, seed=suite.member("circle").seed, keep_trace=False)
    assert rows[0]["ee_max_mm"] == ep.metrics["ee_max_mm"] <= ep.metrics["ee_max_mm_total"]


class _Residualish:
    """A pd controller that claims a quarter of its steps had the residual at its bound."""

    residual_bound_fraction = 0.25

    def __init__(self, env: Any) -> None:
        import policies

        self.inner = policies.make("pd", env)

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = False):
        return self.inner.predict(observation, state=state, episode_start=episode_start, deterministic=deterministic)


def test_the_residual_bound_fraction_is_read_from_the_policy_object():
    # a factory function (a class with a predict method would itself count as a policy object)
    out = score_policies({"fake": lambda env: _Residualish(env)}, TINY, members=["slow-noisy"])
    assert [(r["policy"], r["member"]) for r in out] == [("fake", "slow-noisy")]
    assert out[0]["residual_bound_fraction"] == 0.25
    assert math.isfinite(out[0]["ee_rms_mm"])


def test_summarise_gives_the_mean_over_the_members(rows):
    summary = summarise(rows)
    assert list(summary) == ["pd", "rfac"]
    for policy in ("pd", "rfac"):
        for m in SCORE_METRICS[:-1]:
            values = [r[m] for r in rows if r["policy"] == policy]
            s = summary[policy][m]
            assert s["mean"] == pytest.approx(sum(values) / 2)
            # two members are too few for an interval (eval.stats.MIN_N): none, never a fake one
            assert math.isnan(s["low"]) and math.isnan(s["high"]) and (s["worst"], s["n"]) == (max(values), 2)
            assert s["min"] == min(values) and s["median"] == pytest.approx(s["mean"])
        nan = summary[policy]["residual_bound_fraction"]
        assert math.isnan(nan["mean"]) and math.isnan(nan["low"]) and nan["n"] == 0
    by_member = summarise(rows, by="member")
    assert list(by_member) == ["circle", "slow-noisy"] and by_member["circle"]["ee_rms_mm"]["n"] == 2


def test_markdown_table_cells_and_nan():
    summary = {
        "a": {
            "ee_rms_mm": {"mean": 1.234567, "low": 1.0, "high": 1.5, "worst": 1.5, "n": 3},
            "residual_bound_fraction": {"mean": math.nan, "low": math.nan, "high": math.nan, "worst": math.nan, "n": 0},
        },
        "b": {
            "ee_rms_mm": {"mean": 2.0, "low": math.nan, "high": math.nan, "worst": 2.0, "n": 1},
            "residual_bound_fraction": {"mean": 0.125, "low": 0.1, "high": 0.15, "worst": 0.15, "n": 1},
        },
    }
    text = markdown_table(summary, metrics=["ee_rms_mm", "residual_bound_fraction"], labels={"a": "A (hybrid)"})
    lines = text.splitlines()
    assert lines[0] == "| policy | members | ee_rms_mm [mm] | residual_bound_fraction [-] |"
    assert lines[2] == "| A (hybrid) | 3 | 1.235 (1 .. 1.5) | n/a |"
    assert lines[3] == "| `b` | 1 | 2 | 0.125 (0.1 .. 0.15) |"
    with pytest.raises(ValueError, match="'ee_max_mm'"):
        markdown_table(summary, metrics=["ee_max_mm"])


def test_markdown_table_of_real_rows(rows):
    text = markdown_table(summarise(rows))
    assert text.count("\n") == 4 and "| `pd` | 2 |" in text and "| `rfac` | 2 |" in text
    assert text.splitlines()[2].endswith("| n/a |")  # no residual for a plain controller


def _row(policy: str, member: str, ee_max: float, diverged: bool = False) -> dict[str, Any]:
    return {"policy": policy, "member": member, "family": member, "seed": 0, "diverged": diverged, "ee_max_mm": ee_max}


def test_safety_check_flags_more_than_ten_percent_and_passes_at_exactly_ten():
    rows = [
        _row("base", "a", 10.0),
        _row("base", "b", 10.0),
        _row("base", "c", 4.0),
        _row("base", "d", 8.0),
        _row("hyb", "a", 11.0),  # exactly 1.1 x: ok
        _row("hyb", "b", 11.01),  # 1.101 x: not ok
        _row("hyb", "c", 1.0, diverged=True),  # better, but diverged: not ok
        _row("hyb", "d", 2.0),
    ]
    out = {c["member"]: c for c in safety_check(rows, "hyb", "base")}
    assert list(out) == ["a", "b", "c", "d"]
    assert out["a"]["ok"] is True and out["a"]["ratio"] == pytest.approx(1.1)
    assert out["b"]["ok"] is False and out["b"]["ratio"] == pytest.approx(1.101)
    assert out["c"]["ok"] is False and out["c"]["hybrid_diverged"] is True
    assert out["d"]["ok"] is True and out["d"]["ratio"] == 0.25
    assert (out["a"]["hybrid_max_mm"], out["a"]["base_max_mm"]) == (11.0, 10.0)
    # another tolerance
    assert safety_check(rows, "hyb", "base", tolerance=0.2)[1]["ok"] is True
    assert safety_check(rows, "hyb", "base", tolerance=0.0)[0]["ok"] is False


def test_safety_check_on_scored_rows(rows):
    out = safety_check(rows, "rfac", "pd", tolerance=1e6)
    assert [c["member"] for c in out] == ["circle", "slow-noisy"] and all(c["ok"] for c in out)


@pytest.mark.parametrize(
    "rows, hybrid, base, tolerance, message",
    [
        ([_row("base", "a", 1.0)], "hyb", "base", 0.1, "no rows for policy 'hyb'"),
        ([_row("base", "a", 1.0), _row("hyb", "b", 1.0)], "hyb", "base", 0.1, "only 'hyb': b; only 'base': a"),
        ([_row("base", "a", 1.0), _row("hyb", "a", 1.0)], "hyb", "base", -0.1, "tolerance must be"),
        ([_row("base", "a", 1.0), _row("hyb", "a", 1.0)], "base", "base", 0.1, "'base' twice"),
        ([_row("base", "a", 1.0), _row("base", "a", 2.0), _row("hyb", "a", 1.0)], "hyb", "base", 0.1, "two rows"),
    ],
)
def test_safety_check_refuses_bad_rows(rows, hybrid, base, tolerance, message):
    with pytest.raises(ValueError, match=message):
        safety_check(rows, hybrid, base, tolerance)


@pytest.mark.parametrize(
    "policies, members, message",
    [
        ({}, None, "no policies"),
        ({3: "pd"}, None, "labels must be non-empty strings, got 3"),
        ({"": "pd"}, None, "labels must be non-empty strings, got ''"),
        ({"pd": "pd"}, ["circle", "nope"], "no member 'nope'; valid member names: circle, slow-noisy"),
        ({"pd": "pd"}, [], "members is empty"),
        ({"pd": "pd"}, "circle", "not the string 'circle'"),
        ({"pd": "pd"}, ["circle", "circle"], "'circle' is given twice"),
        ({"x": "nopolicy"}, None, "unknown policy 'nopolicy'"),
        ({"x": "rfac:kp=-1"}, None, "kp"),
    ],
)
def test_bad_inputs_are_refused_before_any_episode(policies, members, message, monkeypatch):
    import eval.training.scoring as scoring

    def no_episode(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError("an episode ran")

    monkeypatch.setattr(scoring, "run_episode", no_episode)
    with pytest.raises(ValueError, match=message):
        score_policies(policies, TINY, members=members)


def test_summarise_refuses_bad_rows():
    with pytest.raises(ValueError, match="no rows"):
        summarise([])
    with pytest.raises(ValueError, match="no key 'family'"):
        summarise([{"policy": "a", **{m: 1.0 for m in SCORE_METRICS}}], by="family")
    with pytest.raises(ValueError, match="no metric 'ee_rms_mm'"):
        summarise([{"policy": "a"}])


def test_importing_the_module_stays_light():
    code = (
        "import sys, eval.training.scoring\n"
        "heavy = [m for m in ('torch', 'stable_baselines3', 'eval.cli', 'eval.sweep') if m in sys.modules]\n"
        "print(heavy)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_safety_check_on_a_saturating_scenario_passes_a_zero_residual_and_flags_a_harmful_one():
    """On a reference beyond the current limits (the shipped limits suite, shortened), a hybrid whose residual is
    zero has the base's max error exactly; a constant 2 N m residual at its bound makes it 3x worse, and the check
    says so. Guards on or off do not rescue a residual that is harmful where the motors are not saturated."""
    import numpy as np

    from policies.hybrid import HybridAgent

    class Constant:
        def __init__(self, action):
            self.action = np.asarray(action, dtype=np.float32)

        def predict(self, features, deterministic=True):
            return np.tile(self.action, (len(features), 1)), None

    spec = load_suite("limits").to_dict()
    spec = {k: v for k, v in spec.items() if k not in ("origin", "digest", "resolved")}
    spec.update(duration=2.0, transient=1.0)
    suite = load_suite(spec)
    member = suite.member("heavy-disturbed")
    from eval.suites import steady_torque_fraction

    assert float(np.max(steady_torque_fraction(load_suite("limits").member("heavy-disturbed").scenario))) > 1.0

    def hybrid(action, **guards):
        return lambda env: HybridAgent(Constant(action), env, "rfac", scale=2.0, **guards)

    rows = score_policies(
        {
            "rfac": "rfac",
            "zero": hybrid([0.0, 0.0], saturation_guard=True, error_guard=0.01),
            "push": hybrid([1.0, -1.0], saturation_guard=True, error_guard=0.01),
        },
        suite,
        members=[member.name],
    )
    by = {r["policy"]: r for r in rows}
    assert by["rfac"]["saturation_fraction"] > 0.0
    assert by["push"]["residual_bound_fraction"] == 1.0 and by["zero"]["residual_bound_fraction"] == 0.0
    (zero,) = safety_check(rows, "zero", "rfac")
    assert zero["ok"] and zero["ratio"] == pytest.approx(1.0, abs=1e-12)
    (push,) = safety_check(rows, "push", "rfac")
    assert not push["ok"] and push["ratio"] > 1.1

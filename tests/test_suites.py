"""Scenario suites (eval.suites): parsing, seeding, the torque check, disjointness, the shipped suites and
``rfac-bench compare --suite``."""

from __future__ import annotations

import copy
import json
import textwrap
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from eval import cli
from eval.scenarios import load_scenario
from eval.suites import (
    MAX_TRIES,
    check_disjoint,
    fold_overrides,
    load_suite,
    overlaps,
    steady_torque_fraction,
    suite_names,
)

SHORT = {"duration": 0.3, "transient": 0.1}  # s: every suite built here has short episodes


def suite(**over: Any) -> dict[str, Any]:
    """A small suite dict: one fixed member and two drawn families; keyword arguments replace top-level entries."""
    base: dict[str, Any] = {
        "name": "s",
        "seed": 7,
        **SHORT,
        "torque_margin": 0.8,
        "members": [{"name": "paper", "overrides": {}}],
        "families": [
            {
                "name": "circle",
                "count": 3,
                "fixed": {"env.trajectory": "circle"},
                "ranges": {
                    "env.omega": {"uniform": [2.0, 4.0]},
                    "env.circle_center": {"uniform": [[0.18, 0.16], [0.26, 0.22]]},
                    "env.arm.payload": {"uniform": [0.0, 0.2]},
                    "env.elbow": {"choice": [1, -1]},
                },
            },
            {
                "name": "fourier",
                "count": 1,
                "fixed": {"env.trajectory": "fourier", "env.initial_q": "reference"},
                "ranges": {"env.trajectory_speed": {"uniform": [0.6, 1.0]}},
            },
        ],
    }
    base.update(over)
    return base


def drawn(s: Any) -> list[tuple[str, int, dict[str, Any]]]:
    return [(m.name, m.seed, dict(m.overrides)) for m in s.members]


# -- parsing and seeding ---------------------------------------------------------------------------------
def test_members_names_order_and_overrides():
    s = load_suite(suite())
    assert s.names() == ["paper", "circle-1", "circle-2", "circle-3", "fourier-1"]
    assert [m.family for m in s.members] == ["paper", "circle", "circle", "circle", "fourier"]
    paper = s.member("paper")
    assert dict(paper.overrides) == {"env.duration": 0.3, "metrics.transient": 0.1}
    assert paper.scenario.name == "s/paper" and paper.scenario.duration == 0.3 and paper.scenario.transient == 0.1
    for m in s.members[1:4]:
        o = m.overrides
        assert o["env.trajectory"] == "circle" and 2.0 <= o["env.omega"] <= 4.0 and o["env.elbow"] in (1, -1)
        cx, cy = o["env.circle_center"]
        assert 0.18 <= cx <= 0.26 and 0.16 <= cy <= 0.22 and 0.0 <= o["env.arm.payload"] <= 0.2
        for v in (o["env.omega"], cx, cy, o["env.arm.payload"]):
            assert v == float(f"{v:.6g}")  # rounded to 6 significant digits
        env = m.scenario.make_env().unwrapped
        assert env.trajectory.omega == o["env.omega"] and env.arm.payload == o["env.arm.payload"]
    # the member scenario is the base with the overrides
    m = s.member("circle-2")
    assert m.scenario.digest() == load_scenario("paper", overrides=dict(m.overrides)).digest()
    with pytest.raises(KeyError, match="circle-1"):
        s.member("nope")


def test_the_same_seed_gives_the_same_members_and_another_seed_others():
    a, b = load_suite(suite()), load_suite(copy.deepcopy(suite()))
    assert drawn(a) == drawn(b) and a.digest() == b.digest()
    c = load_suite(suite(seed=8))
    assert c.digest() != a.digest()
    for ma, mc in zip(a.members, c.members):
        assert ma.seed != mc.seed  # every member seed changes
        if ma.family == "circle":
            assert ma.overrides["env.omega"] != mc.overrides["env.omega"]  # and every draw
    assert len({m.seed for m in a.members}) == len(a.members)


def test_draws_are_stable_under_edits_of_other_entries_and_a_larger_count():
    a = load_suite(suite())
    more = suite()
    more["families"][0]["count"] = 4  # raising count keeps the earlier members
    more["families"][1]["ranges"] = {"env.trajectory_speed": {"uniform": [0.7, 0.9]}}  # another family edited
    more["members"].append({"name": "slow", "overrides": {"env.omega": 2.0}})
    b = load_suite(more)
    same = {m.name: m for m in b.members}
    for m in a.members:
        if m.family in ("circle", "paper"):
            assert same[m.name].overrides == m.overrides and same[m.name].seed == m.seed
    assert "circle-4" in same and same["slow"].overrides["env.omega"] == 2.0


def test_to_dict_loads_back_into_the_same_suite_and_files_work(tmp_path):
    a = load_suite(suite())
    d = a.to_dict()
    assert d["digest"] == a.digest() and [r["name"] for r in d["resolved"]] == a.names()
    assert load_suite(d).digest() == a.digest() and drawn(load_suite(d)) == drawn(a)
    # a TOML file with a base scenario relative to it
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "slow.toml").write_text('base = "paper"\n[env]\nomega = 2.5\n')
    p = tmp_path / "sub" / "my.toml"
    p.write_text(
        textwrap.dedent(
            """\
            base = "slow.toml"
            duration = 0.3
            transient = 0.1
            [[families]]
            name = "r"
            count = 2
            [families.ranges]
            "env.circle_radius" = { uniform = [0.1, 0.14] }   # m
            """
        )
    )
    s = load_suite(p)
    assert s.name == "my" and s.origin == str(p) and s.base == str(tmp_path / "sub" / "slow.toml")
    assert all(m.scenario.make_env().unwrapped.trajectory.omega == 2.5 for m in s.members)
    assert load_suite(str(p)).digest() == s.digest()


@pytest.mark.parametrize(
    "change, message",
    [
        ({"sed": 1}, "unknown key 'sed' in the top level (did you mean 'seed'?)"),
        ({"members": [{"name": "a", "overides": {}}]}, "did you mean 'overrides'?"),
        ({"members": [{"name": "a", "overrides": {"env.omga": 2.0}}]}, "did you mean 'omega'?"),
        ({"members": [], "families": []}, "has no member"),
        ({"members": [{"name": "a"}, {"name": "a"}]}, "member name 'a' is already used"),
        ({"members": [{"name": "circle-1"}]}, "member name 'circle-1' is already used"),
        ({"members": [{"name": "circle"}]}, "the family name is already used by a family or a fixed member"),
        ({"members": [{"name": "bad name"}]}, "name must be a non-empty name"),
        ({"seed": -1}, "seed must be an integer"),
        ({"duration": 0}, "duration must be a number of seconds > 0"),
        ({"torque_margin": "high"}, "torque_margin must be a fraction"),
        ({"base": "nope"}, "unknown scenario 'nope'"),
        ({"members": [{"name": "a", "overrides": {"env.omega": "fast"}}]}, "omega must be"),
    ],
)
def test_bad_suites_are_refused_naming_the_key(change, message):
    with pytest.raises(ValueError, match="suite '<dict>'") as exc:
        load_suite(suite(**change))
    assert message in str(exc.value)


@pytest.mark.parametrize(
    "family, message",
    [
        ({"count": 0}, "count must be an integer in 1 .. 1000"),
        ({"rangs": {}}, "did you mean 'ranges'?"),
        ({"ranges": {}}, "has no ranges"),
        ({"ranges": {"env.omega": {"uniform": [4.0, 2.0]}}}, "uniform needs lo < hi"),
        ({"ranges": {"env.omega": {"unifrm": [2.0, 4.0]}}}, "did you mean 'uniform'?"),
        ({"ranges": {"env.circle_center": {"uniform": [[0.2, 0.2], [0.1, 0.3]]}}}, "uniform needs lo < hi"),
        ({"ranges": {"env.circle_center": {"uniform": [0.2, [0.3, 0.4]]}}}, "uniform needs [lo, hi] with lo and hi"),
        ({"ranges": {"env.trajectory": {"choice": ["circle"]}}}, "is in both fixed"),
    ],
)
def test_bad_families_are_refused(family, message):
    s = suite()
    s["families"][0].update(family)
    with pytest.raises(ValueError, match="circle") as exc:
        load_suite(s)
    assert message in str(exc.value)


def test_a_pair_drawn_uniformly_and_the_former_box_spelling():
    """A pair-valued key takes ``uniform = [[lo1, lo2], [hi1, hi2]]`` (one draw per coordinate, in order); the
    former ``box`` spelling, in saved runs, reads as the same distribution (the same members)."""
    s = load_suite(suite())
    old = suite()
    old["families"][0]["ranges"]["env.circle_center"] = {"box": [[0.18, 0.16], [0.26, 0.22]]}
    assert drawn(load_suite(old)) == drawn(s) and load_suite(old).digest() == s.digest()
    ranges = s.to_dict()["families"][0]["ranges"]
    assert ranges["env.circle_center"] == {"uniform": [[0.18, 0.16], [0.26, 0.22]]}


def test_shipped_names_and_unknown_names():
    assert {"tune", "test"} <= set(suite_names())
    with pytest.raises(ValueError, match=r"unknown suite 'tun' \(did you mean 'tune'\?\); shipped suites: "):
        load_suite("tun")


# -- the torque check ------------------------------------------------------------------------------------
def test_drawn_references_stay_within_the_torque_margin_and_impossible_ranges_fail():
    s = suite(members=[])
    s["families"] = [{"name": "wide", "count": 4, "ranges": {"env.omega": {"uniform": [2.0, 8.0]}}}]
    members = load_suite(s).members  # omega beyond about 4.3 rad/s needs more than 80 % of tau_max: redrawn
    assert all(float(np.max(steady_torque_fraction(m.scenario))) <= 0.8 for m in members)
    assert all(m.overrides["env.omega"] < 4.5 for m in members)
    s["families"] = [{"name": "fast", "count": 1, "ranges": {"env.omega": {"uniform": [7.5, 8.0]}}}]
    with pytest.raises(ValueError, match=rf"\[\[families\]\] 'fast': no draw of member 'fast-1' .* {MAX_TRIES} tries"):
        load_suite(s)
    with pytest.raises(ValueError, match=r"\[\[members\]\] 'quick': .*beyond torque_margin = 0.8"):
        load_suite(suite(members=[{"name": "quick", "overrides": {"env.omega": 8.0}}]))


def test_steady_torque_counts_the_payload_and_the_disturbance():
    base = load_scenario("paper", overrides={"env.duration": 3.0, "metrics.transient": 1.0})
    plain = steady_torque_fraction(base)
    heavy = steady_torque_fraction(base.with_overrides({"env.arm": {"payload": 0.3}}))
    pushed = steady_torque_fraction(base.with_overrides({"env.disturbance": [2.0, 1.5]}))
    assert np.all(heavy > plain) and np.all(pushed > plain)
    tau_max = base.true_arm().tau_max
    assert np.all(pushed <= plain + np.array([2.0, 1.5]) / tau_max + 1e-9)
    assert 0.6 < plain[0] < 0.7  # the paper's circle: about 65 % of tau_max on joint 1


def test_building_members_leaves_the_base_scenario_as_it_was():
    base = load_scenario("paper")
    over = {"env.arm.m1": 0.7, "env.disturbance.amplitude": [0.2, 0.1]}
    folded = fold_overrides(base, over)
    assert folded == {"env.arm": {"m1": 0.7}, "env.disturbance": {"amplitude": [0.2, 0.1]}}
    assert base.with_overrides(folded).digest() == load_scenario("paper", overrides=over).digest()
    assert dict(base.env["arm"]) == {} and "disturbance" not in base.env
    s = load_suite(suite())
    assert dict(s.base_scenario().env["arm"]) == {}
    for m in s.members:  # members that set env.arm.payload do not leak it into the others
        assert m.scenario.true_arm().payload == m.overrides.get("env.arm.payload", 0.0)


# -- disjointness ----------------------------------------------------------------------------------------
def _circles(name: str, *circles: tuple[str, dict[str, Any]]) -> Any:
    return load_suite(
        {"name": name, **SHORT, "members": [{"name": n, "overrides": o} for n, o in circles], "families": []}
    )


def test_overlapping_suites_are_refused_naming_the_members():
    geometry = {"env.circle_center": [0.22, 0.2], "env.circle_radius": 0.12}
    a = _circles("a", ("c3", {"env.omega": 3.0, **geometry}), ("slow", {"env.omega": 1.5, **geometry}))
    b = _circles(
        "b",
        ("near", {"env.omega": 3.2, **geometry, "env.arm.payload": 0.2}),  # 7 % faster, another payload: overlaps
        ("fast", {"env.omega": 3.4, **geometry}),  # 13 % faster: disjoint
        ("moved", {"env.omega": 3.0, "env.circle_center": [0.22, 0.22], "env.circle_radius": 0.12}),  # 2 cm away
        ("wider", {"env.omega": 3.0, "env.circle_center": [0.22, 0.2], "env.circle_radius": 0.14}),  # +17 %
        ("fourier", {"env.trajectory": "fourier", "env.initial_q": "reference"}),
    )
    pairs = overlaps(a, b)
    assert [(x, y) for x, y, _ in pairs] == [("c3", "near")]
    assert "circle_rate 3 rad/s" in pairs[0][2] and "circle_rate 3.2 rad/s" in pairs[0][2]
    with pytest.raises(
        ValueError, match=r"suites 'a' and 'b' are not disjoint: 1 overlapping pair.*\n  a/c3 and b/near"
    ):
        check_disjoint(a, b)
    with pytest.raises(ValueError, match="b/near and a/c3"):
        check_disjoint(b, a)
    # identical scenarios, and a suite against itself
    c = _circles("c", ("same", {"env.omega": 1.5, **geometry}))
    assert overlaps(a, c) == [("slow", "same", overlaps(a, c)[0][2])] and "identical scenarios" in overlaps(a, c)[0][2]
    assert len(overlaps(a, a)) == 2
    # the speed of a Fourier series is its pace; another kind never overlaps
    f1 = _circles("f1", ("f", {"env.trajectory": "fourier", "env.trajectory_speed": 0.8}))
    f2 = _circles("f2", ("f", {"env.trajectory": "fourier", "env.trajectory_speed": 0.85}))
    f3 = _circles("f3", ("f", {"env.trajectory": "fourier", "env.trajectory_speed": 1.0}))
    cf = _circles("cf", ("f", {"env.trajectory": "circle+fourier", "env.initial_q": "reference"}))
    assert len(overlaps(f1, f2)) == 1 and not overlaps(f1, f3) and not overlaps(f1, cf)
    check_disjoint(f1, f3)


def test_the_shipped_tune_and_test_suites():
    tune, test = load_suite("tune"), load_suite("test")
    check_disjoint(tune, test)
    check_disjoint(test, tune)
    check_disjoint(load_suite(Path(__file__).parent.parent / "examples" / "tune-wide.toml"), test)
    assert load_suite("tune").digest() == tune.digest()  # seeded: the same members every time
    assert tune.seed != test.seed and 6 <= len(tune.members) <= 10
    # the held-out suite is broad and stratified: 11 families of 8, enough to decide per family (eval.stats.MIN_N)
    from eval.stats import MIN_N

    families = {m.family for m in test.members}
    assert len(test.members) >= 64 and len(families) == 11
    assert all(sum(1 for m in test.members if m.family == f) >= MIN_N for f in families)
    kinds: dict[str, set[str]] = {"tune": set(), "test": set()}
    for label, s in (("tune", tune), ("test", test)):
        for m in s.members:
            assert m.scenario.duration == 6.0 and m.scenario.transient == 2.0
            assert float(np.max(steady_torque_fraction(m.scenario))) <= 0.8
            kinds[label].add(str(m.scenario.env.get("trajectory", "circle")))
    assert kinds["tune"] == {"circle", "fourier"} and kinds["test"] == {"circle", "fourier", "circle+fourier"}
    # the factors reach what the issue asks: inertia x0.5 .. x2, payloads, Coulomb friction, noise, disturbances
    over = {m.name: dict(m.overrides) for m in test.members}
    rotor = [v["env.arm.rotor_inertia1"] / 7.2e-5 for k, v in over.items() if k.startswith("rotor-inertia")]
    assert min(rotor) >= 0.5 and max(rotor) <= 2.0 and max(rotor) / min(rotor) > 2.0
    noise = [v["env.qd_noise_std"] for k, v in over.items() if k.startswith("noise")]
    assert max(noise) > 0.02  # above tune's 0.01 rad/s


def test_the_former_test_suite_is_kept_as_test_small():
    small = load_suite("test-small")
    assert small.name == "test-small" and len(small.members) == 8
    assert small.seed == 1 and small.names() == [  # the members of the 8-member suite called test until the broad one
        "unmodeled-slow",
        "fast-circle-1",
        "fast-circle-2",
        "slow-circle-1",
        "slow-circle-2",
        "circle-fourier-1",
        "circle-fourier-2",
        "fast-fourier-1",
    ]
    check_disjoint(load_suite("tune"), small)


# -- rfac-bench compare --suite --------------------------------------------------------------------------
TINY = """\
name = "tiny"
seed = 3
duration = 0.3        # s
transient = 0.1       # s
[[members]]
name = "paper"
[[families]]
name = "circle"
count = 1
ranges = { "env.omega" = { uniform = [2.0, 3.0] } }
"""


def run(args: list[Any], capsys: Any) -> tuple[int, str, str]:
    code = cli.main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


def test_compare_suite_runs_every_policy_on_every_member(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "tiny.toml").write_text(TINY)
    code, out, err = run(
        ["compare", "--suite", "tiny.toml", "--policies", "rfac,pd:kp=400", "--out", "run", "--quiet"], capsys
    )
    assert code == 0, err
    table = (tmp_path / "run" / "suite-table.md").read_text()
    assert table in out and "Suite `tiny` (2 members, seed 3" in table
    rows = [line for line in table.split("Paired")[0].splitlines() if line.startswith("| `")]
    assert [r.split("|")[1].strip() for r in rows] == ["`rfac`", "`pd:kp=400`"]
    assert all(r.split("|")[2].strip() == "2" and r.split("|")[3].strip() == "0" for r in rows)
    import pandas as pd

    df = pd.read_csv(tmp_path / "run" / "results.csv")
    s = load_suite(tmp_path / "tiny.toml")
    assert sorted(zip(df["member"], df["seed"])) == sorted((m.name, m.seed) for m in s.members for _ in range(2))
    rfac = df[df["policy"] == "rfac"]["ee_rms_mm"]
    mean = float(table.split("`rfac`")[1].split("|")[3].split()[0])
    assert "too few for an interval" in table  # two members: no interval (eval.stats.MIN_N)
    assert "Paired on the same members" in out and "| `pd:kp=400` | `rfac` | 2 |" in out
    assert mean == pytest.approx(float(rfac.mean()), rel=1e-3)
    # the folder is not reused; --resume continues it (nothing left to compute)
    args = ["compare", "--suite", "tiny.toml", "--policies", "rfac,pd:kp=400", "--out", "run", "--quiet"]
    code, out, err = run(args, capsys)
    assert code == 2 and "already holds a run" in err
    code, out, err = run([*args, "--resume"], capsys)
    assert code == 0 and table in out
    counts = json.loads((tmp_path / "run" / "sweep.json").read_text())["counts"]
    assert counts["resumed"] == 4 and counts["computed"] == 0
    # --set applies on top of every member (a column of the table)
    code, out, err = run(
        ["compare", "--suite", "tiny.toml", "--policies", "pd", "--set", "env.qd_noise_std=0.01", "--out", "r2"], capsys
    )
    assert code == 0, err
    df2 = pd.read_csv(tmp_path / "r2" / "results.csv")
    assert list(df2["env.qd_noise_std"]) == [0.01, 0.01] and list(df2["member"]) == ["paper", "circle-1"]


@pytest.mark.parametrize(
    "extra, named",
    [
        (["--scenario", "paper"], "--suite and --scenario"),
        (["--seeds", "2"], "--suite and --seeds"),
        (["--first-seed", "1"], "--suite and --first-seed"),
        (["--json", "x.json"], "--json"),
        (["--resume"], "--resume with --suite needs --out"),
    ],
)
def test_compare_suite_refuses_options_that_do_not_apply(extra, named, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "tiny.toml").write_text(TINY)
    code, _, err = run(["compare", "--suite", "tiny.toml", "--policies", "pd", *extra], capsys)
    assert code == 2 and named in err and "Traceback" not in err
    assert not (tmp_path / "rfac-bench-runs").exists()


def test_compare_suite_bad_names_exit_2_before_any_folder(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, _, err = run(["compare", "--suite", "tun", "--policies", "pd"], capsys)
    assert code == 2 and "did you mean 'tune'" in err
    (tmp_path / "tiny.toml").write_text(TINY)
    code, _, err = run(["compare", "--suite", "tiny.toml", "--policies", "rfac:kp=-1", "--out", "x"], capsys)
    assert code == 2 and "kp" in err
    assert not (tmp_path / "x").exists() and not (tmp_path / "rfac-bench-runs").exists()


def test_sweep_cli_suite_runs_the_spec_on_every_member(tmp_path, capsys):
    import pandas as pd

    from eval import cli

    suite = tmp_path / "s.toml"
    suite.write_text(
        'name = "s"\nseed = 1\nbase = "paper"\nduration = 0.2\ntransient = 0.1\n'
        '[[members]]\nname = "a"\noverrides = { }\n[[members]]\nname = "b"\noverrides = { "env.omega" = 3.0 }\n'
    )
    spec = tmp_path / "sw.toml"
    spec.write_text('name = "sw"\nseeds = 3\n[[policies]]\nname = "pd"\ngrid = { kp = [100, 200] }\n')
    code = cli.main(
        ["sweep", str(spec), "--suite", str(suite), "--out", str(tmp_path / "o"), "--engine", "serial", "--no-progress"]
    )
    assert code == 0, capsys.readouterr().err
    t = pd.read_csv(tmp_path / "o" / "results.csv")
    assert len(t) == 4 and sorted(set(t["member"])) == ["a", "b"] and sorted(set(t["kp"])) == [100, 200]
    code = cli.main(["sweep", str(spec), "--suite", "nope", "--out", str(tmp_path / "o2"), "--engine", "serial"])
    assert code == 2 and "nope" in capsys.readouterr().err


# -- the shipped limits suite ----------------------------------------------------------------------------
def test_the_shipped_limits_suite_is_beyond_the_limits_and_held_out():
    assert "limits" in suite_names()
    limits = load_suite("limits")
    assert limits.name == "limits" and limits.base == "paper" and 1.0 < limits.torque_margin <= 3.0
    assert limits.names() == ["paper-fast", "small-fast", "fourier-fast", "heavy-disturbed"]
    for m in limits.members:
        assert m.scenario.duration == 6.0 and m.scenario.transient == 2.0
        peak = float(np.max(steady_torque_fraction(m.scenario)))
        assert 1.0 < peak <= limits.torque_margin, (m.name, peak)  # every steady reference needs more than tau_max
    # so the same members are refused under the torque check of the other suites
    strict = {**limits.to_dict(), "torque_margin": 1.0}
    with pytest.raises(ValueError, match=r"\[\[members\]\] 'paper-fast': .*beyond torque_margin = 1"):
        load_suite(strict)
    # held out from tuning and training, and from the test suite too
    tune, test = load_suite("tune"), load_suite("test")
    check_disjoint(tune, limits)
    check_disjoint(limits, tune)
    check_disjoint(test, limits)
    assert len({limits.seed, tune.seed, test.seed}) == 3

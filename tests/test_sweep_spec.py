"""Sweep specs (eval.sweep.spec): expansion order and count, random draws, keys, policy specs, validation."""

from __future__ import annotations

import copy
import json
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from eval.harness import DEFAULT_CHUNK, parse_policy_spec
from eval.metrics import METRICS, episode_metrics
from eval.policy_spec import PolicySpec
from eval.scenarios import load_scenario
from eval.sweep import SweepConfig, SweepSpec, load_sweep
from eval.sweep.spec import (
    MAX_CONFIGS,
    SIGNIFICANT_DIGITS,
    _Axis,
    _Section,
    config_key,
    metric_columns,
)

ROOT = Path(__file__).resolve().parents[1]
SHORT = {"env.duration": 0.3}  # every spec here: short episodes (nothing runs, but keep it honest)


def spec(**over: Any) -> dict[str, Any]:
    """A small valid spec dict; keyword arguments replace top-level entries."""
    base: dict[str, Any] = {
        "name": "t",
        "policies": [{"name": "rfac", "grid": {"kp": [100, 400], "kv": [10, 20, 40]}}],
        "scenarios": {"fixed": dict(SHORT)},
    }
    base.update(over)
    return base


def write(tmp_path: Path, text: str, name: str = "sweep.toml") -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(text), encoding="utf-8")
    return p


# -- expansion -------------------------------------------------------------------------------------
def test_grid_expansion_count_and_order():
    s = load_sweep(
        spec(
            seeds=2,
            scenarios={"fixed": dict(SHORT), "grid": {"env.omega": [2.0, 3.0]}},
        )
    )
    cfgs = s.configs()
    assert len(cfgs) == 2 * 3 * 2 * 2
    # policy points outermost (last grid axis fastest), then scenario points, then seeds
    order = [(c.policy_kwargs["kp"], c.policy_kwargs["kv"], c.overrides["env.omega"], c.seed) for c in cfgs]
    expected = [(kp, kv, w, seed) for kp in (100, 400) for kv in (10, 20, 40) for w in (2.0, 3.0) for seed in (0, 1)]
    assert order == expected
    assert list(cfgs[0].columns) == ["policy", "kp", "kv", "env.duration", "env.omega", "seed"]
    assert cfgs[0].columns == {"policy": "rfac", "kp": 100, "kv": 10, "env.duration": 0.3, "env.omega": 2.0, "seed": 0}
    assert len({c.key for c in cfgs}) == len(cfgs)
    assert s.seeds == (0, 1) and s.chunk == DEFAULT_CHUNK == 256 and s.kind == "episodes" and s.scenario == "paper"


def test_blocks_and_seed_list_and_policy_without_keywords():
    s = load_sweep(spec(seeds=[5, 9], policies=[{"name": "pd"}, {"name": "rfac", "fixed": {"order": 2}}]))
    cfgs = s.configs()
    assert [(c.policy, dict(c.policy_kwargs), c.seed) for c in cfgs] == [
        ("pd", {}, 5),
        ("pd", {}, 9),
        ("rfac", {"order": 2}, 5),
        ("rfac", {"order": 2}, 9),
    ]
    assert cfgs[0].policy_spec() == "pd" and cfgs[2].columns["order"] == 2


def test_grid_times_random_draws_are_a_product():
    s = load_sweep(
        spec(
            policies=[
                {"name": "rfac", "grid": {"kp": [100, 400]}, "random": {"samples": 3, "a": {"uniform": [30, 60]}}}
            ]
        )
    )
    cfgs = s.configs()
    assert len(cfgs) == 6
    a_first = [c.policy_kwargs["a"] for c in cfgs[:3]]
    assert [c.policy_kwargs["a"] for c in cfgs[3:]] == a_first  # the same draws for every grid point
    assert [c.policy_kwargs["kp"] for c in cfgs] == [100, 100, 100, 400, 400, 400]


def test_linked_axis_sets_every_key():
    keys = ["nominal.relative_error.m1", "nominal.relative_error.m2", "nominal.relative_error.I2"]
    s = load_sweep(
        spec(
            policies=[{"name": "ctc"}],
            scenarios={"fixed": dict(SHORT), "linked": {"inertia_error": {"values": [-0.5, 0.0, 1.0], "keys": keys}}},
        )
    )
    cfgs = s.configs()
    assert [c.columns["inertia_error"] for c in cfgs] == [-0.5, 0.0, 1.0]
    base = s.base_scenario()
    for c in cfgs:
        v = c.columns["inertia_error"]
        assert {k: c.overrides[k] for k in keys} == dict.fromkeys(keys, v)
        assert "nominal.relative_error.m1" not in c.columns  # one column for the linked keys
        nominal = c.scenario(base).nominal_model()
        assert nominal.m1 == pytest.approx(base.true_arm().m1 * (1 + v))
        assert nominal.I2 == pytest.approx(base.true_arm().I2 * (1 + v))


def test_nested_tables_mean_dotted_keys(tmp_path: Path):
    quoted = write(
        tmp_path,
        """
        name = "q"
        [[policies]]
        name = "pd"
        [scenarios]
        fixed = { "env.duration" = 0.3, "env.arm.payload" = 0.1 }
        grid = { "env.omega" = [2.0, 3.0] }
        """,
        "quoted.toml",
    )
    nested = write(
        tmp_path,
        """
        name = "q"
        [[policies]]
        name = "pd"
        [scenarios]
        fixed = { env = { duration = 0.3, arm = { payload = 0.1 } } }
        grid.env.omega = [2.0, 3.0]
        """,
        "nested.toml",
    )
    a, b = load_sweep(quoted).configs(), load_sweep(nested).configs()
    assert [c.key for c in a] == [c.key for c in b]
    assert a[0].overrides == {"env.duration": 0.3, "env.arm.payload": 0.1, "env.omega": 2.0}


def test_identical_configurations_are_kept_once():
    s = load_sweep(spec(policies=[{"name": "rfac", "random": {"samples": 30, "order": {"choice": [1, 2]}}}]))
    cfgs = s.configs()
    assert sorted(c.policy_kwargs["order"] for c in cfgs) == [1, 2]
    assert len({c.key for c in cfgs}) == len(cfgs) == 2


# -- random draws ----------------------------------------------------------------------------------
def _random_spec(samples: int = 5, seed: int = 0) -> dict[str, Any]:
    return spec(
        random_seed=seed,
        policies=[
            {
                "name": "rfac",
                "random": {
                    "samples": samples,
                    "kp": {"log_uniform": [50, 800]},
                    "kv": {"uniform": [5, 30]},
                    "order": {"int_uniform": [1, 3]},
                    "check_stability": {"choice": ["off"]},
                    "realisation": {"choice": ["integrator", "acceleration"]},
                },
            }
        ],
        scenarios={"fixed": dict(SHORT), "random": {"samples": 2, "env.qd_noise_std": {"uniform": [0, 0.02]}}},
    )


def test_random_draws_are_deterministic_and_in_bounds():
    a, b = load_sweep(_random_spec()).configs(), load_sweep(_random_spec()).configs()
    assert [c.key for c in a] == [c.key for c in b]
    assert [dict(c.columns) for c in a] == [dict(c.columns) for c in b]
    other = load_sweep(_random_spec(seed=1)).configs()
    assert [c.key for c in other] != [c.key for c in a]
    for c in a:
        kw = c.policy_kwargs
        assert 50 <= kw["kp"] <= 800 and 5 <= kw["kv"] <= 30
        assert kw["order"] in (1, 2, 3) and isinstance(kw["order"], int)
        assert kw["realisation"] in ("integrator", "acceleration")
        assert 0 <= c.overrides["env.qd_noise_std"] <= 0.02
        for v in (kw["kp"], kw["kv"], c.overrides["env.qd_noise_std"]):
            assert isinstance(v, float) and v == float(f"{v:.6g}")  # 6 significant digits


def test_random_draws_follow_the_documented_order():
    """One u = rng.random() per random axis per sample, sample by sample; a stream per section."""
    s = load_sweep(_random_spec(samples=4, seed=7))
    rng = np.random.default_rng([7, 1])  # the first [[policies]] block
    expected = []
    for _ in range(4):
        u = [rng.random() for _ in range(5)]
        expected.append(
            (
                float(f"{math.exp(math.log(50) + (math.log(800) - math.log(50)) * u[0]):.6g}"),
                float(f"{5 + 25 * u[1]:.6g}"),
                1 + math.floor(3 * u[2]),
                ["integrator", "acceleration"][math.floor(2 * u[4])],  # u[3]: check_stability
            )
        )
    srng = np.random.default_rng([7, 0])  # [scenarios]
    noise = [float(f"{0.02 * srng.random():.6g}") for _ in range(2)]
    cfgs = s.configs()
    got = list(
        dict.fromkeys(
            (c.policy_kwargs["kp"], c.policy_kwargs["kv"], c.policy_kwargs["order"], c.policy_kwargs["realisation"])
            for c in cfgs
        )
    )
    assert got == list(dict.fromkeys(expected))
    assert list(dict.fromkeys(c.overrides["env.qd_noise_std"] for c in cfgs)) == noise


def test_more_samples_keep_the_earlier_draws_and_sections_are_independent():
    few, more = load_sweep(_random_spec(samples=3)).configs(), load_sweep(_random_spec(samples=6)).configs()
    assert {c.key for c in few} <= {c.key for c in more}
    edited = _random_spec()
    edited["scenarios"]["random"]["samples"] = 3  # another scenario section: the policy draws stay
    a = {tuple(c.policy_kwargs.items()) for c in load_sweep(_random_spec()).configs()}
    b = {tuple(c.policy_kwargs.items()) for c in load_sweep(edited).configs()}
    assert a == b


_bounds = st.tuples(
    st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False), st.floats(1e-6, 1e6, allow_nan=False)
).map(lambda t: (t[0], t[0] + t[1]))


@settings(max_examples=60, deadline=None)
@given(
    dist=st.sampled_from(["uniform", "log_uniform", "int_uniform", "choice"]),
    bounds=_bounds,
    samples=st.integers(1, 40),
    seed=st.integers(0, 2**63 - 1),
)
def test_distribution_draws_in_bounds(dist: str, bounds: tuple[float, float], samples: int, seed: int):
    lo, hi = bounds
    if dist == "log_uniform":
        lo, hi = abs(lo) + 1e-3, abs(lo) + 1e-3 + (hi - lo)
    if dist == "int_uniform":
        lo, hi = math.floor(lo), math.floor(lo) + max(1, math.floor(hi - lo))
    args: tuple[Any, ...] = ("a", 3, 2.5) if dist == "choice" else (lo, hi)
    if dist != "choice" and not lo < hi:
        return
    section = _Section("test", (_Axis("random", "x", ("x",), dist=dist, args=args),), samples)
    points = section.points(np.random.default_rng([seed, 0]))
    again = section.points(np.random.default_rng([seed, 0]))
    assert points == again and len(points) == samples
    for assign, cols in points:
        v = assign["x"]
        assert cols == {"x": v}
        if dist == "choice":
            assert v in args
        elif dist == "int_uniform":
            assert isinstance(v, int) and lo <= v <= hi
        else:
            assert isinstance(v, float) and lo <= v <= hi
            assert v == float(f"{v:.{SIGNIFICANT_DIGITS}g}") or v in (float(lo), float(hi))


def test_one_search_space_vocabulary():
    """Sweep specs, suites, tuning and the controllers' own search spaces speak one vocabulary (eval.schema)."""
    from eval.schema import DISTRIBUTIONS, search_space
    from eval.tuning import search_space as law_space
    from eval.tuning import tunable_laws
    from policies.base import DISTRIBUTIONS as LAW_DISTRIBUTIONS

    assert set(DISTRIBUTIONS) == set(LAW_DISTRIBUTIONS)
    for law in tunable_laws():
        space = law_space(law)
        assert {k: d.spec() for k, d in search_space(space).items()} == {
            k: {kind: list(v) for kind, v in d.items()} for k, d in space.items()
        }
    with pytest.raises(ValueError, match=r"search_space: \[kp\]: log_uniform needs 0 < lo"):
        search_space({"kp": {"log_uniform": [0.0, 1.0]}})


# -- keys ------------------------------------------------------------------------------------------
def test_key_is_the_canonical_json_hash_and_equal_across_loads():
    s = load_sweep(spec(seeds=2))
    digest = s.base_scenario().digest()
    for c in s.configs():
        assert c.key == config_key(digest, c.policy, c.policy_kwargs, c.overrides, c.seed)
        assert len(c.key) == 16 and int(c.key, 16) >= 0
    assert [c.key for c in s.configs()] == [c.key for c in load_sweep(spec(seeds=2)).configs()]
    assert s.digest() == load_sweep(spec(seeds=2, description="other words", chunk=8)).digest()


def test_key_changes_with_every_field_and_the_base_scenario():
    digest = load_scenario("paper").digest()
    ref = ("rfac", {"kp": 100.0}, {"env.omega": 2.0}, 0)
    k0 = config_key(digest, *ref)
    assert config_key(digest, "pd", *ref[1:]) != k0
    assert config_key(digest, ref[0], {"kp": 101.0}, *ref[2:]) != k0
    assert config_key(digest, ref[0], {"kp": 100.0, "kv": 10.0}, *ref[2:]) != k0
    assert config_key(digest, *ref[:2], {"env.omega": 2.5}, ref[3]) != k0
    assert config_key(digest, *ref[:2], {"env.omega": 2.0, "env.duration": 1.0}, ref[3]) != k0
    assert config_key(digest, *ref[:3], 1) != k0
    assert config_key(load_scenario("fast").digest(), *ref) != k0
    # the same configuration on another base scenario: every key differs
    a = load_sweep(spec()).configs()
    b = load_sweep(spec(scenario="unmodeled")).configs()
    assert [c.columns for c in a] == [c.columns for c in b]
    assert not {c.key for c in a} & {c.key for c in b}


def test_key_is_stable_across_processes_and_import_is_light():
    code = (
        "import sys; from eval.sweep.spec import config_key; "
        "print(config_key('0123456789abcdef', 'rfac', {'kv': 20, 'kp': 0.1}, {'env.omega': 2.0}, 3)); "
        "print(any(m == 'ray' or m.startswith(('ray.', 'pandas')) for m in sys.modules))"
    )
    env = {**os.environ, "PYTHONHASHSEED": "123"}
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, check=True)
    key, heavy = out.stdout.split()
    assert key == config_key("0123456789abcdef", "rfac", {"kp": 0.1, "kv": 20}, {"env.omega": 2.0}, 3)
    assert heavy == "False"


# -- policy specs and scenarios ---------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs",
    [
        {},
        {"kp": 400, "kv": 20.0},
        {"a": 1e-05, "kp": [100.0, 400], "anti_windup": False},
        {"realisation": "acceleration", "f_gain": "lyapunov"},
        {"model": "true", "kp": 1e20},
        {"net_arch": {"pi": [64, 64], "qf": [400, 300]}, "x": -0.0},
    ],
)
def test_policy_spec_round_trip(kwargs: dict[str, Any]):
    text = PolicySpec("rfac", kwargs).text
    name, back = parse_policy_spec(text)
    assert name == "rfac" and json.dumps(back) == json.dumps(kwargs)
    cfg = SweepConfig("rfac", kwargs, {}, 0, {}, "0" * 16)
    assert cfg.policy_spec() == text


def test_configs_round_trip_through_parse_policy_spec_and_dicts():
    s = load_sweep(_random_spec(samples=2))
    for c in s.configs():
        name, kw = parse_policy_spec(c.policy_spec())
        assert name == c.policy and json.dumps(kw) == json.dumps(dict(c.policy_kwargs))
        assert SweepConfig.from_dict(json.loads(json.dumps(c.to_dict()))) == c


def test_scenario_applies_the_overrides():
    s = load_sweep(
        spec(
            policies=[{"name": "pd"}],
            scenarios={
                "fixed": dict(SHORT),
                "grid": {"env.omega": [2.0, 6.0], "env.arm.payload": [0.0, 0.2]},
            },
        )
    )
    base = s.base_scenario()
    assert base.env["omega"] == 4.0
    for c in s.configs():
        scen = c.scenario(base)
        u = scen.make_env().unwrapped
        assert u.trajectory.omega == c.columns["env.omega"] and u.duration == 0.3
        assert u.arm.payload == c.columns["env.arm.payload"]
    assert SweepConfig("pd", {}, {}, 0, {}, "0" * 16).scenario(base) is base


def test_to_dict_loads_again_into_the_same_configs(tmp_path: Path):
    s = load_sweep(_random_spec(samples=3))
    again = load_sweep(s.to_dict())
    assert again.configs() == s.configs() and again.digest() == s.digest()
    p = tmp_path / "sweep.json"
    p.write_text(json.dumps(s.to_dict()), encoding="utf-8")
    assert load_sweep(p).configs() == s.configs()
    bare = SweepSpec(**{k: v for k, v in vars(s).items() if not k.startswith("_")})  # no cached expansion
    assert bare.configs() == s.configs()


def test_toml_file_with_relative_scenario_and_figures(tmp_path: Path):
    scen = tmp_path / "short.toml"
    scen.write_text('name = "short"\nbase = "paper"\n[env]\nduration = 0.3\nomega = 3.0\n', encoding="utf-8")
    p = write(
        tmp_path,
        """
        name = "rfac-gains"
        description = "rfac over Kp x Kv"
        scenario = "short.toml"
        seeds = 2
        chunk = 16
        [[policies]]
        name = "rfac"
        fixed = { order = 1 }
        grid = { kp = [100, 400], kv = [10, 20] }
        [[figures]]
        kind = "heatmap"
        x = "kp"
        y = "kv"
        value = "ee_rms_mm"
        log = true
        [[figures]]
        kind = "line"
        x = "kp"
        y = "q_rms_rad_2"
        hue = "kv"
        reduce = "median"
        """,
    )
    s = load_sweep(p)
    assert s.origin == str(p) and Path(s.scenario) == scen and s.base_scenario().env["omega"] == 3.0
    assert len(s.configs()) == 8 and s.chunk == 16
    assert s.figures[0] == {
        "kind": "heatmap",
        "x": "kp",
        "y": "kv",
        "value": "ee_rms_mm",
        "facet": None,
        "reduce": "mean",
        "log": True,
        "title": None,
        "name": None,
        "where": {},
    }
    assert s.figures[1]["hue"] == "kv" and s.figures[1]["reduce"] == "median" and s.figures[1]["logx"] is False


def test_metric_columns_are_the_metrics_of_an_episode():
    n = 50
    t = np.arange(1, n + 1) * 0.01
    z = np.zeros((n, 2))
    m = episode_metrics(t, np.zeros(n), z, z + 1.0, z, z, np.zeros((n, 2), bool), np.full(n, 1e-6), transient=0.1)
    assert list(m) == list(METRICS)
    cols = metric_columns()
    for k, v in m.items():
        if np.ndim(v) == 0:
            assert k in cols
        else:
            assert sum(c.startswith(k + "_") and c[len(k) + 1 :] and c not in METRICS for c in cols) >= len(v)


# -- errors ----------------------------------------------------------------------------------------
def _error(tmp_path: Path, data: dict[str, Any]) -> str:
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(data), encoding="utf-8")
    with pytest.raises(ValueError) as exc:
        load_sweep(p)
    text = str(exc.value)
    assert str(p) in text, text  # every message names the file
    return text


def _with(path: tuple[Any, ...], value: Any, **over: Any) -> dict[str, Any]:
    data = spec(**over)
    node: Any = data
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value
    return data


@pytest.mark.parametrize(
    ("path", "value", "bad", "hint"),
    [
        (("polices",), [], "polices", "policies"),
        (("policies", 0, "gird"), {"kp": [1]}, "gird", "grid"),
        (("policies", 0, "grid", "kpp"), [100], "kpp", "kp"),
        (("policies", 0, "fixed"), {"ordr": 2}, "ordr", "order"),
        (("scenarios", "grdi"), {}, "grdi", "grid"),
        (("scenarios", "grid"), {"env.omegaa": [2.0]}, "omegaa", "omega"),
        (("scenarios", "grid"), {"evn.omega": [2.0]}, "evn", "env"),
        (("scenarios", "fixed"), {"env.arm.paylod": 0.1}, "paylod", "payload"),
        (("scenarios", "grid"), {"nominal.relative_error.m2x": [0.1]}, "m2x", "m2"),
        (("scenarios", "linked"), {"e": {"values": [1.0], "kyes": ["env.omega"]}}, "kyes", "keys"),
        (("policies", 0, "random"), {"samples": 2, "a": {"unifrom": [1, 2]}}, "unifrom", "uniform"),
        (
            ("figures",),
            [{"kind": "heatmap", "x": "kp", "y": "kv", "value": "ee_rms_mm", "facte": "kp"}],
            "facte",
            "facet",
        ),
        (("figures",), [{"kind": "heatmpa", "x": "kp", "y": "kv"}], "heatmpa", "heatmap"),
    ],
)
def test_unknown_keys_are_named_at_every_level(tmp_path: Path, path: tuple[Any, ...], value: Any, bad: str, hint: str):
    text = _error(tmp_path, _with(path, value))
    assert repr(bad) in text and f"did you mean {hint!r}" in text and "valid" in text


@pytest.mark.parametrize(
    ("top", "message"),
    [
        ({"seeds": 0}, "seeds = 0"),
        ({"seeds": 10001}, "1 .. 10000"),
        ({"seeds": [1, 2, 1]}, "seed 1 is given twice"),
        ({"seeds": [2**63]}, "2**63 - 1"),
        ({"seeds": [1.5]}, "1.5"),
        ({"seeds": []}, "seeds = []"),
        ({"chunk": 0}, "chunk must be an integer in 1 .. 4096"),
        ({"chunk": 5000}, "chunk"),
        ({"chunk": 2.0}, "chunk"),
        ({"random_seed": -1}, "random_seed"),
        ({"kind": "training"}, "'training'"),
        ({"name": ""}, "name must be a non-empty string"),
        ({"scenario": "papr"}, "did you mean 'paper'"),
        ({"policies": []}, "at least one [[policies]]"),
        ({"policies": [{"name": "rfca"}]}, "did you mean 'rfac'"),
        ({"policies": [{"grid": {"kp": [1]}}]}, "needs name"),
        ({"policies": [{"name": "missing/agent.zip"}]}, "does not exist"),
    ],
)
def test_bad_top_level_values_are_named(tmp_path: Path, top: dict[str, Any], message: str):
    assert message in _error(tmp_path, spec(**top))


@pytest.mark.parametrize(
    ("random", "message"),
    [
        ({"samples": 2, "kp": {"uniform": [400, 100]}}, "lo < hi"),
        ({"samples": 2, "kp": {"uniform": [100, 100]}}, "lo < hi"),
        ({"samples": 2, "kp": {"log_uniform": [0, 100]}}, "0 < lo"),
        ({"samples": 2, "kp": {"log_uniform": [-5, 100]}}, "0 < lo"),
        ({"samples": 2, "order": {"int_uniform": [1, 2.5]}}, "integers"),
        ({"samples": 2, "order": {"choice": []}}, "non-empty"),
        ({"samples": 2, "order": {"choice": [1, 1]}}, "given twice"),
        ({"samples": 2, "kp": {"uniform": [1, 2], "choice": [3]}}, "one of"),
        ({"samples": 2, "kp": [1, 2]}, "must be a distribution"),
        ({"samples": 0, "kp": {"uniform": [1, 2]}}, "samples must be an integer >= 1"),
        ({"samples": 1.5, "kp": {"uniform": [1, 2]}}, "samples must be an integer >= 1"),
        ({"kp": {"uniform": [1, 2]}}, "needs samples"),
        ({"samples": 3}, "no distribution"),
    ],
)
def test_bad_distributions_are_named(tmp_path: Path, random: dict[str, Any], message: str):
    text = _error(tmp_path, spec(policies=[{"name": "rfac", "random": random}]))
    assert message in text and "[[policies]] #1 (rfac) random" in text


@pytest.mark.parametrize(
    ("block", "message"),
    [
        ({"name": "rfac", "grid": {"kp": []}}, "non-empty list"),
        ({"name": "rfac", "grid": {"kp": 100}}, "non-empty list"),
        ({"name": "rfac", "grid": {"kp": [100, 100]}}, "given twice"),
        ({"name": "rfac", "fixed": {"kp": 1}, "grid": {"kp": [100]}}, "'kp' is in both fixed and grid"),
        ({"name": "rfac", "fixed": {"f_gain": "a:b"}}, "cannot be written as a policy spec"),
    ],
)
def test_bad_policy_blocks_are_named(tmp_path: Path, block: dict[str, Any], message: str):
    assert message in _error(tmp_path, spec(policies=[block]))


def test_policy_keyword_errors_are_listed_at_once(tmp_path: Path):
    data = spec(
        policies=[
            {"name": "rfac", "grid": {"kp": [100, -1, 400], "kv": [10, "abc"]}},
            {"name": "pd", "fixed": {"kp": "fast"}},
        ]
    )
    text = _error(tmp_path, data)
    assert text.count("\n  ") == 3 and "3 bad policies" in text
    assert "[[policies]] #1 (rfac) grid 'kp' = -1" in text and "kp must be > 0" in text
    assert "[[policies]] #1 (rfac) grid 'kv' = \"abc\"" in text
    assert "[[policies]] #2 (pd)" in text and "'fast'" in text


def test_policy_combination_errors_are_found_at_load(tmp_path: Path):
    # each value is fine alone; a = 200 (beyond the sampled-loop bound) with check_stability = "raise" is not
    data = spec(policies=[{"name": "rfac", "grid": {"check_stability": ["warn", "raise"], "a": [60.0, 200.0]}}])
    text = _error(tmp_path, data)
    assert "[[policies]] #1 (rfac) point 4: policy 'rfac:check_stability=\"raise\":a=200.0'" in text, text


@pytest.mark.parametrize(
    ("scenarios", "message"),
    [
        ({"grid": {"env.omega": [4.0, 1000.0, 2000.0]}}, "2 bad scenario values"),
        ({"grid": {"env.omega": []}}, "non-empty list"),
        ({"grid": {"env.omega": [2.0, 2.0]}}, "given twice"),
        ({"grid": {"env.omega": [2.0]}, "fixed": {"env.omega": 3.0}}, "'env.omega' is in both fixed and grid"),
        ({"grid": {"env.arm": [{"m1": 1.0}]}, "fixed": {"env.arm.m2": 1.0}}, "overlaps"),
        ({"grid": {"omega": [2.0]}}, "not a dotted scenario key"),
        ({"grid": {"env.omega.x": [2.0]}}, "deeper than the scenario format"),
        ({"grid": {"nominal.relative_error.m1": [0.1, -2.0]}}, "finite fraction > -1"),
        ({"fixed": {"metrics.transient": 5.0}}, "not shorter than the episode"),
        ({"linked": {"seed": {"values": [1.0], "keys": ["env.omega"]}}}, "is taken"),
        ({"linked": {"kp": {"values": [1.0], "keys": ["env.omega"]}}}, "is taken"),
        ({"linked": {"ee_rms_mm": {"values": [1.0], "keys": ["env.omega"]}}}, "is taken"),
        ({"linked": {"x": {"values": [], "keys": ["env.omega"]}}}, "values must be a non-empty list"),
        ({"linked": {"x": {"values": [1.0], "keys": []}}}, "keys must be a non-empty list"),
        ({"random": {"samples": 2, "env.qd_noise_std": {"uniform": [0.02, 0.0]}}}, "lo < hi"),
    ],
)
def test_bad_scenario_values_are_named(tmp_path: Path, scenarios: dict[str, Any], message: str):
    scen = copy.deepcopy(scenarios)
    scen.setdefault("fixed", {}).update(SHORT)
    text = _error(tmp_path, spec(scenarios=scen))
    assert message in text, text
    assert "[scenarios" in text


def test_out_of_range_scenario_values_are_refused_at_load_all_at_once(tmp_path: Path):
    text = _error(tmp_path, spec(scenarios={"fixed": dict(SHORT), "grid": {"env.omega": [4.0, 1000.0, 2000.0]}}))
    assert "grid 'env.omega' = 1000.0" in text and "grid 'env.omega' = 2000.0" in text and "omega" in text


@pytest.mark.parametrize(
    ("figure", "message"),
    [
        ({"kind": "heatmap", "x": "kp", "y": "kv"}, "needs value"),
        ({"kind": "heatmap", "x": "kp", "y": "kv", "value": "rms_error"}, "not a metric column"),
        ({"kind": "heatmap", "x": "kp", "y": "kv", "value": "ee_rms"}, "did you mean 'ee_rms_mm'"),
        ({"kind": "heatmap", "x": "kp", "y": "kv", "value": "q_rms_rad"}, "q_rms_rad_1, q_rms_rad_2"),
        ({"kind": "heatmap", "x": "kpp", "y": "kv", "value": "ee_rms_mm"}, "not a configuration column"),
        ({"kind": "heatmap", "x": "kp", "y": "kp", "value": "ee_rms_mm"}, "two different columns"),
        ({"kind": "heatmap", "x": "kp", "y": "kv", "value": "ee_rms_mm", "reduce": "max"}, "mean, median"),
        ({"kind": "heatmap", "x": "kp", "y": "kv", "value": "ee_rms_mm", "log": "yes"}, "true or false"),
        ({"kind": "line", "x": "kp", "y": "kv"}, "not a metric column"),
        ({"kind": "line", "x": "kp", "y": "ee_rms_mm", "hue": "a"}, "not a configuration column"),
        ({"x": "kp"}, "needs kind"),
    ],
)
def test_bad_figures_are_named(tmp_path: Path, figure: dict[str, Any], message: str):
    text = _error(tmp_path, spec(figures=[figure]))
    assert message in text and "[[figures]] #1" in text


def test_figure_columns_may_come_from_any_block_and_the_scenarios():
    s = load_sweep(
        spec(
            policies=[{"name": "rfac", "grid": {"kp": [100, 400]}}, {"name": "pd", "grid": {"kv": [5, 10]}}],
            scenarios={"fixed": dict(SHORT), "grid": {"env.omega": [2.0, 3.0]}},
            figures=[{"kind": "heatmap", "x": "env.omega", "y": "kv", "value": "ee_rms_mm", "facet": "policy"}],
        )
    )
    assert s.figures[0]["x"] == "env.omega"


def test_too_large_and_malformed_files_are_refused(tmp_path: Path):
    big = spec(seeds=10000, policies=[{"name": "rfac", "grid": {"kp": list(range(1, 102))}}])
    text = _error(tmp_path, big)
    assert "1,010,000 configurations" in text and f"{MAX_CONFIGS:,}" in text
    p = write(tmp_path, "name = \n", "broken.toml")
    with pytest.raises(ValueError, match="not valid TOML"):
        load_sweep(p)
    with pytest.raises(ValueError, match="does not exist"):
        load_sweep(tmp_path / "nope.toml")
    (tmp_path / "latin1.toml").write_bytes(b'name = "caf\xe9"\n')
    with pytest.raises(ValueError, match="not UTF-8"):
        load_sweep(tmp_path / "latin1.toml")
    with pytest.raises(TypeError):
        load_sweep(42)  # type: ignore[arg-type]


def test_int_values_where_floats_are_expected_are_fine():
    s = load_sweep(
        spec(
            policies=[{"name": "rfac", "fixed": {"a": 60}, "grid": {"kp": [100, 400]}}],
            scenarios={"fixed": {"env.duration": 1}, "grid": {"env.omega": [2, 3]}},
        )
    )
    assert s.configs()[0].policy_spec() == "rfac:a=60:kp=100"
    assert s.configs()[0].scenario(s.base_scenario()).make_env().unwrapped.trajectory.omega == 2.0


def test_figure_where_filter_is_checked():
    base = {
        "name": "w",
        "scenario": "paper",
        "policies": [{"name": "rfac", "grid": {"kp": [100, 400]}, "fixed": {"order": 1}}],
        "scenarios": {"fixed": {"env.duration": 0.2}},
    }
    fig = {"kind": "line", "x": "kp", "y": "ee_rms_mm", "where": {"order": 1}, "name": "o1"}
    spec = load_sweep({**base, "figures": [fig]})
    assert spec.figures[0]["where"] == {"order": 1} and spec.figures[0]["name"] == "o1"
    with pytest.raises(ValueError, match="'ordr' is not a configuration column.*did you mean 'order'"):
        load_sweep({**base, "figures": [{**fig, "where": {"ordr": 1}}]})
    with pytest.raises(ValueError, match="where order"):
        load_sweep({**base, "figures": [{**fig, "where": {"order": []}}]})


# -- suite = "..." (eval.suites) -----------------------------------------------------------------------
TINY_SUITE = """\
name = "tiny"
seed = 5
duration = 0.3        # s
transient = 0.1       # s
[[members]]
name = "paper"
[[families]]
name = "circle"
count = 1
ranges = { "env.omega" = { uniform = [2.0, 3.0] }, "env.arm.payload" = { uniform = [0.05, 0.2] } }
"""


def test_suite_runs_every_policy_point_on_every_member(tmp_path):
    from eval.suites import load_suite

    (tmp_path / "suites").mkdir()
    write(tmp_path / "suites", TINY_SUITE, "tiny.toml")
    p = write(
        tmp_path,
        """\
        name = "on-suite"
        suite = "suites/tiny.toml"     # relative to this file
        [[policies]]
        name = "rfac"
        grid = { kp = [100, 400] }
        [scenarios]
        grid = { "env.arm.payload" = [0.0, 0.3] }
        """,
    )
    s = load_sweep(p)
    suite = load_suite(tmp_path / "suites" / "tiny.toml")
    members = suite.members
    assert s.suite == str(tmp_path / "suites" / "tiny.toml") and s.scenario == "paper"
    assert s.seeds == tuple(m.seed for m in members)
    cfgs = s.configs()
    assert len(cfgs) == 2 * len(members) * 2  # policy points x members x scenario points
    assert list(cfgs[0].columns) == ["policy", "kp", "member", "family", "env.arm.payload", "seed"]
    order = [(c.columns["kp"], c.columns["member"], c.columns["env.arm.payload"]) for c in cfgs]
    assert order == [(kp, m.name, w) for kp in (100, 400) for m in members for w in (0.0, 0.3)]
    base = s.base_scenario()
    for c in cfgs:
        m = suite.member(c.columns["member"])
        assert c.seed == m.seed == c.columns["seed"] and c.columns["family"] == m.family
        # the member's scenario with the sweep's value on top (its own drawn payload replaced)
        scen = c.scenario(base)
        assert scen.true_arm().payload == c.columns["env.arm.payload"]
        on_top = {**m.overrides, "env.arm.payload": c.columns["env.arm.payload"]}
        assert scen.digest() == load_scenario("paper", overrides=on_top).digest()
        assert c.key == config_key(m.scenario.digest(), "rfac", c.policy_kwargs, c.overrides, c.seed)
    assert dict(base.env["arm"]) == {}  # the checks and the expansion leave the base as it was
    # without sweep axes a configuration's scenario is the member's
    plain = load_sweep({"name": "p", "suite": str(tmp_path / "suites" / "tiny.toml"), "policies": [{"name": "pd"}]})
    assert [c.scenario(plain.base_scenario()).digest() for c in plain.configs()] == [
        m.scenario.digest() for m in members
    ]
    # to_dict loads back into the same sweep
    again = load_sweep(s.to_dict())
    assert [c.key for c in again.configs()] == [c.key for c in cfgs] and again.digest() == s.digest()
    assert "scenario" not in s.to_dict() and "seeds" not in s.to_dict()


def test_suite_replaces_scenario_and_seeds_and_is_checked(tmp_path):
    write(tmp_path, TINY_SUITE, "tiny.toml")
    on = {"name": "x", "policies": [{"name": "pd"}], "suite": str(tmp_path / "tiny.toml")}
    for extra in ({"scenario": "paper"}, {"seeds": 2}):
        with pytest.raises(ValueError, match=f"suite and {next(iter(extra))} cannot both be given"):
            load_sweep({**on, **extra})
    with pytest.raises(ValueError, match=r"suite = 'tun'.*did you mean 'tune'"):
        load_sweep({**on, "suite": "tun"})
    with pytest.raises(ValueError, match="suite must be a shipped suite name"):
        load_sweep({**on, "suite": 3})
    # a scenario value is built on every member: env.omega is refused on a Fourier member, named
    fourier = TINY_SUITE + '[[members]]\nname = "f"\noverrides = { "env.trajectory" = "fourier" }\n'
    write(tmp_path, fourier, "f.toml")
    with pytest.raises(ValueError, match=r"suite member 'f': \[scenarios\] grid 'env.omega' = 2.5: .*omega"):
        load_sweep({**on, "suite": str(tmp_path / "f.toml"), "scenarios": {"grid": {"env.omega": [2.5, 3.0]}}})
    # member and family are column names of a suite sweep
    with pytest.raises(ValueError, match="'member' is taken"):
        load_sweep({**on, "scenarios": {"linked": {"member": {"values": [0.1], "keys": ["env.arm.payload"]}}}})
    # the shipped suites by name
    s = load_sweep({**on, "suite": "tune"})
    assert s.suite == "tune" and len(s.configs()) == len(s.seeds) >= 6

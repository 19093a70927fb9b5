"""Scenario loader: shipped scenarios, every env keyword, clear errors for bad files, resolution round trip."""

from __future__ import annotations

import inspect
import json
import math

import numpy as np
import pytest

from eval.scenarios import Scenario, env_keywords, list_scenarios, load_scenario, parse_override, scenario_names
from rfac_gym import ArmParams, RFACArm2Env


def test_shipped_scenarios_exist_and_load():
    assert {"paper", "paper-noisy", "unmodeled", "fast"} <= set(scenario_names())
    descriptions = list_scenarios()
    for name in scenario_names():
        s = load_scenario(name)
        assert isinstance(s, Scenario) and s.name == name
        assert descriptions[name], f"{name} has no description"
        assert s.period is not None and s.transient == pytest.approx(s.period)


def test_paper_scenario_is_the_papers_setting():
    s = load_scenario("paper")
    env = s.make_env()
    u = env.unwrapped
    assert u.arm == ArmParams()  # default arm
    assert u.dt == 0.001 and u.duration == 10.0
    assert u.period == pytest.approx(2 * math.pi / 4.0)  # omega = 4 rad/s
    np.testing.assert_allclose(u.trajectory.center, [0.24, 0.24])
    assert u.trajectory.radius == 0.15
    _, info = env.reset(seed=0)
    np.testing.assert_allclose(info["ee"], [0.5, 0.0], atol=1e-9)  # starts at (0.5, 0) m (Fig. 9)
    env.close()


def test_variant_scenarios_set_what_they_claim():
    noisy = load_scenario("paper-noisy")
    assert noisy.env["encoder_resolution"] > 0 and noisy.env["qd_noise_std"] > 0
    assert noisy.env["omega"] == 4.0  # inherited from paper
    unm = load_scenario("unmodeled")
    arm = unm.true_arm()
    assert arm.coulomb1 > 0 and arm.coulomb2 > 0 and arm.payload > 0
    assert unm.env["disturbance"]["amplitude"]
    nominal = unm.nominal_model()
    assert nominal.coulomb1 == nominal.coulomb2 == nominal.payload == 0.0  # unmodelled effects unknown
    fast = load_scenario("fast")
    assert fast.env["omega"] == 8.0 and fast.period == pytest.approx(2 * math.pi / 8)


def test_env_keywords_are_the_env_signature():
    params = inspect.signature(RFACArm2Env.__init__).parameters
    assert set(env_keywords()) == set(params) - {"self", "render_mode"}


def test_every_env_keyword_can_be_set():
    defaults = env_keywords()
    raw = {
        "name": "all-keys",
        "env": {k: v for k, v in defaults.items() if v is not None},
        "metrics": {"transient": 0.1},
    }
    raw["env"].update(
        duration=0.5,
        omega=5.0,
        q_noise_std=1e-4,
        qd_noise_std=1e-3,
        encoder_resolution=1e-5,
        disturbance={"constant": [0.1, 0.0]},
        initial_q=[0.0, 0.1],
        initial_noise=0.01,
        arm={"payload": 0.1, "coulomb1": 0.05},
    )
    s = load_scenario(raw)
    u = s.make_env().unwrapped
    assert u.duration == 0.5 and u.period == pytest.approx(2 * math.pi / 5)
    assert u.q_noise_std == 1e-4 and u.encoder_resolution == 1e-5
    assert u.arm.payload == 0.1 and u.arm.coulomb1 == 0.05
    assert s.transient == 0.1


@pytest.mark.parametrize(
    "body, bad_key",
    [
        ("[env]\nomga = 4.0\n", "omga"),
        ("[env.arm]\nmass2 = 1.0\n", "mass2"),
        ("[nominal]\nrelative_eror = { m2 = 0.1 }\n", "relative_eror"),
        ("[nominal.relative_error]\nmasss = 0.1\n", "masss"),
        ("[metrics]\ntransent = 1.0\n", "transent"),
        ("colour = 'red'\n", "colour"),
    ],
)
def test_bad_key_in_file_names_the_key_and_lists_valid_ones(tmp_path, body, bad_key):
    f = tmp_path / "bad.toml"
    f.write_text('name = "bad"\n' + body)
    with pytest.raises(ValueError) as exc:
        load_scenario(str(f))
    msg = str(exc.value)
    assert repr(bad_key) in msg and "valid keys" in msg
    assert "bad.toml" in msg


def test_unknown_env_key_suggests_the_close_one(tmp_path):
    with pytest.raises(ValueError, match=r"did you mean 'omega'.*valid keys: .*duration"):
        load_scenario({"env": {"omga": 4.0}})


def test_env_keyword_at_top_level_is_explained():
    with pytest.raises(ValueError, match=r"'omega' is an env keyword; put it under \[env\]"):
        load_scenario({"omega": 4.0})


@pytest.mark.parametrize(
    "raw, match",
    [
        ({"env": {"duration": -1.0}}, "duration"),
        ({"env": {"omega": 0.0}}, "omega"),
        ({"env": {"circle_radius": 0.4}}, "circle"),
        ({"env": {"arm": {"m2": -1.0}}}, "m2"),
        ({"nominal": {"relative_error": {"m2": -1.5}}}, "m2"),
        ({"nominal": {"source": "no/such/file.json"}}, "source"),
        ({"metrics": {"transient": "later"}}, "transient"),
        ({"env": "fast"}, r"\[env\] must be a table"),
    ],
)
def test_bad_values_raise_clear_errors(raw, match):
    with pytest.raises(ValueError, match=match):
        load_scenario(raw)


def test_unknown_name_lists_valid_names_and_missing_file():
    with pytest.raises(ValueError, match=r"unknown scenario 'papr' \(did you mean 'paper'\?\); valid names: .*fast"):
        load_scenario("papr")
    with pytest.raises(ValueError, match="does not exist"):
        load_scenario("nowhere/scenario.toml")
    with pytest.raises(TypeError):
        load_scenario(42)


def test_malformed_toml_is_a_value_error(tmp_path):
    f = tmp_path / "broken.toml"
    f.write_text("[env\nomega = 4\n")
    with pytest.raises(ValueError, match="not valid TOML"):
        load_scenario(f)


def test_file_with_base_and_overrides(tmp_path):
    f = tmp_path / "mine.toml"
    f.write_text('base = "paper"\n[env]\nomega = 6.0\nduration = 2.0\n')
    s = load_scenario(f)
    assert s.name == "mine" and s.env["omega"] == 6.0 and s.env["circle_radius"] == 0.15
    assert s.nominal["relative_error"]["m2"] == 0.2  # inherited
    s2 = load_scenario(f, overrides=["env.duration=0.5", "metrics.transient=0.2", "env.arm.payload=0.1"])
    assert s2.duration == 0.5 and s2.transient == 0.2 and s2.true_arm().payload == 0.1
    s3 = s.with_overrides({"env.omega": 3.0})
    assert s3.period == pytest.approx(2 * math.pi / 3.0)


def test_parse_override():
    assert parse_override("env.omega=6") == (["env", "omega"], 6)
    assert parse_override("env.start_xy=[0.4, 0.1]") == (["env", "start_xy"], [0.4, 0.1])
    assert parse_override("nominal.source=true") == (["nominal", "source"], True)
    assert parse_override("nominal.source=ident.json") == (["nominal", "source"], "ident.json")
    with pytest.raises(ValueError, match="KEY=VALUE"):
        parse_override("env.omega")


def test_nominal_model_relative_error_and_sources():
    s = load_scenario(
        {
            "env": {"arm": {"payload": 0.3, "coulomb1": 0.2}},
            "nominal": {"relative_error": {"m2": 0.5, "viscous1": -0.5}, "arm": {"l1": 0.26}},
        }
    )
    true, nom = s.true_arm(), s.nominal_model()
    assert nom.m2 == pytest.approx(1.5 * true.m2)
    assert nom.viscous1 == pytest.approx(0.5 * true.viscous1)
    assert nom.l1 == 0.26 and nom.m1 == true.m1
    assert nom.payload == 0.0 and nom.coulomb1 == 0.0
    assert load_scenario({"nominal": {"source": "true"}}).nominal_model() == "true"
    with pytest.raises(ValueError, match="only apply"):
        load_scenario({"nominal": {"source": "true", "relative_error": {"m2": 0.1}}})


def test_resolved_scenario_is_complete_and_round_trips(tmp_path):
    s = load_scenario("unmodeled")
    r = s.resolved()
    # None-valued keys omitted, and the actuator keywords at their defaults (scenario digests stay as they were)
    assert set(env_keywords()) - {"initial_q", "disturbance", "action_delay", "current_bandwidth"} <= set(r["env"])
    assert r["env"]["arm"] == s.true_arm().to_dict()
    assert r["nominal"]["arm"] == s.nominal_model().to_dict()
    assert r["metrics"]["transient_s"] == pytest.approx(s.period)
    path = tmp_path / "scenario.json"
    s.to_json(path)
    again = load_scenario(str(path))
    assert again.digest() == s.digest()
    assert again.nominal_model() == s.nominal_model() and again.true_arm() == s.true_arm()
    assert json.loads(path.read_text())["name"] == "unmodeled"
    assert load_scenario("paper").digest() != s.digest()


# -- files that cannot be read, windows that cannot be scored ---------------------------------------------
def test_unreadable_scenario_files_name_the_file(tmp_path):
    latin1 = tmp_path / "latin1.toml"
    latin1.write_bytes('name = "café"\n'.encode("latin-1"))
    with pytest.raises(ValueError, match=r"latin1\.toml.*not UTF-8"):
        load_scenario(latin1)
    folder = tmp_path / "folder.toml"
    folder.mkdir()
    with pytest.raises(ValueError, match=r"folder\.toml.*is a directory"):
        load_scenario(folder)
    with pytest.raises(ValueError, match=r"is a directory"):
        load_scenario(str(tmp_path) + "/")
    nested = tmp_path / "deep.json"
    nested.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(ValueError, match=r"deep\.json.*not valid JSON"):
        load_scenario(nested)
    with pytest.raises(ValueError, match=r"base must be a scenario name"):
        load_scenario({"base": 3})


def test_explicit_transient_must_be_shorter_than_the_episode(tmp_path):
    with pytest.raises(ValueError, match=r"\[metrics\] transient = 0\.5 s .*\[env\] duration = 0\.3 s"):
        load_scenario({"env": {"duration": 0.3}, "metrics": {"transient": 0.5}})
    with pytest.raises(ValueError, match=r"\[metrics\] transient"):
        load_scenario({"env": {"duration": 0.3}, "metrics": {"transient": 0.3}})
    f = tmp_path / "short.toml"
    f.write_text('base = "paper"\n[env]\nduration = 2.0\n[metrics]\ntransient = 1.0\n')
    assert load_scenario(f).transient == 1.0
    with pytest.raises(ValueError, match=r"short\.toml.*\[metrics\] transient"):
        load_scenario(f, overrides=["env.duration=0.5"])  # an override that leaves nothing to score


def test_derived_transient_longer_than_a_shortened_episode_only_warns_in_the_episode():
    """``transient = "period"`` (derived) with a user-shortened episode loads; the harness warns (RuntimeWarning)
    and the after-transient metrics are NaN: the short training/evaluation scenarios rely on this."""
    s = load_scenario("unmodeled", overrides=["env.duration=0.3"])
    assert s.transient == pytest.approx(s.period) and s.transient > s.duration
    from eval.lockstep import run_episode

    with pytest.warns(RuntimeWarning, match="after-transient window is empty"):
        ep = run_episode(lambda env: __import__("policies").make("pd", env), s, label="pd")
    assert math.isnan(ep.metrics["ee_rms_mm"]) and math.isfinite(ep.metrics["ee_rms_mm_total"])


# -- property-based: any scenario file loads or raises a ValueError naming the file -----------------------
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_SCALARS = st.one_of(
    st.integers(-3, 20),
    st.floats(allow_nan=True, allow_infinity=True),
    st.booleans(),
    st.sampled_from(["period", "arm", "true", "circle", "", "paper", "x.json", "fast"]),
    st.text(max_size=6),
)
_VALUES = st.recursive(
    _SCALARS, lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text("abc", max_size=3), inner, max_size=2)
)
_ENV_KEYS = st.sampled_from(sorted(env_keywords()) + ["omga", "arm", "duration", "duration"])
_ARM_KEYS = st.sampled_from(["m1", "m2", "payload", "coulomb1", "l1", "viscous1", "mass"])


def _toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if v != v else ("inf" if v == float("inf") else "-inf" if v == float("-inf") else repr(v))
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return "{" + ", ".join(f"{json.dumps(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"


@st.composite
def _scenario_text(draw):
    lines = []
    if draw(st.booleans()):
        lines.append(f"base = {_toml_value(draw(st.sampled_from(['paper', 'fast', 'nope', 3])))}")
    if draw(st.integers(0, 4)) == 0:
        lines.append(
            f"{draw(st.sampled_from(['name', 'description', 'colour', 'omega']))} = {_toml_value(draw(_VALUES))}"
        )
    env = {
        draw(_ENV_KEYS): draw(st.one_of(_SCALARS, st.just(0.2), st.just(0.4))) for _ in range(draw(st.integers(0, 3)))
    }
    env.setdefault("duration", draw(st.sampled_from([0.2, 0.3, -1.0, "x", 0.0])))
    env.pop("arm", None)
    lines.append("[env]")
    lines += [f"{k} = {_toml_value(v)}" for k, v in env.items()]
    if draw(st.booleans()):
        lines.append("[env.arm]")
        lines += [f"{draw(_ARM_KEYS)} = {_toml_value(draw(_SCALARS))}" for _ in range(draw(st.integers(1, 2)))]
    if draw(st.booleans()):
        lines.append("[nominal]")
        key = draw(st.sampled_from(["source", "relative_error", "arm", "bogus"]))
        lines.append(f"{key} = {_toml_value(draw(_VALUES))}")
    if draw(st.booleans()):
        lines.append("[metrics]")
        lines.append(f"{draw(st.sampled_from(['transient', 'transent']))} = {_toml_value(draw(_SCALARS))}")
    text = "\n".join(dict.fromkeys(lines)) + "\n"  # a repeated line would only be a TOML duplicate-key error
    if draw(st.integers(0, 9)) == 0:
        text = text[: draw(st.integers(0, len(text)))]  # truncated
    return text


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(text=_scenario_text(), encoding=st.sampled_from(["utf-8", "utf-8", "utf-8", "utf-16"]))
def test_any_scenario_file_loads_or_names_the_file(text, encoding, tmp_path_factory):
    f = tmp_path_factory.mktemp("scen") / "generated.toml"
    f.write_bytes(text.encode(encoding))
    try:
        s = load_scenario(f)
    except ValueError as exc:
        assert "generated.toml" in str(exc), str(exc)
        return
    # what loaded is usable: the env builds, the scenario saves and reloads to the same digest
    assert s.transient < s.duration or s.metrics.get("transient", "period") == "period"
    again = tmp_path_factory.mktemp("again") / "scenario.json"
    s.to_json(again)
    assert load_scenario(again).digest() == s.digest()


@settings(max_examples=50, deadline=None)
@given(
    key=st.sampled_from(["env.duration", "env.omega", "metrics.transient", "env.arm.m2", "nominal.source", "x"]),
    value=st.one_of(_SCALARS.map(_toml_value), st.text(max_size=5)),
)
def test_any_override_works_or_raises_value_error(key, value):
    try:
        load_scenario({"env": {"duration": 0.3}, "metrics": {"transient": 0.1}}, overrides=[f"{key}={value}"])
    except ValueError as exc:
        assert str(exc)


def test_with_overrides_leaves_the_original_untouched():
    base = load_scenario("paper")
    before = base.digest()
    base.with_overrides({"env.arm.payload": 0.2, "env.disturbance": {"constant": [0.1, 0.1]}})
    assert base.env.get("arm") in ({}, None) and "disturbance" not in base.env
    assert base.digest() == before

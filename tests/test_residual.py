"""Tests of policies.residual: the residual wrapper and the composition of base controller and residual."""

from __future__ import annotations

import inspect
import re

import gymnasium as gym
import numpy as np
import pytest

import policies
import rfac_gym  # noqa: F401
from policies.residual import FEATURE_SIZES, FEATURES, ResidualComposer, ResidualEnv, rate_to_decimation


def raw_env(**kw):
    kw = {"duration": 0.2, **kw}
    return gym.make("RFAC-Arm2-v0", disable_env_checker=True, **kw)


def test_spaces_and_decimation():
    env = ResidualEnv(raw_env(), "rfac", rate=100.0)
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    obs, _ = env.reset(seed=0)
    dim = sum(FEATURE_SIZES[f] for f in ("error", "state", "reference", "phase", "offset"))
    assert env.observation_space.shape == (dim,) and obs.shape == (dim,) and obs.dtype == np.float32
    assert env.observation_space.contains(obs)
    obs, reward, terminated, truncated, info = env.step(np.zeros(2, np.float32))
    assert info["control_steps"] == 10 and info["t"] == pytest.approx(0.010)
    assert isinstance(reward, float) and reward < 0 and terminated is False and truncated is False
    steps = 1
    while not truncated:
        obs, reward, terminated, truncated, info = env.step(np.zeros(2))
        steps += 1
    assert steps == 20 and info["t"] == pytest.approx(0.2)
    ep = info["residual_episode"]
    assert ep["steps"] == 200 and ep["residual_rms"] == 0.0 and ep["ee_rms_mm_total"] > 0
    # the env's period (1.57 s) is longer than this episode: no after-transient samples
    assert np.isnan(ep["ee_rms_mm"])


def test_feature_dims_and_bounds():
    for feats in (["error"], ["phase", "time"], list(FEATURES)):
        env = ResidualEnv(raw_env(), "rfac", features=feats, rate=1000.0)
        obs, _ = env.reset(seed=0)
        assert obs.shape == (sum(FEATURE_SIZES[f] for f in feats),)
        for _ in range(5):
            obs, *_ = env.step(np.ones(2))
            assert env.observation_space.contains(obs)


def test_gymnasium_and_sb3_check_env():
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    # The wrapper is what the agent trains on, so the wrapper is what must pass: its spaces, reset and step are its
    # own (checking env.unwrapped would check the arm, which tests/test_env.py does). Gymnasium's checker warns
    # about any env that is not its own unwrapped version; here that is expected, so it is asserted.
    with pytest.warns(UserWarning, match="different from the unwrapped version"):
        check_env(ResidualEnv(raw_env(duration=0.05), "rfac"), skip_render_check=True)
    sb3_check_env(ResidualEnv(raw_env(duration=0.05), "rfac", rate=50.0), warn=True)
    sb3_check_env(ResidualEnv(raw_env(duration=0.05), None, units="current", scale=1.0), warn=True)


def _base_trajectory(name, kw, steps):
    env = raw_env(**kw)
    ctrl = policies.make(name, env, **({"model": "true"} if name == "ctc" else {}))
    obs, _ = env.reset(seed=3)
    qs = []
    for k in range(steps):
        a, _ = ctrl.predict(obs, episode_start=np.array([k == 0]))
        obs, *_, info = env.step(a)
        qs.append(info["q"])
    return np.array(qs)


@pytest.mark.parametrize("injection", ["reference", "output"])
@pytest.mark.parametrize("name", ["rfac", "ctc", "pd"])
def test_zero_residual_equals_base(name, injection):
    kw = {"duration": 0.3}
    ref = _base_trajectory(name, kw, 300)
    env = ResidualEnv(
        raw_env(**kw), name, base_kwargs={"model": "true"} if name == "ctc" else None, injection=injection, rate=200.0
    )
    env.reset(seed=3)
    qs = []
    truncated = False
    while not truncated:
        _, _, _, truncated, info = env.step(np.zeros(2))
        qs.append(info["q"])
    # the last q of each held block equals the base's q at that control step, bit for bit
    np.testing.assert_array_equal(np.array(qs), ref[4::5])


def _run_constant(injection, action, duration=3.0):
    """Base rfac on the paper's circle (started on the reference), constant residual; returns the mean joint error
    and the mean phi_hat - phi over the last second."""
    env = ResidualEnv(
        raw_env(duration=duration, initial_q="reference"), "rfac", scale=1.0, injection=injection, rate=100.0
    )
    env.reset(seed=0)
    qe, pt = [], []
    truncated = False
    while not truncated:
        _, _, _, truncated, info = env.step(np.asarray(action, float))
        qe.append(info["q_error"])
        pt.append(env.composer.phi_hat[0] - info["phi"])  # the base's estimate during the last held step
    qe, pt = np.array(qe)[-100:], np.array(pt)[-100:]
    return qe.mean(axis=0), pt.mean(axis=0)


def test_constant_residual_reference_injection_is_not_cancelled():
    """The injection test: with the reference injection a constant residual r [N m] moves the arm to
    q_d + r / Kp in steady state (Kp = 100) and leaves rfac's estimate of phi untouched; added to the output
    instead, the adaptation absorbs it (phi_hat -> phi - r) and the tracking error does not change."""
    r = np.array([0.5, -0.3])
    e0, p0 = _run_constant("reference", [0.0, 0.0])
    e1, p1 = _run_constant("reference", r)
    np.testing.assert_allclose(e1 - e0, r / 100.0, rtol=0.03)
    np.testing.assert_allclose(p1, p0, atol=0.01)
    e2, p2 = _run_constant("output", r)
    np.testing.assert_allclose(e2 - e0, 0.0, atol=0.03 * np.abs(r).max() / 100.0)
    np.testing.assert_allclose(p2 - p0, -r, rtol=0.05)


def test_reference_injection_adds_exactly_r_to_rfac_law():
    """With the same phi_hat, the reference injection adds exactly r to rfac's law (eq. 19):
    tau_cmd - phi_hat = qdd_d - Kv e' - Kp e + r, with e the error to the true (unshifted) reference."""
    env = raw_env(duration=0.1)
    comp = ResidualComposer(env, policies.make("rfac", env), scale=1.0)
    obs, _ = env.reset(seed=0)
    comp.reset(1)
    r = np.array([0.7, -0.4])
    comp.set_residual(r[None])
    for k in range(50):
        a = comp.control(obs[None].astype(float), np.array([k == 0]))
        o = obs.astype(np.float64)
        e, ed = o[0:2] - o[4:6], o[2:4] - o[6:8]
        law = comp.base.tau_cmd - comp.base.phi_hat
        np.testing.assert_allclose(law.reshape(2), o[8:10] - 10.0 * ed - 100.0 * e + r, atol=1e-9)
        obs, *_ = env.step(a[0])
    assert np.all(comp.delta != 0.0) and np.all(comp.delta_d != 0.0)


def test_output_without_base_is_the_raw_action():
    env = ResidualEnv(raw_env(duration=0.01), None, units="current", scale=1.0, rate=1000.0)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([0.25, -0.5]))
    np.testing.assert_allclose(info["current"], np.array([0.25, -0.5]) * env.unwrapped.i_max)
    env = ResidualEnv(raw_env(duration=0.01), None, units="torque", scale=2.0, rate=1000.0)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([0.5, -0.5]))
    np.testing.assert_allclose(info["tau"], [1.0, -1.0])


def test_reward_modes_and_penalties():
    actions = [np.array([0.5, -0.5]), np.array([0.5, -0.5]), np.array([-0.5, 0.25])]

    def rewards(**kw):
        env = ResidualEnv(raw_env(duration=0.05), "rfac", **kw)
        env.reset(seed=0)
        out = []
        for a in actions:
            _, r, _, _, info = env.step(a)
            out.append(r)
        return np.array(out), info

    plain, info = rewards()
    # log reward of the last held step block: -mean log(1 + e / 1 mm) < 0; linear is its first-order version
    assert np.all(plain < 0)
    lin, _ = rewards(reward="linear")
    assert np.all(lin <= plain + 1e-12)
    env_r, _ = rewards(reward="env")
    assert np.all(env_r < 0) and not np.allclose(env_r, plain)
    smooth, _ = rewards(smoothness_penalty=0.2)
    steps = [actions[0], actions[1] - actions[0], actions[2] - actions[1]]
    np.testing.assert_allclose(plain - smooth, [0.2 * np.sum(d**2) for d in steps], rtol=1e-12)
    mag, _ = rewards(residual_penalty=0.1)
    np.testing.assert_allclose(plain - mag, [0.1 * np.sum(a**2) for a in actions], rtol=1e-12)


def test_seeded_reset_is_deterministic():
    def run(seed):
        env = ResidualEnv(raw_env(duration=0.05, qd_noise_std=0.05), "rfac")
        obs, _ = env.reset(seed=seed)
        out = [obs]
        for k in range(5):
            obs, *_ = env.step(np.array([0.3, -0.2]) * k / 5)
            out.append(obs)
        return np.array(out)

    np.testing.assert_array_equal(run(1), run(1))
    assert not np.array_equal(run(1), run(2))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"rate": 300.0}, "must divide"),
        ({"rate": 0.0}, "positive"),
        ({"rate": True}, "number"),
        ({"scale": 0.0}, "scale"),
        ({"scale": [1.0, -1.0]}, "scale"),
        ({"units": "amps"}, "units"),
        ({"injection": "input"}, "injection"),
        ({"features": ["error", "bogus"]}, "features"),
        ({"features": "error"}, "features"),
        ({"features": ["offset"], "injection": "output"}, "offset"),
        ({"reward": "exp"}, "reward"),
        ({"reward_scale": 0.0}, "reward_scale"),
        ({"residual_penalty": -1.0}, "residual_penalty"),
        ({"smoothness_penalty": float("nan")}, "smoothness_penalty"),
        ({"transient": -1.0}, "transient"),
    ],
)
def test_bad_keywords_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ResidualEnv(raw_env(), "rfac", **kwargs)


def test_bad_base_and_actions():
    with pytest.raises(ValueError, match="needs a base"):
        ResidualEnv(raw_env(), None, injection="reference")
    with pytest.raises(ValueError, match="unknown controller"):
        ResidualEnv(raw_env(), "nope")
    with pytest.raises(TypeError):
        ResidualEnv(raw_env(), 3.0)
    with pytest.raises(TypeError):
        ResidualEnv(raw_env(), "rfac", bogus=1)
    env = ResidualEnv(raw_env(), "rfac")
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(2))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="2 entries"):
        env.step(np.zeros(3))
    assert rate_to_decimation(1000.0, 0.001) == 1 and rate_to_decimation(50, 0.001) == 20


def test_every_keyword_is_documented():
    doc = ResidualEnv.__doc__
    for name in inspect.signature(ResidualEnv.__init__).parameters:
        if name != "self":
            assert re.search(rf"``{name}``", doc), f"ResidualEnv keyword {name!r} is not documented"
    cdoc = ResidualComposer.__doc__
    for name in inspect.signature(ResidualComposer.__init__).parameters:
        if name != "self":
            assert name in cdoc, f"ResidualComposer keyword {name!r} is not documented"


# -- guards (saturation_guard, error_guard) and the residual-at-bound metric ---------------------------------------
def _filter_step(comp, d, dd, r):
    """One exact ZOH step of the reference-offset filter, done by hand (per joint, r held)."""
    return comp._a00 * d + comp._a01 * dd + comp._b0 * r, comp._a10 * d + comp._a11 * dd + comp._b1 * r


def _guarded_run(injection, saturation_guard, steps=300, r=(0.5, -0.5)):
    """rfac from rest (the default start saturates both motors at first), a constant residual action; returns the
    composer and per step: saturation mask, r_eff, delta, env action, base action."""
    env = raw_env(duration=steps * 1e-3)
    comp = ResidualComposer(
        env, policies.make("rfac", env), scale=1.0, injection=injection, saturation_guard=saturation_guard
    )
    obs, _ = env.reset(seed=0)
    comp.reset(1)
    comp.set_residual(np.asarray([r], float))
    rec = {k: [] for k in ("mask", "r_eff", "delta", "delta_d", "action", "base")}
    for k in range(steps):
        a = comp.control(obs[None].astype(np.float64), np.array([k == 0]))
        rec["mask"].append(comp.saturation_mask[0].copy())
        rec["r_eff"].append(comp.r_eff[0].copy())
        rec["delta"].append(comp.delta[0].copy())
        rec["delta_d"].append(comp.delta_d[0].copy())
        rec["action"].append(np.asarray(a[0], np.float64))
        rec["base"].append(comp.last_base_action[0].copy())
        obs, *_ = env.step(a[0])
    return comp, {k: np.array(v) for k, v in rec.items()}


def test_saturation_guard_reference_injection_is_conditional_integration():
    r = np.array([0.5, -0.5])
    comp, g = _guarded_run("reference", True)
    _, free = _guarded_run("reference", False)
    mask = g["mask"]
    # the start from rest saturates both joints (joint 1 longer), then both come off the limit
    assert not mask[0].any()  # the first step of an episode applies the residual normally
    assert mask[1:50].all() and not mask[-50:].any() and not free["mask"].any()  # unguarded: never masked
    # the mask is exactly "the previous env action was at the current limit"
    np.testing.assert_array_equal(mask[1:], np.abs(g["action"][:-1]) >= 1.0 - 1e-6)
    np.testing.assert_array_equal(mask[1:], np.abs(g["base"][:-1]) >= 1.0 - 1e-6)
    # r_eff: 0 where masked, r elsewhere; the held decision is untouched
    np.testing.assert_array_equal(g["r_eff"], np.where(mask, 0.0, r))
    np.testing.assert_array_equal(comp.r[0], r)
    np.testing.assert_array_equal(comp.action[0], r)
    # the offset filter integrates r_eff: replayed by hand, step by step
    d = dd = np.zeros(2)
    for k in range(len(mask)):
        d, dd = _filter_step(comp, d, dd, g["r_eff"][k])
        np.testing.assert_allclose(g["delta"][k], d, rtol=0, atol=1e-15)
        np.testing.assert_allclose(g["delta_d"][k], dd, rtol=0, atol=1e-15)
    # while saturated the offset decays instead of winding up towards r / Kp (the unguarded run)
    k = 40
    assert np.all(np.abs(g["delta"][k]) < 0.1 * np.abs(free["delta"][k]))
    assert np.all(np.diff(np.abs(free["delta"][: k + 1]), axis=0) > 0)  # unguarded: winds up all along
    # guarded: no input after the first step, so the filter's energy Kp delta^2 + delta'^2 only decreases
    energy = comp.filter_kp * g["delta"] ** 2 + g["delta_d"] ** 2
    assert np.all(np.diff(energy[: k + 1], axis=0) <= 0) and np.all(np.diff(energy[:2], axis=0) < 0)
    # once off the limit the residual is applied again: the filter input is r on the last steps
    np.testing.assert_array_equal(g["r_eff"][-50:], np.broadcast_to(r, (50, 2)))
    assert np.all(np.sign(g["delta"][-1]) == np.sign(r))


def test_saturation_guard_output_injection_passes_the_base_action():
    r = np.array([0.5, -0.5])
    comp, g = _guarded_run("output", True)
    mask = g["mask"]
    assert mask[1:50, 0].all() and not mask[0].any() and not mask[-50:].any()
    np.testing.assert_array_equal(mask[1:], np.abs(g["action"][:-1]) >= 1.0 - 1e-6)
    # masked joints: the env action is the base's; elsewhere base + r / tau_max (clipped)
    base32 = g["base"].astype(np.float32).astype(np.float64)
    composed = np.clip(g["base"] + r / comp.tau_max, -1.0, 1.0).astype(np.float32).astype(np.float64)
    np.testing.assert_array_equal(g["action"], np.where(mask, base32, composed))
    assert not np.array_equal(g["action"][-50:], base32[-50:])
    np.testing.assert_array_equal(g["r_eff"], np.where(mask, 0.0, r))


def test_saturation_guard_restarts_at_an_episode_start():
    comp, g = _guarded_run("reference", True, steps=5)
    assert comp.saturation_mask[0].all() and np.all(np.abs(comp.last_action[0]) >= 1.0 - 1e-6)
    env = raw_env()
    obs, _ = env.reset(seed=0)
    # flagged as an episode start: not masked even without start() (the previous command is of another episode)
    comp.control(obs[None].astype(np.float64), np.array([True]))
    assert not comp.saturation_mask.any() and np.array_equal(comp.r_eff, comp.r)
    comp.control(obs[None].astype(np.float64), np.array([False]))
    assert comp.saturation_mask[0].any()  # from rest: saturated again
    comp.start(np.array([True]))
    assert not comp.last_action.any() and comp.control_steps[0] == 0
    comp.set_residual(np.array([[0.5, -0.5]]))
    comp.control(obs[None].astype(np.float64), np.array([False]))
    assert not comp.saturation_mask.any() and np.array_equal(comp.r_eff, comp.r)


def test_error_guard_fades_the_residual_linearly():
    env = raw_env()
    lay = env.unwrapped.observation_layout
    comp = ResidualComposer(env, None, scale=1.0, error_guard=0.01)
    errors = [0.0, 0.005, -0.01, 0.0125, 0.015, -0.0175, 0.02, 0.03, 1.0]
    n = 2 * len(errors)
    comp.reset(n)
    obs = np.zeros((n, env.observation_space.shape[0]))
    obs[:, lay["q_d"]] = [0.0, 0.0]  # e = q exactly (the threshold itself gives g = 1 exactly)
    obs[:, lay["qd_d"]] = [0.5, -0.25]  # the velocity error is not the guard's business
    for i, e in enumerate(errors):  # the error on one joint, the other exact; then the other way round
        obs[2 * i, lay["q"]] = obs[2 * i, lay["q_d"]] + [e, 0.0]
        obs[2 * i + 1, lay["q"]] = obs[2 * i + 1, lay["q_d"]] + [0.2 * e, e]
    r = np.tile([0.8, -0.6], (n, 1))
    comp.set_residual(r)
    action = comp.control(obs, np.zeros(n, bool))
    g = np.repeat(np.clip(2.0 - np.abs(errors) / 0.01, 0.0, 1.0), 2)
    np.testing.assert_allclose(g[::2], [1.0, 1.0, 1.0, 0.75, 0.5, 0.25, 0.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(comp.guard_gain, g, atol=1e-12)
    np.testing.assert_allclose(comp.r_eff, g[:, None] * r, atol=1e-12)
    np.testing.assert_allclose(action, np.clip(g[:, None] * r / comp.tau_max, -1, 1), atol=1e-7)
    np.testing.assert_array_equal(comp.r, r)  # the held decision is untouched
    np.testing.assert_array_equal(comp.guarded_steps, (g < 1.0).astype(int))
    # the true reference, not the one shifted by the offset filter: with the reference injection too
    comp = ResidualComposer(env, policies.make("rfac", env), scale=1.0, error_guard=0.01)
    o, _ = env.reset(seed=0)
    comp.reset(1)
    comp.set_residual(np.array([[1.0, 1.0]]))
    for k in range(30):
        comp.control(o[None].astype(np.float64), np.array([k == 0]))
        e = np.max(np.abs(o[lay["q"]] - o[lay["q_d"]]))
        assert comp.guard_gain[0] == pytest.approx(np.clip(2.0 - e / 0.01, 0.0, 1.0), abs=1e-12)
        o, *_ = env.step(comp.last_action[0])


@pytest.mark.parametrize("value", [0, 0.0, -0.01, float("nan"), float("inf"), True, "0.01", [0.01, 0.02]])
def test_bad_guard_values_raise(value):
    env = raw_env()
    with pytest.raises(ValueError, match=r"error_guard") as exc:
        ResidualComposer(env, None, error_guard=value)
    assert repr(value) in str(exc.value)
    with pytest.raises(ValueError, match=r"error_guard"):
        ResidualEnv(raw_env(), "rfac", error_guard=value)
    with pytest.raises(ValueError, match=r"saturation_guard"):
        ResidualComposer(env, None, saturation_guard="yes")
    with pytest.raises(ValueError, match="saturation_guard=True needs a base controller"):
        ResidualComposer(env, None, saturation_guard=True)
    with pytest.raises(ValueError, match=r"saturation_guard"):
        ResidualEnv(raw_env(), "rfac", saturation_guard=1)
    comp = ResidualComposer(env, None, error_guard=1)  # an int is a number
    assert comp.error_guard == 1.0 and isinstance(comp.error_guard, float)


def test_guard_settings_round_trip_and_defaults():
    env = ResidualEnv(raw_env(), "rfac", saturation_guard=True, error_guard=0.02)
    s = env.settings()
    assert s["saturation_guard"] is True and s["error_guard"] == 0.02
    # RecordConstructorArgs: the keywords are recorded for gymnasium
    assert env._saved_kwargs["saturation_guard"] is True and env._saved_kwargs["error_guard"] == 0.02
    again = ResidualEnv(raw_env(), **{k: v for k, v in s.items() if k != "base"}, base=s["base"])
    assert again.settings() == s
    off = ResidualEnv(raw_env(), "rfac").settings()
    assert off["saturation_guard"] is False and off["error_guard"] is None


def _episode(action, **kw):
    env = ResidualEnv(raw_env(duration=0.05), "rfac", rate=100.0, **kw)
    env.reset(seed=0)
    truncated = False
    while not truncated:
        _, _, _, truncated, info = env.step(np.asarray(action, float))
    return env, info["residual_episode"]


def test_residual_bound_fraction_and_guarded_fraction():
    env, ep = _episode([1.0, 0.2])
    assert ep["residual_bound_fraction"] == 1.0 and ep["guarded_fraction"] == 0.0
    np.testing.assert_array_equal(env.composer.bound_fraction, [1.0])
    assert env.composer.control_steps[0] == ep["steps"] == 50
    _, ep = _episode([0.5, -0.5])
    assert ep["residual_bound_fraction"] == 0.0
    _, ep = _episode([-0.995, 0.0])  # >= 0.99 in magnitude is at the bound
    assert ep["residual_bound_fraction"] == 1.0
    # the start from rest saturates: the saturation guard acts on the first 50 steps but the very first
    env, ep = _episode([0.5, -0.5], saturation_guard=True)
    assert ep["guarded_fraction"] == pytest.approx(49 / 50)
    np.testing.assert_array_equal(env.composer.guarded_steps, [49])
    # counters restart at the next episode (env.reset)
    env.reset(seed=0)
    assert env.composer.control_steps[0] == 0 and env.composer.bound_steps[0] == 0
    assert env.composer.guarded_fraction[0] == 0.0
    _, _, _, _, info = env.step(np.array([1.0, 1.0]))
    assert env.composer.control_steps[0] == 10 and env.composer.bound_steps[0] == 10
    assert "residual_episode" not in info


def test_bound_counters_per_env_and_start():
    env = raw_env()
    comp = ResidualComposer(env, None, scale=1.0)
    comp.reset(3)
    obs = np.tile(env.reset(seed=0)[0].astype(np.float64), (3, 1))
    comp.set_residual(np.array([[1.0, 0.0], [0.5, 0.5], [0.0, -1.0]]))
    for _ in range(4):
        comp.control(obs, np.zeros(3, bool))
    np.testing.assert_array_equal(comp.control_steps, [4, 4, 4])
    np.testing.assert_array_equal(comp.bound_fraction, [1.0, 0.0, 1.0])
    comp.set_residual(np.zeros((3, 2)), np.array([True, False, False]))
    comp.control(obs, np.zeros(3, bool))
    np.testing.assert_allclose(comp.bound_fraction, [0.8, 0.0, 1.0])
    comp.start(np.array([False, False, True]))
    np.testing.assert_array_equal(comp.control_steps, [5, 5, 0])
    np.testing.assert_array_equal(comp.bound_fraction, [0.8, 0.0, 0.0])  # 0 / max(0, 1)
    np.testing.assert_array_equal(comp.guarded_fraction, [0.0, 0.0, 0.0])
    comp.reset(2)
    assert comp.bound_fraction.shape == (2,) and not comp.control_steps.any()

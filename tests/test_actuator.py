"""The actuator dynamics (rfac_gym.actuator): input delay and current-loop lag, through the env, the vector env,
scenarios and lockstep; the defaults leave the env bitwise unchanged."""

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from hypothesis import given, settings
from hypothesis import strategies as st

import policies
import rfac_gym  # noqa: F401  (registers the env id)
from rfac_gym import RFACArm2Env
from rfac_gym.actuator import (
    MAX_ACTION_DELAY,
    Actuator,
    ActuatorDynamics,
    BatchActuator,
    check_action_delay,
    check_current_bandwidth,
)
from rfac_gym.vector import RFACArm2VectorEnv

NOISY = dict(
    qd_noise_std=0.02,
    q_noise_std=1e-4,
    disturbance={"constant": [0.1, 0.0], "amplitude": 0.2, "frequency": 2.0},
    duration=0.3,
)


def record(env, seed=3, gain=1.3):
    """One episode of rfac (scaled so that it saturates): every observation, reward and info value, as arrays."""
    pol = policies.make("rfac", env.unwrapped)
    obs, info = env.reset(seed=seed)
    out = {"obs": [obs], **{f"reset_{k}": [v] for k, v in info.items()}}
    done = False
    while not done:
        a, _ = pol.predict(obs)
        obs, r, term, trunc, info = env.step(a * gain)
        out["obs"].append(obs)
        out.setdefault("reward", []).append(r)
        for k, v in info.items():
            out.setdefault(k, []).append(np.asarray(v))
        done = term or trunc
    return {k: np.array(v) for k, v in out.items()}


def same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]), k


# -- the defaults: bitwise the paper's plant --------------------------------------------------------------------
@pytest.mark.parametrize("kw", [{}, NOISY], ids=["plain", "noisy"])
def test_defaults_are_bitwise_unchanged(kw):
    """The default env, the explicit defaults and an identity actuator forced into the step give the same bits."""
    base = RFACArm2Env(**{"duration": 0.3, **kw})
    assert base._actuator is None and base.action_delay == 0 and base.current_bandwidth is None
    ref = record(base)
    same(ref, record(RFACArm2Env(**{"duration": 0.3, **kw}, action_delay=0, current_bandwidth=None)))
    forced = RFACArm2Env(**{"duration": 0.3, **kw})
    forced._actuator = Actuator(ActuatorDynamics())  # the actuator's own code with no delay and no lag
    same(ref, record(forced))
    assert ref["saturated"].any()  # the episode reached the current limit


def test_keywords_through_gymnasium_make_and_check_env():
    env = gym.make("RFAC-Arm2-v0", action_delay=2, current_bandwidth=80.0, duration=0.05)
    assert env.unwrapped.action_delay == 2 and env.unwrapped.current_bandwidth == 80.0
    check_env(env.unwrapped, skip_render_check=True)
    with pytest.raises(AttributeError):
        env.unwrapped.action_delay = 3  # fixed at construction


# -- validation --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("bad", [-1, MAX_ACTION_DELAY + 1, 1.5, 2.0, True, np.bool_(False), "2", None, [1], math.nan])
def test_bad_action_delay_names_the_keyword_the_value_and_the_rule(bad):
    with pytest.raises(ValueError, match="action_delay") as exc:
        RFACArm2Env(action_delay=bad, duration=0.01)
    assert repr(bad) in str(exc.value) and "integer number of control steps" in str(exc.value)


@pytest.mark.parametrize("bad", [0, 0.0, -5.0, math.inf, math.nan, True, "50", [50.0], 10**400])
def test_bad_current_bandwidth_names_the_keyword_the_value_and_the_rule(bad):
    with pytest.raises(ValueError, match="current_bandwidth") as exc:
        RFACArm2Env(current_bandwidth=bad, duration=0.01)
    assert "None (no current-loop lag) or a finite real number > 0 [Hz]" in str(exc.value)


def test_valid_values_in_every_numeric_form():
    assert check_action_delay(np.int64(3)) == 3 and check_action_delay(MAX_ACTION_DELAY) == MAX_ACTION_DELAY
    assert check_current_bandwidth(np.float32(50.0)) == 50.0 and check_current_bandwidth(7) == 7.0
    assert check_current_bandwidth(None) is None


# -- semantics ---------------------------------------------------------------------------------------------------
def test_delay_applies_each_command_d_steps_later_and_zero_before():
    d = 4
    env = RFACArm2Env(action_delay=d, duration=0.05)
    env.reset(seed=0)
    cmds = np.random.default_rng(0).uniform(-1.4, 1.4, size=(20, 2))
    cur, sat = [], []
    for c in cmds:
        info = env.step(c.astype(np.float32))[4]
        cur.append(info["current"] / env.i_max)
        sat.append(info["saturated"])
    cur = np.array(cur)
    clipped = np.clip(cmds.astype(np.float32).astype(np.float64), -1, 1)
    assert np.all(cur[:d] == 0.0)
    np.testing.assert_allclose(cur[d:], clipped[:-d], rtol=0, atol=1e-15)
    assert np.array_equal(np.array(sat), np.abs(cmds.astype(np.float32)) >= 1.0)  # the command's flag, at once
    env.reset(seed=0)  # nothing carries over from the last episode
    assert np.all(env.step(np.ones(2, dtype=np.float32))[4]["current"] == 0.0)


def test_lag_is_the_exact_mean_of_the_continuous_first_order_response():
    f, dt = 30.0, 0.001
    dyn = ActuatorDynamics.from_keywords(0, f, dt)
    assert dyn.decay == math.exp(-2 * math.pi * f * dt) and dyn.time_constant == pytest.approx(1 / (2 * math.pi * f))
    act = Actuator(dyn)
    T = 1 / (2 * math.pi * f)
    # a step of the set-point from 0 to 1 at t = 0: i(t) = 1 - exp(-t / T); its mean over [k dt, (k + 1) dt]
    got = np.array([act.apply(1.0, -0.5)[0] for _ in range(200)])
    t0 = np.arange(200) * dt
    exact = 1 - T / dt * (np.exp(-t0 / T) - np.exp(-(t0 + dt) / T))
    np.testing.assert_allclose(got, exact, rtol=0, atol=1e-13)
    # a sampled sinusoid of frequency F [Hz] comes out lagging by atan(F / f) (the zero-order hold's half step and
    # the per-step mean's cancel)
    act.reset()
    F, n = 10.0, 4000
    t = np.arange(n) * dt
    out = np.array([act.apply(math.sin(2 * math.pi * F * tk), 0.0)[0] for tk in t])
    tail = slice(n // 2, n)
    z = np.exp(-2j * math.pi * F * t[tail])
    phase = np.angle(np.sum(out[tail] * z) / np.sum(np.sin(2 * math.pi * F * t[tail]) * z))
    assert -phase == pytest.approx(math.atan(F / f), abs=1e-3)
    assert np.abs(out).max() <= 1.0


def test_huge_bandwidth_is_no_lag_and_tiny_bandwidth_holds_the_current():
    ref = record(RFACArm2Env(duration=0.2))
    fast = record(RFACArm2Env(duration=0.2, current_bandwidth=1e9))
    assert np.max(np.abs(fast["current"] - ref["current"])) < 1e-3
    slow = RFACArm2Env(duration=0.02, current_bandwidth=1e-300)
    slow.reset(seed=0)
    assert all(np.all(slow.step(np.ones(2, dtype=np.float32))[4]["tau"] == 0.0) for _ in range(10))


def test_a_delay_destabilises_a_stiff_loop():
    """The unmodelled dynamics matter: rfac at its defaults tracks with 0 and fails with a long delay."""

    def err(**kw):
        return float(np.mean(record(RFACArm2Env(duration=1.0, **kw), gain=1.0)["ee_error"][-300:]))

    assert err(action_delay=40) > 10 * err()


# -- batches, scenarios, lockstep -------------------------------------------------------------------------------
@settings(max_examples=40, deadline=None)
@given(
    delays=st.lists(st.integers(0, 5), min_size=1, max_size=4),
    bws=st.lists(st.one_of(st.none(), st.floats(0.1, 1e4)), min_size=4, max_size=4),
    seed=st.integers(0, 2**16),
)
def test_batch_actuator_equals_single_actuators_bitwise(delays, bws, seed):
    dyns = [ActuatorDynamics.from_keywords(d, b, 0.001) for d, b in zip(delays, bws)]
    batch, singles = BatchActuator(dyns), [Actuator(d) for d in dyns]
    rng = np.random.default_rng(seed)
    n = len(dyns)
    k = np.zeros(n, dtype=np.int64)
    for step in range(12):
        c = rng.uniform(-1, 1, size=(n, 2))
        rows = np.arange(n) if step % 3 else np.flatnonzero(rng.random(n) < 0.6)  # some steps: a subset of arms
        if step == 7:
            batch.reset(0)
            singles[0].reset()
            k[0] = 0
        got = batch.apply(rows, k[rows], c[rows])
        want = np.array([singles[i].apply(*c[i]) for i in rows.tolist()]).reshape(-1, 2)
        assert np.array_equal(got, want)
        assert np.all(np.abs(got) <= 1.0)
        k[rows] += 1


def test_scenarios_suites_and_overrides_accept_and_check_the_keywords():
    from eval.scenarios import load_scenario

    scen = load_scenario({"name": "late", "base": "paper", "env": {"action_delay": 2, "current_bandwidth": 60.0}})
    env = scen.make_env().unwrapped
    assert env.action_delay == 2 and env.current_bandwidth == 60.0
    assert scen.resolved()["env"]["action_delay"] == 2 and "current_bandwidth" in scen.resolved()["env"]
    assert load_scenario("paper", overrides=["env.action_delay=3"]).make_env().unwrapped.action_delay == 3
    # the defaults leave a scenario's digest as it was before the keywords existed (stored runs stay valid)
    paper = load_scenario("paper")
    assert "action_delay" not in paper.resolved()["env"] and "current_bandwidth" not in paper.resolved()["env"]
    assert load_scenario("paper", overrides={"env.action_delay": 0}).digest() == paper.digest()
    assert load_scenario("paper", overrides={"env.action_delay": 1}).digest() != paper.digest()
    for bad in (["env.action_delay=1.5"], ["env.current_bandwidth=-1"], ["env.action_delay=-2"]):
        with pytest.raises(ValueError, match=r"action_delay|current_bandwidth"):
            load_scenario("paper", overrides=bad)


def test_lockstep_batch_equals_single_episodes_with_actuator_dynamics():
    from eval.lockstep import BatchItem, run_batch, run_episode
    from eval.scenarios import load_scenario

    base = load_scenario("paper", overrides={"env.duration": 0.4, "env.qd_noise_std": 0.01, "metrics.transient": 0.1})
    scens = [
        base.with_overrides({"env.action_delay": 3}),
        base.with_overrides({"env.current_bandwidth": 40.0}),
        base,
        base.with_overrides({"env.action_delay": 1, "env.current_bandwidth": 200.0}),
    ]
    items = [BatchItem(p, s, seed=i) for i, (p, s) in enumerate(zip(["rfac", "pd", "tdc", "slotine-li"], scens))]
    for item, res in zip(items, run_batch(items)):
        alone = run_episode(item.policy, item.scenario, item.seed, keep_trace=False)
        for key in ("ee_rms_mm", "current_chatter_a", "saturation_fraction", "ee_max_mm"):
            assert res.metrics[key] == pytest.approx(alone.metrics[key], rel=1e-12, abs=1e-12), (item.policy, key)


def test_vector_env_keeps_the_actuator_state_across_set_attr():
    vec = RFACArm2VectorEnv(per_env=[{"action_delay": 2}, {}], duration=0.05)
    vec.reset(seed=0)
    vec.step(np.full((2, 2), 0.5))
    vec.set_attr("w_ee", 2.0)
    vec.step(np.zeros((2, 2)))
    cur = vec.step(np.zeros((2, 2)))[4]["current"]
    assert cur[0, 0] == pytest.approx(0.5 * vec.i_max[0, 0]) and cur[1, 0] == 0.0

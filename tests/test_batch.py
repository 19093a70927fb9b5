"""policies.batch: one PolicyBatch over a vector env equals one controller per env."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import policies
import rfac_gym  # noqa: F401
from policies.batch import PolicyBatch, group_keys
from rfac_gym.vector import RFACArm2VectorEnv

CFGS = [
    ("pd", {"kp": 400.0}),
    ("rfac", {}),
    ("pd", {"kp": 100.0, "kv": 5.0}),
    ("rfac", {"kp": 400.0, "kv": 20.0}),
    ("rfac", {"order": 2}),
    ("ctc", {"model": "true"}),
]
ARMS = [
    {"omega": 4.0},
    {"omega": 3.0},
    {"omega": 2.0},
    {"omega": 4.0, "arm": {"payload": 0.1}},
    {},
    {"arm": {"m2": 0.5}},
]


def test_group_keys_share_a_controller_only_across_per_env_keywords():
    keys = group_keys(CFGS)
    assert keys[0] == keys[2]  # pd gains are per-env keywords
    assert keys[1] == keys[3]  # rfac gains too
    assert keys[1] != keys[4]  # order is structural
    assert len(set(keys)) == 4


def test_batch_equals_one_controller_per_env():
    n, steps = len(CFGS), 200
    vec = RFACArm2VectorEnv(per_env=ARMS)
    pb = PolicyBatch(vec, CFGS)
    assert len(pb.groups) == 4
    singles = [gym.make("RFAC-Arm2-v0", **cfg) for cfg in ARMS]
    ctrls = [policies.make(name, env, **kw) for (name, kw), env in zip(CFGS, singles)]
    obs, _ = vec.reset(seed=7)
    sobs = [env.reset(seed=7 + i)[0] for i, env in enumerate(singles)]
    for k in range(steps):
        act, _ = pb.predict(obs, episode_start=np.full(n, k == 0))
        for i, (c, env) in enumerate(zip(ctrls, singles)):
            a, _ = c.predict(sobs[i], episode_start=np.array([k == 0]))
            np.testing.assert_allclose(act[i], a, rtol=0, atol=1e-6)  # float32 actions
            np.testing.assert_allclose(pb.tau_cmd[i], c.tau_cmd, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(pb.phi_hat[i], c.phi_hat, rtol=1e-12, atol=1e-12, equal_nan=True)
            sobs[i] = env.step(a)[0]
        obs = vec.step(act)[0]
        np.testing.assert_array_equal(obs, np.array(sobs))
    assert np.isnan(pb.phi_hat[0]).all()  # pd has no model
    ref = pb.reference_model_term(np.array([e.unwrapped.model.coefficients() for e in singles]))
    np.testing.assert_allclose(ref[5], ctrls[5].reference_model_term(singles[5].unwrapped.model), rtol=1e-12)
    assert np.isnan(ref[1]).all()  # rfac's model term estimates phi itself


def test_factories_and_errors():
    vec = RFACArm2VectorEnv(num_envs=2)
    pb = PolicyBatch(vec, [lambda env: policies.make("pd", env), ("rfac", {})])
    act, _ = pb.predict(vec.reset(seed=0)[0])
    assert act.shape == (2, 2) and len(pb.groups) == 2
    with pytest.raises(ValueError, match="one configuration per env"):
        PolicyBatch(vec, [("pd", {})])
    with pytest.raises(ValueError, match="unknown controller 'nope'"):
        PolicyBatch(vec, [("nope", {}), ("pd", {})])
    with pytest.raises(ValueError, match=r"envs \[0, 1\].*kp"):
        PolicyBatch(vec, [("pd", {"kp": -1.0}), ("pd", {"kp": -2.0})])


def test_shared_factories_serve_their_envs_in_one_predict():
    """Shared configurations with equal keys are one group: the factory is called once, with the view of all its
    envs, and answers for them in one predict call per step; a predictor that is not batched is refused."""
    from policies.batch import Shared

    made, calls = [], []

    class Batched:
        def __init__(self, env):
            made.append(env.num_envs)
            self.inner = policies.make("pd", env)

        def predict(self, obs, state=None, episode_start=None, deterministic=True):
            calls.append(np.shape(obs))
            return self.inner.predict(obs, state=state, episode_start=episode_start, deterministic=deterministic)

    vec = RFACArm2VectorEnv(per_env=[{"omega": 4.0}, {}, {"omega": 2.0}, {}])
    cfgs = [Shared("a", Batched), ("rfac", {}), Shared("a", Batched), Shared("b", Batched)]
    pb = PolicyBatch(vec, cfgs)
    assert made == [2, 1] and len(pb.groups) == 3
    singles = [gym.make("RFAC-Arm2-v0", **kw) for kw in ({"omega": 4.0}, {"omega": 2.0})]
    ctrls = [policies.make("pd", env) for env in singles]
    obs, _ = vec.reset(seed=3)
    sobs = [env.reset(seed=3 + i)[0] for i, env in zip((0, 2), singles)]
    for k in range(50):
        act, _ = pb.predict(obs, episode_start=np.full(4, k == 0))
        for j, i in enumerate((0, 2)):
            a, _ = ctrls[j].predict(sobs[j], episode_start=np.array([k == 0]))
            np.testing.assert_array_equal(act[i], a)
            sobs[j] = singles[j].step(a)[0]
        obs = vec.step(act)[0]
    assert calls.count((2, 13)) == 50 and calls.count((1, 13)) == 50 and len(calls) == 100

    class Unbatched(Batched):
        def predict(self, obs, state=None, episode_start=None, deterministic=True):
            return np.zeros(2, dtype=np.float32), None

    pb = PolicyBatch(vec, [Shared("u", Unbatched)] * 3 + [("pd", {})])
    with pytest.raises(ValueError, match="must predict a batch"):
        pb.predict(vec.reset(seed=0)[0])
    with pytest.raises(ValueError, match=r"envs \[0, 1\].*broken"):
        PolicyBatch(RFACArm2VectorEnv(num_envs=2), [Shared("x", _broken)] * 2)


def _broken(env):
    raise ValueError("broken agent file")

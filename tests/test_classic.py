"""PD and computed torque: the laws by hand, saturation handling, the oracle's model term."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

import rfac_gym
from policies import make

LAYOUT = rfac_gym.OBSERVATION_LAYOUT


def _obs(q, qd, q_d, qd_d, qdd_d):
    o = np.zeros(13)
    for k, v in (("q", q), ("qd", qd), ("q_d", q_d), ("qd_d", qd_d), ("qdd_d", qdd_d)):
        o[LAYOUT[k]] = v
    return o


def test_pd_law():
    env = gymnasium.make("RFAC-Arm2-v0")
    c = make("pd", env, kp=(100.0, 50.0), kv=(10.0, 4.0))
    o = _obs([0.1, 0.2], [0.3, -0.1], [0.12, 0.15], [0.2, 0.1], [5.0, 5.0])
    a, _ = c.predict(o)
    tau = -np.array([100.0, 50.0]) * [-0.02, 0.05] - np.array([10.0, 4.0]) * [0.1, -0.2]
    np.testing.assert_allclose(c.tau_cmd, tau, rtol=1e-12)
    np.testing.assert_allclose(a, tau / env.unwrapped.tau_max, rtol=1e-6)
    assert np.all(np.isnan(c.phi_hat)) and c.param_estimate() is None
    a, _ = c.predict(_obs([1.0, -1.0], [0, 0], [0, 0], [0, 0], [0, 0]))
    np.testing.assert_array_equal(a, [-1.0, 1.0])  # clipped to the current limits


def test_ctc_law_with_the_true_model():
    env = gymnasium.make("RFAC-Arm2-v0")
    model = env.unwrapped.model
    c = make("ctc", env, model="true")
    q, qd, q_d, qd_d, qdd_d = [0.1, 1.0], [0.3, -0.1], [0.12, 1.05], [0.2, 0.1], [5.0, -3.0]
    c.predict(_obs(q, qd, q_d, qd_d, qdd_d))
    e, de = np.subtract(q, q_d), np.subtract(qd, qd_d)
    a_ref = np.array(qdd_d) - 10 * de - 100 * e
    tau = model.inverse_dynamics(q, qd, a_ref)  # eq. 5
    np.testing.assert_allclose(c.tau_cmd, tau, rtol=1e-12)
    np.testing.assert_allclose(c.phi_hat, tau - a_ref, rtol=1e-12)  # the model predicts qdd = a_ref
    np.testing.assert_allclose(c.reference_model_term(model), c.model_term)
    # saturated: the model predicts the acceleration of the applied torque
    c.predict(_obs([0.1, 1.0], [0.0, 0.0], [1.5, -1.0], [0.0, 0.0], [0.0, 0.0]))
    applied = np.clip(c.tau_cmd, -env.unwrapped.tau_max, env.unwrapped.tau_max)
    assert np.any(applied != c.tau_cmd)
    qdd = model.forward_dynamics([0.1, 1.0], [0.0, 0.0], applied)
    np.testing.assert_allclose(c.phi_hat, applied - qdd, rtol=1e-9)


def test_ctc_nominal_model_is_used_not_the_truth():
    env = gymnasium.make("RFAC-Arm2-v0", arm=rfac_gym.ArmParams(payload=0.3))
    nominal = rfac_gym.ArmParams()
    c = make("ctc", env, model=nominal)
    np.testing.assert_allclose(c.model.coefficients, rfac_gym.ArmModel(nominal).coefficients())
    assert not np.allclose(c.model.coefficients, env.unwrapped.model.coefficients())
    with pytest.raises(ValueError, match="nominal model"):
        make("ctc", env)


def test_sampled_loop_check_when_made():
    import warnings

    from policies.base import StabilityWarning

    env = gymnasium.make("RFAC-Arm2-v0")
    with warnings.catch_warnings():
        warnings.simplefilter("error", StabilityWarning)
        assert make("pd", env).stability_problems == []  # 10 * 0.001 / 0.08 = 0.125
        assert make("ctc", env, model="true").stability_problems == []
    with pytest.warns(StabilityWarning, match=r"Kv dt / lambda_min\(M\) = 2\.500"):
        make("pd", env, kv=200.0)
    with pytest.warns(StabilityWarning, match="Kv dt = 2"):
        make("ctc", env, model="true", kv=2000.0)
    with pytest.raises(ValueError, match="predictably unstable"):
        make("pd", env, kv=200.0, check_stability="raise")
    assert make("pd", env, kv=200.0, inertia_min=1.0).stability_problems == []


# ---------------------------------------------------------------------------------------------------------------
# per-env keyword values
# ---------------------------------------------------------------------------------------------------------------
#: three arms of one lockstep vector env: other speeds, a heavier arm with a weaker motor 1 (another tau_max), noise
ARMS = [
    {"omega": 2.0},
    {"omega": 4.0, "arm": rfac_gym.ArmParams(payload=0.2, i_max1=3.0)},
    {"omega": 3.0, "q_noise_std": 1e-4},
]


def _close(actual, desired, what):
    np.testing.assert_allclose(actual, desired, rtol=1e-12, atol=1e-12, err_msg=what)


def lockstep_matches_single(name, cfgs, kwargs, steps=300, seed=3, single_kwargs=None):
    """``make(name, vec, **kwargs)`` on ``RFACArm2VectorEnv(per_env=cfgs)`` against, for each env ``i``, the controller
    built with env ``i``'s values (``single_kwargs``, default ``kwargs``) on ``gymnasium.make(**cfgs[i])`` reset with
    ``seed + i``: actions, phi_hat, model_term, tau_cmd, param_estimate and reference_model_term equal to 1e-12."""
    from policies.base import per_env_split
    from rfac_gym.lumped import LumpedModel
    from rfac_gym.vector import RFACArm2VectorEnv

    vec = RFACArm2VectorEnv(per_env=cfgs)
    batch = make(name, vec, **kwargs)
    envs = [gymnasium.make("RFAC-Arm2-v0", **cfg) for cfg in cfgs]
    alone = [make(name, e, **kw) for e, kw in zip(envs, per_env_split(single_kwargs or kwargs, len(cfgs)))]
    trues = [e.unwrapped.model for e in envs]
    true_per_env = LumpedModel(np.array([m.coefficients() for m in trues]))
    obs, _ = vec.reset(seed=seed)
    obs_i = [e.reset(seed=seed + i)[0] for i, e in enumerate(envs)]
    for k in range(steps):
        a, _ = batch.predict(obs)
        ref = batch.reference_model_term(true_per_env)
        est = batch.param_estimate()
        for i, (c, e) in enumerate(zip(alone, envs)):
            where = f"{name} env {i} step {k}"
            a_i, _ = c.predict(obs_i[i])
            _close(a[i], a_i, f"action, {where}")
            for attr in ("phi_hat", "model_term", "tau_cmd"):
                _close(getattr(batch, attr)[i], getattr(c, attr), f"{attr}, {where}")
            if ref is not None:
                _close(ref[i], c.reference_model_term(trues[i]), f"reference_model_term, {where}")
            if est is not None:
                for key, value in c.param_estimate().items():
                    _close(est[key][i], value, f"param_estimate[{key}], {where}")
            obs_i[i] = e.step(a_i)[0]
        obs = vec.step(a)[0]
    vec.close()
    return batch


def test_pd_per_env_equals_single_controllers():
    from policies import PerEnv

    kw = {"kp": PerEnv([100.0, (200.0, 80.0), 50.0]), "kv": PerEnv([10.0, 5.0, (20.0, 8.0)])}
    c = lockstep_matches_single("pd", ARMS, {**kw, "inertia_min": PerEnv([0.08, 0.1, 0.05])})
    assert c.per_env_n == 3 and c.kp.shape == (3, 2)
    # one per-env keyword, one tau_max (the same arm everywhere)
    lockstep_matches_single("pd", [{"omega": 2.0}] * 4, {"kv": PerEnv([0.0, 5.0, 10.0, 20.0])}, steps=100)
    # the comparison can fail: env values swapped
    swapped = {k: PerEnv(v[::-1]) for k, v in kw.items()}
    with pytest.raises(AssertionError):
        lockstep_matches_single("pd", ARMS, swapped, steps=20, single_kwargs=kw)


def test_ctc_per_env_equals_single_controllers():
    from policies import PerEnv
    from policies.bench import nominal_arm

    kw = {
        "model": PerEnv(["true", rfac_gym.ArmParams(payload=0.3), nominal_arm()]),
        "kp": PerEnv([100.0, 400.0, (50.0, 80.0)]),
        "kv": PerEnv([10.0, 20.0, 15.0]),
        "m_min": PerEnv([1e-3, 1e-2, 1e-3]),
    }
    c = lockstep_matches_single("ctc", ARMS, kw)
    assert c.model.per_env and c.model.coefficients.shape == (3, 12)
    # the oracle's reference curve with one ArmModel for every env, as before
    one = gymnasium.make("RFAC-Arm2-v0").unwrapped.model
    np.testing.assert_allclose(c.reference_model_term(one)[1], one.lumped.torque(*(x[1] for x in c._last)))
    with pytest.raises(ValueError, match="2 coefficient sets for a batch of 3"):
        c.reference_model_term(rfac_gym.lumped.LumpedModel(np.stack([one.coefficients()] * 2)))
    # one nominal model, per-env gains only
    lockstep_matches_single("ctc", ARMS, {"model": rfac_gym.ArmParams(), "kv": PerEnv([5.0, 10.0, 30.0])}, steps=100)


def test_per_env_structural_keyword_and_lengths_are_refused():
    from policies import PerEnv
    from policies.classic import CTC, PD

    env = gymnasium.make("RFAC-Arm2-v0")
    for name, cls, kw in (("pd", PD, {}), ("ctc", CTC, {"model": "true"})):
        for build in (make, lambda n, e, c=cls, **k: c(e, **k)):  # through make and the class itself
            with pytest.raises(ValueError, match="'check_stability' cannot take per-env values"):
                build(name, env, **kw, check_stability=PerEnv(["warn", "off"]))
        with pytest.raises(ValueError, match="lengths"):
            make(name, env, **kw, kp=PerEnv([1.0, 2.0]), kv=PerEnv([1.0, 2.0, 3.0]))
    from rfac_gym.vector import RFACArm2VectorEnv

    with pytest.raises(ValueError, match="num_envs = 3"):
        make("pd", RFACArm2VectorEnv(per_env=ARMS), kp=PerEnv([1.0, 2.0]))
    with pytest.raises(ValueError, match="kp must be > 0"):
        make("pd", env, kp=PerEnv([1.0, -2.0]))


def test_per_env_batch_size_is_fixed():
    from policies import PerEnv

    env = gymnasium.make("RFAC-Arm2-v0")
    obs, _ = env.reset(seed=0)
    for name, kw in (("pd", {"kp": PerEnv([1.0, 2.0, 3.0])}), ("ctc", {"model": "true", "kv": PerEnv([1.0, 2, 3])})):
        c = make(name, env, **kw)
        c.predict(np.stack([obs] * 3))
        for bad in (obs, np.stack([obs] * 4)):
            with pytest.raises(ValueError, match="per-env keyword values for 3 envs"):
                c.predict(bad)


def test_sampled_loop_check_per_env():
    import warnings

    from policies import PerEnv
    from policies.base import StabilityWarning

    env = gymnasium.make("RFAC-Arm2-v0")
    with pytest.warns(StabilityWarning, match=r"env 1: Kv = \[200\.0, 200\.0\].*2\.500"):
        c = make("pd", env, kv=PerEnv([10.0, 200.0, 10.0]))
    assert len(c.stability_problems) == 1 and c.stability_problems[0].startswith("env 1: ")
    with warnings.catch_warnings():  # each env's own inertia bound makes the gain stable
        warnings.simplefilter("error", StabilityWarning)
        assert make("pd", env, kv=200.0, inertia_min=PerEnv([1.0, 2.0])).stability_problems == []
    with pytest.raises(ValueError, match="env 2: Kv"):
        make("pd", env, kv=PerEnv([10.0, 10.0, 300.0]), check_stability="raise")
    with pytest.warns(StabilityWarning, match="env 0: Kv = .*Kv dt = 2"):
        c = make("ctc", env, model="true", kv=PerEnv([2000.0, 10.0]))
    assert [p[:7] for p in c.stability_problems] == ["env 0: "]

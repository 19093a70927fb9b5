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

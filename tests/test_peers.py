"""Time-delay control and linear ADRC: hand steps, observer poles, the M_bar design."""

from __future__ import annotations

import math

import gymnasium
import numpy as np

import rfac_gym
from policies import make
from policies.base import NominalModel
from policies.peers import DEFAULT_M_BAR, design_m_bar, eso_gain

LAYOUT = rfac_gym.OBSERVATION_LAYOUT


def _obs(q, qd, q_d=(0.0, 0.0), qd_d=(0.0, 0.0), qdd_d=(0.0, 0.0)):
    o = np.zeros(13)
    for k, v in (("q", q), ("qd", qd), ("q_d", q_d), ("qd_d", qd_d), ("qdd_d", qdd_d)):
        o[LAYOUT[k]] = v
    return o


def test_tdc_hand_steps():
    """h_hat_k = tau_{k-1} - M_bar (qd_k - qd_{k-1}) / dt; tau_k = M_bar a_ref + h_hat_k."""
    env = gymnasium.make("RFAC-Arm2-v0")
    c = make("tdc", env, m_bar=(0.1, 0.05))
    c.predict(_obs([0.01, -0.02], [0.1, 0.2], qdd_d=[3.0, 1.0]))
    a_ref = np.array([3.0, 1.0]) - 10 * np.array([0.1, 0.2]) - 100 * np.array([0.01, -0.02])
    np.testing.assert_allclose(c.tau_cmd, [0.1, 0.05] * a_ref)  # h_hat = 0 at the start
    tau0 = c.tau_cmd
    c.predict(_obs([0.0105, -0.0195], [0.11, 0.19], qdd_d=[3.0, 1.0]))
    h = tau0 - np.array([0.1, 0.05]) * (np.array([0.11, 0.19]) - [0.1, 0.2]) / 0.001
    a_ref = np.array([3.0, 1.0]) - 10 * np.array([0.11, 0.19]) - 100 * np.array([0.0105, -0.0195])
    np.testing.assert_allclose(c.model_term, h, rtol=1e-12)
    np.testing.assert_allclose(c.tau_cmd, [0.1, 0.05] * a_ref + h, rtol=1e-12)


def test_tdc_default_m_bar_satisfies_the_stability_condition():
    """0 < eig(M^-1 M_bar) < 2 over the circle (measured [0.15, 0.97])."""
    model = rfac_gym.ArmModel()
    traj = rfac_gym.CircleTrajectory(model)
    M = model.mass_matrix(traj(np.linspace(0, traj.period, 60))[0])
    ev = np.linalg.eigvals(np.linalg.solve(M, np.diag(DEFAULT_M_BAR)[None])).real
    assert ev.min() > 0.1 and ev.max() < 1.0
    mb = design_m_bar(NominalModel.from_arm_model(model))
    ev = np.linalg.eigvals(np.linalg.solve(M, np.diag(mb)[None])).real
    assert ev.max() < 1.0 + 1e-9 and ev.min() > 0
    c = make("tdc", gymnasium.make("RFAC-Arm2-v0"), model=rfac_gym.ArmParams())
    np.testing.assert_allclose(c.m_bar, mb)


def test_eso_poles():
    for wo in (100.0, 1000.0):
        Phi, L = eso_gain(0.001, wo)
        E = (np.eye(3) - np.outer(L, [1.0, 0.0, 0.0])) @ Phi
        np.testing.assert_allclose(np.poly(E), np.poly([math.exp(-wo * 0.001)] * 3), atol=1e-10)


def test_adrc_observer_estimates_a_constant_disturbance():
    """Per joint qdd = b0 u + f with the controller's own b0 and a constant f: z3 -> f, and the law cancels it."""
    env = gymnasium.make("RFAC-Arm2-v0")
    c = make("adrc", env, omega_o=300.0)
    b0, dt = c.b0, c.dt
    f = np.array([5.0, -8.0])
    q, qd = np.zeros(2), np.zeros(2)
    for _ in range(600):
        c.predict(_obs(q, qd))
        u = np.clip(c.tau_cmd, -c.tau_max, c.tau_max)
        acc = b0 * u + f
        q, qd = q + dt * qd + 0.5 * dt * dt * acc, qd + dt * acc
    np.testing.assert_allclose(-c.model_term * b0, f, rtol=1e-3)  # model_term = -z3 / b0
    assert np.abs(q).max() < 1e-3


def test_tdc_stability_check_when_made():
    """0 < eig(M^-1 M_bar) < 2: with the nominal model over every elbow angle, else max(M_bar) / inertia_min."""
    import warnings

    import pytest

    from policies.base import StabilityWarning

    env = gymnasium.make("RFAC-Arm2-v0")
    with warnings.catch_warnings():
        warnings.simplefilter("error", StabilityWarning)
        assert make("tdc", env).stability_problems == []  # 0.12 / 0.08 = 1.5
        assert make("tdc", env, model="true").stability_problems == []  # designed: 1.0
        make("adrc", env)  # not checked (no simple bound)
    with pytest.warns(StabilityWarning, match=r"M\^-1 M_bar = 2\.500.*0 < eig\(M\^-1 M_bar\) < 2"):
        make("tdc", env, m_bar=(0.2, 0.05))
    with pytest.warns(StabilityWarning, match="nominal model's inertia"):
        make("tdc", env, model="true", m_bar=(1.0, 1.0))
    with pytest.raises(ValueError, match="predictably unstable"):
        make("tdc", env, m_bar=(0.2, 0.05), check_stability="raise")

"""Lyapunov-based adaptive laws: regressors, hand-computed update steps, guards, FAT basis, sampling limit."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

import rfac_gym
from policies import PerEnv, make
from policies.base import StabilityWarning, guarded_inverse, per_env_split
from policies.bench import nominal_arm
from policies.lyapunov import FAT, PAPER_P1, RegressorAdaptive, SlotineLi
from rfac_gym.lumped import LumpedModel
from rfac_gym.lumped import packed_regressor as regressor_features
from rfac_gym.model import ArmParams
from rfac_gym.vector import RFACArm2VectorEnv

LAYOUT = rfac_gym.OBSERVATION_LAYOUT
MODEL = rfac_gym.ArmModel()
P_TRUE = MODEL.coefficients()


def _env(**kw):
    return gymnasium.make("RFAC-Arm2-v0", **kw)


def _obs(q, qd, q_d, qd_d, qdd_d, t=0.0):
    o = np.zeros(13)
    for k, v in (("q", q), ("qd", qd), ("q_d", q_d), ("qd_d", qd_d), ("qdd_d", qdd_d)):
        o[LAYOUT[k]] = v
    o[LAYOUT["t"]] = t
    return o


def _unpack(F):
    """Packed features (n, 12) -> regressor (n, 2, 12)."""
    Y = np.zeros(F.shape[:1] + (2, 12))
    Y[:, 0, :7] = F[:, :7]
    Y[:, 1, 7:] = F[:, 7:]
    return Y


def _christoffel(q, qd, eps=1e-6):
    """C(q, qd) from the Christoffel symbols of MODEL's inertia matrix (finite differences)."""
    dM = np.zeros((2, 2, 2))  # dM[i, j, k] = d M_ij / d q_k
    for k in range(2):
        dq = np.zeros(2)
        dq[k] = eps
        dM[:, :, k] = (MODEL.mass_matrix(q + dq) - MODEL.mass_matrix(q - dq)) / (2 * eps)
    C = np.zeros((2, 2))
    for i in range(2):
        for j in range(2):
            C[i, j] = sum(0.5 * (dM[i, j, k] + dM[i, k, j] - dM[j, k, i]) * qd[k] for k in range(2))
    return C, np.einsum("ijk,k->ij", dM, qd)


def test_regressor_features_match_the_model_regressor():
    rng = np.random.default_rng(0)
    q, qd, qdd = (rng.normal(size=(9, 2)) for _ in range(3))
    F = regressor_features(np.cos(q[:, 1]), np.sin(q[:, 1]), qd, qd, qdd)
    np.testing.assert_allclose(_unpack(F), MODEL.regressor(q, qd, qdd), atol=1e-14)


def test_slotine_li_regressor_is_the_christoffel_form():
    rng = np.random.default_rng(1)
    for _ in range(5):
        q, qd, v, vd = (rng.normal(size=2) for _ in range(4))
        C, Mdot = _christoffel(q, qd)
        F = regressor_features(np.cos(q[None, 1]), np.sin(q[None, 1]), qd[None], v[None], vd[None])
        expected = MODEL.mass_matrix(q) @ vd + C @ v + MODEL.viscous(v)
        np.testing.assert_allclose(_unpack(F)[0] @ P_TRUE, expected, atol=1e-8)
        S = Mdot - 2 * C
        np.testing.assert_allclose(S, -S.T, atol=1e-8)  # the property the Slotine-Li proof needs


def test_guarded_inverse():
    a, b, d = np.array([0.5]), np.array([0.2]), np.array([0.3])
    i11, i12, i22 = guarded_inverse(a, b, b, d, 0.01)
    np.testing.assert_allclose([[i11[0], i12[0]], [i12[0], i22[0]]], np.linalg.inv([[0.5, 0.2], [0.2, 0.3]]))
    z = np.zeros(1)
    i11, i12, i22 = guarded_inverse(z, z, z, z, 0.02)  # singular estimate -> (m_min I)^-1
    np.testing.assert_allclose([i11[0], i12[0], i22[0]], [50.0, 0.0, 50.0])
    i11, i12, i22 = guarded_inverse(np.array([1.0]), np.array([3.0]), np.array([1.0]), np.array([1.0]), 0.1)
    S = np.array([[1.0, 2.0], [2.0, 1.0]]) + (0.1 - (-1.0)) * np.eye(2)  # symmetrised, indefinite -> lambda_min 0.1
    np.testing.assert_allclose([[i11[0], i12[0]], [i12[0], i22[0]]], np.linalg.inv(S))


def test_regressor_update_hand_step():
    """Eq. 13, one step: p_hat+ = p_hat - dt P2^-1 Y(q, qd, qdd)^T M_hat^-1 B^T P1 x (independent computation)."""
    env = _env()
    c = make("regressor", env, model="true", p2=2.0)
    q_d, qd_d, qdd_d = np.array([0.1, 1.2]), np.array([0.5, -0.4]), np.array([2.0, -3.0])
    q0, qd0 = q_d + [0.002, -0.001], qd_d + [0.01, 0.02]
    c.predict(_obs(q0, qd0, q_d, qd_d, qdd_d))
    np.testing.assert_allclose(c.param_estimate()["m11"], P_TRUE[0])  # first step: no acceleration yet, no update
    qd1 = qd0 + [0.003, -0.002]
    q1 = q0 + 0.001 * qd0
    c.predict(_obs(q1, qd1, q_d, qd_d, qdd_d, t=0.001))
    qdd = (qd1 - qd0) / 0.001
    x = np.concatenate([q1 - q_d, qd1 - qd_d])
    w = np.linalg.solve(MODEL.mass_matrix(q1), PAPER_P1[2:4] @ x)
    expected = P_TRUE - 0.001 / 2.0 * MODEL.regressor(q1, qd1, qdd).T @ w
    got = np.array([c.param_estimate()[k] for k in rfac_gym.COEFFICIENTS])
    np.testing.assert_allclose(got, expected, rtol=1e-10, atol=1e-14)
    assert np.abs(c.tau_cmd).max() < 7.5  # unsaturated
    # torque = Y(q, qd, a_ref) p_hat (eq. 6) with the p_hat before this update
    a_ref = qdd_d - 10 * (qd1 - qd_d) - 100 * (q1 - q_d)
    np.testing.assert_allclose(c.tau_cmd, MODEL.inverse_dynamics(q1, qd1, a_ref), rtol=1e-10)


def test_slotine_li_update_hand_step_and_conditional_integration():
    env = _env()
    c = make("slotine-li", env, model="true")
    q_d, qd_d, qdd_d = np.array([0.1, 1.2]), np.array([0.5, -0.4]), np.array([2.0, -3.0])
    q, qd = q_d + [0.002, -0.001], qd_d + [0.01, 0.02]
    c.predict(_obs(q, qd, q_d, qd_d, qdd_d))
    e, de = q - q_d, qd - qd_d
    s = de + 10 * e
    v, vd = qd_d - 10 * e, qdd_d - 10 * de
    Y = _unpack(regressor_features(np.cos(q[None, 1]), np.sin(q[None, 1]), qd[None], v[None], vd[None]))[0]
    np.testing.assert_allclose(c.tau_cmd, Y @ P_TRUE - np.array([200.0, 150.0]) * s, rtol=1e-12)
    np.testing.assert_allclose(c.model_term, Y @ P_TRUE, rtol=1e-12)
    got = np.array([c.param_estimate()[k] for k in rfac_gym.COEFFICIENTS])
    np.testing.assert_allclose(got, P_TRUE - 0.001 * Y.T @ s, rtol=1e-12, atol=1e-15)  # eq. 16, P2 = I
    np.testing.assert_allclose(c.reference_model_term(MODEL), c.model_term)
    # saturated step: conditional integration leaves p_hat unchanged
    before = got
    c.predict(_obs(q + 0.5, qd, q_d, qd_d, qdd_d))
    assert np.any(np.abs(c.tau_cmd) > c.tau_max)
    np.testing.assert_array_equal([c.param_estimate()[k] for k in rfac_gym.COEFFICIENTS], before)


def test_regressor_cannot_start_without_a_model():
    with pytest.raises(ValueError, match="nominal model"):
        make("regressor", _env())


def test_paper_slotine_li_gains_exceed_the_sampling_limit_on_this_arm():
    """Largest eigenvalue of M^-1 K_D dt over the circle: 2.06 for the paper's K_D (zero-order-hold limit ~2; the
    closed-loop consequence is checked in test_policies), 1.03 for K_D = (100, 75)."""
    traj = rfac_gym.CircleTrajectory(MODEL)
    q = traj(np.linspace(0, traj.period, 50))[0]
    M = MODEL.mass_matrix(q)

    def ratio(kd):
        return max(np.linalg.eigvals(np.linalg.solve(Mi, np.diag(kd))).real.max() for Mi in M) * 0.001

    assert 2.0 < ratio((200.0, 150.0)) < 2.2
    assert ratio((100.0, 75.0)) < 1.1


def test_fat_basis_and_hand_steps():
    env = _env()
    c = make("fat", env, harmonics=2, gamma_m=3.0, gamma_f=4.0, gamma_n=5.0)
    assert c.n_basis == 5 and np.isclose(c.basis_period, env.unwrapped.period)
    t = np.array([0.3])
    w = 2 * np.pi / env.unwrapped.period
    np.testing.assert_allclose(
        c.basis(t)[0], [1, np.cos(w * 0.3), np.sin(w * 0.3), np.cos(2 * w * 0.3), np.sin(2 * w * 0.3)]
    )
    q_d, qd_d, qdd_d = np.array([0.1, 1.2]), np.array([0.5, -0.4]), np.array([2.0, -3.0])
    q, qd = q_d + [0.002, -0.001], qd_d + [0.01, 0.02]
    c.predict(_obs(q, qd, q_d, qd_d, qdd_d, t=0.3))
    e, de = q - q_d, qd - qd_d
    s = de + 10 * e
    v, vd = qd_d - 10 * e, qdd_d - 10 * de
    np.testing.assert_allclose(c.tau_cmd, -np.array([100.0, 75.0]) * s)  # W = 0 at the start
    z = c.basis(t)[0]
    W = c.param_estimate()
    # eq. 17 element-wise: w_Mij' = -gamma_m z s_i vd_j, w_Fi' = -gamma_f z s_i v_i, w_Ni' = -gamma_n z s_i
    np.testing.assert_allclose(W["W_M"], -0.001 * 3.0 * np.einsum("i,j,b->ijb", s, vd, z), rtol=1e-12)
    np.testing.assert_allclose(W["W_F"], -0.001 * 4.0 * np.einsum("i,b->ib", s * v, z), rtol=1e-12)
    np.testing.assert_allclose(W["W_N"], -0.001 * 5.0 * np.einsum("i,b->ib", s, z), rtol=1e-12)
    # Kai et al. (eq. 18): W' = -gamma Z x^T P B with A^T P + P A = -I
    k = make("fat", env, variant="kai", harmonics=1, gamma=7.0)
    k.predict(_obs(q, qd, q_d, qd_d, qdd_d, t=0.3))
    A = np.block([[np.zeros((2, 2)), np.eye(2)], [-100 * np.eye(2), -10 * np.eye(2)]])
    np.testing.assert_allclose(A.T @ k.P + k.P @ A, -np.eye(4), atol=1e-12)
    x = np.concatenate([e, de])
    np.testing.assert_allclose(k.param_estimate()["W"], -0.001 * 7.0 * np.outer(x @ k.P[:, 2:4], k.basis(t)[0]))
    np.testing.assert_allclose(k.tau_cmd, qdd_d - 10 * de - 100 * e)


def test_fat_needs_a_period():
    with pytest.raises(ValueError, match="period"):
        make("fat", _env(trajectory=lambda t: (np.zeros(2), np.zeros(2), np.zeros(2))))
    c = make("fat", _env(trajectory=lambda t: (np.zeros(2), np.zeros(2), np.zeros(2))), period=2.0)
    assert c.basis_period == 2.0


# ---------------------------------------------------------------------------------------------------------------
# robustness: leakage while saturated, projection, recovery after a saturating transient, stability checks
# ---------------------------------------------------------------------------------------------------------------
def _params(c):
    return np.array([c.param_estimate()[k] for k in rfac_gym.COEFFICIENTS])


def test_parametric_leakage_while_saturated_and_box_projection_hand_steps():
    """Saturated step: no gradient, p_hat -= (1 - exp(-leakage dt)) (p_hat - p_0); every step: clip to p_0 +- p_radius."""
    env = _env()
    q_d, qd_d, qdd_d = np.array([0.1, 1.2]), np.array([0.5, -0.4]), np.array([2.0, -3.0])
    q, qd = q_d + [0.002, -0.001], qd_d + [0.01, 0.02]
    c = make("slotine-li", env, model="true", leakage=5.0, check_stability="off")
    c.predict(_obs(q, qd, q_d, qd_d, qdd_d))
    p1 = _params(c)
    assert not np.allclose(p1, P_TRUE)  # an unsaturated gradient step (checked by hand above)
    c.predict(_obs(q + 0.5, qd, q_d, qd_d, qdd_d))
    assert np.any(np.abs(c.tau_cmd) > c.tau_max)
    np.testing.assert_allclose(_params(c), p1 - (1 - np.exp(-5.0 * 0.001)) * (p1 - P_TRUE), rtol=1e-12, atol=1e-15)
    # projection onto the box p_0 +- p_radius (coordinate-wise clipping)
    r = 1e-5
    c = make("slotine-li", env, model="true", p_radius=r, check_stability="off")
    c.predict(_obs(q, qd, q_d, qd_d, qdd_d))
    e, de = q - q_d, qd - qd_d
    s = de + 10 * e
    Y = _unpack(
        regressor_features(
            np.cos(q[None, 1]), np.sin(q[None, 1]), qd[None], (qd_d - 10 * e)[None], (qdd_d - 10 * de)[None]
        )
    )[0]
    free = P_TRUE - 0.001 * Y.T @ s
    assert np.abs(free - P_TRUE).max() > r  # the box acts
    np.testing.assert_allclose(_params(c), np.clip(free, P_TRUE - r, P_TRUE + r), rtol=1e-12, atol=1e-15)
    with pytest.raises(ValueError, match="p_radius"):
        make("slotine-li", env, p_radius=0.0)
    with pytest.raises(ValueError, match="leakage"):
        make("regressor", env, model="true", leakage=-1.0)


def test_fat_leakage_while_saturated_and_ball_projection():
    """FAT: a saturated step skips the gradient and scales the weights by exp(-leakage dt); every row of weights is
    projected onto the ball ||w|| <= bound / sqrt(1 + H), which bounds |W^T z(t)| by the bound."""
    env = _env()
    q_d, qd_d, qdd_d = np.array([0.1, 1.2]), np.array([0.5, -0.4]), np.array([2.0, -3.0])
    q, qd = q_d + [0.002, -0.001], qd_d + [0.01, 0.02]
    c = make("fat", env, harmonics=2, leakage=4.0)
    c.predict(_obs(q, qd, q_d, qd_d, qdd_d, t=0.3))
    W1 = c._W.copy()
    assert np.abs(W1).max() > 0
    c.predict(_obs(q + 0.5, qd, q_d, qd_d, qdd_d, t=0.301))
    assert np.any(np.abs(c.tau_cmd) > c.tau_max)
    np.testing.assert_allclose(c._W, W1 * np.exp(-4.0 * 0.001), rtol=1e-12)
    # a tight ball: the rows stay on it, and the function bound holds at every time
    c = make("fat", env, harmonics=2, m_max=1e-6, f_max=1e-6, n_max=1e-6, leakage=0.0)
    rng = np.random.default_rng(0)
    for k in range(50):
        c.predict(_obs(q + rng.normal(0, 0.01, 2), qd + rng.normal(0, 0.1, 2), q_d, qd_d, qdd_d, t=0.001 * k))
    norms = np.linalg.norm(c._W[0], axis=1)
    np.testing.assert_allclose(norms, 1e-6 / np.sqrt(3), rtol=1e-9)
    t = np.linspace(0, c.basis_period, 200)
    assert np.abs(c._W[0] @ c.basis(t).T).max() <= 1e-6 * (1 + 1e-9)
    np.testing.assert_allclose(c.weight_radius, [1e-6 / np.sqrt(3)] * 8)
    k = make("fat", env, variant="kai", harmonics=1)
    np.testing.assert_allclose(k.weight_radius, 10 * env.unwrapped.tau_max / np.sqrt(2))


def _handover(name, t_fast=5.0, t_paper=6.0, **kw):
    """Drive the controller on the fast circle (omega = 8 rad/s: the motors cannot follow it, the current saturates
    almost all the time), then hand the same controller state over to the paper's circle and run it there."""
    fast = _env(omega=8.0, duration=t_fast)
    c = make(name, fast, **kw)
    obs, _ = fast.reset(seed=0)
    model_peak = 0.0
    for _ in range(fast.unwrapped.n_steps):
        a, _ = c.predict(obs)
        obs, *_ = fast.step(a)
        model_peak = max(model_peak, float(np.abs(c.model_term).max()))
    paper = _env(duration=t_paper)
    obs, _ = paper.reset(seed=0)
    ee, sat = [], []
    for _ in range(paper.unwrapped.n_steps):
        a, _ = c.predict(obs)  # no episode_start: the state wound up on the fast circle is kept
        obs, _, _, _, info = paper.step(a)
        ee.append(info["ee_error"])
        sat.append(info["saturated"].any())
    return c, model_peak, np.array(ee), np.array(sat)


def test_fat_stays_bounded_and_recovers_after_winding_up():
    """Measured before the fix (no leakage, no projection): after 5 s on the fast circle the model term had reached
    4.7e3 N m, and 4-6 s after the hand-over to the paper's circle the error was still 0.51 mm RMS with the current
    saturating 3.7 % of the time. Now the projection caps it (370 N m: |M_hat| <= m_max = 2 kg m^2 times the reference
    acceleration) and the arm tracks as well as a fresh controller (0.077 mm; fresh 0.116 mm)."""
    c, model_peak, ee, sat = _handover("fat")
    assert model_peak < 600.0
    assert np.all(np.linalg.norm(c._W[0], axis=1) <= c.weight_radius * (1 + 1e-9))
    late = slice(-2000, None)
    assert 1e3 * np.sqrt(np.mean(ee[late] ** 2)) < 0.25
    assert not sat[late].any()


def test_regressor_recovers_after_the_fast_circle():
    """Measured before the fix (conditional integration only): the estimates drift during the few unsaturated steps
    of the fast circle, and 4-6 s after the hand-over the error is 5.71 mm RMS (a fresh controller: 4.59 mm). With the
    leakage while saturated they stay near the nominal model (max |p_hat - p_0| 0.001) and the error is 4.57 mm."""
    c, _, ee, sat = _handover("regressor", model=nominal_arm())
    assert np.abs(_params(c) - c._p0).max() <= 1.0  # inside the projection box
    late = slice(-2000, None)
    assert 1e3 * np.sqrt(np.mean(ee[late] ** 2)) < 5.1
    assert not sat[late].any()


def test_sampled_loop_checks_of_slotine_li_fat_and_regressor():
    env = _env()
    with pytest.warns(StabilityWarning, match=r"M\^-1 K_D dt \+ Lambda dt = 2\.07.*needs < 2"):
        c = make("slotine-li", env, model="true")  # the paper's K_D on the true inertia (docs/controllers.md: 2.07)
    assert len(c.stability_problems) == 1
    with pytest.warns(StabilityWarning, match=r"inertia_min I = 0\.08 kg m\^2 \(no nominal model\).*2\.510"):
        make("slotine-li", env)
    with pytest.raises(ValueError, match="predictably unstable"):
        make("slotine-li", env, model="true", check_stability="raise")
    with pytest.raises(ValueError, match="check_stability"):
        make("slotine-li", env, check_stability="maybe")
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", StabilityWarning)
        assert make("slotine-li", env, model="true", check_stability="off").stability_problems == []
        assert make("slotine-li", env, kd=(100.0, 75.0)).stability_problems == []
        assert make("slotine-li", env, inertia_min=0.2).stability_problems == []  # a heavier arm
        make("fat", env)
        make("fat", env, variant="kai")
        make("regressor", env, model="true")
    with pytest.warns(StabilityWarning, match="K_D"):
        make("fat", env, kd=(200.0, 150.0))
    with pytest.warns(StabilityWarning, match="Kv dt"):
        make("regressor", env, model="true", kv=2500.0)


def test_fat_rejects_basis_frequencies_above_nyquist():
    env = _env()
    with pytest.raises(ValueError, match="Nyquist"):
        make("fat", env, harmonics=1000)  # 1000 / 1.571 s = 637 Hz > 500 Hz
    with pytest.raises(ValueError, match="Nyquist"):
        make("regressor", env, model="true", accel_cutoff=500.0)


# ---------------------------------------------------------------------------------------------------------------
# per-env keyword values: one controller for N configurations (policies.PerEnv)
# ---------------------------------------------------------------------------------------------------------------
#: three arms: the paper's speed, a fast circle the motors cannot follow (saturation: conditional integration, leakage),
#: a slow circle on an arm with a stronger joint-1 motor (tau_max differs per env)
VEC_CFGS = [
    {"omega": 4.0, "duration": 0.5},
    {"omega": 8.0, "duration": 0.5},
    {"omega": 3.0, "duration": 0.5, "arm": {"i_max1": 2.5}},
]
_MODELS = PerEnv(["true", nominal_arm(), ArmParams(m2=0.5)])
#: (law, keywords): every per-env keyword distinct per env; each one changes the outputs of at least one env within
#: the 300 steps (checked by rotating one keyword's values at a time), except ``inertia_min`` (construction-time only)
PER_ENV_CASES = [
    (
        "regressor",
        dict(
            model=_MODELS,
            kp=PerEnv([100.0, (150.0, 80.0), 60.0]),
            kv=PerEnv([10.0, 12.0, (8.0, 14.0)]),
            p1=PerEnv(["paper", "lyapunov", np.diag([1.0, 1.0, 0.02, 0.02])]),
            p2=PerEnv([100.0, 50.0, 200.0]),
            m_min=PerEnv([0.02, 0.3, 0.1]),
            p_radius=PerEnv([1.0, 0.5, 1e-3]),
            leakage=PerEnv([1.0, 5.0, 0.0]),
        ),
    ),
    (
        "slotine-li",
        dict(
            model=_MODELS,
            lam=PerEnv([10.0, (8.0, 12.0), 5.0]),
            kd=PerEnv([(100.0, 75.0), (80.0, 60.0), 50.0]),
            p2=PerEnv([1.0, 0.5, 2.0]),
            m_min=PerEnv([0.02, 0.3, 0.1]),
            p_radius=PerEnv([1.0, 0.5, 1e-3]),
            leakage=PerEnv([0.0, 5.0, 1.0]),
            inertia_min=PerEnv([0.08, 0.1, 0.05]),
        ),
    ),
    (
        "fat",
        dict(
            lam=PerEnv([10.0, (8.0, 12.0), 5.0]),
            kd=PerEnv([(100.0, 75.0), (80.0, 60.0), 50.0]),
            gamma_m=PerEnv([5.0, 2.0, 8.0]),
            gamma_f=PerEnv([5.0, 1.0, 3.0]),
            gamma_n=PerEnv([100.0, 50.0, 150.0]),
            m_min=PerEnv([0.02, 0.3, 0.1]),
            m_max=PerEnv([2.0, 1e-3, 0.05]),
            f_max=PerEnv([1.0, 0.5, 1e-3]),
            n_max=PerEnv([None, 3.0, (5.0, 1e-3)]),  # None: that env's own tau_max
            leakage=PerEnv([1.0, 5.0, 0.0]),
            inertia_min=PerEnv([0.08, 0.1, 0.05]),
        ),
    ),
    (
        "fat",
        dict(
            variant="kai",
            harmonics=3,
            kp=PerEnv([100.0, (150.0, 80.0), 60.0]),
            kv=PerEnv([10.0, 12.0, (8.0, 14.0)]),
            gamma=PerEnv([200.0, 50.0, 400.0]),
            psi_max=PerEnv([None, 1.0, (5.0, 0.5)]),
            leakage=PerEnv([1.0, 5.0, 0.0]),
        ),
    ),
]


def _outputs(c, model):
    est = c.param_estimate()
    return {
        "phi_hat": c.phi_hat,
        "model_term": c.model_term,
        "tau_cmd": c.tau_cmd,
        "reference_model_term": c.reference_model_term(model),
        **{f"param_estimate[{k}]": v for k, v in est.items()},
    }


def _lockstep_equals_single(name, kw, cfgs, steps, seed=3):
    """Run one controller on the vector env of ``cfgs`` and, for every env k, the controller built with the k-th values
    alone on the single env reset with seed + k; every output agrees to 1e-12 at every step."""
    vec = RFACArm2VectorEnv(per_env=cfgs)
    c = make(name, vec, **kw)
    truth = LumpedModel(np.array([m.coefficients() for m in vec.get_attr("model")]))  # one true arm per env
    obs, _ = vec.reset(seed=seed)
    rec = []
    for _ in range(steps):
        a, _ = c.predict(obs)
        rec.append((a, _outputs(c, truth)))
        obs, *_ = vec.step(a)
    saturated = []
    for k, (cfg, kw_k) in enumerate(zip(cfgs, per_env_split(kw, len(cfgs)))):
        env = _env(**cfg)
        ck = make(name, env, **kw_k)
        o, _ = env.reset(seed=seed + k)
        sat = 0
        for step, (a_vec, out_vec) in enumerate(rec):
            a, _ = ck.predict(o)
            np.testing.assert_allclose(a_vec[k], a, rtol=1e-12, atol=1e-12, err_msg=f"env {k} step {step} action")
            for key, want in _outputs(ck, env.unwrapped.model).items():
                got = out_vec[key]
                if want is None:
                    assert got is None, key
                    continue
                np.testing.assert_allclose(got[k], want, rtol=1e-12, atol=1e-12, err_msg=f"env {k} step {step} {key}")
            o, _, _, _, info = env.step(a)
            sat += bool(info["saturated"].any())
        saturated.append(sat)
    return c, saturated


@pytest.mark.parametrize("name, kw", PER_ENV_CASES, ids=["regressor", "slotine-li", "fat-huang", "fat-kai"])
def test_per_env_values_equal_separate_single_controllers(name, kw):
    c, saturated = _lockstep_equals_single(name, kw, VEC_CFGS, steps=300)
    assert c.per_env_n == 3
    # every env adapts in some steps; the fast circle saturates (conditional integration, leakage)
    assert saturated[1] > 0 and max(saturated) < 300


def test_fat_default_period_and_bounds_follow_each_env():
    """Without per-env values FAT still takes each env's own trajectory period (the omegas differ) and torque limit
    (n_max, psi_max default to it), so env k behaves as FAT alone on env k; the batch size is then fixed."""
    c, _ = _lockstep_equals_single("fat", {}, VEC_CFGS, steps=300)
    np.testing.assert_allclose(np.ravel(c.basis_period), [2 * np.pi / cfg["omega"] for cfg in VEC_CFGS], rtol=1e-12)
    assert c.per_env_n == 3
    np.testing.assert_allclose(c.weight_radius[:, 6:8], c.tau_max / np.sqrt(6.0))
    with pytest.raises(ValueError, match="3 envs"):
        c.predict(np.zeros((2, 13)))
    same = RFACArm2VectorEnv(per_env=[{"omega": 4.0}, {"omega": 4.0}])
    assert make("fat", same).per_env_n is None  # one period: no constraint


@pytest.mark.parametrize(
    "cls, kw",
    [
        (RegressorAdaptive, {"model": "true", "accel_cutoff": PerEnv([None, 50.0])}),
        (RegressorAdaptive, {"model": "true", "check_stability": PerEnv(["warn", "off"])}),
        (SlotineLi, {"check_stability": PerEnv(["warn", "off"])}),
        (FAT, {"variant": PerEnv(["huang", "kai"])}),
        (FAT, {"harmonics": PerEnv([2, 3])}),
    ],
)
def test_per_env_value_of_a_structural_keyword_raises(cls, kw):
    (key,) = (k for k, v in kw.items() if isinstance(v, PerEnv))
    with pytest.raises(ValueError, match=f"keyword '{key}' cannot take per-env values"):
        cls(_env(), **kw)
    with pytest.raises(ValueError, match=f"'{key}'"):
        make(cls.name, _env(), **kw)


def test_per_env_lengths_must_agree():
    with pytest.raises(ValueError, match="lengths"):
        make("slotine-li", _env(), lam=PerEnv([10.0, 5.0]), kd=PerEnv([50.0, 60.0, 70.0]))
    with pytest.raises(ValueError, match="num_envs = 3"):
        make("regressor", RFACArm2VectorEnv(per_env=VEC_CFGS), model="true", kp=PerEnv([100.0, 50.0]))


def test_per_env_controller_refuses_other_batch_sizes():
    c = make("slotine-li", _env(), kd=PerEnv([50.0, 60.0, 70.0]))
    obs = np.tile(_obs([0.1, 1.2], [0.0, 0.0], [0.1, 1.2], [0.0, 0.0], [0.0, 0.0]), (3, 1))
    c.predict(obs)
    assert c.tau_cmd.shape == (3, 2)
    with pytest.raises(ValueError, match="per-env keyword values for 3 envs"):
        c.predict(obs[:2])
    with pytest.raises(ValueError, match="per-env keyword values for 3 envs"):
        c.predict(obs[0])


def test_per_env_values_are_validated():
    with pytest.raises(ValueError, match="kp"):
        make("regressor", _env(), model="true", kp=PerEnv([100.0, -1.0]))
    with pytest.raises(ValueError, match="p_radius"):
        make("slotine-li", _env(), p_radius=PerEnv([1.0, 0.0]))
    with pytest.raises(ValueError, match="p1"):
        make("regressor", _env(), model="true", p1=PerEnv(["paper", "nope"]))
    with pytest.raises(ValueError, match="Nyquist"):
        make("fat", _env(), harmonics=5, period=PerEnv([1.0, 0.005]))


@pytest.mark.parametrize(
    "name, kw, match",
    [
        ("slotine-li", {"kd": PerEnv([(100.0, 75.0), (200.0, 150.0)])}, r"inertia_min I = 0\.08.*2\.510"),
        ("slotine-li", {"model": PerEnv(["true", "true"]), "kd": PerEnv([(100.0, 75.0), (200.0, 150.0)])}, r"2\.07"),
        ("slotine-li", {"inertia_min": PerEnv([0.08, 0.01]), "kd": (50.0, 40.0)}, r"inertia_min I = 0\.01"),
        ("regressor", {"model": "true", "kv": PerEnv([10.0, 2500.0])}, r"Kv dt = 2\.5"),
        ("fat", {"kd": PerEnv([(100.0, 75.0), (200.0, 150.0)])}, r"K_D = \[200\.0, 150\.0\]"),
        ("fat", {"variant": "kai", "kv": PerEnv([10.0, 200.0])}, r"Kv dt / lambda_min\(M\) = 2\.500"),
    ],
)
def test_per_env_stability_check_names_the_env(name, kw, match):
    with pytest.warns(StabilityWarning, match=r"env 1: .*" + match) as record:
        c = make(name, _env(), **kw)
    assert len(c.stability_problems) == 1 and c.stability_problems[0].startswith("env 1: ")
    assert "env 0" not in str(record[0].message)
    with pytest.raises(ValueError, match=r"predictably unstable.*env 1: "):
        make(name, _env(), check_stability="raise", **kw)
    assert make(name, _env(), check_stability="off", **kw).stability_problems == []

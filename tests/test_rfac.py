"""The regressor-free adaptive controller: design (poles, Lyapunov gain), realisations, stability, anti-windup."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
import scipy.linalg

import rfac_gym
from policies import make
from policies.base import StabilityWarning
from policies.rfac import closed_loop_matrix, lyapunov_design, paper_closed_loop, pole_coefficients

LAYOUT = rfac_gym.OBSERVATION_LAYOUT


def _env(**kw):
    return gymnasium.make("RFAC-Arm2-v0", **kw)


def _obs(e, d, qdd_d, q_d=(0.3, 1.0), qd_d=(0.2, -0.1), t=0.0):
    o = np.zeros(13)
    o[LAYOUT["q_d"]] = q_d
    o[LAYOUT["qd_d"]] = qd_d
    o[LAYOUT["q"]] = np.asarray(q_d) + e
    o[LAYOUT["qd"]] = np.asarray(qd_d) + d
    o[LAYOUT["qdd_d"]] = qdd_d
    o[LAYOUT["t"]] = t
    return o


def test_pole_coefficients():
    np.testing.assert_allclose(pole_coefficients(1, 80.0), [80.0])
    np.testing.assert_allclose(pole_coefficients(2, 50.0), [2500.0, 100.0])  # (s + 50)^2
    np.testing.assert_allclose(pole_coefficients(3, [1.0, 2.0, 3.0]), [6.0, 11.0, 6.0])
    for bad in ((0, 1.0), (2, -1.0), (2, [1.0, 2.0, 3.0]), (1.5, 2.0)):
        with pytest.raises(ValueError):
            pole_coefficients(*bad)


def test_defaults_follow_the_paper():
    env = _env()
    c1 = make("rfac", env)
    assert c1.order == 1 and np.allclose(c1.acoef, [80.0])  # a = 80 (paper's experiment)
    c2 = make("rfac", env, order=2)
    assert np.allclose(np.roots(np.r_[1.0, c2.acoef[::-1]]), -50.0, atol=1e-4)  # 5 x |PD pole| = 5 sqrt(100)
    assert np.allclose(c1.kp, 100.0) and np.allclose(c1.kv, 10.0)


def test_lyapunov_gain_m1_by_hand():
    """m = 1, Kp = 100, Kv = 10, a = 80, Q1 = Q2 = I (worked by hand).

    A^T P1 + P1 A = -I gives p12 = 1/(2 Kp) = 0.005, p22 = (1 + 2 p12)/(2 Kv) = 0.0505; P2 = 1/(2 a) = 1/160;
    K = -P2^-1 B^T P1 = -160 [0.005, 0.0505] = [-0.8, -8.08].
    """
    d = lyapunov_design(100.0, 10.0, [80.0])
    np.testing.assert_allclose(d.P1[0, 1], 0.005)
    np.testing.assert_allclose(d.P1[1, 1], 0.0505)
    np.testing.assert_allclose(d.P2, [[1 / 160]])
    np.testing.assert_allclose(d.K, [-0.8, -8.08])
    np.testing.assert_allclose(d.residual, 0.0, atol=1e-14)  # exact cancellation: Theorem 1 holds for m = 1
    np.testing.assert_allclose(d.A.T @ d.P1 + d.P1 @ d.A, -np.eye(2), atol=1e-12)


def test_paper_identity_p_matrices_are_not_lyapunov_solutions():
    """Theorem 1: with P1 = I, A^T P1 + P1 A is indefinite for these A (the proof's P1 = P2 = I is loose)."""
    A = np.array([[0.0, 1.0], [-100.0, -10.0]])
    assert np.max(np.linalg.eigvalsh(A.T + A)) > 0


@pytest.mark.parametrize("m", [1, 2, 3, 4])
def test_lyapunov_function_certifies_the_idealised_loop(m):
    d = lyapunov_design(100.0, 10.0, pole_coefficients(m, 50.0 if m > 1 else 80.0))
    for P, Q, X in ((d.P1, d.Q1, d.A), (d.P2, d.Q2, d.H)):
        np.testing.assert_allclose(X.T @ P + P @ X, -Q, atol=1e-6 * np.abs(Q).max())
        assert np.min(np.linalg.eigvalsh(P)) > 0
    assert np.min(np.linalg.eigvalsh(d.vdot_matrix())) > 0  # V' < 0
    Acl = paper_closed_loop(d)
    P = scipy.linalg.block_diag(d.P1, d.P2)
    assert np.max(np.linalg.eigvalsh(Acl.T @ P + P @ Acl)) < 0  # same statement, directly
    assert np.max(np.linalg.eigvals(Acl).real) < 0
    if m > 1:
        assert np.abs(d.residual).max() > 0  # exact cancellation impossible for m >= 2


def _spectral_radius_on_circle(ctrl, n=13):
    model = rfac_gym.ArmModel()
    traj = rfac_gym.CircleTrajectory(model)
    g_tau, g_state = ctrl.feedback_matrices()
    q, qd, qdd = traj(np.linspace(0, traj.period, n, endpoint=False))
    return max(
        np.max(np.abs(np.linalg.eigvals(closed_loop_matrix(g_tau, g_state, model, *x, ctrl.dt))))
        for x in zip(q, qd, qdd)
    )


@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"order": 2},
        {"order": 3},
        {"realisation": "acceleration"},
        {"order": 2, "realisation": "acceleration"},
        {"f_gain": "zero"},
    ],
)
def test_linearised_sampled_closed_loop_is_stable_on_the_circle(kw):
    rho = _spectral_radius_on_circle(make("rfac", _env(), **kw))
    assert rho < 1.0
    assert rho > 0.99  # the slowest modes are the PD poles -5 +- 8.7j: exp(-5 dt) = 0.995


def test_bandwidth_vs_inertia_limit():
    """(a_{m-1} + Kv) dt < 2 lambda_min(M) (the sampled-loop bound): m = 2 with a double pole at -80 violates it on this arm
    (lambda_min = 0.080 kg m^2: 170 * 0.001 > 0.16) and its sampled loop is unstable; a = 70 (150) is stable."""
    env = _env()
    with pytest.warns(StabilityWarning, match=r"\(a_\{m-1\} \+ Kv\) dt < 2 lambda_min"):  # said when it is made
        assert _spectral_radius_on_circle(make("rfac", env, order=2, a=80.0)) > 1.05
    assert _spectral_radius_on_circle(make("rfac", env, order=2, a=70.0)) < 1.0
    # and in the simulation: the a = 80 loop keeps hitting the current limit long after the transient
    env = _env(duration=1.5)
    c = make("rfac", env, order=2, a=80.0, check_stability="off")
    obs, _ = env.reset(seed=0)
    sat_late = 0
    for k in range(1500):
        a, _ = c.predict(obs)
        obs, _, _, trunc, info = env.step(a)
        sat_late += bool(info["saturated"].any()) and k > 400  # the transient saturation ends at 0.17 s
        if trunc:
            break
    assert sat_late > 20 or info["diverged"]


def test_hand_computed_steps_m1():
    """Two steps of the m = 1 integrator realisation with K = [[-1, -2], [-3, -4]] (numbers worked by hand).

    Step 0 (e = (0.1, -0.2), e' = (0.5, 0.3), qdd_d = (1, 2)): r = a0 (e' + Kv e) - K2 e = (120.2, -136.8), phi_hat = 0,
    tau = (-14, 19) saturates to (-10, 7.5): deficits (4, -11.5).
    Step 1 (e = (0.09, -0.19), e' = (0.4, 0.35)): r += dt (-a0 (Kp e - delta) + K1 e) = (119.7199, -136.1194);
    phi_hat = -a0 (e' + Kv e) + K2 e + r = (15.5399, -11.3594); tau = (3.5399, 6.1406).
    """
    env = _env()
    c = make("rfac", env, f_gain=[[-1.0, -2.0], [-3.0, -4.0]])
    a, _ = c.predict(_obs([0.1, -0.2], [0.5, 0.3], [1.0, 2.0]))
    np.testing.assert_allclose(c.phi_hat, [0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(c.tau_cmd, [-14.0, 19.0], atol=1e-12)
    np.testing.assert_allclose(a, [-1.0, 1.0])
    np.testing.assert_allclose(c.state_vector()[0], [119.7199, -136.1194], atol=1e-9)
    a, _ = c.predict(_obs([0.09, -0.19], [0.4, 0.35], [1.0, 2.0]))
    np.testing.assert_allclose(c.phi_hat, [15.5399, -11.3594], atol=1e-9)
    np.testing.assert_allclose(c.tau_cmd, [3.5399, 6.1406], atol=1e-9)
    np.testing.assert_allclose(a, [0.35399, 6.1406 / 7.5], atol=1e-6)
    # without anti-windup the deficit is not fed back
    c = make("rfac", env, f_gain=[[-1.0, -2.0], [-3.0, -4.0]], anti_windup=False)
    c.predict(_obs([0.1, -0.2], [0.5, 0.3], [1.0, 2.0]))
    np.testing.assert_allclose(c.state_vector()[0], [120.2 - 0.001 * 800.1, -136.8 + 0.001 * 1600.6], atol=1e-9)


@pytest.mark.parametrize("order", [1, 2, 3])
@pytest.mark.parametrize("realisation", ["integrator", "acceleration"])
def test_realisations_solve_the_update_law(order, realisation):
    """For a smooth error e(t) (no saturation), phi_hat(t) = -sum_i a_i I^{m-i}[X] + I^m[f] with X = e'' + Kv e' + Kp e
    (eq. 22 integrated m times from the start), up to the O(dt) discretisation error (anti-windup off: the linear
    law)."""
    c = make("rfac", _env(), order=order, a=30.0, realisation=realisation, accel_cutoff=None, anti_windup=False)
    dt, T = c.dt, 0.6
    t = np.arange(int(round(T / dt)) + 1) * dt
    w = np.array([7.0, 11.0])
    e = 0.01 * np.sin(w * t[:, None] + 0.3)
    d = 0.01 * w * np.cos(w * t[:, None] + 0.3)
    dd = -0.01 * w**2 * np.sin(w * t[:, None] + 0.3)
    X = dd + c.kv * d + c.kp * e
    f = c.f_gain[:, 0] * e + c.f_gain[:, 1] * d

    # reference by fine numerical integration (cumulative trapezoid)
    def integ(y):
        return np.concatenate([np.zeros((1, 2)), np.cumsum(0.5 * (y[1:] + y[:-1]) * dt, axis=0)])

    ref = np.zeros_like(e)
    for i in range(order):  # -a_i I^{m-i}[X]
        y = X
        for _ in range(order - i):
            y = integ(y)
        ref -= c.acoef[i] * y
    y = f
    for _ in range(order):
        y = integ(y)
    ref += y
    got = []
    for k in range(len(t)):
        c.predict(_obs(e[k], d[k], np.zeros(2), t=t[k]))
        got.append(c.phi_hat)
    got = np.array(got)
    scale = np.abs(ref).max()
    assert scale > 1e-3
    assert np.abs(got - ref).max() < 0.05 * scale


def test_vectorised_law_equals_readable_scalar_law():
    """The matrices used by predict are the readable per-joint laws (including the saturation deficit)."""
    rng = np.random.default_rng(3)
    for kw in ({"order": 1}, {"order": 3}, {"order": 2, "realisation": "acceleration"}):
        c = make("rfac", _env(), **kw)
        xi = None
        for k in range(40):
            e, d, qdd = rng.normal(0, 0.1, 2), rng.normal(0, 0.5, 2), rng.normal(0, 20, 2)
            c.predict(_obs(e, d, qdd))
            if xi is None:
                xi = [c.scalar_init(j, e[j], d[j]) for j in range(2)]
            tau = c.tau_cmd
            delta = np.clip(tau, -c.tau_max, c.tau_max) - tau
            for j in range(2):
                u, xi[j] = c.scalar_step(j, xi[j], e[j], d[j], delta[j])
                assert abs(u - c.phi_hat[j]) < 1e-9 * max(1.0, abs(u)), (kw, k, j)
                np.testing.assert_allclose(tau[j], u + qdd[j] - c.kv[j] * d[j] - c.kp[j] * e[j], rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(c.state_vector()[0], np.concatenate(xi), rtol=1e-9, atol=1e-9)


def test_anti_windup_keeps_the_estimate_bounded_and_tracking():
    """Back-calculation: during the saturated transient phi_hat keeps estimating phi (bounded); without it the
    estimator integrates the deficit and the loop never recovers (measured on 10 s: 508 mm RMS, current saturated
    99 % of the time)."""
    res = {}
    for aw in (True, False):
        env = _env(duration=2.0)
        c = make("rfac", env, anti_windup=aw)
        obs, _ = env.reset(seed=0)
        rec = {"ee": [], "phi_hat": [], "phi": [], "sat": []}
        for _ in range(2000):
            a, _ = c.predict(obs)
            obs, _, _, trunc, info = env.step(a)
            rec["ee"].append(info["ee_error"])
            rec["phi_hat"].append(c.phi_hat)
            rec["phi"].append(info["phi"])
            rec["sat"].append(info["saturated"].any())
            if trunc:
                break
        res[aw] = {k: np.array(v) for k, v in rec.items()}
    r = res[True]
    assert r["sat"][:100].any() and not r["sat"][500:].any()
    assert np.abs(r["phi_hat"]).max() < 1.5 * np.abs(r["phi"]).max()  # bounded by the physics while saturated
    assert np.abs(r["phi_hat"] - r["phi"])[50:].max() < 0.3 * np.abs(r["phi"]).max()  # and tracks it
    assert r["ee"][1000:].max() < 5e-3
    r = res[False]
    assert np.abs(r["phi_hat"]).max() > 10 * np.abs(r["phi"][:200]).max()  # winds up
    assert r["ee"][1000:].max() > 0.05 and r["sat"][1000:].mean() > 0.5


# ---------------------------------------------------------------------------------------------------------------
# what is accepted when the controller is made: the order range, the Lyapunov design, the sampled-loop check
# ---------------------------------------------------------------------------------------------------------------
def test_order_is_validated():
    """m in 1 .. 6; and a design whose Lyapunov equation cannot be solved accurately is refused (m = 6 with the
    default poles at 50 rad/s: relative residual 8), while slower poles at the same order are accepted."""
    from policies.rfac import MAX_ORDER

    env = _env()
    assert MAX_ORDER == 6
    for bad in (0, 7, 10, -1, 2.5, True, "2"):
        with pytest.raises(ValueError, match=r"order must be an integer in 1 \.\. 6"):
            make("rfac", env, order=bad)
    with pytest.raises(ValueError, match=r"Lyapunov design of eq\. 23.*relative residual"):
        make("rfac", env, order=6)
    assert make("rfac", env, order=6, a=20.0).order == 6
    with pytest.raises(ValueError, match="Nyquist"):
        make("rfac", env, realisation="acceleration", accel_cutoff=600.0)


def test_stability_check_when_the_controller_is_made():
    """rfac:order=2:a=80 (the docs' unstable example) is reported with the bound it violates and the eigenvalue modulus
    found; the defaults (m = 1, 2, 3, both realisations) are not."""
    import warnings

    from policies.base import StabilityWarning

    env = _env()
    with pytest.warns(StabilityWarning) as rec:
        c = make("rfac", env, order=2, a=80.0)
    msg = str(rec[0].message)
    assert r"(a_{m-1} + Kv) dt < 2 lambda_min(M)" in msg and "(160 + 10) * 0.001 = 0.17 >= 0.16" in msg
    assert "largest eigenvalue modulus of the sampled closed loop 1.087" in msg
    assert c.stability_problems and "1.087" in c.stability_problems[0]
    with pytest.raises(ValueError, match="predictably unstable"):
        make("rfac", env, order=2, a=80.0, check_stability="raise")
    with pytest.warns(StabilityWarning, match="order=4"):
        make("rfac", env, order=4)  # the default poles: 4 * 50 + 10 = 210 > 160
    with warnings.catch_warnings():
        warnings.simplefilter("error", StabilityWarning)
        for kw in ({}, {"order": 2}, {"order": 3}, {"realisation": "acceleration"}, {"order": 2, "a": 70.0}):
            assert make("rfac", env, **kw).stability_problems == [], kw
        assert make("rfac", env, order=2, a=80.0, check_stability="off").stability_problems == []
        assert make("rfac", env, order=2, a=80.0, check_stability=False).stability_problems == []
        assert make("rfac", env, order=2, a=80.0, inertia_min=0.2).stability_problems == []  # a heavier arm


@pytest.mark.parametrize("kw", [{}, {"order": 2}, {"order": 2, "a": 80.0}, {"order": 3, "realisation": "acceleration"}])
def test_model_free_check_agrees_with_the_arm(kw):
    """The construction-time check (decoupled plant lambda_min(M) qdd = tau) gives the spectral radius of the
    linearised sampled loop on the default arm along the circle to 1e-3."""
    import warnings

    from policies.rfac import inertia_loop_radius

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        c = make("rfac", _env(), **kw)
    g_tau, g_state = c.feedback_matrices()
    assert abs(inertia_loop_radius(g_tau, g_state, 0.08, c.dt) - _spectral_radius_on_circle(c)) < 1e-3


# ---------------------------------------------------------------------------------------------------------------
# per-env keyword values: one controller for a lockstep batch of configurations
# ---------------------------------------------------------------------------------------------------------------
#: four arms: different trajectories, one with a lower current limit on joint 1 (tau_max differs between arms)
PER_ENV_ARMS = [
    {"omega": 4.0},
    {"omega": 3.0, "arm": {"i_max1": 1.2}},
    {"omega": 5.0, "q_noise_std": 1e-4},
    {"omega": 2.0},
]

#: (common keywords, per-env keywords): several per-env keywords at once, in two structures
PER_ENV_CASES = [
    (
        {},
        {
            "kp": [100.0, (80.0, 120.0), 150.0, 60.0],
            "kv": [10.0, 12.0, (9.0, 11.0), 8.0],
            "a": [80.0, 60.0, 70.0, 50.0],
            "q1": [1.0, 2.0, 0.5, 1.0],
            "q2": [1.0, 0.5, 3.0, 1.0],
            "inertia_min": [0.08, 0.1, 0.06, 0.2],
        },
    ),
    (
        {"order": 2, "realisation": "acceleration"},
        {
            "kp": [100.0, 64.0, (90.0, 110.0), 81.0],
            "a": [50.0, (40.0, 55.0), None, 45.0],  # None: the default 5 sqrt(max Kp) of that env
            "accel_cutoff": [50.0, None, 100.0, 30.0],
            "f_gain": [np.zeros((2, 2)), [[-1.0, -2.0], [-3.0, -4.0]], [[-0.5, -1.0], [-0.2, -0.4]], np.zeros((2, 2))],
        },
    ),
]


def _run_single(cfg, kw, seed, steps):
    env = _env(**cfg)
    c = make("rfac", env, **kw)
    obs, _ = env.reset(seed=seed)
    rec = []
    for _ in range(steps):
        a, _ = c.predict(obs)
        rec.append(np.concatenate([a, c.phi_hat, c.model_term, c.tau_cmd, c.state_vector()[0]]))
        obs, *_ = env.step(a)
    assert c.param_estimate() is None and c.reference_model_term(env.unwrapped.model) is None
    return np.array(rec), c


@pytest.mark.parametrize("common, per_env", PER_ENV_CASES)
def test_per_env_values_equal_single_controllers(common, per_env):
    """Env i of one controller with per-env values on a lockstep vector env behaves as the controller built with the
    i-th values alone on env i (seed s + i), to 1e-12 over 300 steps (including the saturated start)."""
    import warnings

    from policies import PerEnv
    from policies.base import per_env_split
    from rfac_gym.vector import RFACArm2VectorEnv

    steps, seed, n = 300, 7, len(PER_ENV_ARMS)
    arms = [{**a, "duration": 0.4} for a in PER_ENV_ARMS]
    vec = RFACArm2VectorEnv(per_env=arms)
    values = {k: PerEnv(v) for k, v in per_env.items()}
    with warnings.catch_warnings():
        warnings.simplefilter("error", StabilityWarning)
        c = make("rfac", vec, **common, **values)
    assert c.per_env_n == n and c.tau_max.shape == (n, 2)  # tau_max folded per env
    obs, _ = vec.reset(seed=seed)
    rec = []
    for _ in range(steps):
        a, _ = c.predict(obs)
        rec.append(np.concatenate([a, c.phi_hat, c.model_term, c.tau_cmd, c.state_vector()], axis=1))
        obs, *_ = vec.step(a)
    rec = np.array(rec)
    assert c.param_estimate() is None
    singles = [_run_single(arms[i], {**common, **kw}, seed + i, steps) for i, kw in enumerate(per_env_split(values, n))]
    for i, (ref, single) in enumerate(singles):
        scale = np.abs(ref).max(axis=0)
        np.testing.assert_allclose(rec[:, i], ref, rtol=1e-12, atol=1e-12 * scale.max(), err_msg=f"env {i}")
        assert (np.abs(ref[:, :2]) == 1.0).any()  # the saturated start (anti-windup path) is exercised
        for name in ("kp", "kv", "acoef", "poles", "f_gain"):
            np.testing.assert_array_equal(getattr(c, name)[i], getattr(single, name), err_msg=name)
        for got, want in zip(c.feedback_matrices(), single.feedback_matrices()):
            np.testing.assert_array_equal(got[i], want)
    # the envs really differ (so swapped values would fail above)
    for i in range(1, n):
        assert np.abs(singles[i][0][:, 4:6] - singles[0][0][:, 4:6]).max() > 1e-2


def test_per_env_values_on_a_single_env_and_uniform_values_agree():
    """PerEnv values all equal to the defaults: the batched law equals the uniform (fast path) law on a batch."""
    from policies import PerEnv

    env = _env()
    rng = np.random.default_rng(5)
    obs = np.array([_obs(rng.normal(0, 0.2, 2), rng.normal(0, 1.0, 2), rng.normal(0, 20, 2)) for _ in range(3)])
    uni, per = make("rfac", env, order=2), make("rfac", env, order=2, kp=PerEnv([100.0] * 3))
    for k in range(50):
        o = obs + 1e-3 * k
        a1, _ = uni.predict(o)
        a2, _ = per.predict(o)
        np.testing.assert_array_equal(a1, a2)
        np.testing.assert_allclose(per.state_vector(), uni.state_vector(), rtol=1e-13, atol=1e-12)
    with pytest.raises(ValueError, match="per-env keyword values for 3 envs; it cannot control a batch of 2"):
        per.predict(obs[:2])  # a batch of the wrong size is refused
    with pytest.raises(ValueError, match="cannot control a batch of 1"):
        per.predict(obs[0])


@pytest.mark.parametrize(
    "kw, name",
    [
        ({"order": [1, 2]}, "order"),
        ({"realisation": ["integrator", "acceleration"]}, "realisation"),
        ({"anti_windup": [True, False]}, "anti_windup"),
        ({"check_stability": ["warn", "off"]}, "check_stability"),
    ],
)
def test_per_env_structural_keywords_are_refused(kw, name):
    from policies import PerEnv
    from policies.rfac import RFAC

    values = {k: PerEnv(v) for k, v in kw.items()}
    for build in (lambda: make("rfac", _env(), **values), lambda: RFAC(_env(), **values)):
        with pytest.raises(ValueError, match=rf"keyword '{name}' cannot take per-env values"):
            build()


def test_per_env_value_errors_name_the_env():
    from policies import PerEnv
    from rfac_gym.vector import RFACArm2VectorEnv

    env = _env()
    with pytest.raises(ValueError, match=r"f_gain='lyapunov' or 'zero' is a choice common to every env"):
        make("rfac", env, f_gain=PerEnv(["lyapunov", "zero"]))
    with pytest.raises(ValueError, match=r"per-env values must all have one value per env"):
        make("rfac", env, kp=PerEnv([100.0, 200.0, 300.0]), kv=PerEnv([10.0, 12.0]))
    with pytest.raises(ValueError, match=r"per-env values have 3 entries .* num_envs = 2"):
        make("rfac", RFACArm2VectorEnv(num_envs=2, duration=0.1), kp=PerEnv([100.0, 200.0, 300.0]))
    with pytest.raises(ValueError, match=r"rfac: env 1: kv must be > 0"):
        make("rfac", env, kv=PerEnv([10.0, -1.0]))
    with pytest.raises(ValueError, match=r"rfac: env 2: a must be a positive pole .* or 2 positive poles"):
        make("rfac", env, order=2, a=PerEnv([50.0, (40.0, 60.0), (1.0, 2.0, 3.0)]))
    with pytest.raises(ValueError, match=r"rfac: env 1: accel_cutoff must be below the Nyquist"):
        make("rfac", env, realisation="acceleration", accel_cutoff=PerEnv([50.0, 600.0]))
    with pytest.raises(ValueError, match=r"rfac: env 1: order=6 .* Lyapunov design of eq\. 23"):
        make("rfac", env, order=6, a=PerEnv([20.0, 50.0]))


def test_per_env_stability_check_runs_for_every_env():
    """order = 2 with a double pole at -80 is unstable on inertia_min = 0.08 kg m^2 and stable on 0.2 (the scalar
    check, test_stability_check_when_the_controller_is_made); per env, only the unstable env is reported, by index."""
    import warnings

    from policies import PerEnv

    env = _env()
    with pytest.warns(StabilityWarning, match=r"env 1: order=2, a_\{m-1\} = 160") as rec:
        c = make("rfac", env, order=2, a=PerEnv([50.0, 80.0, 80.0]), inertia_min=PerEnv([0.08, 0.08, 0.2]))
    assert len(rec) == 1 and "env 0" not in str(rec[0].message) and "env 2" not in str(rec[0].message)
    assert len(c.stability_problems) == 1 and c.stability_problems[0].startswith("env 1: ")
    assert "1.087" in c.stability_problems[0]  # the scalar check's number
    with pytest.raises(ValueError, match=r"predictably unstable.*env 0: "):
        make("rfac", env, order=2, a=PerEnv([80.0, 50.0]), check_stability="raise")
    with warnings.catch_warnings():
        warnings.simplefilter("error", StabilityWarning)
        c = make("rfac", env, order=2, a=PerEnv([50.0, 80.0]), inertia_min=PerEnv([0.08, 0.2]))
    assert c.stability_problems == []
    np.testing.assert_array_equal(c.inertia_min, [[0.08], [0.2]])

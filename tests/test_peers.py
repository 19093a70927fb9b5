"""Time-delay control and linear ADRC: hand steps, observer poles, the M_bar design."""

from __future__ import annotations

import math

import gymnasium
import numpy as np
import pytest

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
    ``seed + i``: actions, phi_hat, model_term and tau_cmd equal to 1e-12 (tdc and adrc have no parameter estimate
    and no reference model term)."""
    from policies.base import per_env_split
    from rfac_gym.vector import RFACArm2VectorEnv

    vec = RFACArm2VectorEnv(per_env=cfgs)
    batch = make(name, vec, **kwargs)
    envs = [gymnasium.make("RFAC-Arm2-v0", **cfg) for cfg in cfgs]
    alone = [make(name, e, **kw) for e, kw in zip(envs, per_env_split(single_kwargs or kwargs, len(cfgs)))]
    obs, _ = vec.reset(seed=seed)
    obs_i = [e.reset(seed=seed + i)[0] for i, e in enumerate(envs)]
    for k in range(steps):
        a, _ = batch.predict(obs)
        assert batch.param_estimate() is None and batch.reference_model_term(envs[0].unwrapped.model) is None
        for i, (c, e) in enumerate(zip(alone, envs)):
            where = f"{name} env {i} step {k}"
            a_i, _ = c.predict(obs_i[i])
            _close(a[i], a_i, f"action, {where}")
            for attr in ("phi_hat", "model_term", "tau_cmd"):
                _close(getattr(batch, attr)[i], getattr(c, attr), f"{attr}, {where}")
            obs_i[i] = e.step(a_i)[0]
        obs = vec.step(a)[0]
    vec.close()
    return batch


def test_tdc_per_env_equals_single_controllers():
    from policies import PerEnv
    from policies.bench import nominal_arm

    models = PerEnv(["true", rfac_gym.ArmParams(payload=0.3), nominal_arm()])
    kw = {"kp": PerEnv([100.0, 400.0, (50.0, 80.0)]), "kv": PerEnv([10.0, 20.0, (15.0, 5.0)])}
    # M_bar designed per env from each env's nominal model
    c = lockstep_matches_single("tdc", ARMS, {"model": models, **kw, "inertia_min": PerEnv([0.08, 0.1, 0.05])})
    assert c.m_bar.shape == (3, 2) and len({tuple(m) for m in c.m_bar}) == 3
    np.testing.assert_array_equal(c.m_bar[1], make("tdc", gymnasium.make("RFAC-Arm2-v0"), model=models[1]).m_bar)
    # per-env M_bar, one gain set
    m_bars = PerEnv([(0.12, 0.06), (0.08, 0.04), DEFAULT_M_BAR])
    lockstep_matches_single("tdc", ARMS, {"m_bar": m_bars, "kv": 12.0}, steps=100)
    swapped = {k: PerEnv(v[::-1]) for k, v in kw.items()}
    with pytest.raises(AssertionError):  # the comparison can fail: env values swapped
        lockstep_matches_single("tdc", ARMS, swapped, steps=20, single_kwargs=kw)


def test_adrc_per_env_equals_single_controllers():
    from policies import PerEnv

    kw = {
        "model": PerEnv(["true", rfac_gym.ArmParams(payload=0.3), rfac_gym.ArmParams()]),
        "omega_c": PerEnv([10.0, (20.0, 15.0), 5.0]),
        "omega_o": PerEnv([1000.0, 300.0, 500.0]),
    }
    c = lockstep_matches_single("adrc", ARMS, kw)
    assert c._L.shape == (3, 1, 3) and c.b0.shape == (3, 2)
    lockstep_matches_single("adrc", ARMS, {"m_bar": PerEnv([(0.12, 0.06), (0.2, 0.1), 0.05])}, steps=100)
    swapped = {k: PerEnv(v[::-1]) for k, v in kw.items() if k != "model"}
    with pytest.raises(AssertionError):
        lockstep_matches_single("adrc", ARMS, swapped, steps=20, single_kwargs={k: kw[k] for k in swapped})


def test_per_env_structural_keyword_lengths_and_batch_size():
    from policies import PerEnv
    from policies.peers import TDC
    from rfac_gym.vector import RFACArm2VectorEnv

    env = gymnasium.make("RFAC-Arm2-v0")
    for build in (make, lambda n, e, **k: TDC(e, **k)):  # through make and the class itself
        with pytest.raises(ValueError, match="'check_stability' cannot take per-env values"):
            build("tdc", env, check_stability=PerEnv(["warn", "off"]))
    for name in ("tdc", "adrc"):  # every adrc keyword may be per env: lengths and batch size only
        g = "kp" if name == "tdc" else "omega_c"
        with pytest.raises(ValueError, match="lengths"):
            make(name, env, m_bar=PerEnv([0.1, 0.1]), **{g: PerEnv([1.0, 2.0, 3.0])})
        with pytest.raises(ValueError, match="num_envs = 3"):
            make(name, RFACArm2VectorEnv(per_env=ARMS), **{g: PerEnv([1.0, 2.0])})
        c = make(name, env, **{g: PerEnv([1.0, 2.0, 3.0])})
        obs, _ = env.reset(seed=0)
        c.predict(np.stack([obs] * 3))
        for bad in (obs, np.stack([obs] * 2)):
            with pytest.raises(ValueError, match="per-env keyword values for 3 envs"):
                c.predict(bad)
    with pytest.raises(ValueError, match="m_bar must be > 0"):
        make("adrc", env, m_bar=PerEnv([0.1, -0.1]))
    with pytest.raises(ValueError, match="entry 1 is None"):
        make("tdc", env, model=PerEnv(["true", None]))


def test_per_env_construction_checks():
    """tdc's stability check and adrc's observer bound run for every env and name the env."""
    import warnings

    from policies import PerEnv
    from policies.base import StabilityWarning

    env = gymnasium.make("RFAC-Arm2-v0")
    with pytest.warns(StabilityWarning, match=r"env 1: M_bar = \[0\.2, 0\.05\].*M\^-1 M_bar = 2\.500"):
        c = make("tdc", env, m_bar=PerEnv([DEFAULT_M_BAR, (0.2, 0.05), DEFAULT_M_BAR]))
    assert [p[:7] for p in c.stability_problems] == ["env 1: "]
    with warnings.catch_warnings():  # each env's own inertia bound; M_bar designed per nominal model
        warnings.simplefilter("error", StabilityWarning)
        assert make("tdc", env, m_bar=(0.2, 0.05), inertia_min=PerEnv([0.2, 0.5])).stability_problems == []
        assert make("tdc", env, model=PerEnv(["true", rfac_gym.ArmParams(payload=0.5)])).stability_problems == []
    with pytest.raises(ValueError, match="env 0: M_bar.*nominal model's inertia"):
        make("tdc", env, model=PerEnv(["true", "true"]), m_bar=PerEnv([(1.0, 1.0), 0.1]), check_stability="raise")
    with pytest.raises(ValueError, match=r"omega_o \* dt must be <= 2 .*\(env 2\), got 3\.0"):
        make("adrc", env, omega_o=PerEnv([1000.0, 300.0, 3000.0]))

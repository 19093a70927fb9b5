"""Controllers as SB3-compatible policies: the contract (:func:`policies.check_controller`) of every law, the registry,
model resolution, VecEnvs, and the paper-scenario behaviour.

The closed-loop checks run one 10 s episode (1 kHz) per controller on ``RFAC-Arm2-v0``'s default scenario (the
paper's circle at 4 rad/s from rest at (0.5, 0) m, the transient saturates the currents) and on the same scenario
with 20x larger current limits (no saturation). Thresholds carry margins over the measured values quoted beside
them (``python -m policies.bench --tracking`` prints the measurements).
"""

from __future__ import annotations

import inspect
import json
import re
import warnings

import gymnasium
import numpy as np
import pytest

import policies
import rfac_gym
from policies import check_controller, make
from policies.base import NominalModel, read_env, resolve_model
from policies.bench import nominal_arm

#: the built-in laws (laws registered by other tests or installed plugins are checked by test_check_controller only)
BUILTINS = tuple(e.name for e in policies.registry.entries(load=False) if e.origin == "built-in")


def needs(name: str) -> dict:
    """The keywords a law must be built with (its ``bench_kwargs``, without ``check_stability``)."""
    return {k: v for k, v in policies.get_class(name).bench_kwargs.items() if k != "check_stability"}


BIG_CURRENT = rfac_gym.ArmParams(i_max1=40.0, i_max2=40.0)


def _env(**kw):
    return gymnasium.make("RFAC-Arm2-v0", **kw)


def make_monitored_env():
    """Module-level (picklable) factory for SubprocVecEnv: a short episode, Monitor-wrapped."""
    from stable_baselines3.common.monitor import Monitor

    return Monitor(gymnasium.make("RFAC-Arm2-v0", duration=0.05))


def run_episode(name, env_kwargs=None, **kwargs):
    """One full episode; returns per-step arrays."""
    env = _env(**(env_kwargs or {}))
    true = env.unwrapped.model
    kwargs = {k: (nominal_arm(env.unwrapped.arm) if v == "nominal" else v) for k, v in kwargs.items()}
    ctrl = make(name, env, **kwargs)
    obs, _ = env.reset(seed=0)
    n = env.unwrapped.n_steps
    out = {k: [] for k in ("t", "ee", "phi", "phit", "fig8", "sat", "action", "tau_cmd")}
    diverged = False
    for _ in range(n):
        a, _ = ctrl.predict(obs)
        obs, _, terminated, truncated, info = env.step(a)
        ref = ctrl.reference_model_term(true)
        out["t"].append(info["t"])
        out["ee"].append(info["ee_error"])
        out["phi"].append(info["phi"])
        out["phit"].append(ctrl.phi_hat - info["phi"])
        out["fig8"].append(out["phit"][-1] if ref is None else ctrl.model_term - ref)
        out["sat"].append(info["saturated"])
        out["action"].append(a)
        out["tau_cmd"].append(ctrl.tau_cmd)
        if terminated or truncated:
            diverged = bool(info["diverged"])
            break
    res = {k: np.array(v) for k, v in out.items()}
    res["diverged"] = diverged
    res["ctrl"] = ctrl
    res["true"] = true
    return res


def rms(x):
    return float(np.sqrt(np.mean(np.asarray(x) ** 2)))


def window(res, key, t0, t1=np.inf):
    m = (res["t"] > t0) & (res["t"] <= t1)
    return res[key][m]


# label -> (name, kwargs); the defaults of every controller, plus the variants the assertions need
SCENARIOS = {
    "pd": ("pd", {}),
    "ctc-oracle": ("ctc", {"model": "true"}),
    "ctc-nominal": ("ctc", {"model": "nominal"}),
    "regressor": ("regressor", {"model": "nominal"}),
    "slotine-li": ("slotine-li", {}),
    "slotine-li-nominal": ("slotine-li", {"model": "nominal"}),
    "slotine-li-kd": ("slotine-li", {"kd": (100.0, 75.0)}),
    "fat": ("fat", {}),
    "fat-kai": ("fat", {"variant": "kai"}),
    "rfac": ("rfac", {}),
    "rfac-acc": ("rfac", {"realisation": "acceleration"}),
    "rfac2": ("rfac", {"order": 2}),
    "rfac3": ("rfac", {"order": 3}),
    "tdc": ("tdc", {}),
    "adrc": ("adrc", {}),
}
_CACHE: dict = {}


def episode(label, big_current=False):
    key = (label, big_current)
    if key not in _CACHE:
        name, kw = SCENARIOS[label]
        _CACHE[key] = run_episode(name, {"arm": BIG_CURRENT} if big_current else None, **kw)
    return _CACHE[key]


# ---------------------------------------------------------------------------------------------------------------
# the contract, the registry, make, keywords
# ---------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", policies.names())
def test_check_controller(name):
    """Every law meets the contract of policies.check_controller (the checks of policies/checks.py: declarations,
    predict shapes and copies, bad observations, batched = separate controllers, per-env keywords, SB3's
    evaluate_policy on a DummyVecEnv, the declared search space, matched gains and identification outputs)."""
    report = check_controller(name, raise_on_error=False)
    assert report.ok, str(report)
    for check in ("build", "predict", "bad observations", "batched = separate", "evaluate_policy"):
        assert report.status(check) == "ok", (check, str(report))


def test_builtins_are_registered_under_their_names_and_make_builds_them():
    env = _env()
    classes = [getattr(policies, n) for n in policies.__all__]
    classes = [
        c
        for c in classes
        if isinstance(c, type) and issubclass(c, policies.Controller) and c is not policies.Controller
    ]
    assert sorted(c.name for c in classes) == sorted(BUILTINS)
    for cls in classes:
        assert (
            policies.get_class(cls.name) is cls
            and policies.CONTROLLERS[cls.name] is cls
            and cls.name in policies.names()
        )
        c = make(cls.name, env, **needs(cls.name))
        assert type(c) is cls and c.name == cls.name
        with pytest.raises(TypeError, match="valid keywords"):  # make() lists them (check_controller checks the class)
            make(cls.name, env, no_such_gain=1.0, **needs(cls.name))
    with pytest.raises(ValueError, match=re.escape(", ".join(BUILTINS))):
        make("lqr", env)
    with pytest.raises(TypeError, match="string"):
        make(3, env)


def test_phi_hat_of_the_builtins():
    """Every built-in law but pd estimates phi (declares "phi_hat", which check_controller verifies is finite); pd has
    no model: NaN."""
    for name in BUILTINS:
        assert ("phi_hat" in policies.get_class(name).identification) == (name != "pd"), name
    env = _env()
    c = make("pd", env)
    c.predict(env.reset(seed=0)[0])
    assert np.all(np.isnan(c.phi_hat))


def test_bad_gain_values_raise_clear_errors():
    env = _env()
    with pytest.raises(ValueError, match="kp"):
        make("pd", env, kp=-1.0)
    with pytest.raises(ValueError, match="kp"):
        make("rfac", env, kp=(1.0, 2.0, 3.0))
    with pytest.raises(ValueError, match="order"):
        make("rfac", env, order=0)
    with pytest.raises(ValueError, match="realisation"):
        make("rfac", env, realisation="magic")
    with pytest.raises(ValueError, match="variant"):
        make("fat", env, variant="x")
    with pytest.raises(ValueError, match="nominal model"):
        make("ctc", env)
    with pytest.raises(ValueError, match="cannot start|nominal model"):
        make("regressor", env)


def test_default_gains_pass_the_construction_time_stability_check():
    """No StabilityWarning for any controller's defaults, with the model the harness gives it (the paper scenario's
    nominal model, +20 % inertia) or none, except slotine-li without a model: its default K_D (the paper's) is past the
    1 kHz sampled-loop limit of this arm (2.06 with the true inertia, docs/environment.md), and without a model the check
    assumes lambda_min(M) = 0.08 kg m^2 (2.51)."""

    from eval.scenarios import load_scenario
    from policies.base import StabilityWarning

    env = _env()
    nominal = load_scenario("paper").nominal_model()
    with warnings.catch_warnings():
        warnings.simplefilter("error", StabilityWarning)
        for name in BUILTINS:
            takes_model = "model" in inspect.signature(policies.CONTROLLERS[name].__init__).parameters
            c = make(name, env, **({"model": nominal} if takes_model else {}))
            assert c.stability_problems == [], name
        for name in BUILTINS:
            if name != "slotine-li":
                make(name, env, **needs(name))
    with pytest.warns(StabilityWarning, match="slotine-li"):
        make("slotine-li", env)
    # the check changes nothing else: every law (and the kai variant) works with it off
    obs, _ = env.reset(seed=0)
    for name, kw in [(n, needs(n)) for n in BUILTINS] + [("fat", {"variant": "kai"})]:
        if "check_stability" not in inspect.signature(policies.CONTROLLERS[name].__init__).parameters:
            continue
        on, off = make(name, env, check_stability="warn", **kw), make(name, env, check_stability="off", **kw)
        for _ in range(3):
            np.testing.assert_array_equal(on.predict(obs)[0], off.predict(obs)[0])


# ---------------------------------------------------------------------------------------------------------------
# model= resolution
# ---------------------------------------------------------------------------------------------------------------
def test_model_resolution_forms(tmp_path):
    env = _env()
    true = env.unwrapped.model
    c_true = true.coefficients()
    assert np.allclose(resolve_model("true", env, "x").coefficients, c_true)
    assert np.allclose(resolve_model(true, env, "x").coefficients, c_true)
    assert np.allclose(resolve_model(rfac_gym.ArmParams(), env, "x").coefficients, c_true)
    assert resolve_model(None, env, "x") is None
    coeffs = {k: float(v) * 1.1 for k, v in zip(rfac_gym.COEFFICIENTS, c_true)}
    wrapped = tmp_path / "ident.json"
    wrapped.write_text(json.dumps({"coefficients": coeffs, "meta": {"source": "test"}}))
    flat = tmp_path / "flat.json"
    flat.write_text(json.dumps(coeffs))
    for path in (wrapped, str(flat)):
        m = resolve_model(path, env, "x")
        assert isinstance(m, NominalModel) and np.allclose(m.coefficients, 1.1 * c_true)
    ctc = make("ctc", env, model=wrapped)
    assert np.allclose(ctc.model.coefficients, 1.1 * c_true)


@pytest.mark.parametrize(
    "content, match",
    [
        ({"coefficients": {"m11": 1.0}}, "missing"),
        ({**{k: 0.1 for k in rfac_gym.COEFFICIENTS}, "m99": 1.0}, "unknown.*m99"),
        ({**{k: 0.1 for k in rfac_gym.COEFFICIENTS}, "m11": "heavy"}, "m11.*finite number"),
        ({**{k: 0.1 for k in rfac_gym.COEFFICIENTS}, "f22": None}, "f22"),
        ([1, 2, 3], "JSON object"),
    ],
)
def test_bad_coefficient_files_raise(tmp_path, content, match):
    env = _env()
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(content))
    with pytest.raises(ValueError, match=match):
        make("ctc", env, model=path)


def test_unreadable_coefficient_files_raise(tmp_path):
    env = _env()
    bad = tmp_path / "garbage.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        make("ctc", env, model=bad)
    with pytest.raises(ValueError, match="does not exist"):
        make("ctc", env, model=tmp_path / "missing.json")
    with pytest.raises(TypeError, match="model must be"):
        make("ctc", env, model=3.5)


def test_nominal_model_matches_rfac_gym_model():
    """The controllers' flat 12-coefficient formulas agree with rfac_gym.model (the one source of the physics)."""
    rng = np.random.default_rng(1)
    arm = rfac_gym.ArmParams(payload=0.2, coulomb1=0.05, viscous2=0.02)
    model = rfac_gym.ArmModel(arm)
    nom = NominalModel.from_arm_model(model)
    q, qd, a = (rng.normal(size=(7, 2)) for _ in range(3))
    assert np.allclose(nom.torque(q, qd, a), model.inverse_dynamics(q, qd, a))
    nom0 = NominalModel(model.coefficients())
    assert np.allclose(nom0.torque(q, qd, a), model.inverse_dynamics(q, qd, a, include_coulomb=False))
    assert np.allclose(nom0.torque(q, qd, a), model.regressor(q, qd, a) @ model.coefficients())


# ---------------------------------------------------------------------------------------------------------------
# predict: shapes, bad input, resets, batching
# ---------------------------------------------------------------------------------------------------------------
def test_bad_observation_messages():
    """The base class's messages name the expected shape and the non-finite entry (check_controller checks every law
    raises ValueError naming the problem)."""
    env = _env()
    c = make("rfac", env)
    obs, _ = env.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(13,\) or \(n_envs, 13\)"):
        c.predict(obs[:12])
    bad = obs.copy()
    bad[2] = np.nan
    with pytest.raises(ValueError, match=r"non-finite.*'qd'"):
        c.predict(bad)


def test_env_without_the_interface_is_rejected():
    class NoAttrs:
        unwrapped = object()

    with pytest.raises(TypeError, match="dt"):
        make("pd", NoAttrs())


def test_episode_start_resets_only_that_env():
    env = _env()
    c = make("rfac", env, order=2)
    obs, _ = env.reset(seed=0)
    batch = np.stack([obs, obs])
    for _ in range(20):
        c.predict(batch)
        batch[:, 0:2] += 0.01  # drift the angles so the integrators move
    before = c.state_vector()
    c.predict(batch, episode_start=np.array([False, True]))
    fresh = make("rfac", env, order=2)
    fresh.predict(batch[1])
    np.testing.assert_allclose(c.phi_hat[1], fresh.phi_hat, atol=1e-12)
    assert not np.allclose(c.phi_hat[0], fresh.phi_hat)
    assert not np.allclose(before[0], 0.0)


def test_vecenv_with_different_motor_constants():
    """A DummyVecEnv whose envs have different current limits: each env gets its own tau_max."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    arms = [rfac_gym.ArmParams(), rfac_gym.ArmParams(i_max1=3.0, i_max2=2.0)]
    venv = DummyVecEnv([lambda a=a: gymnasium.make("RFAC-Arm2-v0", arm=a, duration=0.05) for a in arms])
    for name in ("pd", "rfac", "tdc"):
        c = make(name, venv)
        assert c.tau_max.shape == (2, 2)
        obs = venv.reset()
        a, _ = c.predict(obs)
        np.testing.assert_allclose(a, np.clip(c.tau_cmd / c.tau_max, -1, 1), rtol=1e-6, atol=1e-7)
        with pytest.raises(ValueError, match="different motor constants"):
            c.predict(obs[0])
    # rfac's fast path (one tau_max folded into its gain matrix) equals its per-env path, saturation included
    fast = make("rfac", gymnasium.make("RFAC-Arm2-v0", arm=arms[0]))
    slow = make("rfac", venv)
    assert fast._uniform_tau and not slow._uniform_tau
    env = _env()
    obs, _ = env.reset(seed=0)
    other = obs.copy()
    for _ in range(300):  # includes the saturated transient
        a_f, _ = fast.predict(obs)
        a_s, _ = slow.predict(np.stack([obs, other]))
        np.testing.assert_allclose(a_s[0], a_f, atol=1e-6)
        np.testing.assert_allclose(slow.phi_hat[0], fast.phi_hat, rtol=1e-9, atol=1e-9)
        obs = env.step(a_f)[0]
    venv.close()


# ---------------------------------------------------------------------------------------------------------------
# Stable-Baselines3
# ---------------------------------------------------------------------------------------------------------------
def test_evaluate_policy_subproc_vec_env():
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import SubprocVecEnv

    venv = SubprocVecEnv([make_monitored_env] * 2, start_method="fork")
    try:
        for name in BUILTINS:
            c = make(name, venv, **needs(name))  # reads dt, tau_max, layout, period (and model) via get_attr
            rewards, lengths = evaluate_policy(c, venv, n_eval_episodes=4, return_episode_rewards=True)
            assert len(rewards) == 4 and all(np.isfinite(rewards)) and all(n == 50 for n in lengths)
    finally:
        venv.close()


def test_read_env_from_wrapped_and_vec_envs():
    from stable_baselines3.common.vec_env import DummyVecEnv

    env = _env(dt=0.002)
    spec = read_env(env)
    assert spec.dt == 0.002 and spec.obs_dim == 13 and spec.num_envs is None
    np.testing.assert_allclose(spec.tau_max, env.unwrapped.tau_max)
    vspec = read_env(DummyVecEnv([lambda: _env(dt=0.002)] * 2))
    assert vspec.dt == 0.002 and vspec.num_envs == 2 and vspec.tau_max.shape == (2,)
    with pytest.raises(ValueError, match="control step"):
        read_env(DummyVecEnv([lambda: _env(dt=0.002), lambda: _env(dt=0.001)]))


# ---------------------------------------------------------------------------------------------------------------
# behaviour on the paper's scenario (10 s, circle at 4 rad/s, from rest at (0.5, 0) m)
# ---------------------------------------------------------------------------------------------------------------
#: label -> upper bound on the post-transient (t > 2 s) RMS Cartesian error [mm]; measured values in comments
RMS_BOUNDS_MM = {
    "pd": 20.0,  # 11.3
    "ctc-oracle": 0.3,  # 0.141
    "ctc-nominal": 10.0,  # 5.74
    "regressor": 8.0,  # 4.24
    "slotine-li": 0.6,  # 0.221 (limit-cycles against the current limit, see below)
    "slotine-li-nominal": 0.3,  # 0.074
    "slotine-li-kd": 0.6,  # 0.224
    "fat": 0.35,  # 0.106
    "fat-kai": 35.0,  # 16.4
    "rfac": 2.5,  # 1.28
    "rfac-acc": 2.5,  # 1.28
    "rfac2": 0.8,  # 0.373
    "rfac3": 0.3,  # 0.122
    "tdc": 2.0,  # 0.92
    "adrc": 3.5,  # 1.63
}


@pytest.mark.parametrize("label", list(SCENARIOS))
def test_tracks_the_circle_with_saturating_transient(label):
    r = episode(label)
    assert not r["diverged"] and len(r["t"]) == 10000
    assert np.all(np.isfinite(r["action"])) and np.all(np.abs(r["action"]) <= 1.0)
    assert np.all(np.isfinite(r["tau_cmd"]))
    assert r["sat"][:100].any(), "the transient must saturate the current (intended scenario)"
    err = 1e3 * rms(window(r, "ee", 2.0))
    assert err < RMS_BOUNDS_MM[label], f"{label}: {err:.3f} mm"
    late_sat = window(r, "sat", 2.0).any(axis=1).mean()
    if label in ("slotine-li", "slotine-li-nominal"):
        # the paper's K_D = diag(200, 150) is past the 1 kHz sampled-loop limit on this arm (M^-1 K_D dt up to 2.06):
        # a limit cycle against the current limit, the current keeps saturating (measured 3.5 % of the steps)
        assert late_sat > 0.01
    else:
        assert late_sat == 0.0, f"{label} saturates after the transient"


#: without current saturation (20x current limits): what holds and what does not
NO_SAT_BOUNDS_MM = {
    "pd": 20.0,
    "ctc-oracle": 0.3,
    "regressor": 9.0,
    "slotine-li": None,
    "slotine-li-kd": 0.4,
    "fat": 0.35,
    "fat-kai": 45.0,
    "rfac": 2.5,
    "rfac2": 0.8,
    "tdc": 2.0,
    "adrc": 3.5,
}


@pytest.mark.parametrize("label", list(NO_SAT_BOUNDS_MM))
def test_tracks_the_circle_without_saturation(label):
    r = episode(label, big_current=True)
    bound = NO_SAT_BOUNDS_MM[label]
    assert np.all(np.isfinite(r["action"]))
    assert not r["diverged"] and len(r["t"]) == 10000
    if label == "slotine-li":
        # the paper's K_D = diag(200, 150) is past the 1 kHz sampled-loop limit on this arm: without the current
        # limit close by, the limit cycle is large (measured 10.8 mm, current saturated at 200 N m half the time)
        assert window(r, "sat", 2.0).mean() > 0.2
        assert 1e3 * rms(window(r, "ee", 2.0)) < 30.0
        return
    assert not window(r, "sat", 0.5).any(), f"{label} saturates without a transient reason"
    err = 1e3 * rms(window(r, "ee", 2.0))
    assert err < bound, f"{label}: {err:.3f} mm"


def test_regressor_with_the_papers_p2_diverges_on_this_arm():
    """The paper's P2 = I (hence not the default) fails on the paper's circle: without the current limits it diverges
    at 0.4 s (the adaptation gain scales with M_hat^-1, three times larger on this arm). With the limits it diverged at
    t = 5.9 s while the estimates drifted during saturation (conditional integration only, ``leakage=0``, still does);
    the leakage while saturated now keeps them near the nominal model and the simulation bounded, but the law still
    does not track (measured 435 mm RMS after 2 s, the current saturated 73 % of the time)."""
    r = run_episode("regressor", {"arm": BIG_CURRENT}, model="nominal", p2=1.0)
    assert r["diverged"] and r["t"][-1] < 1.0
    r = run_episode("regressor", None, model="nominal", p2=1.0, leakage=0.0)
    assert r["diverged"] and r["t"][-1] < 7.0
    r = run_episode("regressor", None, model="nominal", p2=1.0)
    assert r["diverged"] or (1e3 * rms(window(r, "ee", 2.0)) > 100.0 and window(r, "sat", 2.0).any(axis=1).mean() > 0.3)


def test_oracle_and_rfac_accuracy():
    ctc = 1e3 * rms(window(episode("ctc-oracle"), "ee", 2.0))
    r1 = 1e3 * rms(window(episode("rfac"), "ee", 2.0))
    r2 = 1e3 * rms(window(episode("rfac2"), "ee", 2.0))
    r3 = 1e3 * rms(window(episode("rfac3"), "ee", 2.0))
    assert ctc < 1.0  # sub-millimetre oracle (measured 0.141 mm)
    assert r2 < 4.0 * ctc  # m = 2 within a small factor of the oracle (measured 2.6x)
    assert r2 < 0.5 * r1 and r3 < 0.5 * r2  # higher order helps (1.28 -> 0.37 -> 0.12 mm)


def test_rfac_phi_tilde_decays_and_stays_small():
    for label, frac in (("rfac", 0.15), ("rfac2", 0.07)):
        r = episode(label)
        late = rms(window(r, "phit", 2.0))
        assert late < frac * rms(window(r, "phi", 2.0)), label  # measured 9.5 % and 4.0 % of RMS(phi)
        # decays from the transient (peak 16.5 N m in the first 50 ms) and stays in its band (max 2.8 / 1.8 N m)
        assert np.abs(window(r, "phit", 0.0, 0.05)).max() > 10 * late
        assert np.abs(window(r, "phit", 2.0)).max() < 8 * late  # crest factors 3.3 and 5.1
        assert rms(window(r, "phit", 8.0)) < 1.5 * late  # no drift
    r1, r2 = episode("rfac"), episode("rfac2")
    assert rms(window(r2, "phit", 2.0)) < 0.6 * rms(window(r1, "phit", 2.0))


def test_fig8_claim_what_holds_and_what_does_not():
    """Paper Fig. 8: the Lyapunov laws' mismatch never converges, RFAC's does.

    Measured on this arm: the paper's own mismatch quantities of the Lyapunov laws (``Y p_tilde``,
    ``Y(q, qd, v, vd) p_tilde``, ``W^T Z`` minus the true term) after the transient are *not* larger than RFAC
    m = 1's ``phi_tilde`` (0.84 N m RMS): regressor 0.41, Slotine-Li from the nominal model 0.32, FAT 0.17 and still
    decaying (0.036 N m in the last 2 s). What does hold: the Lyapunov laws' *models* do not converge to the arm
    (parameter errors stay large or grow) so the phi they predict is far off, while RFAC's phi_hat tracks phi.
    """
    rf = rms(window(episode("rfac"), "phit", 8.0))
    fat = episode("fat")
    assert rms(window(fat, "fig8", 8.0)) < 0.3 * rf  # claim does not hold for FAT (measured 0.035 vs 0.89)
    assert rms(window(episode("slotine-li-nominal"), "fig8", 2.0)) < rf  # nor for Slotine-Li (0.32 vs 0.84)
    assert rms(window(episode("regressor"), "fig8", 2.0)) < rf  # nor for the regressor law (0.41 vs 0.84)
    # ... but their models do not predict phi (phi_hat - phi): 20-75 N m vs RFAC's 0.84
    for label in ("slotine-li", "slotine-li-nominal", "fat"):
        assert rms(window(episode(label), "phit", 2.0)) > 10 * rf, label
    # and the parameter estimates do not converge to the true coefficients (no persistent excitation on one circle):
    # Slotine-Li from zero ends 50 % off, the regressor law from the 14 %-off nominal model ends 13 % off
    true = episode("ctc-oracle")["true"].coefficients()
    p0 = np.asarray(NominalModel.from_arm_model(rfac_gym.ArmModel(nominal_arm())).coefficients)

    def rel_err(label):
        est = episode(label)["ctrl"].param_estimate()
        return np.linalg.norm(np.array([est[k] for k in rfac_gym.COEFFICIENTS]) - true) / np.linalg.norm(true)

    assert rel_err("slotine-li") > 0.3
    assert rel_err("regressor") > 0.8 * np.linalg.norm(p0 - true) / np.linalg.norm(true)


def test_docs_list_every_per_env_keyword():
    import re
    from pathlib import Path

    page = (Path(__file__).resolve().parents[1] / "docs" / "controllers.md").read_text(encoding="utf-8")
    section = page.split("### Per-env keyword values", 1)[1].split("\n## ", 1)[0]
    for name in BUILTINS:
        cls = policies.get_class(name)
        row = re.search(rf"^\| `{re.escape(name)}` \| (.*) \|$", section, flags=re.M)
        assert row is not None, f"docs/controllers.md has no per-env row for {name}"
        listed = set(re.findall(r"`([a-z_0-9]+)`", row.group(1)))
        assert listed == set(cls.per_env_keywords), (name, listed ^ set(cls.per_env_keywords))

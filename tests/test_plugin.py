"""The example plugin (examples/plugin/, package rfac_smc, law ``smc``): the law, its three ways in, and every command.

The plugin is not pip-installed for the tests: its ``src/`` goes on ``sys.path`` (in this process) or ``PYTHONPATH``
(subprocesses, which Ray workers inherit), and the entry point comes from a fake distribution in ``tmp_path``
(``rfac_gym_smc-0.1.dist-info/`` with ``METADATA`` and ``entry_points.txt``), which ``importlib.metadata`` finds on the
path exactly as it finds an installed one. The registry scans entry points once per process
(``policies.registry._PLUGINS``): in-process tests reset that cache.
"""

from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys
import tomllib
import warnings
from pathlib import Path

import gymnasium
import numpy as np
import pytest

import policies
import rfac_gym  # registers RFAC-Arm2-v0; rfac_gym.COEFFICIENTS, ArmParams
from policies import registry
from policies.base import PerEnv, StabilityWarning

ROOT = Path(__file__).resolve().parents[1]
PLUGIN = ROOT / "examples" / "plugin"
PLUGIN_SRC = PLUGIN / "src"
ENTRY_POINTS = "[rfac_gym.controllers]\nsmc = rfac_smc:SlidingMode\n"

if str(PLUGIN_SRC) not in sys.path:  # the path-loaded example package (as PYTHONPATH=examples/plugin/src would)
    sys.path.insert(0, str(PLUGIN_SRC))

from rfac_smc import SlidingMode  # noqa: E402

# -- helpers --------------------------------------------------------------------------------------------------------


def fake_distribution(where: Path, entry_points: str = ENTRY_POINTS, name: str = "rfac-gym-smc") -> Path:
    """A distribution ``importlib.metadata`` finds when ``where`` is on the path: METADATA and entry_points.txt."""
    info = where / f"{name.replace('-', '_')}-0.1.dist-info"
    info.mkdir(parents=True, exist_ok=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(entry_points)
    return info


@pytest.fixture
def plugin_on_path(tmp_path, monkeypatch):
    """The fake distribution of the example plugin on sys.path, and a fresh entry-point scan of the registry."""
    fake_distribution(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    importlib.invalidate_caches()
    monkeypatch.setattr(registry, "_PLUGINS", None)
    monkeypatch.setattr(registry, "_ERRORS", {})
    return tmp_path


BROKEN_MODULE = 'raise ImportError("rfac_smc_broken needs the library libsmc, which is not installed")\n'
BAD_SPACE_MODULE = '''
from rfac_smc import SlidingMode


class BadSpace(SlidingMode):
    """The example law with a search space outside its keyword range (k must be >= 0 N m).

    Args:
        env: the environment.
        model, lam, kd, k, boundary, m_min, check_stability: as for SlidingMode.
    """

    name = "bad"
    search_space = {"k": {"uniform": [-5.0, 1.0]}}
'''


def bad_plugins(where: Path) -> None:
    """Three entry points: the good ``smc``, ``broken`` (its module raises ImportError) and ``bad`` (a search space
    outside the keyword range)."""
    (where / "rfac_smc_broken.py").write_text(BROKEN_MODULE)
    (where / "rfac_smc_badspace.py").write_text(BAD_SPACE_MODULE)
    fake_distribution(
        where,
        ENTRY_POINTS + "broken = rfac_smc_broken:Law\nbad = rfac_smc_badspace:BadSpace\n",
    )


def _env(**kw):
    return gymnasium.make("RFAC-Arm2-v0", **kw)


def _run(c, env, steps, seed=0):
    """Closed loop: per step the sliding variable after the step, the action and info."""
    obs, _ = env.reset(seed=seed)
    s, acts, infos = [], [], []
    for _ in range(steps):
        a, _ = c.predict(obs)
        phi_hat = c.phi_hat  # the estimate of phi during the step this action is applied
        obs, _, term, trunc, info = env.step(a)
        s.append(c.sliding_variable(obs))
        acts.append(a)
        infos.append({**info, "phi_hat": phi_hat})
        if term or trunc:
            break
    return np.array(s), np.array(acts), infos


# -- the law ----------------------------------------------------------------------------------------------------------


def test_torque_known_answer():
    """tau = M vd + C v + F v - K_D s - K sat(s / Phi), written out here from the paper's lumped model (Section V)."""
    env = _env()
    c = SlidingMode(env, model="true", lam=(15.0, 25.0), kd=(3.0, 2.0), k=(0.8, 0.4), boundary=(0.5, 0.2))
    lay = env.unwrapped.observation_layout
    obs = np.zeros(env.observation_space.shape)
    vals = {"q": (0.3, 1.1), "qd": (0.7, -0.4), "q_d": (0.31, 1.09), "qd_d": (0.69, -0.38), "qdd_d": (2.0, -3.0)}
    for key, v in vals.items():
        obs[lay[key]] = v
    c.predict(obs)
    p = dict(zip(rfac_gym.COEFFICIENTS, env.unwrapped.model.lumped.coefficients))
    q, qd = np.array(vals["q"]), np.array(vals["qd"])
    e, ed = q - vals["q_d"], qd - np.array(vals["qd_d"])
    lam = np.array([15.0, 25.0])
    s = ed + lam * e
    v = np.array(vals["qd_d"]) - lam * e
    vd = np.array(vals["qdd_d"]) - lam * ed
    c2, s2 = np.cos(q[1]), np.sin(q[1])
    M = np.array([[p["m11"] + p["m11p"] * c2, p["m12"] + p["m12p"] * c2], [p["m21"] + p["m21p"] * c2, p["m22"]]])
    # Christoffel form of N = [-n11 s2 qd2^2 - n12 s2 qd1 qd2, n21 s2 qd1^2] (n12 split between qd1 v2 and qd2 v1)
    Cv = np.array(
        [
            -p["n11"] * s2 * qd[1] * v[1] - 0.5 * p["n12"] * s2 * (qd[0] * v[1] + qd[1] * v[0]),
            p["n21"] * s2 * qd[0] * v[0],
        ]
    )
    Fv = np.array([p["f11"] * v[0], p["f22"] * v[1]])
    model_term = M @ vd + Cv + Fv
    sat = np.clip(s / np.array([0.5, 0.2]), -1.0, 1.0)
    assert abs(s[0]) < 0.5 and abs(s[1]) > 0.2  # joint 1 inside its boundary layer, joint 2 outside
    expected = model_term - np.array([3.0, 2.0]) * s - np.array([0.8, 0.4]) * sat
    np.testing.assert_allclose(c.model_term, model_term, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(c.tau_cmd, expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(c.sliding_variable(obs), s, rtol=1e-12, atol=1e-15)
    # phi_hat = tau_applied - M^-1 (tau_applied - N - F qd): the acceleration the (here exact) model predicts
    applied = np.clip(expected, -env.unwrapped.tau_max, env.unwrapped.tau_max)
    N = np.array([-p["n11"] * s2 * qd[1] ** 2 - p["n12"] * s2 * qd[0] * qd[1], p["n21"] * s2 * qd[0] ** 2])
    qdd_pred = np.linalg.solve(0.5 * (M + M.T), applied - N - np.array([p["f11"], p["f22"]]) * qd)
    np.testing.assert_allclose(c.phi_hat, applied - qdd_pred, rtol=1e-10, atol=1e-12)


def test_sliding_variable_decays_and_the_error_stays_within_phi_over_lambda():
    """With the true model and no disturbance ``V = s^T M s / 2`` falls monotonically once the current stops
    saturating (``V' = -s^T (F + K_D) s - s^T K sat(s / Phi)``) by six decades, ``s`` enters the boundary layer and the
    error settles within the guaranteed precision ``|e_j| <= Phi_j / Lambda_j``; ``phi_hat`` then matches ``phi``."""
    env = _env(duration=2.0)
    c = SlidingMode(env, model="true")
    s, _, infos = _run(c, env, 2000)
    mag = np.abs(s).max(axis=1)
    assert mag[0] > 5.0  # rad/s: starts far from the surface (from rest, off the circle)
    saturated = np.array([i["saturated"].any() for i in infos])
    start = int(np.nonzero(saturated)[0].max()) + 1
    assert start < 300  # the reaching phase saturates only briefly
    M = env.unwrapped.model.lumped.mass_matrix(np.array([i["q"] for i in infos]))
    V = 0.5 * np.einsum("ki,kij,kj->k", s, M, s)  # [kg m^2 rad^2/s^2]
    floor = np.nonzero(V < 1e-6 * V[start])[0]
    assert floor.size and floor[0] < 1000
    assert np.all(np.diff(V[start : floor[0]]) < 0)  # the Lyapunov function falls every step
    assert np.all(np.abs(s[800:]) < c.boundary)  # inside the layer after 0.8 s
    assert mag[1000:].max() < 0.04 * c.boundary.min()  # rad/s: deep inside it (the residue: simulator vs model)
    q_err = np.array([i["q_error"] for i in infos[800:]])
    assert np.all(np.abs(q_err) <= c.boundary / c.lam)  # |e| <= Phi / Lambda [rad]
    phi = np.array([i["phi"] for i in infos[100:]])
    phi_hat = np.array([i["phi_hat"] for i in infos[100:]])
    rms = np.sqrt(np.mean((phi_hat - phi) ** 2, axis=0))
    assert np.all(rms < 1e-3 * np.sqrt(np.mean(phi**2, axis=0)))  # the exact model predicts qdd: phi_hat = phi


def test_boundary_layer_removes_chatter():
    """A tiny boundary layer (almost K sign(s)) chatters with amplitude K; the default layer does not. The sampled-loop
    check warns about the tiny one (K / Phi beyond what 1 kHz can hold)."""
    env = _env(duration=1.5)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the default gains pass the check silently
        smooth = SlidingMode(env, model="true")
    with pytest.warns(StabilityWarning, match=r"K_D \+ K / Phi"):
        SlidingMode(env, model="true", boundary=1e-4)
    relay = SlidingMode(env, model="true", boundary=1e-4, check_stability="off")
    assert relay.stability_problems == [] and smooth.stability_problems == []
    chatter = {}
    for label, c in (("smooth", smooth), ("relay", relay)):
        _, acts, _ = _run(c, env, 1500)
        chatter[label] = float(np.sqrt(np.mean(np.diff(acts[500:], axis=0) ** 2)))
    assert chatter["relay"] > 20 * chatter["smooth"]
    assert chatter["smooth"] < 0.01  # normalised current per step


def test_switching_term_is_bounded_and_the_law_is_stateless():
    """Far outside the layer the switching term is exactly -K sign(s) whatever |s|; the law keeps no state, so after a
    long saturated stretch its command equals a fresh controller's (nothing winds up)."""
    env = _env()
    c = SlidingMode(env, model="true")
    lay = env.unwrapped.observation_layout
    obs, _ = env.reset(seed=0)
    for scale in (1.0, 10.0, 100.0):
        o = obs.copy()
        o[lay["qd"]] = obs[lay["qd"]] + scale * np.array([1.0, -1.0])
        c.predict(o)
        s = c.sliding_variable(o)
        assert np.all(np.abs(s) > c.boundary)
        np.testing.assert_allclose(c.tau_cmd - c.model_term + c.kd * s, -c.k * np.sign(s), rtol=0, atol=1e-9)
    # a saturating stretch: a 1 rad error for 500 steps, then the real observation
    far = obs.copy()
    far[lay["q"]] += 1.0
    for _ in range(500):
        a, _ = c.predict(far)
        assert np.all(np.abs(a) <= 1.0)
    assert np.all(np.abs(c.tau_cmd) > env.unwrapped.tau_max)  # it saturated
    a_after, _ = c.predict(obs)
    fresh = SlidingMode(env, model="true")
    a_fresh, _ = fresh.predict(obs)
    np.testing.assert_array_equal(a_after, a_fresh)
    np.testing.assert_array_equal(c.tau_cmd, fresh.tau_cmd)


def test_keywords_are_validated():
    env = _env()
    with pytest.raises(ValueError, match="smc needs a nominal model"):
        SlidingMode(env)
    for kw, match in (({"boundary": 0.0}, "boundary"), ({"k": -1.0}, "k must be"), ({"lam": [1, 2, 3]}, "lam")):
        with pytest.raises(ValueError, match=match):
            SlidingMode(env, model="true", **kw)
    with pytest.raises(ValueError, match="Kv dt|K_D \\+ K / Phi"):
        SlidingMode(env, model="true", kd=500.0, check_stability="raise")
    SlidingMode(env, model="true", k=0.0, kd=0.0)  # both may be zero (then a fixed-model Slotine-Li law)


def test_per_env_values_match_single_controllers():
    """Per-env lam, boundary and models (a sweep batches smc this way): env i equals the law built with values i."""
    from rfac_gym.vector import RFACArm2VectorEnv

    arms = [{"omega": 4.0}, {"omega": 3.0}, {"omega": 4.0, "arm": {"payload": 0.1}}]
    vec = RFACArm2VectorEnv(per_env=arms)
    per = {
        "lam": PerEnv([10.0, 20.0, 40.0]),
        "boundary": PerEnv([0.1, 0.25, (1.0, 0.5)]),
        "model": PerEnv(["true", rfac_gym.ArmParams(m2=0.5), "true"]),
    }
    batched = SlidingMode(vec, **per)
    singles = [_env(**a) for a in arms]
    ctrls = [SlidingMode(e, **{k: v[i] for k, v in per.items()}) for i, e in enumerate(singles)]
    obs, _ = vec.reset(seed=5)
    sobs = [e.reset(seed=5 + i)[0] for i, e in enumerate(singles)]
    for k in range(100):
        act, _ = batched.predict(obs)
        for i, c in enumerate(ctrls):
            a, _ = c.predict(sobs[i])
            np.testing.assert_array_equal(act[i], a)
            np.testing.assert_allclose(batched.tau_cmd[i], c.tau_cmd, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(batched.phi_hat[i], c.phi_hat, rtol=1e-12, atol=1e-12)
            sobs[i] = singles[i].step(a)[0]
        obs = vec.step(act)[0]


def test_matched_gains_put_both_poles_at_minus_omega():
    from eval.scenarios import load_scenario
    from rfac_gym.model import ArmModel

    nominal = load_scenario("paper").nominal_model()  # what the verdict passes
    c2 = np.cos(np.linspace(-np.pi, np.pi, 73))
    for arm in (None, nominal):  # (m ends as the paper nominal's)
        m11, _, _, m22 = ArmModel(arm or rfac_gym.ArmParams()).lumped.mass_elements(c2)
        m = np.array([np.mean(m11), np.mean(m22)])  # the nominal inertia's diagonal averaged over the elbow angle
        g = SlidingMode.matched_gains(20.0, 1.0, arm)
        np.testing.assert_allclose(g["kd"], m * 20.0 / 2, rtol=1e-12)
    for omega in (10.0, 20.0, 40.0):
        g = SlidingMode.matched_gains(omega, 1.0, nominal)
        assert set(g) == {"lam", "kd", "boundary"} and g["lam"] == omega
        k = np.array([1.0, 0.5])  # the default K
        np.testing.assert_allclose(np.array(g["kd"]) + k / np.array(g["boundary"]), m * omega, rtol=1e-12)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            SlidingMode(_env(), model="true", **g)  # builds, and its sampled loop passes the check
    with pytest.raises(ValueError, match="zeta = 1"):
        SlidingMode.matched_gains(20.0, 0.7, None)
    with pytest.raises(ValueError, match="omega"):
        SlidingMode.matched_gains(-1.0, 1.0, None)
    assert registry.matched_description(SlidingMode).startswith("Lambda = omega, K_D = M_jj omega / 2")


def test_check_controller_passes():
    report = policies.check_controller(SlidingMode)
    assert report.ok, str(report)
    assert all(status == "ok" for _, status in report.results), str(report)


# -- the three ways in ------------------------------------------------------------------------------------------------


def test_the_pyproject_declares_the_entry_point_the_tests_fake():
    meta = tomllib.loads((PLUGIN / "pyproject.toml").read_text())
    assert meta["project"]["entry-points"]["rfac_gym.controllers"] == {"smc": "rfac_smc:SlidingMode"}
    assert "rfac-gym" in meta["project"]["dependencies"]
    assert registry._import("rfac_smc:SlidingMode") is SlidingMode


def test_register_and_class_path():
    env = _env()
    assert "smc" not in registry._REGISTRY or registry._REGISTRY["smc"].origin != "register()"
    policies.register(SlidingMode)
    try:
        assert "smc" in policies.names()
        c = policies.make("smc", env, model="true")
        assert isinstance(c, SlidingMode)
        assert registry.snapshot()["smc"] == "rfac_smc.sliding_mode:SlidingMode"  # what a Ray worker imports
    finally:
        policies.unregister("smc")
    c = policies.make("rfac_smc:SlidingMode", env, model="true", lam=30.0)
    assert isinstance(c, SlidingMode) and c.lam.tolist() == [30.0, 30.0]
    assert registry.split_spec("rfac_smc:SlidingMode:lam=30") == ("rfac_smc:SlidingMode", ["lam=30"])


def test_entry_point_is_discovered(plugin_on_path):
    assert "smc" in policies.names()
    assert policies.get_class("smc") is SlidingMode
    (entry,) = [e for e in registry.entries() if e.name == "smc"]
    assert entry.origin.startswith("entry point (rfac-gym-smc ") and entry.target == "rfac_smc:SlidingMode"
    assert isinstance(policies.make("smc", _env(), model="true"), SlidingMode)
    assert "smc" in registry.tunable()


def test_the_example_sweep_spec_loads(plugin_on_path):
    from eval.sweep.spec import load_sweep

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the thinnest layers at the largest Lambda exceed the sampled-loop bound
        spec = load_sweep(PLUGIN / "sweep-smc.toml")
    configs = spec.configs()
    assert spec.name == "smc" and len(configs) == 20
    assert {c.policy for c in configs} == {"smc"}


def test_broken_plugins_are_reported_by_name(tmp_path, monkeypatch):
    bad_plugins(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    importlib.invalidate_caches()
    monkeypatch.setattr(registry, "_PLUGINS", None)
    monkeypatch.setattr(registry, "_ERRORS", {})
    assert {"smc", "broken", "bad"} <= set(policies.names())
    with pytest.raises(ValueError, match="broken.*libsmc"):
        policies.get_class("broken")
    with pytest.raises(ValueError, match="bad"):
        policies.make("bad", _env(), model="true")
    assert policies.get_class("smc") is SlidingMode  # the good plugin still works
    entries = {e.name: e for e in registry.entries(load=True)}
    assert entries["smc"].cls is SlidingMode and entries["broken"].cls is None
    assert "libsmc" in registry.plugin_errors()["broken"]


# -- the command line (subprocesses: the plugin on PYTHONPATH, the fake distribution beside it) -----------------------
TUNE_SUITE = """
name = "tiny-tune"
seed = 3
base = "paper"
duration = 0.3
transient = 0.1

[[members]]
name = "circle"
overrides = { }
"""
TEST_SUITE = """
name = "tiny-test"
seed = 4
base = "paper"
duration = 0.3
transient = 0.1

[[members]]
name = "slow"
overrides = { "env.omega" = 2.0 }

[[members]]
name = "slow-noisy"
overrides = { "env.omega" = 1.5, "env.qd_noise_std" = 0.01 }
"""
SHORT = ["--set", "env.duration=0.5", "--set", "metrics.transient=0.1"]


@pytest.fixture(scope="module")
def cli_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("plugin-cli")
    fake_distribution(d / "site")
    (d / "tune.toml").write_text(TUNE_SUITE)
    (d / "test.toml").write_text(TEST_SUITE)
    return d


def rfac_bench(*args, path=(), cwd=None, timeout=600):
    """``rfac-bench ARGS`` in a subprocess with ``path`` (and the plugin's src/) on PYTHONPATH."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([*map(str, path), str(PLUGIN_SRC)])
    return subprocess.run(
        [sys.executable, "-m", "eval", *map(str, args)],
        capture_output=True,
        text=True,
        cwd=cwd,
        env=env,
        timeout=timeout,
    )


def _ok(proc):
    assert proc.returncode == 0, (
        f"exit {proc.returncode}\nstdout:\n{proc.stdout[-3000:]}\nstderr:\n{proc.stderr[-3000:]}"
    )
    return proc


def test_cli_compare_smc_and_rfac(cli_dir):
    out = cli_dir / "compare"
    _ok(
        rfac_bench(
            "compare",
            "--policies",
            "smc",
            "rfac",
            *SHORT,
            "--no-plots",
            "--quiet",
            "--out",
            out,
            path=[cli_dir / "site"],
        )
    )
    text = (out / "results.json").read_text()
    assert '"smc"' in text and '"rfac"' in text


def test_cli_compare_class_path_without_an_entry_point(cli_dir):
    out = cli_dir / "compare-path"
    proc = _ok(
        rfac_bench(
            "compare", "--policies", "rfac_smc:SlidingMode:lam=20", *SHORT, "--no-plots", "--quiet", "--out", out
        )
    )
    assert "SlidingMode" in (out / "results.json").read_text() or "smc" in (out / "results.json").read_text(), (
        proc.stdout
    )


def test_cli_compare_on_a_suite(cli_dir):
    out = cli_dir / "compare-suite"
    _ok(
        rfac_bench(
            "compare",
            "--policies",
            "smc",
            "--suite",
            cli_dir / "test.toml",
            "--no-plots",
            "--quiet",
            "--out",
            out,
            path=[cli_dir / "site"],
        )
    )
    assert "smc" in (out / "suite-table.md").read_text()


def test_cli_sweep_on_ray_with_two_workers(cli_dir):
    spec = {
        "name": "smc-tiny",
        "scenario": "paper",
        "seeds": 1,
        "chunk": 2,
        "policies": [{"name": "smc", "grid": {"lam": [10.0, 20.0], "boundary": [0.1, 0.5]}}],
        "scenarios": {"fixed": {"env.duration": 0.3, "metrics.transient": 0.1}},
    }
    (cli_dir / "sweep.json").write_text(json.dumps(spec))
    out = cli_dir / "sweep"
    proc = _ok(
        rfac_bench(
            "sweep",
            cli_dir / "sweep.json",
            "--out",
            out,
            "--engine",
            "ray",
            "--jobs",
            "2",
            "--no-progress",
            path=[cli_dir / "site"],
        )
    )
    info = json.loads((out / "sweep.json").read_text())
    assert info.get("engine") == "ray", proc.stdout
    import pandas as pd

    table = pd.read_csv(out / "results.csv")
    assert len(table) == 4 and set(table["policy"]) == {"smc"}
    assert sorted(zip(table["lam"], table["boundary"])) == [(10.0, 0.1), (10.0, 0.5), (20.0, 0.1), (20.0, 0.5)]
    assert np.all(np.isfinite(table["ee_rms_mm"]))


@pytest.fixture(scope="module")
def tuned(cli_dir):
    """``rfac-bench tune smc`` on the one-member tiny suite: 2 trials in one batch of 2 (the process's result)."""
    out = cli_dir / "tuned"
    proc = rfac_bench(
        "tune", "smc", "--suite", cli_dir / "tune.toml", "--budget", "2", "--batch", "2", "--engine", "serial",
        "--chatter-max", "10", "--saturation-max", "1", "--no-progress", "--out", out, path=[cli_dir / "site"],
    )  # fmt: skip
    return out, proc


def test_cli_tune(tuned):
    out, proc = tuned
    _ok(proc)
    info = json.loads((out / "tune.json").read_text())
    assert list(info["laws"]) == ["smc"]
    trials = (out / "trials.csv").read_text().splitlines()
    assert len(trials) == 1 + 2
    text = (out / "tuned-smc.toml").read_text()
    assert "smc" in text and "lam" in text


def test_cli_verdict(cli_dir, tuned):
    """The verdict restricted to smc on a held-out tiny suite: paper, matched (the class's matched_gains), tuned."""
    _ok(tuned[1])
    out = cli_dir / "verdict"
    _ok(
        rfac_bench(
            "verdict",
            "--tuned",
            tuned[0],
            "--laws",
            "smc",
            "--suite",
            cli_dir / "test.toml",
            "--engine",
            "serial",
            "--no-progress",
            "--out",
            out,
            path=[cli_dir / "site"],
        )  # fmt: skip
    )
    rows = json.loads((out / "verdict.json").read_text())["rows"]
    assert {("smc", g) for g in ("paper", "matched", "tuned")} <= {(r["law"], r["gains"]) for r in rows}
    matched = next(r for r in rows if r["gains"] == "matched")
    from eval.scenarios import load_scenario

    assert matched["keywords"] == SlidingMode.matched_gains(20.0, 1.0, load_scenario("paper").nominal_model())
    assert all(r["members"] == 2 for r in rows)


def test_cli_check_controller(cli_dir):
    proc = _ok(rfac_bench("check-controller", "smc", path=[cli_dir / "site"]))
    assert "ok" in proc.stdout and "smc" in proc.stdout


def test_cli_bad_plugins(tmp_path):
    bad_plugins(tmp_path)
    for name, problem in (("broken", "libsmc"), ("bad", "search_space['k']")):
        proc = rfac_bench(
            "compare", "--policies", name, *SHORT, "--no-plots", "--quiet", "--out", tmp_path / name, path=[tmp_path]
        )
        assert proc.returncode == 2, proc.stdout + proc.stderr
        assert name in proc.stderr and problem in proc.stderr, proc.stderr
        assert not (tmp_path / name / "results.json").exists()
    proc = rfac_bench("list", "policies", path=[tmp_path])
    assert proc.returncode == 0, proc.stderr
    text = proc.stdout + proc.stderr
    listed = [line.split()[0] for line in proc.stdout.splitlines() if line.startswith("  ") and line.split()]
    assert "smc" in listed
    assert "broken" in text and "libsmc" in text
    assert "bad" in text


def test_register_refuses_an_installed_plugins_name_without_replace(plugin_on_path):
    class Other(SlidingMode):
        """The example law under another module: a second class named 'smc'."""

    with pytest.raises(ValueError, match=r"register: 'smc' is the name of an installed plugin .*replace=True"):
        policies.register(Other)
    assert policies.get_class("smc") is SlidingMode
    try:
        assert policies.register(Other, replace=True) is Other and policies.get_class("smc", validate=False) is Other
    finally:
        policies.unregister("smc")
    assert policies.get_class("smc") is SlidingMode  # the plugin again


def test_list_shows_entry_points_whose_name_is_taken(plugin_on_path, capsys):
    from eval.cli import main

    taken = "[rfac_gym.controllers]\nrfac = rfac_smc:SlidingMode\nsmc = rfac_smc:SlidingMode\n"
    fake_distribution(plugin_on_path, taken, name="rfac-gym-bad")
    importlib.invalidate_caches()
    assert main(["list", "policies"]) == 0
    lines = capsys.readouterr().out.splitlines()
    broken = [ln.split()[0] for ln in lines if "BROKEN" in ln and "is taken" in ln]
    assert sorted(broken) == ["rfac", "smc"]
    assert any(ln.split()[0] == "smc" and "BROKEN" not in ln for ln in lines)  # the first smc still works

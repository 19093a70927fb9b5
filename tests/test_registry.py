"""policies.registry: register / unregister, entry-point plugins, module:Class names, worker snapshots."""

from __future__ import annotations

import sys
import textwrap
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import policies
import rfac_gym  # noqa: F401
from policies import registry

# A law from outside the package: a PD with a constant-inertia feed-forward (the CONTRIBUTING example).
LAW = '''
"""A user's module with one controller."""
from typing import Any

import numpy as np

from policies.base import Controller, gain_vector


class PIDFF(Controller):
    """PD with a constant-inertia feed-forward ``tau = m_bar qdd_d - Kp e - Kv e'`` [N m].

    Args:
        env: the environment.
        m_bar: constant diagonal inertia per joint [kg m^2] (default (0.12, 0.06)).
        kp: position gain [N m/rad] (default 100).
        kv: velocity gain [N m s/rad] (default 10).
    """

    name = "{name}"
    search_space = {{"kp": {{"log_uniform": [10.0, 2000.0]}}, "kv": {{"log_uniform": [1.0, 100.0]}}}}

    def __init__(self, env: Any, *, m_bar: Any = (0.12, 0.06), kp: Any = 100.0, kv: Any = 10.0) -> None:
        super().__init__(env)
        self.m_bar = gain_vector("m_bar", m_bar)
        self.kp = gain_vector("kp", kp)
        self.kv = gain_vector("kv", kv, allow_zero=True)

    def _act(self, obs):
        E = self._error(obs)
        ff = self.m_bar * obs[:, self._cqdd_des]
        tau = ff - self.kp * E[:, :2] - self.kv * E[:, 2:]
        action, applied, _ = self._saturate(tau)
        self._phi_hat = np.full_like(applied, np.nan)
        self._model_term = ff
        self._tau_cmd = tau
        return action
'''


def _module(tmp: Path, module: str, name: str, extra: str = "") -> None:
    (tmp / f"{module}.py").write_text(textwrap.dedent(LAW.format(name=name)) + extra)


def _dist(tmp: Path, dist: str, entries: dict[str, str]) -> None:
    """A fake installed distribution with entry points in the group rfac_gym.controllers."""
    d = tmp / f"{dist}-0.1.dist-info"
    d.mkdir()
    (d / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 0.1\n")
    (d / "entry_points.txt").write_text(
        "[rfac_gym.controllers]\n" + "".join(f"{k} = {v}\n" for k, v in entries.items())
    )


@pytest.fixture
def user_path(tmp_path, monkeypatch):
    """tmp_path on sys.path, the entry-point scan redone, and the registry restored afterwards."""
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(registry, "_PLUGINS", None)
    monkeypatch.setattr(registry, "_ERRORS", {})
    before = dict(registry._REGISTRY)
    yield tmp_path
    registry._REGISTRY.clear()
    registry._REGISTRY.update(before)
    for m in [m for m in sys.modules if m.startswith("userlaw")]:
        del sys.modules[m]


def test_builtins_are_registered_with_their_class_declarations():
    assert {"pd", "ctc", "rfac"} <= set(registry.builtin_names())
    for name in registry.builtin_names():
        cls = policies.get_class(name)
        assert cls.name == name and policies.CONTROLLERS[name] is cls
        e = next(e for e in registry.entries() if e.name == name)
        assert e.origin == "built-in" and e.target == f"{cls.__module__}:{cls.__qualname__}"
    assert "pd" in policies.CONTROLLERS and "nope" not in policies.CONTROLLERS
    assert registry.takes_model("ctc") and not registry.takes_model("pd")


def test_register_unregister_and_live_names(user_path):
    _module(user_path, "userlaw_a", "pidff")
    import userlaw_a

    assert "pidff" not in policies.NAMES
    assert policies.register(userlaw_a.PIDFF) is userlaw_a.PIDFF
    assert "pidff" in policies.NAMES and "pidff" in policies.names() and policies.CONTROLLERS["pidff"]
    env = gym.make("RFAC-Arm2-v0")
    c = policies.make("pidff", env, kp=200.0)
    a, _ = c.predict(env.reset(seed=0)[0])
    assert a.shape == (2,) and np.all(np.isfinite(a))
    assert registry.snapshot() == {"pidff": "userlaw_a:PIDFF"}
    assert "pidff" in registry.tunable()
    policies.register(userlaw_a.PIDFF)  # the same class again: fine
    with pytest.raises(ValueError, match="already registered"):
        policies.register(type("Other", (userlaw_a.PIDFF,), {"name": "pidff"}))
    policies.unregister("pidff")
    assert "pidff" not in policies.names()
    with pytest.raises(ValueError, match="not registered"):
        policies.unregister("pidff")
    with pytest.raises(ValueError, match="built-in"):
        policies.unregister("rfac")
    with pytest.raises(ValueError, match="built-in"):
        policies.register(type("Fake", (userlaw_a.PIDFF,), {"name": "rfac"}))


def test_register_refuses_what_is_not_a_law():
    with pytest.raises(ValueError, match="not a subclass"):
        policies.register(dict)  # type: ignore[arg-type]
    from policies.base import Controller

    with pytest.raises(ValueError, match="name must be"):
        policies.register(type("NoName", (Controller,), {"_act": lambda self, obs: obs}))
    with pytest.raises(ValueError, match="does not implement _act"):
        policies.register(type("NoAct", (Controller,), {"name": "noact"}))


def test_module_class_names_resolve_anywhere_a_name_does(user_path):
    _module(user_path, "userlaw_b", "pidff-b")
    env = gym.make("RFAC-Arm2-v0")
    c = policies.make("userlaw_b:PIDFF", env, kv=5.0)
    assert c.name == "pidff-b" and c.kv.tolist() == [5.0, 5.0]
    assert registry.split_spec("userlaw_b:PIDFF:kp=3") == ("userlaw_b:PIDFF", ["kp=3"])
    assert registry.split_spec("rfac:order=2") == ("rfac", ["order=2"])
    with pytest.raises(ValueError, match="cannot import module 'nowhere'"):
        policies.get_class("nowhere.mod:Law")
    with pytest.raises(ValueError, match="has no 'Missing'"):
        policies.get_class("userlaw_b:Missing")
    with pytest.raises(ValueError, match="not a subclass"):
        policies.get_class("numpy:ndarray")
    with pytest.raises(ValueError, match=r"unknown controller 'rfca' \(did you mean 'rfac'\?\)"):
        policies.get_class("rfca")


def test_entry_point_plugins_load_lazily_and_a_broken_one_is_named(user_path):
    _module(user_path, "userlaw_c", "plug")
    (user_path / "userlaw_broken.py").write_text("raise ImportError('libfoo is missing')\n")
    _dist(user_path, "good_plugin", {"plug": "userlaw_c:PIDFF"})
    _dist(user_path, "bad_plugin", {"broken": "userlaw_broken:Law", "misnamed": "userlaw_c:PIDFF"})
    assert {"plug", "broken", "misnamed"} <= set(policies.names())
    assert "userlaw_c" not in sys.modules  # listed, not imported
    cls = policies.get_class("plug")
    assert cls.name == "plug" and "userlaw_c" in sys.modules
    with pytest.raises(ValueError, match=r"plugin 'broken' .*does not load: ImportError: libfoo is missing"):
        policies.get_class("broken")
    with pytest.raises(ValueError, match="not the entry point's name 'misnamed'"):
        policies.get_class("misnamed")
    by = {e.name: e for e in registry.entries()}
    assert by["plug"].cls is cls and by["plug"].origin == "entry point (good_plugin 0.1)"
    assert by["broken"].cls is None and "libfoo" in (by["broken"].error or "")
    assert set(registry.plugin_errors()) == {"broken", "misnamed"}
    assert "plug" in registry.tunable() and "broken" not in registry.tunable()
    assert registry.snapshot() == {}  # plugins are found by the workers' own scan


def test_bad_declarations_are_refused_before_any_work(user_path):
    extra = textwrap.dedent(
        """
        class BadSpace(PIDFF):
            name = "bad-space"
            search_space = {"kp": {"log_uniform": [-5.0, 10.0]}, "gain": {"uniform": [0.0, 1.0]}}


        class BadMatched(PIDFF):
            name = "bad-matched"

            @classmethod
            def matched_gains(cls, omega, zeta, nominal=None):
                '''Kp = omega^2.'''
                return {"kp": omega**2, "stiffness": 1.0}
        """
    )
    _module(user_path, "userlaw_d", "good-d", extra)
    with pytest.raises(ValueError) as info:
        policies.get_class("userlaw_d:BadSpace")
    text = str(info.value)
    assert "bad-space" in text and "kp" in text and "gain" in text
    with pytest.raises(ValueError, match="stiffness"):
        policies.get_class("userlaw_d:BadMatched")
    assert policies.get_class("userlaw_d:BadSpace", validate=False).name == "bad-space"


def test_restore_registers_a_snapshot_and_names_what_cannot_be_imported(user_path):
    _module(user_path, "userlaw_e", "pidff-e")
    registry.restore({"pidff-e": "userlaw_e:PIDFF"})
    assert policies.get_class("pidff-e").__module__ == "userlaw_e"
    with pytest.raises(ValueError, match="cannot be imported in this worker"):
        registry.restore({"ghost": "__main__:Ghost"})


def test_a_registered_law_reaches_ray_workers(user_path, tmp_path):
    """A script registers a class from its own module and sweeps it on Ray with 2 workers: the workers import it."""
    pytest.importorskip("ray")
    pytest.importorskip("pandas")
    import os
    import subprocess

    _module(user_path, "userlaw_f", "pidff-f")
    script = tmp_path / "run.py"
    script.write_text(
        textwrap.dedent(
            f"""
            import os, policies, userlaw_f
            from eval.sweep.engine import run_sweep

            policies.register(userlaw_f.PIDFF)
            spec = {{
                "name": "registered",
                "scenario": "paper",
                "scenarios": {{"grid": {{"env.duration": [0.05]}}}},
                "chunk": 1,
                "policies": [{{"name": "pidff-f", "grid": {{"kp": [100.0, 200.0, 400.0, 800.0]}}}}],
            }}
            res = run_sweep(spec, {str(tmp_path / "sw")!r}, engine="ray", jobs=2, progress=False)
            bad = res.table["error"].dropna().tolist()
            assert len(res.table) == 4 and not bad, bad
            print("workers", res.table["worker"].nunique() if "worker" in res.table else "?")
            """
        )
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(user_path), os.environ.get("PYTHONPATH", "")])}
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]


def test_a_class_in_main_is_refused_for_ray_with_the_reason(user_path):
    from eval.sweep.engine import Runner

    cls = type("MainLaw", (policies.PD,), {"name": "main-law", "__module__": "__main__"})
    policies.register(cls)
    runner = Runner("ray", 1, None)
    with pytest.raises(ValueError, match="defined in __main__"):
        runner.run(lambda p: [], [], lambda c, r: None, lambda c, t: None)

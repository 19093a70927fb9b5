"""policies.check_controller: a minimal law passes, each broken variant is reported with a clear message."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import pytest
from numpy.typing import NDArray

import policies
from policies.base import Controller, gain_vector
from policies.checks import (
    CHECKS,
    DECLARATION_CHECKS,
    ControllerCheckError,
    ControllerReport,
    check_controller,
    check_declarations,
)


class Minimal(Controller):
    """PI on the joint error: ``tau = -kp e - kv e' - ki I[e]`` [N m] (a minimal law for the checks).

    Args:
        env: the environment (reads dt, tau_max, observation_layout).
        kp, kv: proportional and derivative gains per joint [N m/rad], [N m s/rad] (default 100, 10).
        ki: integral gain per joint [N m/(rad s)] (default 50).
    """

    name = "minimal-test"

    def __init__(self, env: Any, *, kp: Any = 100.0, kv: Any = 10.0, ki: Any = 50.0) -> None:
        super().__init__(env)
        self.kp = gain_vector("kp", kp)
        self.kv = gain_vector("kv", kv)
        self.ki = gain_vector("ki", ki, allow_zero=True)

    def _allocate(self, n: int) -> None:
        self._integral = np.zeros((n, 2))

    def _start(self, obs: NDArray, mask: NDArray[np.bool_]) -> None:
        self._integral[mask] = 0.0

    def _integrate(self, E: NDArray) -> None:
        self._integral += self.dt * E[:, :2]

    def _act(self, obs: NDArray) -> NDArray[np.float32]:
        E = self._error(obs)
        tau = -self.kp * E[:, :2] - self.kv * E[:, 2:] - self.ki * self._integral
        action, _, _ = self._saturate(tau)
        self._integrate(E)
        self._phi_hat = np.full_like(tau, np.nan)
        self._model_term = np.zeros_like(tau)
        self._tau_cmd = tau
        return action


# -- broken variants ---------------------------------------------------------------------------------------------
class Undocumented(Minimal):
    name = "undocumented"

    def __init__(self, env: Any, *, kp: Any = 100.0, kv: Any = 10.0, ki: Any = 50.0, leak: float = 0.0) -> None:
        super().__init__(env, kp=kp, kv=kv, ki=ki)
        self.leak = leak


class Swallows(Minimal):
    """As Minimal, but its ``**kwargs`` accepts anything. Keywords kp, kv, ki as Minimal."""

    name = "swallows"

    def __init__(self, env: Any, *, kp: Any = 100.0, kv: Any = 10.0, ki: Any = 50.0, **kwargs: Any) -> None:
        super().__init__(env, kp=kp, kv=kv, ki=ki)


class SharedState(Minimal):
    """As Minimal (kp, kv, ki), but one integral for every env of a batch: the state is not per env."""

    name = "shared-state"

    def _allocate(self, n: int) -> None:
        self._integral = np.zeros((1, 2))

    def _start(self, obs: NDArray, mask: NDArray[np.bool_]) -> None:
        if mask.all():
            self._integral[:] = 0.0

    def _integrate(self, E: NDArray) -> None:
        self._integral += self.dt * E[:, :2].sum(axis=0)


class OutOfRange(Minimal):
    name = "out-of-range"
    search_space = {"kp": {"uniform": [-10.0, 1000.0]}, "kv": {"log_uniform": [1.0, 100.0]}}


class UnknownDistribution(Minimal):
    name = "unknown-distribution"
    search_space = {"kp": {"normal": [100.0, 10.0]}}


class BadMatched(Minimal):
    name = "bad-matched"

    @classmethod
    def matched_gains(cls, omega: float, zeta: float, nominal: Any = None) -> dict[str, Any]:
        return {"kp": omega**2, "kd": 2.0 * zeta * omega}


class GoodMatched(Minimal):
    name = "good-matched"
    search_space = {"kp": {"log_uniform": [10.0, 1e4]}, "ki": {"choice": [0.0, 50.0]}}

    @classmethod
    def matched_gains(cls, omega: float, zeta: float, nominal: Any = None) -> dict[str, Any]:
        if zeta != 1.0:
            raise ValueError("only zeta = 1")
        return {"kp": 0.1 * omega**2, "kv": 0.2 * omega}


class ClaimsIdentification(Minimal):
    name = "claims-identification"
    identification = frozenset({"phi_hat", "coefficients", "estimator_lag"})


class NeedsModel(Minimal):
    """Minimal with a required keyword: kp, kv, ki, and model (required)."""

    name = "needs-model"

    def __init__(self, env: Any, *, model: Any, kp: Any = 100.0, kv: Any = 10.0, ki: Any = 50.0) -> None:
        super().__init__(env, kp=kp, kv=kv, ki=ki)


class WithModel(NeedsModel):
    name = "with-model"
    bench_kwargs = {"model": "true"}


def _problems(cls: type[Controller], **kw: Any) -> list[str]:
    report = check_controller(cls, raise_on_error=False, **kw)
    assert isinstance(report, ControllerReport) and report.law == cls.name
    return report.problems


# ---------------------------------------------------------------------------------------------------------------
def test_minimal_law_passes():
    report = check_controller(Minimal)
    assert report.ok and report.problems == []
    assert [c for c, _ in report.results] == list(CHECKS)
    statuses = dict(report.results)
    for check in ("class", "name", "keywords documented", "build", "unknown keyword", "predict", "bad observations"):
        assert statuses[check] == "ok", check
    assert statuses["batched = separate"] == "ok" and statuses["evaluate_policy"] == "ok"
    for check in ("search space", "matched gains", "per-env keywords", "identification"):
        assert statuses[check].startswith("skipped: "), check
    assert report.target == f"{__name__}:Minimal"
    assert check_declarations(Minimal) == []
    assert check_controller(Minimal, vec_env=False).status("evaluate_policy") == "skipped: vec_env=False"


def test_report_table_and_dict():
    report = check_controller(SharedState, raise_on_error=False)
    text = str(report)
    assert text.splitlines()[0].startswith("check_controller(shared-state") and "1 problem" in text
    assert "batched = separate" in text and "failed" in text and report.problems[0] in text
    data = report.to_dict()
    json.dumps(data)
    assert data["law"] == "shared-state" and data["ok"] is False and data["problems"] == report.problems
    assert {"check": "batched = separate", "status": "failed"} in data["results"]
    with pytest.raises(KeyError):
        report.status("no such check")


def test_undocumented_keyword():
    (p,) = _problems(Undocumented)
    assert p.startswith("undocumented: ") and "'leak'" in p and "not documented" in p


def test_unknown_keyword_accepted():
    (p,) = _problems(Swallows)
    assert p.startswith("swallows: ") and "no_such_keyword" in p and "TypeError" in p and "**kwargs" in p


def test_state_shared_between_envs():
    (p,) = _problems(SharedState)
    assert p.startswith("shared-state: batched = separate: env ") and "per env" in p
    assert check_declarations(SharedState) == []  # an episode check: not among the declaration checks


def test_search_space_outside_the_keyword_range():
    (p,) = _problems(OutOfRange)
    assert p.startswith("out-of-range: search_space['kp'] = {'uniform': [-10.0, 1000.0]}: ")
    assert "building out-of-range with kp=-10.0 failed: ValueError: kp must be > 0" in p
    assert check_declarations(OutOfRange) == [p]


def test_unknown_distribution():
    (p,) = _problems(UnknownDistribution)
    assert "search_space['kp']" in p and "unknown distribution 'normal'" in p
    for d in policies.base.DISTRIBUTIONS:
        assert d in p  # what is allowed


@pytest.mark.parametrize(
    "space, message",
    [
        ({"kq": {"uniform": [1.0, 2.0]}}, "'kq' is not a keyword of __init__"),
        ({"kp": {"log_uniform": [-1, 10]}}, "lower bound -1 must be > 0 for log_uniform"),
        ({"kp": {"log_uniform": [0.0, 10]}}, "lower bound 0.0 must be > 0 for log_uniform"),
        ({"kp": {"uniform": [10.0, 1.0]}}, "lower bound 10.0 must be < upper bound 1.0"),
        ({"kp": {"uniform": [1.0]}}, "uniform needs [lo, hi]"),
        ({"kp": {"uniform": [1.0, float("inf")]}}, "finite numbers"),
        ({"kp": {"int_uniform": [1.5, 10]}}, "int_uniform bounds must be integers"),
        ({"kp": {"choice": []}}, "choice needs one or more values"),
        ({"kp": {"choice": [1.0, -1.0]}}, "building bad-space with kp=-1.0 failed"),
        ({"kp": {"uniform": 3.0}}, "must be a list"),
        ({"kp": {"uniform": [1.0, 2.0], "log_uniform": [1.0, 2.0]}}, "a dict of one entry"),
        ({"kp": "log"}, "a dict of one entry"),
    ],
)
def test_malformed_search_spaces(space, message):
    cls = type("BadSpace", (Minimal,), {"name": "bad-space", "search_space": space})
    problems = check_declarations(cls)
    assert len(problems) == 1 and message in problems[0], problems
    assert problems[0].startswith(f"bad-space: search_space[{next(iter(space))!r}] = ")


def test_matched_gains_with_an_unknown_keyword():
    problems = _problems(BadMatched)
    assert len(problems) == 4  # omega = 10, 20, 40 at zeta = 1, and zeta = 0.7
    assert all("returned keyword 'kd', which is not a keyword of __init__" in p for p in problems)
    assert problems[0].startswith("bad-matched: matched_gains(10, 1, None)")


def test_good_matched_gains_and_search_space_pass():
    report = check_controller(GoodMatched)
    assert report.status("matched gains") == "ok" and report.status("search space") == "ok"


def test_matched_gains_that_do_not_build_or_crash():
    def raises(cls, omega, zeta, nominal=None):
        raise RuntimeError("boom")

    def negative(cls, omega, zeta, nominal=None):
        return {"kp": -omega}

    def not_a_dict(cls, omega, zeta, nominal=None):
        return [omega]

    for fn, message in (
        (raises, "raised RuntimeError: boom"),
        (negative, "building m with kp=-10.0 failed: ValueError"),
        (not_a_dict, "must return a dict of keywords"),
    ):
        cls = type("M", (Minimal,), {"name": "m", "matched_gains": classmethod(fn)})
        problems = check_declarations(cls)
        assert problems and message in problems[0], problems


def test_identification_claimed_but_not_delivered():
    problems = _problems(ClaimsIdentification)
    assert len(problems) == 3, problems
    text = "\n".join(problems)
    assert "declares 'phi_hat' but phi_hat is" in text
    assert "declares 'coefficients' but param_estimate() returned None" in text
    assert "declares 'estimator_lag' but estimator_lag() returned None" in text


@pytest.mark.parametrize(
    "attrs, message",
    [
        ({"name": "My Law"}, "name 'My Law' is not a valid law name"),
        ({"name": "controller"}, "keeps the base class's name"),
        ({"identification": frozenset({"phi"})}, "identification declares 'phi', not an identification output"),
        ({"identification": "phi_hat"}, "identification must be a frozenset"),
        ({"per_env_keywords": ("kp", "gain")}, "per_env_keywords lists 'gain'"),
        ({"bench_kwargs": {"gain": 1.0}}, "bench_kwargs has 'gain'"),
        ({"__doc__": "A law without a word on its gains."}, "keyword 'kp' of __init__ is not documented"),
    ],
)
def test_bad_declarations(attrs, message):
    cls = type("Bad", (Minimal,), {"name": "bad", **attrs})
    problems = check_declarations(cls)
    assert any(message in p for p in problems), problems


def test_required_keyword_needs_bench_kwargs():
    (p,) = check_declarations(NeedsModel)
    assert (
        p.startswith("needs-model: building needs-model(env) on RFAC-Arm2-v0 failed: TypeError") and "bench_kwargs" in p
    )
    report = check_controller(NeedsModel, raise_on_error=False)
    assert report.status("predict") == "skipped: the law does not build with bench_kwargs"
    assert check_controller(WithModel).ok


def test_not_a_controller_class():
    report = check_controller(dict, raise_on_error=False)  # type: ignore[arg-type]
    assert (
        report.results[0] == ("class", "failed") and "not a subclass of policies.base.Controller" in report.problems[0]
    )
    assert all(s == "skipped: not a controller class" for _, s in report.results[1:])
    no_act = type("NoAct", (Controller,), {"name": "no-act", "__doc__": "Nothing."})
    assert any("does not implement _act" in p for p in check_declarations(no_act))

    class NoDoc(Controller):
        name = "no-doc"

        def __init__(self, env: Any, *, kp: float = 1.0) -> None:
            super().__init__(env)

        _act = Minimal._act

    assert check_declarations(NoDoc) == [
        "no-doc: the class has no docstring; document every keyword of __init__ in it: ['kp']"
    ]


def test_raise_on_error_lists_every_problem():
    class Many(Swallows):
        name = "many"
        search_space = {"kp": {"normal": [1, 2]}, "kv": {"log_uniform": [-1.0, 10.0]}}
        identification = frozenset({"coefficients"})

        def __init__(self, env: Any, *, kp: Any = 100.0, kv: Any = 10.0, ki: Any = 50.0, gain: float = 1.0, **kw: Any):
            super().__init__(env, kp=kp, kv=kv, ki=ki)

    report = check_controller(Many, raise_on_error=False)
    assert len(report.problems) == 5, report.problems
    with pytest.raises(ControllerCheckError) as info:
        check_controller(Many)
    assert isinstance(info.value, ValueError)
    assert info.value.report.problems == report.problems
    message = str(info.value)
    assert message.startswith("controller 'many' fails 5 conformance checks:")
    for p in report.problems:
        assert p in message
    for word in ("'gain'", "no_such_keyword", "'normal'", "-1.0", "coefficients"):
        assert word in message


def test_names_and_import_paths():
    assert check_controller("pd", vec_env=False).target == "policies.classic:PD"
    assert check_controller("policies.classic:PD", vec_env=False).law == "pd"
    report = check_controller("no-such-law", raise_on_error=False)
    assert not report.ok and report.problems[0].startswith("no-such-law: unknown controller 'no-such-law'")
    policies.register(Minimal)
    try:
        assert check_controller("minimal-test", vec_env=False).ok
    finally:
        policies.unregister("minimal-test")
    # an import path the registry refuses (a bad name) is still checked, reporting every problem
    report = check_controller(f"{__name__}:BadName", raise_on_error=False)
    assert report.target == f"{__name__}:BadName" and any("not a valid law name" in p for p in report.problems)


class BadName(Minimal):
    name = "Bad Name"


def test_env_argument():
    assert check_controller(Minimal, env={"dt": 0.002}, vec_env=False).ok
    assert check_controller(Minimal, env=gymnasium.make("RFAC-Arm2-v0", dt=0.002, duration=0.05)).ok
    with pytest.raises(TypeError, match="env must be None"):
        check_controller(Minimal, env=object())


def test_policies_exports_check_controller():
    assert policies.check_controller is check_controller
    assert set(DECLARATION_CHECKS) < set(CHECKS)


def test_check_declarations_is_fast():
    check_declarations("rfac")  # imports, env registration
    t0 = time.perf_counter()
    for name in policies.names():
        assert check_declarations(name) == [], name
    assert (time.perf_counter() - t0) / len(policies.names()) < 1.0


def test_the_contributing_example_law_passes(tmp_path, monkeypatch):
    """The class CONTRIBUTING.md shows under "Add a controller" passes every check, as it says."""
    text = (Path(__file__).resolve().parents[1] / "CONTRIBUTING.md").read_text(encoding="utf-8")
    start = text.index('"""PID on the joint error with a constant-inertia feed-forward')
    (tmp_path / "contrib_pidff.py").write_text(text[start : text.index("```", start)])
    monkeypatch.syspath_prepend(str(tmp_path))
    report = check_controller("contrib_pidff:PIDFF", raise_on_error=False)
    assert report.ok, str(report)

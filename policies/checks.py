"""Conformance checks of a controller class: :func:`check_controller` (as Gymnasium's ``check_env`` for an env).

``policies.check_controller(MyLaw)`` (or a name, ``"rfac"``, or an import path, ``"mypkg.smc:SMC"``) runs every check
below on ``RFAC-Arm2-v0`` and reports every problem found, each naming the law, the check and what is wrong (or what
is allowed). The built-in laws pass them all (``tests/test_policies.py``); a new law passes them when it meets the
contract of ``CONTRIBUTING.md`` ("Add a controller"). A capability the class does not declare (per-env keywords, a
search space, matched gains, identification outputs) is not checked: a minimal law (a ``name``, a docstring that
documents its keywords, ``_allocate``/``_start``/``_act``) passes.

:func:`check_declarations` runs only the cheap checks (marked *declaration*: the class, its attributes and a few
constructions, no episode) in well under a second; the registry and the command line use it to refuse a bad plugin
before any work starts.

========================  ============  ===============================================================================
check                     kind          what it checks
========================  ============  ===============================================================================
``class``                 declaration   a subclass of :class:`policies.base.Controller` implementing ``_act``
                                        (``_allocate`` / ``_start`` only if it has state), ``__init__(self, env, ...)``
``name``                  declaration   ``name`` is a lowercase name (letters, digits, ``. _ + -``), not the base's
``keywords documented``   declaration   every ``__init__`` keyword (besides ``self``, ``env``) appears in the class
                                        docstring
``declared attributes``   declaration   ``per_env_keywords``, ``bench_kwargs``, ``derived_defaults`` name keywords;
                                        ``identification`` is a set of :data:`policies.base.IDENTIFICATION_OUTPUTS`
``build``                 declaration   the law builds with ``bench_kwargs`` on ``gymnasium.make("RFAC-Arm2-v0")``
``unknown keyword``       declaration   an unknown keyword raises ``TypeError`` (no ``**kwargs`` that swallows it)
``search space``          declaration   every key is an ``__init__`` keyword, every distribution one of
                                        :data:`policies.base.DISTRIBUTIONS` with a well-formed value; the law builds
                                        and predicts one step at each bound (each choice), ``check_stability="off"``
``matched gains``         declaration   ``matched_gains(omega, 1, None)`` returns a dict of ``__init__`` keywords
                                        with which the law builds, at omega = 10, 20, 40 rad/s; ``zeta = 0.7`` returns
                                        such a dict or raises ``ValueError``
``predict``               episode       action (2,) float32 in [-1, 1], state None; ``phi_hat``, ``model_term``,
                                        ``tau_cmd`` (2,), and (3, 2) after a batch of 3; ``tau_cmd`` finite;
                                        ``phi_hat`` finite or all NaN (no model); outputs and actions are copies;
                                        ``param_estimate()`` None or finite
``bad observations``      episode       a wrong shape, NaN / inf values and a bad ``episode_start`` raise ValueError
``batched = separate``    episode       3 envs in one batch give the actions, ``tau_cmd`` and ``phi_hat`` of 3 separate
                                        controllers, with one env reset mid-way (all state is per env)
``per-env keywords``      episode       the ``per_env_keywords`` accept :class:`policies.PerEnv` values; env ``i``
                                        gives the actions, ``tau_cmd`` and ``phi_hat`` of the law built with the
                                        ``i``-th values alone (numbers scaled 0.8 / 1 / 1.25, ``model`` per env)
``evaluate_policy``       episode       SB3's ``evaluate_policy`` on a ``DummyVecEnv`` of 2 short envs
                                        (``vec_env=True``)
``identification``        episode       each declared output is delivered: ``phi_hat`` finite after a predict,
                                        ``param_estimate()`` has the 12 coefficients of
                                        :data:`rfac_gym.lumped.COEFFICIENTS`, ``estimator_lag()`` finite (m,) or (n, m)
========================  ============  ===============================================================================

Gains are probed with ``StabilityWarning`` (and every other warning) silenced: the checks test the contract, not the
gains.
"""

from __future__ import annotations

import inspect
import math
import re
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .base import DISTRIBUTIONS, IDENTIFICATION_OUTPUTS, Controller, PerEnv
from .registry import _NAME_RE

__all__ = [
    "ENV_ID",
    "CHECKS",
    "DECLARATION_CHECKS",
    "ControllerReport",
    "ControllerCheckError",
    "check_controller",
    "check_declarations",
]

#: The environment every check runs on.
ENV_ID = "RFAC-Arm2-v0"

#: The names of the declaration checks (:func:`check_declarations`), in order.
DECLARATION_CHECKS: tuple[str, ...] = (
    "class",
    "name",
    "keywords documented",
    "declared attributes",
    "build",
    "unknown keyword",
    "search space",
    "matched gains",
)
#: The names of every check of :func:`check_controller`, in order.
CHECKS: tuple[str, ...] = DECLARATION_CHECKS + (
    "predict",
    "bad observations",
    "batched = separate",
    "per-env keywords",
    "evaluate_policy",
    "identification",
)

#: The same rule as the registry's (``policies.registry``): lowercase letters, digits and ``. _ + -``.
#: omega [rad/s] at which ``matched_gains`` is called
_OMEGAS = (10.0, 20.0, 40.0)
_UNKNOWN = "no_such_keyword"


# ---------------------------------------------------------------------------------------------------------------
# the report
# ---------------------------------------------------------------------------------------------------------------
class ControllerCheckError(ValueError):
    """A controller class fails :func:`check_controller`; the message lists every problem, ``report`` has them all."""

    def __init__(self, report: ControllerReport) -> None:
        self.report = report
        n = len(report.problems)
        lines = "\n".join(f"  - {p}" for p in report.problems)
        super().__init__(f"controller {report.law!r} fails {n} conformance check{'s' if n != 1 else ''}:\n{lines}")


@dataclass
class ControllerReport:
    """What :func:`check_controller` found.

    Attributes:
        law: the law's name (its class name if it has no valid ``name``).
        target: the class's import path ``module:Class`` ("" if the law did not resolve to a class).
        results: one ``(check, status)`` per check of :data:`CHECKS`, status ``"ok"``, ``"failed"`` or
            ``"skipped: <reason>"``.
        problems: every problem found, each naming the law, the check and what is wrong.
    """

    law: str
    target: str = ""
    results: list[tuple[str, str]] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """True when no check found a problem (skipped checks do not count)."""
        return not self.problems

    def status(self, check: str) -> str:
        """The status of one check.

        Raises:
            KeyError: a check that did not run.
        """
        for name, status in self.results:
            if name == check:
                return status
        raise KeyError(check)

    def __str__(self) -> str:
        head = f"check_controller({self.law}{', ' + self.target if self.target else ''}): "
        head += "ok" if self.ok else f"{len(self.problems)} problem{'s' if len(self.problems) != 1 else ''}"
        width = max([len("check")] + [len(c) for c, _ in self.results])
        lines = [head, f"  {'check':<{width}}  status", f"  {'-' * width}  {'-' * 6}"]
        lines += [f"  {c:<{width}}  {s}" for c, s in self.results]
        if self.problems:
            lines.append("problems:")
            lines += [f"  - {p}" for p in self.problems]
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        """Plain data (JSON friendly): ``law``, ``target``, ``ok``, ``results`` (``check``, ``status``), ``problems``."""
        return {
            "law": self.law,
            "target": self.target,
            "ok": self.ok,
            "results": [{"check": c, "status": s} for c, s in self.results],
            "problems": list(self.problems),
        }


# ---------------------------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------------------------
class _Skip(Exception):
    """A check that does not apply (its message is the reason)."""


def _exc(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


def _kw(values: Mapping[str, Any]) -> str:
    return ", ".join(f"{k}={v!r}" for k, v in values.items())


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_))


def _is_int(x: Any) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))


def _finite(x: Any) -> bool:
    try:
        return bool(np.all(np.isfinite(np.asarray(x, dtype=np.float64))))
    except (TypeError, ValueError):
        return False


def _first_mismatch(a: Any, b: Any, rtol: float, atol: float) -> str | None:
    """None when ``a`` and ``b`` agree (NaN equals NaN), else a description of the largest difference."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape:
        return f"shapes {a.shape} and {b.shape}"
    if np.all(np.isclose(a, b, rtol=rtol, atol=atol, equal_nan=True)):
        return None
    return f"{a.tolist()} vs {b.tolist()} (atol {atol:g}, rtol {rtol:g})"


def _resolve(law: Any) -> tuple[Any, str | None]:
    """The object a law names and, if it cannot be resolved, why not."""
    if not isinstance(law, str):
        return law, None
    from . import registry

    try:
        return registry.get_class(law, validate=False), None
    except ValueError as exc:
        # the registry refuses a class that fails its structural checks: import it anyway to report every problem
        if registry.is_class_path(law):
            try:
                return registry._import(law), None
            except Exception:
                pass
        return None, str(exc)


def _label(obj: Any, fallback: str = "?") -> str:
    name = getattr(obj, "name", None)
    if isinstance(name, str) and name and name != Controller.name:
        return name
    return getattr(obj, "__qualname__", fallback)


class _Envs:
    """Makes the environments of the checks: ``RFAC-Arm2-v0`` with the user's keywords (and the checks' overrides)."""

    def __init__(self, env: Any) -> None:
        if env is None:
            self.kwargs: dict[str, Any] = {}
        elif isinstance(env, Mapping):
            self.kwargs = dict(env)
        else:
            spec = getattr(env, "spec", None)
            if getattr(spec, "id", None) != ENV_ID:
                raise TypeError(
                    f"check_controller: env must be None, a dict of {ENV_ID} keywords, or an env made by "
                    f"gymnasium.make({ENV_ID!r}, ...) (its keywords are reused); got {env!r}"
                )
            self.kwargs = dict(getattr(spec, "kwargs", None) or {})
        self._default: Any = None

    @property
    def default(self) -> Any:
        """One env with the user's keywords (made once)."""
        if self._default is None:
            self._default = self.make()
        return self._default

    def make(self, **overrides: Any) -> Any:
        import gymnasium

        import rfac_gym  # noqa: F401  (registers the env id)

        return gymnasium.make(ENV_ID, **{**self.kwargs, **overrides})

    @property
    def dt(self) -> float:
        return float(self.default.unwrapped.dt)

    def at_least(self, steps: int) -> dict[str, Any]:
        """The ``duration`` override for episodes of at least ``steps`` control steps (none if they are)."""
        if int(self.default.unwrapped.n_steps) >= steps:
            return {}
        return {"duration": (steps + 5) * self.dt}

    def payload_arm(self) -> Any:
        """The user's arm with 0.1 kg more payload (a second true arm for the per-env checks)."""
        from rfac_gym.model import ArmParams

        arm = ArmParams.from_dict(self.kwargs.get("arm") or {})
        return arm.replace(payload=arm.payload + 0.1)


# ---------------------------------------------------------------------------------------------------------------
# the checks
# ---------------------------------------------------------------------------------------------------------------
class _Checker:
    """Runs the checks of one class; each ``_check_*`` method returns its problems or raises :class:`_Skip`."""

    def __init__(self, cls: Any, envs: _Envs, vec_env: bool = True) -> None:
        self.cls = cls
        self.envs = envs
        self.vec_env = vec_env
        self.law = _label(cls)
        self.is_class = False
        self.keywords: list[str] = []
        self.var_keyword = False
        self.bench: dict[str, Any] = {}
        self.builds = False
        self._first_obs: NDArray[np.float64] | None = None

    # -- helpers ----------------------------------------------------------------------------------------------
    def _p(self, text: str) -> str:
        return f"{self.law}: {text}"

    def _stability_off(self, values: Mapping[str, Any]) -> dict[str, Any]:
        if "check_stability" in self.keywords and "check_stability" not in values:
            return {"check_stability": "off"}
        return {}

    def build(self, env: Any = None, **kwargs: Any) -> Any:
        """The law built on ``env`` (default: the user's env) with ``bench_kwargs`` overridden by ``kwargs``."""
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return self.cls(self.envs.default if env is None else env, **{**self.bench, **kwargs})

    def _obs(self) -> NDArray[np.float64]:
        """The first observation of the user's env (seed 0), a fresh copy each call."""
        if self._first_obs is None:
            obs, _ = self.envs.default.reset(seed=0)
            self._first_obs = np.asarray(obs, dtype=np.float64)
        return self._first_obs.copy()

    def _probe(self, what: str, values: Mapping[str, Any]) -> str | None:
        """Build the law with ``values`` (stability check off) and predict one step; None or the problem."""
        extra = self._stability_off(values)
        try:
            c = self.build(**values, **extra)
        except Exception as exc:
            return self._p(f"{what}: building {self.law} with {_kw(values)} failed: {_exc(exc)}")
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                a, _ = c.predict(self._obs())
        except Exception as exc:
            return self._p(f"{what}: {self.law} built with {_kw(values)} failed to predict one step: {_exc(exc)}")
        if not _finite(a):
            return self._p(f"{what}: {self.law} built with {_kw(values)} gave a non-finite action {a!r}")
        return None

    def _needs_build(self) -> None:
        if not self.builds:
            raise _Skip("the law does not build with bench_kwargs")

    # -- declaration checks -----------------------------------------------------------------------------------
    def _check_class(self) -> list[str]:
        cls = self.cls
        if not isinstance(cls, type) or not issubclass(cls, Controller):
            return [self._p(f"{cls!r} is not a subclass of policies.base.Controller")]
        self.is_class = True
        params = inspect.signature(cls.__init__).parameters
        self.keywords = [
            p.name
            for p in params.values()
            if p.name not in ("self", "env") and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)
        ]
        self.var_keyword = any(p.kind is p.VAR_KEYWORD for p in params.values())
        bench = getattr(cls, "bench_kwargs", {})
        self.bench = dict(bench) if isinstance(bench, Mapping) else {}
        out = []
        if cls._act is Controller._act:
            out.append(
                self._p(
                    f"{cls.__qualname__} does not implement _act(obs) (one control step for the batch; a law with state "
                    f"also implements _allocate(n) and _start(obs, mask); see policies.base.Controller)"
                )
            )
        names = list(params)
        if names[:2] != ["self", "env"]:
            out.append(self._p(f"__init__ must take (self, env, *, keywords...); its parameters are {names}"))
        return out

    def _check_name(self) -> list[str]:
        name = self.cls.name
        if not isinstance(name, str) or not _NAME_RE.match(name):  # the registry's rule
            return [
                self._p(
                    f"name {name!r} is not a valid law name: set the class attribute name to a lowercase name of "
                    f'letters, digits and . _ + - (e.g. name = "smc")'
                )
            ]
        if name == Controller.name:
            return [self._p(f'the class keeps the base class\'s name {name!r}: set the class attribute name = "..."')]
        return []

    def _check_documented(self) -> list[str]:
        doc = None
        for klass in self.cls.__mro__:
            if klass is Controller or klass is object:
                break
            if klass.__doc__:
                doc = klass.__doc__
                break
        if not self.keywords:
            return []
        if not doc:
            return [self._p(f"the class has no docstring; document every keyword of __init__ in it: {self.keywords}")]
        missing = [k for k in self.keywords if not re.search(rf"\b{re.escape(k)}\b", doc)]
        return [
            self._p(f"keyword {k!r} of __init__ is not documented in the class docstring (document every keyword)")
            for k in missing
        ]

    def _check_attributes(self) -> list[str]:
        cls, out = self.cls, []
        per = getattr(cls, "per_env_keywords", ())
        if isinstance(per, str) or not isinstance(per, Sequence):
            out.append(self._p(f"per_env_keywords must be a tuple of keyword names, got {per!r}"))
        else:
            for k in per:
                if k not in self.keywords:
                    out.append(
                        self._p(f"per_env_keywords lists {k!r}, which is not a keyword of __init__ ({self.keywords})")
                    )
        bench = getattr(cls, "bench_kwargs", {})
        if not isinstance(bench, Mapping):
            out.append(self._p(f"bench_kwargs must be a dict of keywords, got {bench!r}"))
        else:
            for k in bench:
                if k not in self.keywords and not self.var_keyword:
                    out.append(self._p(f"bench_kwargs has {k!r}, which is not a keyword of __init__ ({self.keywords})"))
        derived = getattr(cls, "derived_defaults", {})
        if not isinstance(derived, Mapping):
            out.append(self._p(f"derived_defaults must be a dict of keywords, got {derived!r}"))
        else:
            for k in derived:
                if k not in self.keywords:
                    out.append(
                        self._p(f"derived_defaults has {k!r}, which is not a keyword of __init__ ({self.keywords})")
                    )
        ident: Any = getattr(cls, "identification", frozenset())
        allowed = ", ".join(sorted(IDENTIFICATION_OUTPUTS))
        if isinstance(ident, str) or not isinstance(ident, (set, frozenset, tuple, list)):
            out.append(self._p(f"identification must be a frozenset of names ({allowed}), got {ident!r}"))
        else:
            for k in ident:
                if k not in IDENTIFICATION_OUTPUTS:
                    out.append(
                        self._p(f"identification declares {k!r}, not an identification output; allowed: {allowed}")
                    )
        space = getattr(cls, "search_space", {})
        if not isinstance(space, Mapping):
            out.append(self._p(f"search_space must be a dict keyword -> distribution, got {space!r}"))
        return out

    def _check_build(self) -> list[str]:
        try:
            self.build()
        except Exception as exc:
            hint = ""
            if re.search(r"missing|required|needs", str(exc)):
                hint = " (a keyword the law requires, such as model=, belongs in the class attribute bench_kwargs)"
            args = "".join(f", {k}={v!r}" for k, v in self.bench.items())
            return [self._p(f"building {self.law}(env{args}) on {ENV_ID} failed: {_exc(exc)}{hint}")]
        self.builds = True
        return []

    def _check_unknown_keyword(self) -> list[str]:
        self._needs_build()
        try:
            self.build(**{_UNKNOWN: 1.0})
        except TypeError:
            return []
        except Exception as exc:
            return [self._p(f"an unknown keyword {_UNKNOWN}=1.0 must raise TypeError, it raised {_exc(exc)}")]
        return [
            self._p(
                f"an unknown keyword {_UNKNOWN}=1.0 was accepted; it must raise TypeError (does __init__ swallow "
                f"**kwargs?)"
            )
        ]

    def _check_search_space(self) -> list[str]:
        space = getattr(self.cls, "search_space", {})
        if not isinstance(space, Mapping):
            raise _Skip("search_space is not a dict (see declared attributes)")
        if not space:
            raise _Skip("no search space")
        out: list[str] = []
        allowed = "; ".join(f"{d} ({form})" for d, form in DISTRIBUTIONS.items())
        for key, dist in space.items():
            where = f"search_space[{key!r}] = {dist!r}"
            if key not in self.keywords:
                out.append(self._p(f"{where}: {key!r} is not a keyword of __init__ ({self.keywords})"))
                continue
            if not isinstance(dist, Mapping) or len(dist) != 1:
                out.append(self._p(f"{where}: a distribution is a dict of one entry, one of: {allowed}"))
                continue
            ((kind, value),) = dist.items()
            if kind not in DISTRIBUTIONS:
                out.append(self._p(f"{where}: unknown distribution {kind!r}; allowed: {allowed}"))
                continue
            problem, points = self._distribution(kind, value)
            if problem:
                out.append(self._p(f"{where}: {problem}"))
                continue
            if not self.builds:
                continue
            for v in points:
                p = self._probe(where, {key: v})
                if p:
                    out.append(p)
        return out

    @staticmethod
    def _distribution(kind: str, value: Any) -> tuple[str | None, list[Any]]:
        """The problem of a distribution's value (None if well formed) and the points to build the law at."""
        if not isinstance(value, (list, tuple)):
            return f"the value of {kind} must be a list {DISTRIBUTIONS[kind]}, got {value!r}", []
        if kind == "choice":
            if not value:
                return "choice needs one or more values, got an empty list", []
            return None, list(value)
        if len(value) != 2:
            return f"{kind} needs [lo, hi] ({DISTRIBUTIONS[kind]}), got {len(value)} values", []
        lo, hi = value
        if kind == "int_uniform":
            if not (_is_int(lo) and _is_int(hi)):
                return f"int_uniform bounds must be integers, got {lo!r} and {hi!r}", []
        elif not (_is_number(lo) and _is_number(hi) and math.isfinite(lo) and math.isfinite(hi)):
            return f"{kind} bounds must be finite numbers, got {lo!r} and {hi!r}", []
        if not lo < hi:
            return f"lower bound {lo!r} must be < upper bound {hi!r}", []
        if kind == "log_uniform" and not lo > 0:
            return f"lower bound {lo!r} must be > 0 for log_uniform", []
        return None, [lo, hi]

    def _check_matched_gains(self) -> list[str]:
        fn = getattr(self.cls, "matched_gains", None)
        if fn is None:
            raise _Skip("no matched_gains")
        if not callable(fn):
            return [self._p(f"matched_gains must be a classmethod (omega, zeta, nominal) -> dict, got {fn!r}")]
        out: list[str] = []
        for omega, zeta in [(w, 1.0) for w in _OMEGAS] + [(20.0, 0.7)]:
            call = f"matched_gains({omega:g}, {zeta:g}, None)"
            try:
                gains = fn(omega, zeta, None)
            except ValueError as exc:
                if zeta != 1.0:
                    continue  # the structure cannot realise this damping: allowed
                out.append(self._p(f"{call} raised {_exc(exc)}"))
                continue
            except Exception as exc:
                out.append(
                    self._p(
                        f"{call} raised {_exc(exc)} (it returns a dict, or raises ValueError for a zeta "
                        f"the structure cannot realise)"
                    )
                )
                continue
            if not isinstance(gains, Mapping):
                out.append(self._p(f"{call} must return a dict of keywords, got {gains!r}"))
                continue
            bad = [k for k in gains if k not in self.keywords]
            for k in bad:
                out.append(
                    self._p(f"{call} returned keyword {k!r}, which is not a keyword of __init__ ({self.keywords})")
                )
            if bad or not self.builds:
                continue
            p = self._probe(call, dict(gains))
            if p:
                out.append(p)
        return out

    # -- episode checks ---------------------------------------------------------------------------------------
    def _check_predict(self) -> list[str]:
        self._needs_build()
        out: list[str] = []
        c = self.build()
        obs = self._obs()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            a, state = c.predict(obs)
            if not (isinstance(a, np.ndarray) and a.shape == (2,) and a.dtype == np.float32):
                out.append(self._p(f"predict(one observation) must return an action of shape (2,), float32; got {a!r}"))
            elif not (np.all(np.isfinite(a)) and np.all(np.abs(a) <= 1.0)):
                out.append(self._p(f"the action must be finite and in [-1, 1] (normalised currents), got {a!r}"))
            if state is not None:
                out.append(self._p(f"predict(obs) must return the state it was given (None), got {state!r}"))
            out += self._outputs(c, (2,), "one observation")
            batch = np.stack([obs, obs, obs])
            a3, _ = c.predict(batch, episode_start=np.ones(3, dtype=bool))
            if not (isinstance(a3, np.ndarray) and a3.shape == (3, 2) and a3.dtype == np.float32):
                out.append(self._p(f"predict(a batch of 3) must return actions of shape (3, 2), float32; got {a3!r}"))
            if c.n_envs != 3:
                out.append(self._p(f"n_envs is {c.n_envs} after a batch of 3 observations"))
            out += self._outputs(c, (3, 2), "a batch of 3")
            held = {k: getattr(c, k) for k in ("phi_hat", "model_term", "tau_cmd")}
            for k, v in held.items():
                if np.shares_memory(v, getattr(c, k)):
                    out.append(self._p(f"{k} returns the same array twice; outputs must be copies (they are held)"))
            before = {k: np.array(v) for k, v in held.items()}
            a3_before = np.array(a3)
            c.predict(batch * 0.5)
            for k, v in held.items():
                if np.shares_memory(v, getattr(c, k)) or not np.array_equal(v, before[k], equal_nan=True):
                    out.append(self._p(f"{k} held from one step changed at the next predict; outputs must be copies"))
            if not np.array_equal(a3, a3_before):
                out.append(self._p("an action returned by predict changed at the next predict; return a new array"))
            est = c.param_estimate()
        if est is not None:
            if not isinstance(est, Mapping):
                out.append(self._p(f"param_estimate() must return None or a dict name -> array, got {type(est)}"))
            else:
                bad = [k for k, v in est.items() if not _finite(v)]
                if bad:
                    out.append(self._p(f"param_estimate() has non-finite (or non-numeric) entries {bad}"))
        return out

    def _outputs(self, c: Any, shape: tuple[int, ...], after: str) -> list[str]:
        out = []
        values = {}
        for k in ("phi_hat", "model_term", "tau_cmd"):
            v = values[k] = np.asarray(getattr(c, k))
            if v.shape != shape:
                out.append(self._p(f"{k} must have shape {shape} after predict({after}), got {v.shape}"))
        tau, phi = values["tau_cmd"], values["phi_hat"]
        if tau.shape == shape and not np.all(np.isfinite(tau)):
            out.append(self._p(f"tau_cmd must be finite after predict({after}), got {tau.tolist()}"))
        if phi.shape == shape and not (np.all(np.isfinite(phi)) or np.all(np.isnan(phi))):
            out.append(
                self._p(
                    f"phi_hat must be finite (an estimate of phi) or NaN everywhere (a law without a model) after "
                    f"predict({after}), got {phi.tolist()}"
                )
            )
        return out

    def _check_bad_observations(self) -> list[str]:
        self._needs_build()
        c = self.build()
        obs = self._obs()
        qd = c.observation_layout["qd"].indices(obs.size)[0]
        nan, inf = obs.copy(), obs.copy()
        nan[qd] = np.nan
        inf[qd] = np.inf
        cases = [
            (f"an observation of shape ({obs.size - 1},)", "shape", lambda: c.predict(obs[:-1])),
            (f"an observation of shape (1, 1, {obs.size})", "shape", lambda: c.predict(obs.reshape(1, 1, -1))),
            ("an observation with a NaN", "non-finite", lambda: c.predict(nan)),
            ("a batch with an inf", "non-finite", lambda: c.predict(np.stack([obs, inf]))),
            (
                "episode_start of shape (3,) for a batch of 2",
                "episode_start",
                lambda: c.predict(np.stack([obs, obs]), episode_start=np.ones(3, dtype=bool)),
            ),
        ]
        out = []
        for what, word, call in cases:
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    call()
            except ValueError as exc:
                if word not in str(exc):
                    out.append(self._p(f"{what} raised ValueError without naming the problem ({word!r}): {exc}"))
                continue
            except Exception as exc:
                out.append(self._p(f"{what} must raise ValueError, it raised {_exc(exc)}"))
                continue
            out.append(self._p(f"{what} was accepted; it must raise ValueError"))
        return out

    def _check_batched(self) -> list[str]:
        """A batch of 3 envs against 3 separate controllers fed the same observations; env 1 reset at step 30."""
        self._needs_build()
        n, steps, reset_at = 3, 60, (30, 1)
        kw = {"initial_noise": 0.05} if "initial_noise" not in self.envs.kwargs else {}
        envs = [self.envs.make(**kw, **self.envs.at_least(steps)) for _ in range(n)]
        obs = np.stack([e.reset(seed=i)[0] for i, e in enumerate(envs)])
        batched = self.build()
        singles = [self.build() for _ in range(n)]
        starts = np.ones(n, dtype=bool)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for k in range(steps):
                a, _ = batched.predict(obs, episode_start=starts)
                phi_b, tau_b = batched.phi_hat, batched.tau_cmd
                for i, s in enumerate(singles):
                    ai, _ = s.predict(obs[i], episode_start=np.array([starts[i]]))
                    for what, x, y, rtol, atol in (
                        ("action", a[i], ai, 0.0, 1e-6),
                        ("tau_cmd", tau_b[i], s.tau_cmd, 1e-9, 1e-9),
                        ("phi_hat", phi_b[i], s.phi_hat, 1e-9, 1e-9),
                    ):
                        bad = _first_mismatch(x, y, rtol, atol)
                        if bad:
                            return [
                                self._p(
                                    f"batched = separate: env {i} of a batch of {n} differs from a separate controller "
                                    f"at step {k}{' (after its reset at step 30)' if k >= reset_at[0] else ''}: "
                                    f"{what} {bad}; all state must be per env (row i of every state array belongs to "
                                    f"env i, re-initialised in _start where the mask is true)"
                                )
                            ]
                starts = np.zeros(n, dtype=bool)
                new = []
                for i, e in enumerate(envs):
                    if (k, i) == reset_at:
                        o, _ = e.reset(seed=10 + i)
                        starts[i] = True
                    else:
                        o, _, terminated, truncated, _ = e.step(a[i])
                        if terminated or truncated:
                            o, _ = e.reset(seed=20 + i)
                            starts[i] = True
                    new.append(o)
                obs = np.stack(new)
        return []

    def _per_env_variants(self) -> dict[str, PerEnv]:
        """Per-env values of every per-env keyword: the default scaled by 0.8, 1, 1.25 (numbers and number pairs;
        integers unchanged), ``model`` the env's own true arm / a perturbed arm / the true arm; keywords whose default
        is None, a string or a bool are left out."""
        from rfac_gym.model import ArmParams

        sig = inspect.signature(self.cls.__init__).parameters
        out: dict[str, PerEnv] = {}
        for k in self.cls.per_env_keywords:
            if k not in sig:
                continue
            d = sig[k].default
            if k == "model":
                out[k] = PerEnv(["true", ArmParams(m2=0.5), "true"])
            elif isinstance(d, bool) or d is None or isinstance(d, str) or d is inspect.Parameter.empty:
                continue
            elif isinstance(d, (int, float)):
                out[k] = PerEnv([type(d)(d * f) if isinstance(d, float) else d for f in (0.8, 1.0, 1.25)])
            elif isinstance(d, tuple) and all(isinstance(x, (int, float)) for x in d):
                out[k] = PerEnv([[x * f for x in d] for f in (0.8, 1.0, 1.25)])
        return out

    def _check_per_env(self) -> list[str]:
        self._needs_build()
        per = getattr(self.cls, "per_env_keywords", ())
        if not per:
            raise _Skip("no per-env keywords")
        variants = self._per_env_variants()
        if not variants:
            raise _Skip("no numeric per-env keyword")
        from rfac_gym.vector import RFACArm2VectorEnv

        steps = 150
        common = {**self.envs.kwargs, **self.envs.at_least(steps)}
        arms: list[dict[str, Any]] = [{"omega": 4.0}, {"omega": 3.0}, {"omega": 4.0, "arm": self.envs.payload_arm()}]
        base = {k: v for k, v in self.bench.items() if k not in variants}
        vec = RFACArm2VectorEnv(per_env=arms, **common)
        try:
            batched = self.build(vec, **base, **variants)
        except Exception as exc:
            out = []
            for k, v in variants.items():  # name the keywords that refuse per-env values
                try:
                    self.build(vec, **{kk: vv for kk, vv in base.items() if kk != k}, **{k: v})
                except Exception as one:
                    out.append(self._p(f"per-env keywords: building {self.law} with {k}={v!r} failed: {_exc(one)}"))
            return out or [self._p(f"per-env keywords: building {self.law} with {_kw(variants)} failed: {_exc(exc)}")]
        if batched.per_env_n != 3:
            return [
                self._p(
                    f"per-env keywords: per_env_n is {batched.per_env_n!r} after building with PerEnv values for 3 "
                    f"envs; call self._bind_per_env(...) in __init__ with every keyword"
                )
            ]
        singles = [self.envs.make(**common, **a) for a in arms]
        ctrls = [self.build(e, **base, **{k: v[i] for k, v in variants.items()}) for i, e in enumerate(singles)]
        obs, _ = vec.reset(seed=5)
        sobs = [e.reset(seed=5 + i)[0] for i, e in enumerate(singles)]
        differs = False
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for step in range(steps):
                act, _ = batched.predict(obs, episode_start=np.full(3, step == 0))
                for i, c in enumerate(ctrls):
                    a, _ = c.predict(sobs[i], episode_start=np.array([step == 0]))
                    for what, x, y, tol in (
                        ("action", act[i], a, 2e-7),
                        ("tau_cmd", batched.tau_cmd[i], c.tau_cmd, 1e-12),
                        ("phi_hat", batched.phi_hat[i], c.phi_hat, 1e-12),
                    ):
                        bad = _first_mismatch(x, y, 0.0 if what == "action" else tol, tol)
                        if bad:
                            values = {kk: vv[i] for kk, vv in variants.items()}
                            return [
                                self._p(
                                    f"per-env keywords: env {i} of the law built with {_kw(variants)} differs at step "
                                    f"{step} from the law built with its values ({_kw(values)}) alone: {what} {bad}"
                                )
                            ]
                    sobs[i] = singles[i].step(a)[0]
                differs |= not np.allclose(batched.tau_cmd[0], batched.tau_cmd[1])
                obs = vec.step(act)[0]
        if not differs:
            return [self._p("per-env keywords: envs 0 and 1 gave the same tau_cmd for 150 steps of different configs")]
        return []

    def _check_evaluate_policy(self) -> list[str]:
        self._needs_build()
        if not self.vec_env:
            raise _Skip("vec_env=False")
        try:
            from stable_baselines3.common.evaluation import evaluate_policy
            from stable_baselines3.common.monitor import Monitor
            from stable_baselines3.common.vec_env import DummyVecEnv
        except ImportError:
            raise _Skip("stable_baselines3 is not installed") from None
        short = {"duration": 0.05}
        length = int(self.envs.make(**short).unwrapped.n_steps)
        venv = DummyVecEnv([lambda: Monitor(self.envs.make(**short))] * 2)
        try:
            c = self.build(venv)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                rewards, lengths = evaluate_policy(c, venv, n_eval_episodes=4, return_episode_rewards=True)
        except Exception as exc:
            return [self._p(f"evaluate_policy on a DummyVecEnv of 2 envs failed: {_exc(exc)}")]
        finally:
            venv.close()
        out = []
        rewards, lengths = list(np.atleast_1d(rewards)), list(np.atleast_1d(lengths))
        if len(rewards) != 4 or not _finite(rewards):
            out.append(self._p(f"evaluate_policy: 4 episodes must give 4 finite returns, got {rewards}"))
        if any(int(n) != length for n in lengths):
            out.append(self._p(f"evaluate_policy: every episode must run its {length} steps, got lengths {lengths}"))
        if c.n_envs != 2:
            out.append(self._p(f"evaluate_policy: n_envs is {c.n_envs} after a DummyVecEnv of 2 envs"))
        return out

    def _check_identification(self) -> list[str]:
        self._needs_build()
        ident: Any = getattr(self.cls, "identification", frozenset())
        if isinstance(ident, str) or not isinstance(ident, (set, frozenset, tuple, list)):
            raise _Skip("identification is not a set (see declared attributes)")
        declared = [k for k in sorted(ident) if k in IDENTIFICATION_OUTPUTS]
        if not declared:
            raise _Skip("declares no identification outputs")
        from rfac_gym.lumped import COEFFICIENTS

        out = []
        c = self.build()
        env = self.envs.default
        obs, _ = env.reset(seed=0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for k in range(5):
                a, _ = c.predict(obs)
                if "phi_hat" in declared and not _finite(c.phi_hat):
                    out.append(self._p(f"identification: declares 'phi_hat' but phi_hat is {c.phi_hat!r} at step {k}"))
                    break
                obs = env.step(a)[0]
            if "coefficients" in declared:
                try:
                    est = c.param_estimate()
                except Exception as exc:
                    est = exc
                if not isinstance(est, Mapping):
                    out.append(
                        self._p(
                            f"identification: declares 'coefficients' but param_estimate() returned {est!r}, not a "
                            f"dict with the 12 coefficients {list(COEFFICIENTS)}"
                        )
                    )
                else:
                    missing = [n for n in COEFFICIENTS if n not in est]
                    if missing:
                        out.append(
                            self._p(
                                f"identification: declares 'coefficients' but param_estimate() lacks {missing} (it has "
                                f"{list(est)})"
                            )
                        )
                    bad = [n for n in COEFFICIENTS if n in est and not _finite(est[n])]
                    if bad:
                        out.append(self._p(f"identification: param_estimate() has non-finite coefficients {bad}"))
            if "estimator_lag" in declared:
                try:
                    lag: Any = c.estimator_lag()
                    arr = None if lag is None else np.asarray(lag, dtype=np.float64)
                except Exception as exc:
                    lag, arr = exc, None
                if arr is None or arr.ndim not in (1, 2) or arr.shape[-1] < 1 or not np.all(np.isfinite(arr)):
                    out.append(
                        self._p(
                            f"identification: declares 'estimator_lag' but estimator_lag() returned {lag!r}, not "
                            f"finite coefficients of shape (m,) or (n, m)"
                        )
                    )
        return out

    # -- running ----------------------------------------------------------------------------------------------
    def run(self, names: Sequence[str]) -> ControllerReport:
        methods: dict[str, Callable[[], list[str]]] = {
            "class": self._check_class,
            "name": self._check_name,
            "keywords documented": self._check_documented,
            "declared attributes": self._check_attributes,
            "build": self._check_build,
            "unknown keyword": self._check_unknown_keyword,
            "search space": self._check_search_space,
            "matched gains": self._check_matched_gains,
            "predict": self._check_predict,
            "bad observations": self._check_bad_observations,
            "batched = separate": self._check_batched,
            "per-env keywords": self._check_per_env,
            "evaluate_policy": self._check_evaluate_policy,
            "identification": self._check_identification,
        }
        target = f"{self.cls.__module__}:{self.cls.__qualname__}" if isinstance(self.cls, type) else ""
        report = ControllerReport(self.law, target)
        for name in names:
            if name != "class" and not self.is_class:
                report.results.append((name, "skipped: not a controller class"))
                continue
            try:
                problems = methods[name]()
            except _Skip as skip:
                report.results.append((name, f"skipped: {skip}"))
                continue
            except Exception as exc:  # a check that crashes is a problem of the law, not of the checker
                problems = [self._p(f"{name}: the check raised {_exc(exc)}")]
            report.results.append((name, "failed" if problems else "ok"))
            report.problems += problems
        return report


# ---------------------------------------------------------------------------------------------------------------
# public API
# ---------------------------------------------------------------------------------------------------------------
def _run(law: Any, names: Sequence[str], env: Any, vec_env: bool) -> ControllerReport:
    envs = _Envs(env)
    obj, error = _resolve(law)
    if error is not None:
        report = ControllerReport(str(law))
        report.results.append(("class", "failed"))
        report.results += [(n, "skipped: not a controller class") for n in names if n != "class"]
        report.problems.append(f"{law}: {error}")
        return report
    return _Checker(obj, envs, vec_env).run(names)


def check_controller(
    law: type[Controller] | str, *, env: Any = None, raise_on_error: bool = True, vec_env: bool = True
) -> ControllerReport:
    """Check a controller class against the contract every law meets (the checks of the module docstring).

    Every check runs (a problem never stops the others) and every problem is reported.

    Args:
        law: a :class:`policies.base.Controller` subclass, a registered name (``"rfac"``) or an import path
            (``"mypkg.smc:SMC"``, resolved with :func:`policies.registry.get_class`).
        env: the environments to check on: None (``RFAC-Arm2-v0``'s defaults), a dict of its keywords
            (``{"dt": 0.002}``), or an env made by ``gymnasium.make("RFAC-Arm2-v0", ...)`` (its keywords are reused).
            The checks make several envs and override a few keywords (``duration``, ``omega``, ``initial_noise``).
        raise_on_error: raise :class:`ControllerCheckError` when a check fails.
        vec_env: run SB3's ``evaluate_policy`` on a ``DummyVecEnv`` (check ``evaluate_policy``).

    Returns:
        A :class:`ControllerReport`: one ``(check, status)`` per check of :data:`CHECKS` and every problem.

    Raises:
        ControllerCheckError: (a ``ValueError``) with ``raise_on_error``, when a check fails; the message lists every
            problem.
        TypeError: ``env`` is none of the accepted forms.
    """
    report = _run(law, CHECKS, env, vec_env)
    if raise_on_error and not report.ok:
        raise ControllerCheckError(report)
    return report


def check_declarations(law: type[Controller] | str, *, env: Any = None) -> list[str]:
    """The cheap checks of :func:`check_controller` (:data:`DECLARATION_CHECKS`): the class, its name, its documented
    keywords and declared attributes, and constructions (with ``bench_kwargs``, an unknown keyword, each search-space
    bound, the matched gains), without episodes. For the registry and the command line, to refuse a bad plugin before
    any work starts.

    Args:
        law: a controller class, a registered name or an import path ``module:Class``.
        env: as for :func:`check_controller`.

    Returns:
        Every problem found (empty: the declarations are fine), each a self-contained sentence naming the law.

    Raises:
        TypeError: ``env`` is none of the accepted forms.
    """
    return _run(law, DECLARATION_CHECKS, env, False).problems

"""Scenarios as data: every keyword of the environment, the controllers' nominal model and the metric window.

A scenario is a TOML file (read with the standard library's :mod:`tomllib`), a JSON file or a dict with the
sections below (declared as models of :mod:`eval.schema`: :func:`scenario_model`). Unknown keys anywhere raise
``ValueError`` naming the key (with a "did you mean" hint) and listing the valid ones.

.. code-block:: toml

    name = "my-scenario"
    description = "what this tests"
    base = "paper"              # optional: start from a named scenario (or a file) and override it

    [env]                       # any keyword of rfac_gym.RFACArm2Env (except render_mode)
    omega = 6.0                 # rad/s
    duration = 5.0              # s
    qd_noise_std = 0.02         # rad/s
    disturbance = { constant = [0.3, 0.2], amplitude = [0.5, 0.3], frequency = 1.0 }   # N m, Hz

    [env.arm]                   # fields of rfac_gym.ArmParams for the TRUE arm (the rest: defaults)
    coulomb1 = 0.3              # N m
    payload = 0.2               # kg

    [nominal]                   # the model handed to model-based controllers as policies.make(..., model=)
    source = "arm"              # "arm" (default), "true" (oracle) or a path to identified coefficients (JSON)
    relative_error = { m2 = 0.2, rotor_inertia2 = 0.2 }   # nominal field = true field * (1 + error)
    arm = { viscous1 = 0.0 }    # absolute overrides, applied after relative_error

    [metrics]
    transient = "period"        # start of the after-transient window: seconds, or "period" (one circle)

With ``source = "arm"`` the nominal arm starts from the true arm *without* the effects outside the paper's
model (``coulomb1 = coulomb2 = payload = 0``: the designer does not know them), then applies
``relative_error`` and ``arm``. The named scenarios shipped in ``eval/scenarios/*.toml`` are listed by
:func:`list_scenarios`.

:meth:`Scenario.resolved` is the fully expanded scenario (every env keyword with its value, the full true and
nominal arms): the harness saves it next to every result, and it loads again with :func:`load_scenario`.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import hashlib
import inspect
import json
import os
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

from pydantic import Field

from rfac_gym.io import atomic_write_text, read_table_file, to_jsonable
from rfac_gym.model import ArmParams

from .schema import Number, Schema, Text, did_you_mean, table, validate

__all__ = [
    "Scenario",
    "load_scenario",
    "list_scenarios",
    "scenario_names",
    "env_keywords",
    "parse_override",
    "scenario_model",
    "TOP_LEVEL_KEYS",
    "NOMINAL_KEYS",
    "METRICS_KEYS",
]

#: Keys written by :meth:`Scenario.resolved` for information only; ignored (recomputed) on load.
_INFO_KEYS = ("origin", "period_s")
#: Env keywords a scenario may not set (rendering is not part of an experiment).
_EXCLUDED_ENV_KEYS = ("render_mode",)
#: Env keywords added after scenario digests were first recorded, with their defaults: :meth:`Scenario.resolved`
#: leaves them out at these values, so a scenario that does not use them keeps its digest (and stored runs, sweep
#: configuration keys and tuning suites stay valid).
_OMITTED_AT_DEFAULT: dict[str, Any] = {"action_delay": 0}
#: ArmParams fields outside the paper's model, which the default nominal model does not know.
_UNMODELED_FIELDS = ("coulomb1", "coulomb2", "payload")
_ARM_FIELDS = tuple(f.name for f in dataclasses.fields(ArmParams))


def env_keywords() -> dict[str, Any]:
    """Keyword -> default of :class:`rfac_gym.RFACArm2Env` that a scenario may set (read from its signature)."""
    from rfac_gym.env import RFACArm2Env

    sig = inspect.signature(RFACArm2Env.__init__)
    return {
        n: p.default
        for n, p in sig.parameters.items()
        if n != "self" and n not in _EXCLUDED_ENV_KEYS and p.kind is not p.VAR_KEYWORD
    }


def _scenario_dir() -> Path:
    # next to this module (package data "scenarios/*.toml"); a plain path works for regular, editable and
    # namespace-style installs alike, where importlib.resources.files does not
    return Path(__file__).resolve().parent / "scenarios"


def scenario_names() -> list[str]:
    """Names of the scenarios shipped with the package (``eval/scenarios/*.toml``)."""
    return sorted(p.name[:-5] for p in _scenario_dir().iterdir() if p.name.endswith(".toml"))


def list_scenarios() -> dict[str, str]:
    """Name -> description of the shipped scenarios."""
    out = {}
    for name in scenario_names():
        data = tomllib.loads(_scenario_dir().joinpath(f"{name}.toml").read_text(encoding="utf-8"))
        out[name] = str(data.get("description", ""))
    return out


class _Nominal(Schema):
    source: Annotated[Text, Field(min_length=1, description="'arm', 'true' or a file path")] = "arm"
    relative_error: Any = None  # a table of ArmParams fields (scenario_model)
    arm: Any = None


class _Metrics(Schema):
    transient: Annotated[
        Literal["period"] | Annotated[Number, Field(ge=0)], Field(description="'period' or seconds >= 0")
    ] = "period"


class _Table(Schema):
    allowed: ClassVar[str | None] = "a table of ArmParams fields"


class _Scenario(Schema):
    name: Annotated[Text, Field(min_length=1, description="a non-empty string")] = "unnamed"
    description: Text = ""
    base: Any = None  # resolved before: load_scenario
    env: Any = {}  # the env's keywords (scenario_model)
    nominal: _Nominal = _Nominal()
    metrics: _Metrics = _Metrics()


TOP_LEVEL_KEYS: tuple[str, ...] = tuple(_Scenario.model_fields)
NOMINAL_KEYS: tuple[str, ...] = tuple(_Nominal.model_fields)
METRICS_KEYS: tuple[str, ...] = tuple(_Metrics.model_fields)


@functools.cache
def scenario_model() -> type[Schema]:
    """The scenario format as a model of :mod:`eval.schema` (built once: the env keywords are the env's)."""
    fraction = Annotated[Number, Field(gt=-1, description="a finite fraction > -1 (nominal = true * (1 + error))")]
    arm = table("arm", _Table, **{f: (Any, None) for f in _ARM_FIELDS})  # values: ArmParams's
    errors = table("relative_error", _Table, **{f: (fraction | None, None) for f in _ARM_FIELDS})
    nominal = table("nominal", _Nominal, relative_error=(errors | None, None), arm=(arm | None, None))
    env_fields: dict[str, Any] = {k: (arm | None, None) if k == "arm" else (Any, None) for k in env_keywords()}
    env = table("env", **env_fields)  # values: checked by building the env
    return table("scenario", _Scenario, env=(env, {}), nominal=(nominal, {}))


_jsonable = to_jsonable


def _deep_merge(
    base: Mapping[str, Any], over: Mapping[str, Any], whole: tuple[str, ...] = ("disturbance", "trajectory")
) -> dict[str, Any]:
    """A copy of ``base`` with ``over`` merged in, table by table; a table under a key of ``whole`` (default: the
    env's ``disturbance`` and ``trajectory`` specs) is replaced as a whole. Callables are kept, not copied."""
    out = copy.deepcopy(dict(base))
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping) and k not in whole:
            out[k] = _deep_merge(out[k], v, whole)
        else:
            out[k] = copy.deepcopy(v) if not callable(v) else v
    return out


def parse_override(text: str) -> tuple[list[str], Any]:
    """Parse a command-line override ``"env.omega=6"`` into ``(["env", "omega"], 6.0)``.

    The value is read as a TOML value (numbers, booleans, strings in quotes, ``[1, 2]`` lists,
    ``{a = 1}`` tables); anything that is not valid TOML is taken as a plain string.
    """
    if "=" not in text:
        raise ValueError(f"override {text!r} must look like SECTION.KEY=VALUE, e.g. env.duration=0.5")
    key, raw = text.split("=", 1)
    path = [p for p in key.strip().split(".") if p]
    if not path:
        raise ValueError(f"override {text!r} has an empty key")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return path, value


def _set_path(data: dict[str, Any], path: list[str], value: Any) -> None:
    node = data
    for p in path[:-1]:
        nxt = node.get(p)
        if nxt is None:
            nxt = node[p] = {}
        if not isinstance(nxt, dict):
            raise ValueError(f"cannot set {'.'.join(path)}: {p!r} is not a table")
        node = nxt
    node[path[-1]] = value


@dataclass(frozen=True)
class Scenario:
    """A validated scenario. Build with :func:`load_scenario`.

    Attributes:
        name: short name (file stem for files).
        description: one or two sentences.
        env: env keywords as given (only those the scenario sets).
        nominal: the ``[nominal]`` section as given.
        metrics: the ``[metrics]`` section as given.
        origin: where it came from (``builtin:paper``, a file path or ``<dict>``).
        period: period of the reference trajectory [s] (None if it has none), read from the built env.
    """

    name: str
    description: str = ""
    env: Mapping[str, Any] = field(default_factory=dict)
    nominal: Mapping[str, Any] = field(default_factory=dict)
    metrics: Mapping[str, Any] = field(default_factory=dict)
    origin: str = "<dict>"
    period: float | None = None

    # -- what the harness needs ------------------------------------------------------------------
    def env_kwargs(self) -> dict[str, Any]:
        """Keywords for ``gymnasium.make("RFAC-Arm2-v0", **kwargs)`` (``arm`` as :class:`ArmParams`)."""
        kw = copy.deepcopy({k: v for k, v in self.env.items() if not callable(v)})
        kw.update({k: v for k, v in self.env.items() if callable(v)})
        kw["arm"] = self.true_arm()
        for k, v in list(kw.items()):  # TOML has no tuples; the env accepts lists everywhere
            if isinstance(v, list) and all(isinstance(x, (int, float)) for x in v):
                kw[k] = tuple(v)
        return kw

    def make_env(self, **overrides: Any) -> Any:
        """A fresh environment for this scenario (``gymnasium.make``; the passive env checker disabled)."""
        import gymnasium

        import rfac_gym  # noqa: F401  (registers the env id)

        return gymnasium.make("RFAC-Arm2-v0", disable_env_checker=True, **{**self.env_kwargs(), **overrides})

    def true_arm(self) -> ArmParams:
        """The simulated arm: ``ArmParams`` defaults updated by ``[env.arm]``."""
        return ArmParams.from_dict(dict(self.env.get("arm", {}) or {}))

    def nominal_model(self) -> ArmParams | str:
        """What model-based controllers receive as ``model=``: an ``ArmParams``, ``"true"`` or a file path."""
        source = self.nominal.get("source", "arm")
        if source != "arm":
            return str(source)
        true = self.true_arm().to_dict()
        base = {**true, **{f: 0.0 for f in _UNMODELED_FIELDS}}
        for f, e in dict(self.nominal.get("relative_error", {})).items():
            base[f] = base[f] * (1.0 + float(e))
        base.update(dict(self.nominal.get("arm", {})))
        return ArmParams.from_dict(base)

    @property
    def transient(self) -> float:
        """Start of the after-transient window [s] (``"period"`` -> one reference period, 1 s if none)."""
        value = self.metrics.get("transient", "period")
        if value == "period":
            return float(self.period) if self.period is not None else 1.0
        return float(value)

    @property
    def duration(self) -> float:
        """Episode length [s]."""
        return float(self.env.get("duration", env_keywords()["duration"]))

    # -- serialisation -----------------------------------------------------------------------------
    def resolved(self) -> dict[str, Any]:
        """The fully expanded scenario as plain JSON-able data (loads again with :func:`load_scenario`)."""
        env = {**env_keywords(), **dict(self.env)}
        for key, default in _OMITTED_AT_DEFAULT.items():
            if key in env and type(env[key]) is type(default) and env[key] == default:
                del env[key]
        env["arm"] = self.true_arm().to_dict()
        nominal_model = self.nominal_model()
        nominal: dict[str, Any] = {"source": self.nominal.get("source", "arm")}
        if isinstance(nominal_model, ArmParams):
            nominal["relative_error"] = dict(self.nominal.get("relative_error", {}))
            nominal["arm"] = nominal_model.to_dict()  # full nominal arm (absolute): reloading gives the same
        return {
            "name": self.name,
            "description": self.description,
            "env": _jsonable({k: v for k, v in env.items() if v is not None}),
            "nominal": _jsonable(nominal),
            "metrics": {"transient": self.metrics.get("transient", "period"), "transient_s": self.transient},
            "period_s": self.period,
            "origin": self.origin,
        }

    def digest(self) -> str:
        """Short hash of what determines the results (env, nominal model, metric window)."""
        r = self.resolved()
        payload = json.dumps({k: r[k] for k in ("env", "nominal", "metrics")}, sort_keys=True)
        return hashlib.sha256(payload.encode()).hexdigest()[:16]

    def to_json(self, path: str | os.PathLike[str] | None = None) -> str:
        """The resolved scenario as JSON text; written atomically to ``path`` if given."""
        text = json.dumps(self.resolved(), indent=2, allow_nan=False) + "\n"
        if path is not None:
            atomic_write_text(Path(path), text)
        return text

    def with_overrides(self, overrides: Mapping[str, Any] | Sequence[str]) -> Scenario:
        """A copy with dotted-key overrides (``{"env.duration": 0.5}`` or ``["env.duration=0.5"]``)."""
        return load_scenario(self, overrides=overrides)


def _raw_from(spec: Any) -> tuple[dict[str, Any], str, Path | None]:
    """Raw dict, origin label and directory (for relative paths) of a scenario spec."""
    if isinstance(spec, Scenario):
        raw = {
            "name": spec.name,
            "description": spec.description,
            "env": _deep_merge({}, spec.env),  # nested tables copied too: overrides never reach the original
            "nominal": copy.deepcopy(dict(spec.nominal)),
            "metrics": dict(spec.metrics),
        }
        return raw, spec.origin, None
    if isinstance(spec, Mapping):
        return _deep_merge({}, spec), "<dict>", None
    if isinstance(spec, (str, os.PathLike)):
        text = os.fspath(spec)
        path = Path(text)
        looks_like_file = path.suffix.lower() in (".toml", ".json") or os.sep in text or "/" in text
        if not looks_like_file:
            names = scenario_names()
            if text not in names:
                raise ValueError(
                    f"unknown scenario {text!r}{did_you_mean(text, names)}; valid names: {', '.join(names)} "
                    f"(or a path to a .toml/.json file)"
                )
            raw = tomllib.loads(_scenario_dir().joinpath(f"{text}.toml").read_text(encoding="utf-8"))
            return raw, f"builtin:{text}", None
        raw = read_table_file(path, "scenario file")
        raw.setdefault("name", path.stem)
        return raw, str(path), path.parent
    raise TypeError(f"a scenario must be a name, a path, a dict or a Scenario; got {type(spec).__name__}")


def load_scenario(
    spec: Any = "paper", overrides: Mapping[str, Any] | Sequence[str] | None = None, _depth: int = 0
) -> Scenario:
    """Load and validate a scenario.

    Args:
        spec: a shipped name (see :func:`scenario_names`), a path to a ``.toml``/``.json`` file, a dict with the
            sections described in the module docstring, or a :class:`Scenario`.
        overrides: dotted keys to set after loading, as a dict (``{"env.duration": 0.5}``) or a list of
            ``"KEY=VALUE"`` strings (values read as TOML, see :func:`parse_override`).

    Raises:
        ValueError: unknown name or key (the message names it and lists the valid ones), a bad value (the
            environment's own message, prefixed with the scenario), a missing or malformed file.
        TypeError: ``spec`` of the wrong type.
    """
    if _depth > 8:
        raise ValueError("scenario 'base' chain is too deep (a cycle?)")
    raw, origin, folder = _raw_from(spec)
    label = repr(origin)
    if "base" in raw and raw["base"] is not None:
        base_spec = raw["base"]
        if not isinstance(base_spec, str):
            raise ValueError(f"scenario {label}: base must be a scenario name or a .toml/.json file, got {base_spec!r}")
        if folder is not None and base_spec.endswith((".toml", ".json")):
            base_spec = str(folder / base_spec)
        try:
            base = load_scenario(base_spec, _depth=_depth + 1)
        except ValueError as exc:
            raise ValueError(f"scenario {label}: base = {raw['base']!r}: {exc}") from exc
        base_raw, _, _ = _raw_from(base)
        raw = _deep_merge(base_raw, raw)  # base_raw has the base's description
    raw.pop("base", None)
    for key in _INFO_KEYS:
        raw.pop(key, None)
    if isinstance(raw.get("metrics"), dict):
        raw["metrics"] = {k: v for k, v in raw["metrics"].items() if k != "transient_s"}
    if isinstance(overrides, Mapping):
        items = [(k.split(".") if isinstance(k, str) else list(k), v) for k, v in overrides.items()]
    else:
        items = [parse_override(o) for o in overrides or ()]
    for path, value in items:
        _set_path(raw, path, value)

    for key in raw:
        if key not in TOP_LEVEL_KEYS and key in env_keywords():
            raise ValueError(
                f"scenario {label}: {key!r} is an env keyword; put it under [env] "
                f"(top-level keys: {', '.join(TOP_LEVEL_KEYS)})"
            )
    if isinstance(raw.get("env"), Mapping) and isinstance(raw["env"].get("arm"), ArmParams):
        raw["env"] = {**raw["env"], "arm": raw["env"]["arm"].to_dict()}
    validate(scenario_model(), raw, f"scenario {label}")
    env, nominal, metrics = (dict(raw.get(k, {})) for k in ("env", "nominal", "metrics"))
    env["arm"] = dict(env.get("arm") or {})
    source = nominal.get("source", "arm")
    if source not in ("arm", "true"):
        p = Path(source)
        if not p.is_absolute() and folder is not None:
            p = folder / p
        if not p.is_file():
            raise ValueError(
                f"scenario {label}: [nominal] source {source!r} is neither 'arm', 'true' nor an "
                f"existing file of identified coefficients"
            )
        nominal["source"] = str(p)
    if source == "true" and (nominal.get("relative_error") or nominal.get("arm")):
        raise ValueError(f"scenario {label}: [nominal] relative_error/arm only apply to source = 'arm'")
    transient = metrics.get("transient", "period")
    name = raw.get("name", "unnamed")

    scen = Scenario(
        name=name, description=raw.get("description", ""), env=env, nominal=nominal, metrics=metrics, origin=origin
    )
    # Validate every value by building what the harness will build (cheap: ~20 ms). Any failure to build is a bad
    # value of that section (a wrong type can surface as TypeError, AttributeError, ...): a ValueError naming it.
    for section, build in (("[env.arm]", scen.true_arm), ("[nominal]", scen.nominal_model), ("[env]", scen.make_env)):
        try:
            env_obj: Any = build()  # the env: built last
        except Exception as exc:
            raise ValueError(f"scenario {label}: {section}: {_why(exc)}") from exc
    try:
        period = env_obj.unwrapped.period
        duration = float(env_obj.unwrapped.duration)
    finally:
        env_obj.close()
    if transient != "period" and float(transient) >= duration:
        raise ValueError(
            f"scenario {label}: [metrics] transient = {transient!r} s is not shorter than the episode "
            f"([env] duration = {duration:g} s), so no sample would be scored after the transient; set "
            f"[metrics] transient below {duration:g} (e.g. --set metrics.transient={duration / 3:.3g}) or "
            f"lengthen [env] duration"
        )
    scen = dataclasses.replace(scen, period=period)
    try:
        scen.to_json()  # what every run saves (and digests): plain, finite JSON
    except (TypeError, ValueError) as exc:
        raise ValueError(f"scenario {label}: a value cannot be saved as JSON: {_why(exc)}") from exc
    return scen


def _why(exc: BaseException) -> str:
    """An exception as message text (its type named when it is not a ValueError)."""
    return str(exc) if isinstance(exc, ValueError) else f"{type(exc).__name__}: {exc}"

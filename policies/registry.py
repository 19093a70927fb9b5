"""The controller registry: one place that turns a law's name into its class.

A law is one :class:`~policies.base.Controller` subclass that carries everything the benchmark needs about it (its
``name``, documented keywords, ``per_env_keywords``, ``search_space``, ``bench_kwargs``, ``identification`` and,
optionally, the classmethod ``matched_gains``). The registry knows four kinds of names, resolved by
:func:`get_class` in this order:

==================  ===============================================================================================
built-in            the laws of this package (``pd``, ``ctc``, ..., ``adrc``), registered when ``policies`` loads
registered          a class given to :func:`register` in this process (``policies.register(MyLaw)``)
entry point         an installed package's entry point in the group :data:`ENTRY_POINT_GROUP`
                    (``[project.entry-points."rfac_gym.controllers"] smc = "mypkg.smc:SMC"``), loaded on first use;
                    a plugin that fails to load is reported by name (:func:`plugin_errors`) and the others still work
``module:Class``    any importable class, named by its import path (``mypkg.smc:SMC``); wherever a policy spec is
                    accepted, ``module:Class:key=value`` gives keywords, as ``rfac:order=2`` does for a name
==================  ===============================================================================================

Processes that run episodes for a sweep (process pool or Ray workers) resolve the same names: built-ins and entry
points from their own installation, ``module:Class`` by import, and the run-time registrations of the driving
process through :func:`snapshot` / :func:`restore` (each as its ``module:Class`` path, so the class must live in an
importable module, not ``__main__``, to reach Ray workers).
"""

from __future__ import annotations

import difflib
import importlib
import re
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .base import Controller

__all__ = [
    "ENTRY_POINT_GROUP",
    "Entry",
    "register",
    "unregister",
    "get_class",
    "names",
    "builtin_names",
    "takes_model",
    "entries",
    "plugin_errors",
    "is_class_path",
    "class_path",
    "split_spec",
    "snapshot",
    "restore",
    "matched_gains",
    "matched_description",
    "tunable",
    "ControllerMapping",
]

#: The entry-point group installed packages declare their controllers in (name -> ``"module:Class"``).
ENTRY_POINT_GROUP = "rfac_gym.controllers"

_NAME_RE = re.compile(r"^[a-z0-9][a-z0-9_.+-]*$")
_PATH_RE = re.compile(
    r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*:[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*$"
)


@dataclass(frozen=True)
class Entry:
    """One registered law.

    Attributes:
        name: the name of :func:`policies.make` and the command line.
        origin: ``"built-in"``, ``"register()"``, ``"entry point (DIST VERSION)"`` or ``"module:Class"``.
        target: the class's import path ``module:Class`` (what another process imports).
        cls: the class (None for an entry point not loaded yet or one that failed to load).
        error: why the plugin failed to load (None if it loaded or was not tried).
    """

    name: str
    origin: str
    target: str
    cls: type[Controller] | None = None
    error: str | None = None


_REGISTRY: dict[str, Entry] = {}
_BUILTIN: list[str] = []
_PLUGINS: dict[str, Entry] | None = None  # entry-point name -> entry (cls None until loaded)
_ERRORS: dict[str, str] = {}


def class_path(cls: type) -> str:
    """``"module:QualName"`` of a class (how another process imports it)."""
    return f"{cls.__module__}:{cls.__qualname__}"


def is_class_path(text: Any) -> bool:
    """Whether ``text`` is an import path ``module.sub:Class`` (not a law name, not ``name:key=value``)."""
    return isinstance(text, str) and bool(_PATH_RE.match(text.strip()))


def split_spec(spec: str) -> tuple[str, list[str]]:
    """Split a policy spec into the law (a name or ``module:Class``) and its ``key=value`` parts.

    ``"rfac:order=2"`` -> ``("rfac", ["order=2"])``; ``"mypkg.smc:SMC:lam=30"`` -> ``("mypkg.smc:SMC",
    ["lam=30"])``: the second ``:``-part is a class name when it has no ``=`` and the first part is not a law's name
    (``"rfac:order"`` stays a malformed keyword of ``rfac``).
    """
    parts = spec.strip().split(":")
    if (
        len(parts) >= 2
        and "=" not in parts[1]
        and parts[0].strip() not in names()
        and is_class_path(f"{parts[0]}:{parts[1]}")
    ):
        return f"{parts[0].strip()}:{parts[1].strip()}", parts[2:]
    return parts[0].strip(), parts[1:]


def _check_class(cls: Any, where: str) -> type[Controller]:
    """The cheap structural checks of a law class (the full contract is :func:`policies.checks.check_controller`)."""
    from .base import Controller

    if not isinstance(cls, type) or not issubclass(cls, Controller):
        raise ValueError(f"{where}: {cls!r} is not a subclass of policies.base.Controller")
    name = cls.name
    if not isinstance(name, str) or not _NAME_RE.match(name) or name == Controller.name:
        raise ValueError(
            f"{where}: {cls.__qualname__}.name must be a lowercase name of letters, digits and . _ + - (set the class "
            f'attribute name = "..."), got {name!r}'
        )
    missing = [m for m in ("_act",) if getattr(cls, m) is getattr(Controller, m)]
    if missing:
        raise ValueError(f"{where}: {cls.__qualname__} does not implement {', '.join(missing)}")
    return cls


def _builtin(cls: type[Controller]) -> None:
    """Register a built-in law (called once per law by ``policies/__init__.py``)."""
    _check_class(cls, "built-in law")
    _REGISTRY[cls.name] = Entry(cls.name, "built-in", class_path(cls), cls)
    _BUILTIN.append(cls.name)


def register(cls: type[Controller], *, replace: bool = False) -> type[Controller]:
    """Register a controller class under its ``name`` (usable as a decorator).

    Afterwards ``policies.make(cls.name, env)``, every command's policy specs (``NAME:key=value``), tuning and the
    verdict (if the class declares a ``search_space``) know it, in this process and in the sweep engine's workers
    (which import it from ``cls.__module__``).

    Args:
        cls: a subclass of :class:`policies.base.Controller` with a ``name``.
        replace: replace a law registered earlier, or an installed plugin, of the same name (never a built-in).

    Raises:
        ValueError: not a Controller subclass, a bad or missing ``name``, a missing ``_allocate``/``_start``/``_act``,
            or the name is taken (a built-in, or without ``replace`` a law registered before or an installed plugin).
    """
    cls = _check_class(cls, "register")
    name = cls.name
    old = _REGISTRY.get(name)
    if old is not None and old.cls is not cls:
        if old.origin == "built-in":
            raise ValueError(f"register: {name!r} is a built-in law; give your class another name")
        if not replace:
            raise ValueError(
                f"register: {name!r} is already registered ({old.target}); pass replace=True to replace it"
            )
    plugin = _plugins().get(name) if old is None else None
    own = plugin is not None and plugin.target.partition(".")[0].partition(":")[0] == cls.__module__.partition(".")[0]
    if plugin is not None and not replace and plugin.cls is not cls and not own:  # (own: the plugin registers itself)
        raise ValueError(
            f"register: {name!r} is the name of an installed plugin ({plugin.origin}, {plugin.target}); pass "
            "replace=True to use your class under that name in this process"
        )
    _REGISTRY[name] = Entry(name, "register()", class_path(cls), cls)
    return cls


def unregister(name: str) -> None:
    """Remove a law registered with :func:`register` (or a loaded plugin) from this process.

    Raises:
        ValueError: a built-in law or an unknown name.
    """
    if name in _BUILTIN:
        raise ValueError(f"unregister: {name!r} is a built-in law and cannot be removed")
    if name not in _REGISTRY:
        raise ValueError(
            f"unregister: {name!r} is not registered; registered: {', '.join(n for n in _REGISTRY if n not in _BUILTIN) or 'none'}"
        )
    del _REGISTRY[name]


def _plugins() -> dict[str, Entry]:
    """The installed entry points of :data:`ENTRY_POINT_GROUP` (scanned once, not loaded)."""
    global _PLUGINS
    if _PLUGINS is None:
        from importlib.metadata import entry_points

        found: dict[str, Entry] = {}
        for ep in entry_points(group=ENTRY_POINT_GROUP):
            dist = getattr(ep, "dist", None)
            where = f"entry point ({dist.name} {dist.version})" if dist is not None else "entry point"
            if ep.name in found or ep.name in _BUILTIN:
                _note(
                    ep.name,
                    f"{where}, {ep.value}: the name {ep.name!r} is taken (a built-in or another plugin); not loaded",
                )
                continue
            found[ep.name] = Entry(ep.name, where, ep.value)
        _PLUGINS = found
    return _PLUGINS


def _note(name: str, problem: str) -> None:
    """Record a plugin's problem (a name can have two: an entry point whose name was taken, and the load error of
    the one that has it)."""
    _ERRORS[name] = "\n".join(dict.fromkeys([*filter(None, [_ERRORS.get(name)]), problem]))


def _load_plugin(name: str) -> type[Controller]:
    entry = _plugins()[name]
    if entry.cls is not None:
        return entry.cls
    if entry.error is not None:
        raise ValueError(f"plugin {name!r} ({entry.origin}, {entry.target}) does not load: {entry.error}")
    try:
        cls = _check_class(_import(entry.target), f"plugin {name!r}")
        if cls.name != name:
            raise ValueError(f"its class {entry.target} has name {cls.name!r}, not the entry point's name {name!r}")
    except Exception as exc:
        text = f"{type(exc).__name__}: {exc}" if not isinstance(exc, ValueError) else str(exc)
        _plugins()[name] = Entry(name, entry.origin, entry.target, None, text)
        _note(name, text)
        raise ValueError(f"plugin {name!r} ({entry.origin}, {entry.target}) does not load: {text}") from None
    _plugins()[name] = Entry(name, entry.origin, entry.target, cls)
    return cls


def _import(path: str) -> Any:
    """The object at ``module:Qual.Name``."""
    module, _, qual = path.strip().partition(":")
    obj: Any = importlib.import_module(module)
    for part in qual.split("."):
        obj = getattr(obj, part)
    return obj


def _resolve_path(path: str) -> type[Controller]:
    try:
        obj = _import(path)
    except ModuleNotFoundError as exc:
        raise ValueError(f"policy {path!r}: cannot import module {exc.name!r} (is its package installed?)") from None
    except AttributeError:
        module, _, qual = path.partition(":")
        raise ValueError(f"policy {path!r}: module {module!r} has no {qual!r}") from None
    except Exception as exc:
        raise ValueError(f"policy {path!r}: importing it failed: {type(exc).__name__}: {exc}") from None
    return _check_class(obj, f"policy {path!r}")


def get_class(name: str, validate: bool = True) -> type[Controller]:
    """The class of a law: a built-in or registered name, an installed plugin's name, or ``module:Class``.

    Args:
        name: the law's name or import path.
        validate: check a law from outside the package (registered, plugin, ``module:Class``) once per process with
            :func:`policies.checks.check_declarations` (keywords documented, search space and matched gains valid,
            ...; cheap, no episodes), so a bad plugin is refused before any work starts.

    Raises:
        ValueError: an unknown name (the message lists the valid ones, with a close match), a plugin that does not
            load or whose declarations are wrong (every problem listed), or a ``module:Class`` that cannot be imported
            or is not a controller class.
    """
    if not isinstance(name, str) or not name.strip():
        raise ValueError(f"a controller name must be a non-empty string; valid names: {', '.join(names())}")
    name = name.strip()
    entry = _REGISTRY.get(name)
    if entry is not None and entry.cls is not None:
        return _validated(entry.cls, name) if validate else entry.cls
    if name in _plugins():
        cls = _load_plugin(name)
        return _validated(cls, f"plugin {name!r} ({_plugins()[name].target})") if validate else cls
    if is_class_path(name):
        cls = _resolve_path(name)
        return _validated(cls, f"policy {name!r}") if validate else cls
    close = difflib.get_close_matches(name, names(), n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    raise ValueError(f"unknown controller {name!r}{hint}; valid names: {', '.join(names())} (or module:Class)")


_VALIDATED: dict[type, list[str]] = {}
#: The declaration check of a law from outside the package: ``cls -> list of problems``; set by ``policies/__init__.py``
#: to :func:`policies.checks.check_declarations` (this module does not import the checks, which import it).
validator: Callable[[type], Sequence[str]] | None = None


def _validated(cls: type[Controller], where: str) -> type[Controller]:
    """``cls`` if its declarations pass :func:`policies.checks.check_declarations` (built-ins are tested instead)."""
    if cls.name in _BUILTIN and _REGISTRY[cls.name].cls is cls:
        return cls
    if cls not in _VALIDATED and validator is not None:
        _VALIDATED[cls] = []  # a check that builds the law resolves it again: no recursion
        _VALIDATED[cls] = list(validator(cls))
    problems = _VALIDATED.get(cls, [])
    if problems:
        raise ValueError(f"{where}: {len(problems)} problem(s) with {class_path(cls)}:\n  " + "\n  ".join(problems))
    return cls


def builtin_names() -> tuple[str, ...]:
    """The names of the package's own laws, in their documented order."""
    return tuple(_BUILTIN)


def takes_model(name: str) -> bool:
    """Whether the law accepts ``model=`` (a nominal model: model-based; ``compare`` then hands it the scenario's)."""
    import inspect

    return "model" in inspect.signature(get_class(name, validate=False).__init__).parameters


def names() -> tuple[str, ...]:
    """Every law's name: built-ins, then registered laws, then installed plugins (not loaded by this call)."""
    return tuple(dict.fromkeys([*_REGISTRY, *_plugins()]))


def entries(load: bool = True) -> list[Entry]:
    """Every law with its origin; ``load`` imports the plugins (a failing one has ``error`` set, ``cls`` None)."""
    out = list(_REGISTRY.values())
    for name in list(_plugins()):
        if name in _REGISTRY:
            continue
        if load:
            try:
                _load_plugin(name)
            except ValueError:
                pass
        out.append(_plugins()[name])
    return out


def plugin_errors() -> dict[str, str]:
    """Plugins that failed to load so far, and entry points left out because their name is taken (by a built-in or
    an earlier entry point): name -> the problems, one a line."""
    return dict(_ERRORS)


def snapshot() -> dict[str, str]:
    """The run-time registrations of this process, name -> ``module:Class`` (for :func:`restore` in a worker)."""
    return {e.name: e.target for e in _REGISTRY.values() if e.origin == "register()"}


def restore(registrations: Mapping[str, str]) -> None:
    """Register in this process the classes of :func:`snapshot` that it does not know yet (a worker's start).

    Raises:
        ValueError: a class that cannot be imported here (e.g. defined in the driver's ``__main__``).
    """
    for name, target in registrations.items():
        e = _REGISTRY.get(name)
        if e is not None and e.target == target:
            continue
        try:
            cls = _import(target)
        except Exception as exc:
            raise ValueError(
                f"controller {name!r} registered as {target} cannot be imported in this worker ({type(exc).__name__}: "
                f"{exc}); define it in an installed or importable module, not __main__"
            ) from None
        register(cls, replace=True)


def matched_gains(cls: type[Controller], omega: float, zeta: float, nominal: Any = None) -> dict[str, Any] | None:
    """The law's own ``matched_gains(omega, zeta, nominal)`` (its keywords at a target error bandwidth), or None for a
    law that declares none. Never another law's mapping."""
    fn = getattr(cls, "matched_gains", None)
    if fn is None:
        return None
    out = fn(float(omega), float(zeta), nominal)
    if not isinstance(out, Mapping):
        raise ValueError(f"{cls.name}.matched_gains must return a dict of keywords, got {out!r}")
    return dict(out)


def matched_description(cls: type[Controller]) -> str | None:
    """The first paragraph of the law's ``matched_gains`` docstring (how its feedback is set), or None."""
    import inspect

    fn = getattr(cls, "matched_gains", None)
    if fn is None:
        return None
    doc = inspect.getdoc(fn) or ""
    para = doc.split("\n\n", 1)[0]
    return " ".join(para.split()) or None


def tunable(load: bool = True) -> list[str]:
    """The names of every law with a non-empty ``search_space`` (built-ins, registered, loadable plugins)."""
    out = []
    for e in entries(load=load):
        if e.cls is not None and e.cls.search_space:
            out.append(e.name)
    return out


class ControllerMapping(Mapping[str, "type[Controller]"]):
    """A live read-only view ``name -> class`` of the registry (``policies.CONTROLLERS``); plugins load on access."""

    def __getitem__(self, key: str) -> type[Controller]:
        try:
            return get_class(key)
        except ValueError:
            raise KeyError(key) from None

    def get(self, key: str, default: Any = None) -> Any:
        try:
            return get_class(key)
        except ValueError:
            return default

    def __contains__(self, key: object) -> bool:
        return isinstance(key, str) and key in names()

    def __iter__(self) -> Iterator[str]:
        return iter(names())

    def __len__(self) -> int:
        return len(names())

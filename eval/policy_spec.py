"""A policy spec, parsed once and formatted once: ``"name:key=value:key=value"``.

:class:`PolicySpec` is what travels between the command line, sweep specs, suites, the engine's chunk payloads,
the lockstep runner and the result labels. The text form is the one ``rfac-bench compare --policies`` takes:

* ``name`` is a controller of :func:`policies.names`, ``module:Class`` (:func:`policies.registry.split_spec`), or
  anything else a policy may be named by (a saved agent's path, a tuned policy file);
* each ``key=value`` is a keyword of ``policies.make``, its value a TOML value (``2`` -> int, ``0.5`` -> float,
  ``true`` -> bool, ``[64, 64]`` -> list, ``"x"`` -> str); a value that is not TOML stays the text itself;
  ``model`` is kept as written (``model=true`` is the oracle, ``model=runs/id.json`` a file).

``PolicySpec.parse(spec.text) == spec`` for every spec this module writes (tested with Hypothesis).
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

__all__ = ["PolicySpec", "toml_value"]

_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def toml_value(v: Any) -> str:
    """``v`` as a TOML value (what ``tomllib`` reads back to an equal value).

    Raises:
        TypeError: a value TOML cannot hold (None, an object).
    """
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a TOML basic string (JSON escapes are TOML escapes)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, Mapping):
        items = [(k if _BARE_KEY.match(str(k)) else json.dumps(str(k))) + " = " + toml_value(x) for k, x in v.items()]
        return "{" + ", ".join(items) + "}"
    if hasattr(v, "item") and callable(v.item):  # a numpy scalar
        return toml_value(v.item())
    raise TypeError(f"cannot write {v!r} ({type(v).__name__}) as a TOML value")


def _parse_value(raw: str) -> Any:
    import tomllib

    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw


@dataclass(frozen=True)
class PolicySpec:
    """A policy name with its keywords (see the module docstring).

    Attributes:
        name: the controller name, ``module:Class``, or a saved agent's path.
        kwargs: keywords for ``policies.make`` (TOML values; ``model`` as written, e.g. ``"true"``).
    """

    name: str
    kwargs: Mapping[str, Any] = field(default_factory=dict)

    @classmethod
    def parse(cls, spec: str) -> PolicySpec:
        """Read ``"name:key=value:..."`` (``"module:Class:key=value"`` too).

        Raises:
            ValueError: an empty spec, a part without ``=``, a keyword that is not a name or is given twice.
        """
        if not isinstance(spec, str) or not spec.strip():
            raise ValueError(f"a policy must be a non-empty name or path, got {spec!r}")
        from policies.registry import split_spec

        name, parts = split_spec(spec)
        return cls(name, parse_keywords(spec, parts))

    @property
    def text(self) -> str:
        """The spec as text, ``"rfac:kp=400:kv=20"``; :meth:`parse` reads it back to an equal spec."""
        parts = [self.name]
        for k, v in self.kwargs.items():
            value = v if k == "model" and isinstance(v, str) else ("true" if k == "model" and v is True else None)
            parts.append(f"{k}={value if value is not None else toml_value(v)}")
        return ":".join(parts)

    def __str__(self) -> str:
        return self.text

    def as_tuple(self) -> tuple[str, dict[str, Any]]:
        """``(name, kwargs)`` (a copy of the keywords)."""
        return self.name, dict(self.kwargs)


def parse_keywords(spec: str, parts: list[str] | tuple[str, ...]) -> dict[str, Any]:
    """The ``key=value`` parts of ``spec`` as keywords (see the module docstring).

    Raises:
        ValueError: naming the spec and the bad part.
    """
    kwargs: dict[str, Any] = {}
    for part in parts:
        if "=" not in part:
            raise ValueError(f"policy {spec!r}: {part!r} must look like key=value (e.g. rfac:order=2)")
        k, v = part.split("=", 1)
        k = k.strip()
        if not k.isidentifier():
            raise ValueError(f"policy {spec!r}: {k!r} is not a keyword name")
        if k in kwargs:
            raise ValueError(f"policy {spec!r}: keyword {k!r} is given twice")
        kwargs[k] = v.strip() if k == "model" else _parse_value(v.strip())
    return kwargs

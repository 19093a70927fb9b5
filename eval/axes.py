"""Parsing primitives shared by sweep specs (:mod:`eval.sweep.spec`) and scenario suites (:mod:`eval.suites`).

A message context (:class:`_Ctx`: the file's origin and folder), value checks, random axes and their draws
(``uniform``, ``log_uniform``, ``int_uniform``, ``choice``; draws rounded to :data:`SIGNIFICANT_DIGITS` significant
digits), dotted scenario keys checked against the scenario schema, and canonical JSON / TOML values.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import json
import math
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rfac_gym.model import ArmParams

from .scenarios import METRICS_KEYS, NOMINAL_KEYS, env_keywords

DISTRIBUTIONS: tuple[str, ...] = ("uniform", "log_uniform", "int_uniform", "choice")


#: Significant digits of the continuous random draws.
SIGNIFICANT_DIGITS = 6


#: Scenario paths that hold tables of fields: a table value there is read as nested keys.
_CONTAINERS = ("env", "nominal", "metrics", "env.arm", "nominal.relative_error", "nominal.arm")


_ARM_FIELDS = tuple(f.name for f in dataclasses.fields(ArmParams))


_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def _canonical(obj: Any) -> str:
    """Canonical JSON: sorted keys, no spaces, ASCII, floats as repr, no NaN."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a TOML basic string (JSON escapes are TOML escapes)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, Mapping):
        items = [(k if _BARE_KEY.match(str(k)) else json.dumps(str(k))) + " = " + _toml_value(x) for k, x in v.items()]
        return "{" + ", ".join(items) + "}"
    raise TypeError(f"cannot write {v!r} ({type(v).__name__}) as a TOML value")


class _Ctx:
    """The spec's origin (for messages) and folder (for relative paths)."""

    def __init__(self, origin: str, folder: Path | None) -> None:
        self.origin, self.folder = origin, folder

    def error(self, text: str) -> ValueError:
        return ValueError(f"sweep {self.origin!r}: {text}")

    def unknown(self, keys: Iterable[Any], valid: Sequence[str], where: str, what: str = "key") -> None:
        for key in keys:
            if key not in valid:
                close = difflib.get_close_matches(str(key), list(valid), n=1)
                hint = f" (did you mean {close[0]!r}?)" if close else ""
                raise self.error(f"unknown {what} {key!r} in {where}{hint}; valid {what}s: {', '.join(valid)}")

    def path(self, text: str) -> str:
        p = Path(text)
        if self.folder is not None and not p.is_absolute():
            return str(self.folder / p)
        return text


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _plain(v: Any, where: str, ctx: _Ctx) -> Any:
    """A plain, finite JSON-able copy of a TOML/JSON value (tuples become lists)."""
    if v is None or isinstance(v, (bool, int, str)):
        if v is None:
            raise ctx.error(f"{where}: a value is null/None; give a TOML value")
        return v
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ctx.error(f"{where}: {v!r} is not a finite number")
        return v
    if isinstance(v, (list, tuple)):
        return [_plain(x, where, ctx) for x in v]
    if isinstance(v, Mapping):
        return {str(k): _plain(x, where, ctx) for k, x in v.items()}
    raise ctx.error(f"{where}: {v!r} ({type(v).__name__}) is not a number, boolean, string, list or table")


def _table(raw: Any, where: str, ctx: _Ctx) -> dict[str, Any]:
    if raw is None:
        return {}
    if not isinstance(raw, Mapping):
        raise ctx.error(f"{where} must be a table, got {raw!r}")
    return dict(raw)


def _same(a: Any, b: Any) -> bool:
    """Equal as configuration values (``1`` and ``1.0`` and ``True`` differ, as in the key)."""
    return _canonical(a) == _canonical(b)


def _distinct(values: Sequence[Any], where: str, ctx: _Ctx) -> None:
    seen: set[str] = set()
    for v in values:
        c = _canonical(v)
        if c in seen:
            raise ctx.error(f"{where}: the value {v!r} is given twice (values must be distinct)")
        seen.add(c)


@dataclass(frozen=True)
class _Axis:
    """One column: a fixed value, a list of values (grid/linked) or a distribution (random)."""

    section: str  # "fixed", "grid", "linked", "random"
    column: str
    keys: tuple[str, ...]  # what it sets: one policy keyword, or dotted scenario keys
    values: tuple[Any, ...] = ()
    dist: str | None = None
    args: tuple[Any, ...] = ()

    def label(self) -> str:
        return f"{self.section} {self.column!r}"

    def check_values(self) -> tuple[Any, ...]:
        """The values tried alone at load: every listed value; a distribution's bounds or choices."""
        if self.dist is None:
            return self.values
        if self.dist in ("choice",):
            return self.args
        return (self.args[0], self.args[1])


def _round(x: float, lo: float, hi: float) -> float:
    r = float(f"{x:.{SIGNIFICANT_DIGITS}g}")
    return float(lo) if r < lo else float(hi) if r > hi else r


def _draw(axis: _Axis, u: float) -> Any:
    """One draw of a random axis from ``u`` uniform in [0, 1)."""
    args = axis.args
    if axis.dist == "uniform":
        lo, hi = float(args[0]), float(args[1])
        return _round(lo + (hi - lo) * u, lo, hi)
    if axis.dist == "log_uniform":
        lo, hi = float(args[0]), float(args[1])
        return _round(math.exp(math.log(lo) + (math.log(hi) - math.log(lo)) * u), lo, hi)
    if axis.dist == "int_uniform":
        lo_i, hi_i = int(args[0]), int(args[1])
        return min(hi_i, lo_i + math.floor((hi_i - lo_i + 1) * u))
    if axis.dist == "choice":
        return copy.deepcopy(args[min(len(args) - 1, math.floor(len(args) * u))])
    raise AssertionError(axis.dist)


def _distribution(raw: Any, where: str, ctx: _Ctx) -> tuple[str, tuple[Any, ...]]:
    if not isinstance(raw, Mapping) or len(raw) != 1:
        raise ctx.error(
            f"{where} must be a distribution, a table with one of {', '.join(DISTRIBUTIONS)} "
            f"(e.g. {{ uniform = [0, 1] }}), got {raw!r}"
        )
    ((dist, args),) = raw.items()
    ctx.unknown([dist], DISTRIBUTIONS, where, "distribution")
    if not isinstance(args, list) or not args:
        raise ctx.error(f"{where}: {dist} needs a non-empty list, got {args!r}")
    if dist == "choice":
        vals = [_plain(v, where, ctx) for v in args]
        _distinct(vals, f"{where} choice", ctx)
        return dist, tuple(vals)
    if len(args) != 2:
        raise ctx.error(f"{where}: {dist} needs [lo, hi], got {args!r}")
    lo, hi = args
    if dist == "int_uniform":
        if not (_is_int(lo) and _is_int(hi)):
            raise ctx.error(f"{where}: int_uniform bounds must be integers, got {args!r}")
    elif not (_is_number(lo) and _is_number(hi)):
        raise ctx.error(f"{where}: {dist} bounds must be finite numbers, got {args!r}")
    if not lo < hi:
        raise ctx.error(f"{where}: {dist} needs lo < hi, got [{lo!r}, {hi!r}]")
    if dist == "log_uniform" and not lo > 0:
        raise ctx.error(f"{where}: log_uniform needs 0 < lo, got [{lo!r}, {hi!r}]")
    return dist, (lo, hi)


def _flatten(raw: Mapping[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    """Nested tables of scenario keys -> ``(dotted key, value)`` (a table at a container path is read as keys)."""
    out = []
    for k, v in raw.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping) and key in _CONTAINERS and not (set(v) & set(DISTRIBUTIONS) and len(v) == 1):
            out.extend(_flatten(v, key + "."))
        else:
            out.append((key, v))
    return out


def _check_dotted(key: str, where: str, ctx: _Ctx) -> None:
    """A dotted scenario key against the scenario schema (:mod:`eval.scenarios`)."""
    parts = key.split(".")
    if len(parts) < 2 or not all(parts):
        raise ctx.error(
            f"{where}: {key!r} is not a dotted scenario key; give SECTION.KEY, e.g. env.omega, env.arm.payload, "
            f"nominal.relative_error.m2, metrics.transient"
        )
    sections = ("env", "nominal", "metrics")
    ctx.unknown([parts[0]], sections, f"{where} ({key!r})", "scenario section")
    if parts[0] == "env":
        ctx.unknown([parts[1]], list(env_keywords()), f"{where} ({key!r})", "env keyword")
        if parts[1] == "arm" and len(parts) > 2:
            ctx.unknown([parts[2]], _ARM_FIELDS, f"{where} ({key!r})", "arm field")
        depth = 3 if parts[1] in ("arm", "disturbance") else 2
    elif parts[0] == "nominal":
        ctx.unknown([parts[1]], NOMINAL_KEYS, f"{where} ({key!r})", "nominal key")
        if parts[1] in ("relative_error", "arm") and len(parts) > 2:
            ctx.unknown([parts[2]], _ARM_FIELDS, f"{where} ({key!r})", "arm field")
        depth = 3 if parts[1] in ("relative_error", "arm") else 2
    else:
        ctx.unknown([parts[1]], METRICS_KEYS, f"{where} ({key!r})", "metrics key")
        depth = 2
    if len(parts) > depth:
        raise ctx.error(f"{where}: {key!r} goes deeper than the scenario format ({'.'.join(parts[:depth])} is a value)")

"""Axes shared by sweep specs (:mod:`eval.sweep.spec`) and scenario suites (:mod:`eval.suites`).

A message context (:class:`_Ctx`: the file's origin and folder), random axes and their draws (the distributions
of :mod:`eval.schema`; continuous draws rounded to :data:`SIGNIFICANT_DIGITS` significant digits), dotted scenario
keys (nested tables flattened, keys checked against the scenario format and each other) and canonical JSON / TOML values.
"""

from __future__ import annotations

import copy
import math
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .schema import DISTRIBUTIONS, Distribution, canonical, did_you_mean, is_model, unwrap

#: Significant digits of the continuous random draws.
SIGNIFICANT_DIGITS = 6

#: Scenario paths that hold tables of fields: a table value there is read as nested keys.
_CONTAINERS = ("env", "nominal", "metrics", "env.arm", "nominal.relative_error", "nominal.arm")
#: Env keywords whose value is a table a dotted key may reach into (its keys are the env's to check).
_OPEN_TABLES = ("env.disturbance",)
_canonical = canonical


class _Ctx:
    """The file's origin (for messages: ``"{kind} '{origin}': ..."``) and folder (for relative paths)."""

    def __init__(self, origin: str, folder: Path | None, kind: str = "sweep") -> None:
        self.origin, self.folder, self.label = origin, folder, f"{kind} {origin!r}"

    def error(self, text: str) -> ValueError:
        return ValueError(f"{self.label}: {text}")

    def unknown(self, key: Any, valid: list[str], where: str, what: str = "key") -> None:
        if key not in valid:
            hint = did_you_mean(key, valid)
            raise self.error(f"unknown {what} {key!r} in {where}{hint}; valid {what}s: {', '.join(valid)}")

    def path(self, text: str) -> str:
        p = Path(text)
        if self.folder is not None and not p.is_absolute():
            return str(self.folder / p)
        return text

    def file(self, text: str) -> str:
        """``text`` as :meth:`path` if it names a file (``.toml``/``.json``, or a path), else as it is (a name)."""
        return self.path(text) if text.lower().endswith((".toml", ".json")) or "/" in text or os.sep in text else text


def _same(a: Any, b: Any) -> bool:
    """Equal as configuration values (``1`` and ``1.0`` and ``True`` differ, as in the key)."""
    return canonical(a) == canonical(b)


@dataclass(frozen=True)
class _Axis:
    """One column: a fixed value, a list of values (grid/linked) or a distribution (random)."""

    section: str  # "fixed", "grid", "linked", "random"
    column: str
    keys: tuple[str, ...]  # what it sets: one policy keyword, or dotted scenario keys
    values: tuple[Any, ...] = ()
    dist: str | None = None
    args: tuple[Any, ...] = ()

    @classmethod
    def random(cls, key: str, d: Distribution) -> _Axis:
        return cls("random", key, (key,), dist=d.kind, args=d.args)

    def label(self) -> str:
        return f"{self.section} {self.column!r}"

    def check_values(self) -> tuple[Any, ...]:
        """The values tried alone at load: every listed value; a distribution's bounds or choices."""
        return self.values if self.dist is None else self.args

    def spec(self) -> dict[str, list[Any]]:
        return {str(self.dist): list(self.args)}


def _round(x: float, lo: float, hi: float) -> float:
    r = float(f"{x:.{SIGNIFICANT_DIGITS}g}")
    return float(lo) if r < lo else float(hi) if r > hi else r


def _one(dist: str | None, lo: Any, hi: Any, u: float) -> Any:
    if dist == "uniform":
        return _round(float(lo) + (float(hi) - float(lo)) * u, lo, hi)
    if dist == "log_uniform":
        return _round(math.exp(math.log(lo) + (math.log(hi) - math.log(lo)) * u), lo, hi)
    if dist == "int_uniform":
        return min(int(hi), int(lo) + math.floor((int(hi) - int(lo) + 1) * u))
    raise AssertionError(dist)


def _draw(axis: _Axis, rng: np.random.Generator) -> Any:
    """One draw of a random axis: one ``u = rng.random()`` (uniform in [0, 1)), one per coordinate of a vector."""
    if axis.dist == "choice":
        n = len(axis.args)
        return copy.deepcopy(axis.args[min(n - 1, math.floor(n * float(rng.random())))])
    lo, hi = axis.args
    if isinstance(lo, list):
        return [_one(axis.dist, a, b, float(rng.random())) for a, b in zip(lo, hi)]
    return _one(axis.dist, lo, hi, float(rng.random()))


def _flatten(raw: Any, prefix: str = "") -> Any:
    """Nested tables of scenario keys -> ``{dotted key: value}`` (a table at a container path is read as keys; a
    key given twice is refused). Not a table: returned as it is, for the schema to refuse."""
    if not isinstance(raw, Mapping):
        return raw
    out: dict[str, Any] = {}
    for k, v in raw.items():
        key = f"{prefix}{k}"
        is_dist = isinstance(v, Mapping) and len(v) == 1 and set(v) <= {*DISTRIBUTIONS, "box"}
        for dotted, x in (
            _flatten(v, key + ".") if isinstance(v, Mapping) and key in _CONTAINERS and not is_dist else {key: v}
        ).items():
            if dotted in out:
                raise ValueError(f"scenario key {dotted!r} is given twice")
            out[dotted] = x
    return out


def _check_dotted(key: str, where: str, ctx: _Ctx) -> None:
    """A dotted scenario key against the scenario format (:func:`eval.scenarios.scenario_model`)."""
    from .scenarios import scenario_model

    parts = key.split(".")
    if len(parts) < 2 or not all(parts):
        raise ctx.error(
            f"{where}: {key!r} is not a dotted scenario key; give SECTION.KEY, e.g. env.omega, env.arm.payload, "
            f"nominal.relative_error.m2, metrics.transient"
        )
    node: Any = scenario_model()
    for i, part in enumerate(parts):
        valid = [f for f in node.model_fields if i or f in ("env", "nominal", "metrics")]
        table = f"[{'.'.join(parts[:i])}]" if i else "the scenario's sections"
        ctx.unknown(part, valid, f"{where} ({key!r}: {table})")
        node = unwrap(node.model_fields[part].annotation)[0]
        if not is_model(node):
            depth = i + (2 if ".".join(parts[: i + 1]) in _OPEN_TABLES else 1)
            if len(parts) > depth:
                raise ctx.error(
                    f"{where}: {key!r} goes deeper than the scenario format ({'.'.join(parts[:depth])} is a value)"
                )
            return


def _claim_keys(parts: Mapping[str, Iterable[str]], where: str, ctx: _Ctx) -> None:
    """The dotted scenario keys of each part of ``where`` (``{"fixed": [...], "grid": [...]}``), each checked against
    the scenario format (:func:`_check_dotted`) and against the keys before it: a key is set once, and not beside a
    key it contains (``env.arm`` and ``env.arm.m1``)."""
    seen: dict[str, str] = {}
    for part, keys in parts.items():
        for key in keys:
            _check_dotted(key, f"{where} {part}", ctx)
            for other, p in seen.items():
                if other == key or other.startswith(key + ".") or key.startswith(other + "."):
                    what = f"is in both {p} and {part}" if other == key else f"({part}) overlaps {other!r} ({p})"
                    raise ctx.error(f"{where}: scenario key {key!r} {what}; set each key once")
            seen[key] = part

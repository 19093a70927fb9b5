"""Sweep specs: grids and random draws over controller keywords, scenario keys and seeds, as TOML data.

A sweep spec is a TOML file (read with :mod:`tomllib`), a JSON file or a dict, its structure declared as models of
:mod:`eval.schema`. :func:`load_sweep` validates it completely before anything runs and :meth:`SweepSpec.configs` expands it into :class:`SweepConfig` s, one per
episode. Unknown keys at every level raise ``ValueError`` naming the file, the key (with a "did you mean" hint)
and the valid keys; bad values raise ``ValueError`` naming the file, where the value is and what is allowed.

.. code-block:: toml

    name = "rfac-gains"            # required: a non-empty string (names the sweep's output)
    description = "rfac over Kp x Kv x a"
    kind = "episodes"              # default; the only kind: one closed-loop episode per configuration
    scenario = "paper"             # base scenario: a shipped name or a .toml/.json file (default "paper")
    seeds = 3                      # env seeds: a count N (seeds 0 .. N-1, 1 <= N <= 10000) or a list [0, 5, 9]
                                   #   (distinct integers in 0 .. 2**63 - 1); default 1 (seed 0)
    # suite = "tune"               # instead of scenario and seeds: a scenario suite (see "Suites" below)
    chunk = 256                    # episodes per lockstep batch (one task of the engine), 1 .. 4096; default 256
    random_seed = 0                # seed of every random draw below, an integer >= 0; default 0

    [[policies]]                   # one block per law; at least one
    name = "rfac"                  # a controller name (rfac-bench list), module:Class, or a saved agent (*.zip)
    fixed = { order = 1 }          # keywords of policies.make held fixed (each one is a column too)
    grid = { kp = [100, 400, 1600], kv = [10, 20, 40] }   # cartesian product of the lists
    random = { samples = 20, a = { log_uniform = [20, 200] } }   # 20 joint draws of the random keywords

    [scenarios]                    # applies to every [[policies]] block; dotted keys of the scenario
    fixed = { "env.duration" = 2.0 }                       # s; set in every configuration (a column too)
    grid = { "env.omega" = [2.0, 4.0] }                    # rad/s
    random = { samples = 5, "env.qd_noise_std" = { uniform = [0, 0.02] } }   # rad/s

    [scenarios.linked]             # one column that sets several keys to the same value
    inertia_error = { values = [-0.5, 0.0, 1.0], keys = ["nominal.relative_error.m1", "nominal.relative_error.m2"] }

    [[figures]]                    # figures the engine draws from the table after the sweep (optional)
    kind = "heatmap"               # "heatmap": x, y, value (required), facet (optional)
    x = "kp"                       # "line": x, y (required; y is the metric), hue, facet (optional)
    y = "kv"
    value = "ee_rms_mm"            # a metric column (see metric_columns(): e.g. ee_rms_mm, q_rms_rad_2)
    facet = "a"                    # one panel per value of this column
    reduce = "mean"                # over seeds and every other column: "mean" (default) or "median"
    log = true                     # the metric on a logarithmic scale (colours / y axis); default false
    title = "rfac: RMS error"      # optional (default: the metric and the reduction)
    name = "rfac-error"            # optional: the file is figures/<n>-<name>.png (default <n>-<kind>.png)
    where = { order = 1 }          # optional: only the rows with these column values (a value or a list)
                                   # line only: hue (one line per value of this column), logx = true (log x axis)

**Policy keywords** are those of the controller's class (``rfac-bench list policies``, docs/controllers.md;
e.g. ``rfac``: ``kp`` [1/s^2], ``kv`` [1/s], ``a`` [rad/s], ``order``), with TOML values: numbers, booleans,
strings, lists and tables (an integer where the keyword takes a float is fine). ``model`` is a string (``"true"``
for the oracle, or a coefficient file) or ``true``. A keyword may appear in only one of fixed, grid and random.

**Scenario keys** are the dotted keys of the scenario format (:mod:`eval.scenarios`, the same as ``rfac-bench
compare --set``), each one a column named by the key: ``env.<keyword>`` (``env.omega`` [rad/s], ``env.duration``
[s], ``env.qd_noise_std`` [rad/s], ``env.q_noise_std`` [rad], ``env.circle_radius`` [m], ``env.trajectory``,
``env.disturbance``, ...), ``env.arm.<field>`` (the true arm: ``env.arm.payload`` [kg], ``env.arm.coulomb1``
[N m], ``env.arm.m2`` [kg], ...), ``nominal.relative_error.<field>`` (nominal model error as a fraction: nominal =
true * (1 + error)), ``nominal.arm.<field>``, ``nominal.source`` and ``metrics.transient`` [s]. In TOML write
them quoted (``"env.omega" = ...``) or as nested tables (``env = { omega = [2.0, 4.0] }``): both mean the key
``env.omega``. A key may appear in only one axis (fixed, grid, random or linked), and not beside a key it
contains (``env.arm`` and ``env.arm.m1``). A linked axis is a column named by its table key, whose every value
sets each of its ``keys``.

**Distributions** (a table with exactly one of these keys; ``samples`` >= 1, an integer, is required beside them):
``uniform = [lo, hi]`` (lo < hi), ``log_uniform = [lo, hi]`` (0 < lo < hi; uniform in log), ``int_uniform = [lo,
hi]`` (integers, lo < hi, both ends included) and ``choice = [v1, v2, ...]`` (distinct values, equally likely); the
``lo`` and ``hi`` of ``uniform`` and ``log_uniform`` may be lists of one length, for a list-valued key (each
coordinate drawn in its interval, e.g. ``"env.circle_center" = { uniform = [[0.18, 0.16], [0.26, 0.22]] }``).

**Expansion.** Per ``[[policies]]`` block the *policy points* are the grid's cartesian product (axes in the order
written, the last one varying fastest) and, for each grid point, every random draw of the block (the same draws
for every grid point). The *scenario points* are built the same way from ``[scenarios]``: the product of the grid
axes then the linked axes, times the random draws. The configurations are, in this order: for each block (file
order), for each of its policy points, for each scenario point, for each seed. A configuration equal to an earlier
one (the same :attr:`SweepConfig.key`) is kept once, at its first place. An expansion with more than
:data:`MAX_CONFIGS` is refused (none is empty: every block, axis, ``samples`` and seed list has at least one).

**Random draws.** Each section has its own generator, ``np.random.default_rng([random_seed, i])`` with ``i = 0``
for ``[scenarios]`` and ``i = 1 + n`` for the ``n``-th ``[[policies]]`` block (0-based), so editing one section
does not change the draws of the others, and raising ``samples`` keeps the earlier draws. A section draws sample by
sample and, within a sample, one ``u = rng.random()`` (uniform in [0, 1)) per random axis in the order written (one
per coordinate of a list-valued axis):
``uniform``: ``lo + (hi - lo) u``; ``log_uniform``: ``exp(log lo + (log hi - log lo) u)``; ``int_uniform``:
``lo + floor((hi - lo + 1) u)``; ``choice``: ``values[floor(n u)]``. Continuous draws are rounded to
:data:`SIGNIFICANT_DIGITS` (6) significant digits (``float(f"{x:.6g}")``, then clipped to [lo, hi]), so the
values, the table's columns and the configuration keys are the same on every platform.

**Suites.** ``suite = NAME|FILE`` (a shipped suite of :mod:`eval.suites`, ``"tune"`` or ``"test"``, or a suite
file, relative to the spec's folder) replaces ``scenario`` and ``seeds`` (giving either beside it is refused):
every policy point runs on every member of the suite, with the member's scenario and its env seed. The base
scenario is the suite's ``base``; a configuration's ``overrides`` are the member's overrides (those that make the
member from that base: its duration, transient and drawn values) with the spec's ``[scenarios]`` values on top (a
``[scenarios]`` key replaces the member's value of that key and every key under it), so the ``[scenarios]`` axes
apply to every member. The configuration columns gain ``member`` and ``family`` (after the policy keywords, before
the scenario axes); ``seed`` is the member's seed. The order is: for each block, for each policy point, for each
member (suite order), for each scenario point. The key (below) hashes the member's scenario digest in place of the
base's. At load, each ``[scenarios]`` value alone is built on every member, the full points on the first member.

**Configuration key.** :attr:`SweepConfig.key` is the first 16 hex digits of the SHA-256 of the canonical JSON
(sorted keys, no spaces, floats as ``repr``) of ``{"overrides", "policy", "policy_kwargs", "scenario_digest",
"seed"}``, where ``scenario_digest`` is the base scenario's :meth:`~eval.scenarios.Scenario.digest`: it is the same
in every process and run, and changing the base scenario changes every key. Values are keyed as written (``100``
and ``100.0`` are different keys). Relative paths in the spec (the base scenario, agent files, ``model=`` files)
are relative to the spec file's folder.

**Checked at load.** Besides keys, types and ranges, :func:`load_sweep` builds what the sweep will build. Scenarios:
every value of every axis alone (on the base scenario with the ``fixed`` keys; a random axis at its bounds or each
choice), so an out-of-range value such as a too-fast ``env.omega`` is refused and every bad value is listed at
once; then, when each value is fine alone, the full scenario points (up to :data:`CHECK_LIMIT_SCENARIOS`), which
catches combinations (``metrics.transient`` against ``env.duration``). Policies, the same way per block on the env
of the first scenario point: each keyword value alone on the ``fixed`` keywords, then the full policy points (up to
:data:`CHECK_LIMIT_POLICIES`), so a wrong keyword or value fails at load, all of them listed together; warnings of
these builds (e.g. gains beyond the sampled-loop bound, which a sweep may explore on purpose) are summarised in one
``UserWarning``. Figure columns must be configuration columns and figure values metric columns.
"""

from __future__ import annotations

import copy
import hashlib
import inspect
import itertools
import os
import warnings
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal, get_args

import numpy as np
from pydantic import BeforeValidator, ConfigDict, Field, model_validator

from eval.axes import SIGNIFICANT_DIGITS, _Axis, _canonical, _claim_keys, _Ctx, _draw, _flatten, _same
from eval.harness import DEFAULT_CHUNK, MAX_SEED
from eval.harness import MAX_SEEDS as _MAX_SEEDS
from eval.metrics import METRICS
from eval.policy_spec import PolicySpec, toml_value
from eval.scenarios import Scenario, load_scenario
from eval.schema import (
    DISTRIBUTIONS,
    Distribution,
    Flag,
    Int,
    Number,
    Schema,
    Tables,
    Text,
    Value,
    Values,
    did_you_mean,
    validate,
)
from rfac_gym.io import read_table_file

__all__ = [
    "SweepConfig",
    "SweepSpec",
    "load_sweep",
    "metric_columns",
    "config_key",
    "TOP_LEVEL_KEYS",
    "POLICY_KEYS",
    "SCENARIO_KEYS",
    "LINKED_KEYS",
    "DISTRIBUTIONS",
    "FIGURE_KINDS",
    "FIGURE_REDUCE",
    "KINDS",
    "RESERVED_COLUMNS",
    "MAX_CONFIGS",
    "MAX_SEEDS",
    "MAX_SEED_VALUE",
    "MAX_CHUNK",
    "SIGNIFICANT_DIGITS",
    "CHECK_LIMIT_POLICIES",
    "CHECK_LIMIT_SCENARIOS",
]

#: Columns of the engine's rows besides the configuration and metric columns (no axis may be named so).
RESERVED_COLUMNS: tuple[str, ...] = ("policy", "seed", "key", "error", "steps", "wall_s", "member", "family")
#: Largest number of configurations of one sweep.
MAX_CONFIGS = 1_000_000
#: Largest seed count of ``seeds = N``.
MAX_SEEDS = _MAX_SEEDS
#: Largest seed of a ``seeds = [...]`` list.
MAX_SEED_VALUE = MAX_SEED
#: Largest ``chunk``.
MAX_CHUNK = 4096
#: At most this many full policy points are built at load (after every keyword value alone).
CHECK_LIMIT_POLICIES = 500
#: At most this many full scenario points are built at load (after every axis value alone).
CHECK_LIMIT_SCENARIOS = 500

_SEED_STREAM_SCENARIOS = 0


# -- the format ------------------------------------------------------------------------------------
def _none_if_empty(v: Any) -> Any:
    return None if isinstance(v, Mapping) and not v else v


class _Random(Schema):
    """``random = { samples = N, KEY = { DISTRIBUTION = [...] }, ... }``: joint draws of the keys."""

    model_config = ConfigDict(extra="allow")
    samples: Annotated[Int, Field(ge=1, description="an integer >= 1 (the number of draws)")]
    __pydantic_extra__: dict[str, Distribution]

    @model_validator(mode="after")
    def _some(self) -> _Random:
        if not self.model_extra:
            raise ValueError("has samples but no distribution (e.g. kp = { uniform = [100, 400] })")
        return self


def _draws(raw: _Random | None) -> tuple[dict[str, Distribution], int]:
    """The distributions (key -> distribution) and ``samples`` of a ``random`` table (none and 0 without one)."""
    return (dict(raw.model_extra or {}), raw.samples) if raw else ({}, 0)


class _Policy(Schema):
    name: Annotated[Text, Field(description="a controller name, module:Class or the path of a saved agent (*.zip)")]
    fixed: dict[str, Value] = {}
    grid: dict[str, Values] = {}
    random: Annotated[_Random | None, BeforeValidator(_none_if_empty)] = None


class _Linked(Schema):
    allowed: ClassVar[str | None] = "a table { values = [...], keys = [...] }"
    values: Values
    keys: Annotated[list[Text], Field(min_length=1, description="a non-empty list of dotted scenario keys")]


_Dotted = BeforeValidator(_flatten)


class _Scenarios(Schema):
    fixed: Annotated[dict[str, Value], _Dotted] = {}
    grid: Annotated[dict[str, Values], _Dotted] = {}
    linked: dict[str, _Linked] = {}
    random: Annotated[_Random | None, _Dotted, BeforeValidator(_none_if_empty)] = None


_Column = Annotated[Text, Field(description="a column name (a string)")]
_Scalar = Flag | Number | Text


class _Figure(Schema):
    kind: Text
    x: _Column
    y: _Column
    facet: _Column | None = None
    reduce: Literal["mean", "median"] = "mean"
    log: Flag = False
    title: Text | None = None
    name: Text | None = None
    where: dict[
        str,
        Annotated[
            _Scalar | Annotated[list[_Scalar], Field(min_length=1)],
            Field(description="a value or a non-empty list of values"),
        ],
    ] = {}


class _Heatmap(_Figure):
    kind: Literal["heatmap"]
    value: _Column


class _Line(_Figure):
    kind: Literal["line"]
    hue: _Column | None = None
    logx: Flag = False


class _Spec(Schema):
    name: Annotated[Text, Field(pattern=r"\S", description="a non-empty string (required)")]
    description: Text = ""
    kind: Literal["episodes"] = "episodes"
    scenario: Annotated[Text, Field(min_length=1, description="a shipped scenario name or a .toml/.json file")] = (
        "paper"
    )
    seeds: Annotated[
        Int | list[Int],
        Field(description=f"a count (1 .. {MAX_SEEDS}) or a list of distinct integer seeds in 0 .. 2**63 - 1"),
    ] = 1
    chunk: Annotated[Int, Field(ge=1, le=MAX_CHUNK, description=f"an integer in 1 .. {MAX_CHUNK}")] = DEFAULT_CHUNK
    random_seed: Annotated[Int, Field(ge=0, le=2**63 - 1, description="an integer in 0 .. 2**63 - 1")] = 0
    policies: Annotated[
        Tables[_Policy],
        Field(min_length=1, description='a list of at least one [[policies]] block (e.g. [[policies]] name = "rfac")'),
    ]
    scenarios: Annotated[_Scenarios, BeforeValidator(lambda v: {} if v is None else v)] = Field(
        default_factory=_Scenarios
    )
    figures: Annotated[
        Tables[Annotated[_Heatmap | _Line, Field(discriminator="kind")]],
        Field(description="a list of [[figures]] tables"),
    ] = []
    suite: (
        Annotated[
            Annotated[Text, Field(min_length=1)] | dict[str, Any],
            Field(description="a shipped suite name (tune, test) or a .toml/.json file"),
        ]
        | None
    ) = None


TOP_LEVEL_KEYS: tuple[str, ...] = tuple(_Spec.model_fields)
POLICY_KEYS: tuple[str, ...] = tuple(_Policy.model_fields)
SCENARIO_KEYS: tuple[str, ...] = tuple(_Scenarios.model_fields)
LINKED_KEYS: tuple[str, ...] = tuple(_Linked.model_fields)
#: Sweep kinds (the engine's task functions, ``eval.sweep.tasks.TASKS``).
KINDS: tuple[str, ...] = get_args(_Spec.model_fields["kind"].annotation)
#: Figure kind -> (required fields, optional fields) besides ``kind``.
FIGURE_KINDS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    get_args(m.model_fields["kind"].annotation)[0]: (
        tuple(k for k, f in m.model_fields.items() if f.is_required() and k != "kind"),
        tuple(k for k, f in m.model_fields.items() if not f.is_required()),
    )
    for m in (_Heatmap, _Line)
}
FIGURE_REDUCE: tuple[str, ...] = get_args(_Figure.model_fields["reduce"].annotation)


def metric_columns() -> tuple[str, ...]:
    """The metric columns of a sweep table: every metric of :data:`eval.metrics.METRICS` (the canonical list)
    flattened to scalars as the engine's rows are (:func:`eval.sweep.tasks.metric_columns`).

    A scalar metric is one column named by its key; a per-joint metric of shape ``(2,)`` gives ``KEY_1`` and
    ``KEY_2`` (e.g. ``q_rms_rad_2``); a per-coefficient metric of shape ``(12,)`` gives ``KEY_<coefficient>`` in the
    order of ``rfac_gym.COEFFICIENTS`` (e.g. ``ident_rel_err_m11``).
    """
    try:
        from .tasks import metric_columns as row_columns
    except ImportError:  # the engine is not installed: the same rule
        from rfac_gym.lumped import COEFFICIENTS

        out: list[str] = []
        for k, (shape, _, _) in METRICS.items():
            if not shape:
                out.append(k)
            elif shape == (len(COEFFICIENTS),):
                out.extend(f"{k}_{c}" for c in COEFFICIENTS)
            else:
                out.extend(f"{k}_{j}" for j in range(1, int(np.prod(shape)) + 1))
        return tuple(out)
    return tuple(row_columns())


def _figure_values() -> tuple[str, ...]:
    return (*metric_columns(), "steps", "wall_s")


# -- canonical values ------------------------------------------------------------------------------


def config_key(
    scenario_digest: str, policy: str, policy_kwargs: Mapping[str, Any], overrides: Mapping[str, Any], seed: int
) -> str:
    """The configuration key: 16 hex digits of the SHA-256 of the canonical JSON of the configuration."""
    payload = {
        "overrides": dict(overrides),
        "policy": policy,
        "policy_kwargs": dict(policy_kwargs),
        "scenario_digest": scenario_digest,
        "seed": int(seed),
    }
    return hashlib.sha256(_canonical(payload).encode("ascii")).hexdigest()[:16]


# -- the configuration -----------------------------------------------------------------------------
@dataclass(frozen=True)
class SweepConfig:
    """One episode of a sweep (plain, picklable data; treat the mappings as read-only).

    Attributes:
        policy: a controller name of :func:`policies.names`, ``module:Class`` (or a saved agent's path).
        policy_kwargs: keywords for ``policies.make`` (TOML values; may be empty).
        overrides: dotted scenario key -> value (``{"env.omega": 6.0, "nominal.relative_error.m2": 0.5}``).
        seed: env seed of the episode.
        columns: configuration columns of the table, in order: ``policy``, each fixed/grid/random policy keyword
            of the block, each scenario axis (fixed, grid, linked, random), ``seed``.
        key: 16 hex digits, see :func:`config_key` (stable across processes and runs).
    """

    policy: str
    policy_kwargs: Mapping[str, Any]
    overrides: Mapping[str, Any]
    seed: int
    columns: Mapping[str, Any]
    key: str

    def __hash__(self) -> int:
        return hash(self.key)

    def policy_spec(self) -> str:
        """The policy as a spec string, ``"rfac:kp=400:kv=20"`` (:func:`eval.harness.parse_policy_spec` reads
        it back into ``(policy, policy_kwargs)``)."""
        return PolicySpec(self.policy, dict(self.policy_kwargs)).text

    def scenario(self, base: Scenario) -> Scenario:
        """The episode's scenario: ``base.with_overrides(self.overrides)`` (``base`` itself without overrides)."""
        if not self.overrides:
            return base
        return base.with_overrides(dict(self.overrides))

    def to_dict(self) -> dict[str, Any]:
        """Plain data (for a task payload); :meth:`from_dict` builds the config again."""
        return {
            "policy": self.policy,
            "policy_kwargs": copy.deepcopy(dict(self.policy_kwargs)),
            "overrides": copy.deepcopy(dict(self.overrides)),
            "seed": self.seed,
            "columns": copy.deepcopy(dict(self.columns)),
            "key": self.key,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> SweepConfig:
        """The config of :meth:`to_dict` (or of ``dataclasses.asdict``)."""
        return cls(
            policy=str(data["policy"]),
            policy_kwargs=dict(data.get("policy_kwargs", {})),
            overrides=dict(data.get("overrides", {})),
            seed=int(data["seed"]),
            columns=dict(data.get("columns", {})),
            key=str(data["key"]),
        )


# -- the spec --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep spec. Build with :func:`load_sweep`.

    Attributes:
        name, description: from the file.
        kind: ``"episodes"`` (the only kind now).
        scenario: the base scenario: a shipped name or a path (with a suite: the suite's base).
        seeds: the env seeds of every configuration (with a suite: the member seeds, in member order).
        chunk: episodes per lockstep batch.
        random_seed: seed of the random draws.
        policies: the ``[[policies]]`` blocks, normalised (``name``, ``fixed``, ``grid``, ``random``).
        scenarios: the ``[scenarios]`` section, normalised (flat dotted keys).
        figures: the figure specs with their defaults filled in (``facet``, ``hue``, ``title`` None, ``reduce``
            ``"mean"``, ``log`` and ``logx`` False).
        origin: where it came from (a file path or ``<dict>``).
        suite: the scenario suite (a shipped name, a resolved path or a suite dict) or None.
    """

    name: str
    description: str = ""
    kind: str = "episodes"
    scenario: str = "paper"
    seeds: tuple[int, ...] = (0,)
    chunk: int = DEFAULT_CHUNK
    random_seed: int = 0
    figures: tuple[Mapping[str, Any], ...] = ()
    origin: str = "<dict>"
    policies: tuple[Mapping[str, Any], ...] = ()
    scenarios: Mapping[str, Any] = field(default_factory=dict)
    suite: str | Mapping[str, Any] | None = None
    _base: Scenario | None = field(default=None, repr=False, compare=False)
    _configs: tuple[SweepConfig, ...] | None = field(default=None, repr=False, compare=False)

    def base_scenario(self) -> Scenario:
        """The base scenario (loaded once, at :func:`load_sweep`)."""
        if self._base is None:
            object.__setattr__(self, "_base", load_scenario(self.scenario))
        assert self._base is not None
        return self._base

    def configs(self) -> list[SweepConfig]:
        """Every configuration, in the documented order (validated at :func:`load_sweep`)."""
        if self._configs is None:
            object.__setattr__(self, "_configs", load_sweep(self.to_dict())._configs)
        assert self._configs is not None
        return list(self._configs)

    def to_dict(self) -> dict[str, Any]:
        """The spec as plain JSON-able data (loads again with :func:`load_sweep` into the same configs)."""
        where: dict[str, Any] = (
            {"suite": copy.deepcopy(self.suite)}
            if self.suite is not None
            else {"scenario": self.scenario, "seeds": list(self.seeds)}
        )
        return {
            "name": self.name,
            "description": self.description,
            "kind": self.kind,
            **where,
            "chunk": self.chunk,
            "random_seed": self.random_seed,
            "policies": copy.deepcopy([dict(p) for p in self.policies]),
            "scenarios": copy.deepcopy(dict(self.scenarios)),
            "figures": [{k: v for k, v in f.items() if v is not None} for f in self.figures],
        }

    def digest(self) -> str:
        """16 hex digits of the kind, the base scenario's digest and the ordered configuration keys: equal for
        two specs that run the same episodes (name, description, chunk and figures do not count)."""
        payload = {
            "kind": self.kind,
            "scenario_digest": self.base_scenario().digest(),
            "keys": [c.key for c in self.configs()],
        }
        return hashlib.sha256(_canonical(payload).encode("ascii")).hexdigest()[:16]


# -- loading ---------------------------------------------------------------------------------------


def _read(source: Any) -> tuple[dict[str, Any], _Ctx]:
    if isinstance(source, SweepSpec):
        return source.to_dict(), _Ctx(source.origin, None)
    if isinstance(source, Mapping):
        return copy.deepcopy(dict(source)), _Ctx("<dict>", None)
    if not isinstance(source, (str, os.PathLike)):
        raise TypeError(f"a sweep spec must be a path or a dict; got {type(source).__name__}")
    text = os.fspath(source)
    path = Path(text)
    raw = read_table_file(path, "sweep spec")
    return raw, _Ctx(text, path.parent)


@dataclass(frozen=True)
class _Section:
    where: str
    axes: tuple[_Axis, ...]
    samples: int  # 0: no random axes

    def fixed(self) -> list[_Axis]:
        return [a for a in self.axes if a.section == "fixed"]

    def listed(self) -> list[_Axis]:
        return [a for a in self.axes if a.section in ("grid", "linked")]

    def random(self) -> list[_Axis]:
        return [a for a in self.axes if a.section == "random"]

    def size(self) -> int:
        n = 1
        for a in self.listed():
            n *= len(a.values)
        return n * max(1, self.samples)

    def columns(self) -> list[str]:
        return [a.column for a in self.axes]

    def points(self, rng: np.random.Generator) -> list[tuple[dict[str, Any], dict[str, Any]]]:
        """(assignments key -> value, columns column -> value) of every point, in the documented order."""
        random_axes = self.random()
        draws: list[list[Any]] = [[]]
        if random_axes:
            draws = [[_draw(a, rng) for a in random_axes] for _ in range(self.samples)]
        fixed = self.fixed()
        listed = self.listed()
        out = []
        for combo in itertools.product(*(a.values for a in listed)):
            for draw in draws:
                assign: dict[str, Any] = {}
                cols: dict[str, Any] = {}
                for a, v in itertools.chain(
                    ((a, a.values[0]) for a in fixed), zip(listed, combo), zip(random_axes, draw)
                ):
                    cols[a.column] = v
                    for k in a.keys:
                        assign[k] = v
                # columns in the order written (fixed, grid, linked, random)
                cols = {c: cols[c] for c in self.columns()}
                out.append((assign, cols))
        return out


# -- policies --------------------------------------------------------------------------------------
def _keyword_names(name: str) -> list[str] | None:
    """The keywords of controller ``name`` (None: unknown, e.g. an agent or a class taking **kwargs)."""
    from policies.registry import get_class

    try:
        cls = get_class(name, validate=False)
    except ValueError:
        return None
    params = inspect.signature(cls.__init__).parameters
    if any(p.kind is p.VAR_KEYWORD for p in params.values()):
        return None
    return [p for p in params if p not in ("self", "env")]


def _policy_name(raw: str, where: str, ctx: _Ctx) -> str:
    """The controller name (checked by importing it) or the agent's path (checked to exist) of ``name``; an empty
    or unknown name is refused with the valid names."""
    import policies
    from eval.harness import _is_agent_path
    from policies.registry import get_class, is_class_path

    name = raw.strip()
    if is_class_path(name) or name in policies.names():
        try:
            get_class(name)  # imports / loads it and checks its declarations
        except ValueError as exc:
            raise ctx.error(f"{where}: {exc}") from None
        return name
    if _is_agent_path(name):
        if ":" in name:
            raise ctx.error(f"{where}: agent path {name!r} must not contain ':'")
        path = ctx.path(name)
        if not Path(path).is_file():
            raise ctx.error(f"{where}: saved agent {path!r} does not exist")
        return path
    if ":" in name and name.split(":", 1)[0] in policies.names():
        raise ctx.error(
            f"{where}: name = {name!r}: give the controller's name alone and its keywords in fixed, e.g. "
            f"name = {name.split(':', 1)[0]!r} and fixed = {{ {', '.join(p.replace('=', ' = ') for p in name.split(':')[1:])} }}"
        )
    raise ctx.error(
        f"{where}: unknown policy {name!r}{did_you_mean(name, policies.names())}; valid names: "
        f"{', '.join(policies.names())} (or module:Class, or the path of a saved agent, *.zip)"
    )


def _keyword_value(k: str, v: Any, where: str, ctx: _Ctx) -> Any:
    if k != "model" or v is True or v == "true":
        return "true" if k == "model" else v
    if not isinstance(v, str) or not v:
        raise ctx.error(f'{where}: model must be "true" (the oracle) or a coefficient file, got {v!r}')
    return ctx.path(v)


def _norm(axes: Sequence[_Axis], samples: int, keep: Sequence[str] = ()) -> dict[str, Any]:
    """A section as data (:attr:`SweepSpec.policies`, :attr:`SweepSpec.scenarios`): its non-empty parts (and
    ``keep``) in the order fixed, grid, linked, random."""
    out: dict[str, Any] = {}
    for part in ("fixed", "grid", "linked"):
        these = [a for a in axes if a.section == part]
        if these or part in keep:
            out[part] = {
                a.column: a.values[0]
                if part == "fixed"
                else list(a.values)
                if part == "grid"
                else {"values": list(a.values), "keys": list(a.keys)}
                for a in these
            }
    if samples:
        out["random"] = {"samples": samples, **{a.column: a.spec() for a in axes if a.section == "random"}}
    return out


def _policy_section(raw: _Policy, n: int, ctx: _Ctx) -> tuple[str, _Section, dict[str, Any]]:
    name = _policy_name(raw.name, f"[[policies]] #{n + 1}", ctx)
    where = f"[[policies]] #{n + 1} ({raw.name})"
    valid_kw = _keyword_names(name)
    axes: list[_Axis] = []
    seen: dict[str, str] = {}

    def keyword(k: str, part: str) -> str:
        if not k.isidentifier():
            raise ctx.error(f"{where} {part}: {k!r} is not a keyword name")
        if valid_kw is not None:
            ctx.unknown(k, valid_kw, f"{where} {part} (keywords of {name})", "keyword")
        if k in seen:
            raise ctx.error(f"{where}: keyword {k!r} is in both {seen[k]} and {part}; give it in one of them")
        if k in RESERVED_COLUMNS or k in metric_columns():
            raise ctx.error(
                f"{where} {part}: {k!r} is a column of the table ({', '.join(RESERVED_COLUMNS)} or a metric)"
            )
        if k == "model" and part == "random":
            raise ctx.error(f"{where} random: model cannot be drawn; use grid or fixed")
        seen[k] = part
        return k

    for k, v in raw.fixed.items():
        axes.append(_Axis("fixed", keyword(k, "fixed"), (k,), (_keyword_value(k, v, f"{where} fixed {k}", ctx),)))
    for k, vals in raw.grid.items():
        values = tuple(_keyword_value(k, x, f"{where} grid {k}", ctx) for x in vals)
        axes.append(_Axis("grid", keyword(k, "grid"), (k,), values))
    dists, samples = _draws(raw.random)
    axes += [_Axis.random(keyword(k, "random"), d) for k, d in dists.items()]
    return name, _Section(where, tuple(axes), samples), {"name": name, **_norm(axes, samples, ("fixed", "grid"))}


# -- scenarios -------------------------------------------------------------------------------------


def _scenario_section(raw: _Scenarios, ctx: _Ctx, policy_columns: set[str]) -> tuple[_Section, dict[str, Any]]:
    where = "[scenarios]"
    dists, samples = _draws(raw.random)
    linked = {f"linked {col}": spec.keys for col, spec in raw.linked.items()}
    _claim_keys({"fixed": raw.fixed, "grid": raw.grid, **linked, "random": dists}, where, ctx)
    for col in raw.linked:
        w = f"[scenarios.linked] {col}"
        if not col or "." in col:
            raise ctx.error(f"{w}: the column name must be a non-empty name without '.' (dotted names are keys)")
        if col in RESERVED_COLUMNS or col in policy_columns or col in metric_columns():
            raise ctx.error(
                f"{w}: the column name {col!r} is taken (reserved: {', '.join(RESERVED_COLUMNS)}; a metric column; or "
                f"a policy keyword column); rename it"
            )
    axes = [
        *(_Axis("fixed", k, (k,), (v,)) for k, v in raw.fixed.items()),
        *(_Axis("grid", k, (k,), tuple(vals)) for k, vals in raw.grid.items()),
        *(_Axis("linked", col, tuple(spec.keys), tuple(spec.values)) for col, spec in raw.linked.items()),
        *(_Axis.random(k, d) for k, d in dists.items()),
    ]
    return _Section(where, tuple(axes), samples), _norm(axes, samples)


# -- checks by building ----------------------------------------------------------------------------
_MAX_LISTED = 20


def _trials(
    section: _Section, points: Sequence[Mapping[str, Any]], limit: int
) -> tuple[list[tuple[str, dict[str, Any]]], list[tuple[str, dict[str, Any]]]]:
    """What to build at load, distinct: ``alone``, the fixed values (first, label "") then every value of every
    other axis alone on top of them; ``full``, the first ``limit`` points. Each a list of (label, assignments)."""
    seen: set[str] = set()

    def distinct(items: Iterable[tuple[str, dict[str, Any]]]) -> list[tuple[str, dict[str, Any]]]:
        out = []
        for label, assign in items:
            c = _canonical(assign)
            if c not in seen:
                seen.add(c)
                out.append((label, assign))
        return out

    fixed = {k: a.values[0] for a in section.fixed() for k in a.keys}
    alone = distinct(
        [("", fixed)]
        + [
            (f"{a.label()} = {toml_value(v)}", {**fixed, **{k: v for k in a.keys}})
            for a in section.axes
            if a.section != "fixed"
            for v in a.check_values()
        ]
    )
    full = distinct((f"point {i + 1}", dict(p)) for i, p in enumerate(points[:limit]))
    return alone, full


def _listing(problems: Sequence[str], what: str, ctx: _Ctx) -> ValueError:
    if len(problems) == 1:
        return ctx.error(problems[0])
    shown = list(problems[:_MAX_LISTED])
    if len(problems) > _MAX_LISTED:
        shown.append(f"... and {len(problems) - _MAX_LISTED} more")
    return ctx.error(f"{len(problems)} {what}:\n  " + "\n  ".join(shown))


def _why(exc: BaseException) -> str:
    return str(exc) if isinstance(exc, ValueError) else f"{type(exc).__name__}: {exc}"


def _shown(assign: Mapping[str, Any]) -> str:
    return ", ".join(f"{k} = {toml_value(v)}" for k, v in assign.items())


def _check_scenarios(
    base: Scenario,
    section: _Section,
    points: Sequence[Mapping[str, Any]],
    ctx: _Ctx,
    full_points: bool = True,
    prefix: str = "",
) -> Scenario:
    """Build the scenario of every trial (see :func:`_trials`) on ``base``; return the first point's scenario;
    raise listing every bad value (every value alone first; the full points only when each value is fine alone,
    and only with ``full_points``). ``prefix`` starts every problem (e.g. the suite member)."""
    from eval.suites import fold_overrides  # with_overrides on folded keys leaves ``base`` as it is

    alone, full = _trials(section, points, CHECK_LIMIT_SCENARIOS)
    built: dict[str, Scenario] = {}
    for phase in (alone, full) if full_points else (alone,):
        problems: list[str] = []
        for label, assign in phase:
            try:
                built[_canonical(assign)] = base.with_overrides(fold_overrides(base, assign)) if assign else base
            except Exception as exc:
                if not label:
                    raise ctx.error(f"{prefix}[scenarios] fixed ({_shown(assign)}): {_why(exc)}") from None
                head = f"{prefix}[scenarios] {label}"
                if label.startswith("point "):
                    head += f" ({_shown(assign)})"
                problems.append(f"{head}: {_why(exc)}")
        if problems:
            raise _listing(problems, "bad scenario values", ctx)
    first = _canonical(points[0])
    return (
        built[first] if first in built else base.with_overrides(fold_overrides(base, points[0])) if points[0] else base
    )


def _check_policies(
    blocks: Sequence[tuple[str, _Section, list[tuple[dict[str, Any], dict[str, Any]]]]], scen: Scenario, ctx: _Ctx
) -> None:
    """Build every trial policy once on the env of ``scen`` (see :func:`_trials`); raise listing every bad one."""
    from eval.harness import check_policy_specs, parse_policy_spec

    problems: list[str] = []
    built = 0
    env = scen.make_env()
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            for name, section, points in blocks:
                alone, full = _trials(section, [p for p, _ in points], CHECK_LIMIT_POLICIES)
                for phase in (alone, full):
                    before = len(problems)
                    for label, kwargs in phase:
                        where = section.where + (f" {label}" if label else "")
                        spec = PolicySpec(name, dict(kwargs)).text
                        try:
                            back: Any = parse_policy_spec(spec)
                        except ValueError as exc:
                            back = str(exc)
                        if not isinstance(back, tuple) or back[0] != name or not _same(back[1], kwargs):
                            problems.append(
                                f"{where}: the keywords cannot be written as a policy spec ({spec!r} reads back as "
                                f"{back!r}; a ':' inside a value?)"
                            )
                            continue
                        try:
                            built += 1
                            check_policy_specs([spec], scen, env=env)
                        except ValueError as exc:
                            problems.append(f"{where}: {exc}")
                    if len(problems) > before:
                        break  # a value bad alone fails every point that holds it: list it once
    finally:
        env.close()
    if problems:
        raise _listing(problems, "bad policies", ctx)
    texts = list(dict.fromkeys(str(w.message) for w in caught))
    if texts:  # e.g. gains beyond the sampled-loop bound, which a sweep may explore on purpose: said once
        warnings.warn(
            f"sweep {ctx.origin!r}: building the policies at load gave {len(texts)} warning(s) (of {built} policies "
            f"built; the episodes will warn too), the first: {texts[0]}",
            UserWarning,
            stacklevel=3,
        )


# -- figures ---------------------------------------------------------------------------------------
def _figure(fig: _Heatmap | _Line, n: int, columns: Sequence[str], ctx: _Ctx) -> dict[str, Any]:
    """The figure as data (its defaults filled in), its columns checked against the configuration columns and
    its metric against the metric columns."""
    where, out, values = f"[[figures]] #{n + 1}", fig.model_dump(), _figure_values()
    metric_field = "value" if fig.kind == "heatmap" else "y"
    named = [(f, out[f]) for f in ("x", "y", "value", "hue", "facet") if out.get(f) is not None]
    for f, v in named + [("where", col) for col in out["where"]]:
        if f == metric_field and v not in values:
            hint = did_you_mean(v, values)
            if METRICS.get(v, ((), "", ""))[0]:  # a metric of several values: one column each
                cols = [c for c in values if c.startswith(v + "_") and c[len(v) + 1 :] and c not in METRICS]
                hint = f" ({v} has {len(cols)} values, one column each: {', '.join(cols)})"
            raise ctx.error(f"{where} {f}: {v!r} is not a metric column{hint}; metric columns: {', '.join(values)}")
        if f != metric_field and v not in columns:
            raise ctx.error(
                f"{where} {f}: {v!r} is not a configuration column{did_you_mean(v, columns)}; columns: "
                f"{', '.join(columns)}"
            )
    if fig.kind == "heatmap" and out["x"] == out["y"]:
        raise ctx.error(f"{where}: x and y are both {out['x']!r}; give two different columns")
    return out


# -- the top level ---------------------------------------------------------------------------------
def _seeds(raw: int | list[int], ctx: _Ctx) -> tuple[int, ...]:
    """The seeds of ``seeds`` (a count or a list of integers, as :class:`_Spec` checked): 1 .. MAX_SEEDS of them,
    distinct, each in 0 .. MAX_SEED_VALUE (the bad one named)."""
    n = raw if isinstance(raw, int) else len(raw)
    if not 1 <= n <= MAX_SEEDS:
        given = f"seeds = {raw!r}" if isinstance(raw, int) or not raw else f"seeds (a list of {n})"
        raise ctx.error(f"{given}: give a count 1 .. {MAX_SEEDS} (seeds = 3) or a list of 1 .. {MAX_SEEDS} seeds")
    bad = next((s for s in raw if not 0 <= s <= MAX_SEED_VALUE), None) if isinstance(raw, list) else None
    if bad is not None:
        raise ctx.error(f"seeds: {bad!r} is not an integer in 0 .. 2**63 - 1 ({MAX_SEED_VALUE})")
    if isinstance(raw, list) and len(set(raw)) < n:
        raise ctx.error(f"seeds: seed {next(s for s in raw if raw.count(s) > 1)} is given twice")
    return tuple(range(n)) if isinstance(raw, int) else tuple(raw)


def _suite(raw: Mapping[str, Any], spec: _Spec, ctx: _Ctx) -> tuple[Any, str | dict[str, Any] | None]:
    """The spec's suite (an :class:`eval.suites.Suite`) and its source as the spec keeps it (a shipped name, a
    resolved path or a suite dict), or ``(None, None)`` without ``suite``."""
    if spec.suite is None:
        return None, None
    both = [k for k in ("scenario", "seeds") if k in raw]
    if both:
        raise ctx.error(
            f"suite and {' and '.join(both)} cannot both be given: a suite sets the scenario and the seed of each of "
            "its members; remove " + " and ".join(both)
        )
    from eval.suites import load_suite

    source = ctx.file(spec.suite) if isinstance(spec.suite, str) else copy.deepcopy(spec.suite)
    try:
        suite = load_suite(source)
    except ValueError as exc:
        raise ctx.error(f"suite = {raw.get('suite')!r}: {exc}") from None
    return suite, source


def load_sweep(source: str | os.PathLike[str] | Mapping[str, Any]) -> SweepSpec:
    """Load, validate and expand a sweep spec (the format is in the module docstring).

    Args:
        source: a ``.toml``/``.json`` file, a dict of the same content (e.g. :meth:`SweepSpec.to_dict`) or a
            :class:`SweepSpec`.

    Raises:
        ValueError: an unknown key (named, with a "did you mean" hint and the valid keys), a bad value (named,
            with what is allowed), a scenario value the scenario refuses, policy keywords ``policies.make``
            refuses (all of them listed), a too large expansion, a missing or malformed file; every
            message names the file.
        TypeError: ``source`` of the wrong type.
    """
    raw, ctx = _read(source)
    spec = validate(_Spec, raw, ctx.label)
    suite, suite_source = _suite(raw, spec, ctx)
    if suite is not None:
        scenario_name = suite.base
        seeds = tuple(m.seed for m in suite.members)
        base = suite.base_scenario()
    else:
        scenario_name = ctx.file(spec.scenario)
        seeds = _seeds(spec.seeds, ctx)
        try:
            base = load_scenario(scenario_name)
        except ValueError as exc:
            raise ctx.error(f"scenario = {spec.scenario!r}: {exc}") from None

    # policies
    sections = [_policy_section(b, i, ctx) for i, b in enumerate(spec.policies)]
    policy_columns = {c for _, s, _ in sections for c in s.columns()}
    scen_section, scen_norm = _scenario_section(spec.scenarios, ctx, policy_columns)

    # size, before expanding anything
    total = sum(s.size() for _, s, _ in sections) * scen_section.size() * len(seeds)
    if total > MAX_CONFIGS:
        raise ctx.error(
            f"the sweep expands to {total:,} configurations, more than {MAX_CONFIGS:,}; shrink a grid, the samples "
            f"or the seeds"
        )

    # figures (columns known from the sections alone)
    columns = [
        "policy",
        *dict.fromkeys(c for _, s, _ in sections for c in s.columns()),
        *(("member", "family") if suite is not None else ()),
        *scen_section.columns(),
        "seed",
    ]
    figures = tuple(_figure(f, i, columns, ctx) for i, f in enumerate(spec.figures))

    # expand
    scen_points = scen_section.points(np.random.default_rng([spec.random_seed, _SEED_STREAM_SCENARIOS]))
    blocks = [
        (pname, section, section.points(np.random.default_rng([spec.random_seed, 1 + i])))
        for i, (pname, section, _) in enumerate(sections)
    ]
    point_assigns = [p for p, _ in scen_points]
    # (overrides, columns, scenario digest, seeds) of every scenario entry: the scenario points, or with a suite
    # every member x scenario point (the member's overrides with the point's on top, the member's digest and seed)
    entries: list[tuple[dict[str, Any], dict[str, Any], str, tuple[int, ...]]]
    if suite is None:
        first_scen = _check_scenarios(base, scen_section, point_assigns, ctx)
        entries = [(o, c, base.digest(), seeds) for o, c in scen_points]
    else:
        from eval.suites import fold_overrides, layer_overrides

        first_scen = [
            _check_scenarios(
                m.scenario, scen_section, point_assigns, ctx, full_points=i == 0, prefix=f"suite member {m.name!r}: "
            )
            for i, m in enumerate(suite.members)
        ][0]
        entries = [
            (
                fold_overrides(base, layer_overrides(m.overrides, o)),
                {"member": m.name, "family": m.family, **c},
                m.scenario.digest(),
                (m.seed,),
            )
            for m in suite.members
            for o, c in scen_points
        ]
    _check_policies(blocks, first_scen, ctx)

    entry_json = [_canonical(o) for o, _, _, _ in entries]
    configs: list[SweepConfig] = []
    seen: set[str] = set()
    for pname, _, points in blocks:
        pname_json = _canonical(pname)
        for kwargs, pcols in points:
            kw_json = _canonical(kwargs)
            for (overrides, scols, digest, entry_seeds), o_json in zip(entries, entry_json):
                for seed in entry_seeds:
                    # the canonical JSON of config_key(), assembled from its parts (keys in sorted order)
                    text = (
                        f'{{"overrides":{o_json},"policy":{pname_json},"policy_kwargs":{kw_json},'
                        f'"scenario_digest":"{digest}","seed":{seed}}}'
                    )
                    key = hashlib.sha256(text.encode("ascii")).hexdigest()[:16]
                    if key in seen:
                        continue
                    seen.add(key)
                    cols = {"policy": pname, **pcols, **scols, "seed": seed}
                    configs.append(SweepConfig(pname, kwargs, overrides, seed, cols, key))

    norm_policies = tuple(n for _, _, n in sections)
    return SweepSpec(
        name=spec.name.strip(),
        description=spec.description,
        kind=spec.kind,
        scenario=scenario_name,
        seeds=seeds,
        chunk=spec.chunk,
        random_seed=spec.random_seed,
        figures=figures,
        origin=ctx.origin,
        policies=norm_policies,
        scenarios=scen_norm,
        suite=suite_source,
        _base=base,
        _configs=tuple(configs),
    )

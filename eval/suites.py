"""Scenario suites: named, seeded sets of scenarios (fixed members and drawn families) in TOML.

A suite is a list of *members*, each one a full scenario (:class:`~eval.scenarios.Scenario`) with its own env
seed: fixed members written out, and families of members drawn from ranges. Suites are what controllers are
tuned on and tested on: the shipped ``tune`` suite (``eval/suites/tune.toml``) and the disjoint ``test`` suite
(``eval/suites/test.toml``), or a user's own file. ``rfac-bench compare --suite NAME|FILE`` runs policies on
every member, and a sweep spec takes ``suite = "tune"`` instead of ``scenario`` and ``seeds``
(:mod:`eval.sweep.spec`).

A suite is a TOML file (read with :mod:`tomllib`), a JSON file or a dict, its structure declared as models of
:mod:`eval.schema`; unknown keys raise ``ValueError`` naming the file, the key (with a "did you mean" hint) and the
valid keys; bad values raise ``ValueError`` naming the file, where the value is and what is allowed.

.. code-block:: toml

    name = "tune"                  # required: a non-empty name
    description = "..."            # optional
    seed = 0                       # an integer >= 0 (default 0): every draw and every member's env seed
                                   #   derive from it (see "Seeds and draws")
    base = "paper"                 # the base scenario of every member: a shipped scenario name or a .toml/.json
                                   #   file (relative to the suite file); default "paper"
    duration = 6.0                 # s (> 0): env.duration of every member (default: the base's)
    transient = 2.0                # s (>= 0, shorter than the episode) or "period": [metrics] transient of every
                                   #   member (default: the base's)
    torque_margin = 0.8            # fraction of tau_max (> 0; default 1.0), see "The torque check"

    [[members]]                    # fixed members, in file order (optional)
    name = "paper"                 # unique within the suite; letters, digits and . _ + - only; its own family
    overrides = { }                # dotted scenario keys applied to the base (the keys of `compare --set`)

    [[families]]                   # drawn members, after the fixed ones, in file order (optional)
    name = "circle"                # the family; its members are named "circle-1", "circle-2", ...
    count = 4                      # members drawn, 1 .. 1000
    fixed = { "env.trajectory" = "circle" }                      # dotted keys set in every member of the family
    ranges = { "env.omega" = { uniform = [2.0, 4.0] },            # rad/s
               "env.circle_radius" = { uniform = [0.08, 0.15] },  # m
               "env.circle_center" = { uniform = [[0.18, 0.16], [0.26, 0.22]] } }   # m: a pair

A suite needs at least one member. **Keys** (``overrides``, ``fixed``, ``ranges``) are the dotted keys of the
scenario format (:mod:`eval.scenarios`; the same as a sweep spec's ``[scenarios]``), quoted or as nested tables:
``env.<keyword>`` (``env.omega`` [rad/s], ``env.circle_center`` [m, m], ``env.circle_radius`` [m],
``env.trajectory`` (``"circle"``, ``"fourier"`` (eq. 24), ``"circle+fourier"``), ``env.trajectory_speed`` [-],
``env.initial_q`` (``"reference"`` starts on the reference), ``env.qd_noise_std`` [rad/s], ``env.q_noise_std``
[rad], ``env.disturbance.amplitude`` [N m], ``env.disturbance.frequency`` [Hz], ...), ``env.arm.<field>`` (the
true arm: ``env.arm.payload`` [kg], ``env.arm.m1`` [kg], ``env.arm.I2`` [kg m^2], ``env.arm.coulomb1`` [N m],
...), ``nominal.relative_error.<field>`` and ``metrics.transient`` [s]. A member's scenario is the base with, in
this order, the suite's ``duration`` and ``transient``, the member's ``overrides`` (a family's ``fixed`` keys), and
the drawn values (a later key replaces an earlier one and everything under it). A key may appear in only one of a
family's ``fixed`` and ``ranges``, and not beside a key it contains.

**Ranges** are distributions as in a sweep spec (:mod:`eval.schema`): ``uniform = [lo, hi]``, ``log_uniform
= [lo, hi]`` (0 < lo < hi), ``int_uniform = [lo, hi]`` (integers, both ends included), ``choice = [v1, v2, ...]``;
for a pair-valued key (``env.circle_center``, ``env.disturbance.amplitude``, ``env.initial_q``) ``lo`` and ``hi``
are pairs, ``uniform = [[lo1, lo2], [hi1, hi2]]`` (each coordinate uniform in its interval, lo < hi). Continuous
draws are rounded to 6 significant digits (``float(f"{x:.6g}")``, clipped to the range), as in a sweep spec.

**Seeds and draws.** Member ``NAME``'s env seed (the ``seed`` of its episode) is the first 31 bits of the SHA-256
of ``"<suite seed>:<NAME>"``; the draws of family ``F`` come from ``numpy.random.default_rng([seed, h(F)])`` with
``h(F)`` the first 64 bits of the SHA-256 of ``"family:<F>"``. So the same file and seed give the same members
(values and seeds) on every platform, another ``seed`` gives other draws and other seeds, editing one family does
not change the others, and raising ``count`` keeps the earlier members. A candidate takes one ``u =
rng.random()`` per range in the order written (one per coordinate of a pair), mapped as in a sweep spec
(``uniform``: ``lo + (hi - lo) u``, ...).

**The torque check.** A candidate is kept only if its scenario loads (e.g. its circle fits the workspace) and the
torque that follows its reference is within ``torque_margin`` of the limits: ``|tau_j(t)| <= torque_margin *
tau_max_j`` on both joints for every control step after the member's transient (over the whole episode if the
transient is not shorter), with ``tau = M(q_d) qdd_d + N(q_d, qd_d) + F qd_d + tau_c + tau_a(t)`` the inverse
dynamics of the TRUE arm (payload and Coulomb friction included) along the reference plus the scenario's
disturbance torque ``tau_a`` (:func:`steady_torque_fraction`). Otherwise the candidate is drawn again, at most
:data:`MAX_TRIES` (200) times per member, then ``ValueError`` naming the family, the member and the last reason.
A fixed member that fails the check raises ``ValueError`` naming it. (The transient itself may saturate the
motors: the paper's start from rest is off the circle.)

**Disjointness** (:func:`check_disjoint`, e.g. of ``tune`` and ``test``): two suites overlap if a member of one
and a member of the other have identical scenario digests, or *near references*: the same trajectory kind (the
value of ``env.trajectory``: ``"circle"``, ``"fourier"``, ``"circle+fourier"``, or the type of a dict spec, whose
other entries must be equal), every speed-like parameter within 10 % (``max / min <= 1.1``: the circle's angular
rate ``|omega| * trajectory_speed`` [rad/s] for a circle, the pace ``trajectory_speed`` [-] for a Fourier series,
both for ``circle+fourier``), and, for a circle, the same direction and elbow, centres within 0.01 m and radii
within 10 %. The arm, payload, noise and disturbance do not count: a suite of the same references on another arm
is not disjoint. (:data:`RATE_TOLERANCE`, :data:`CENTER_TOLERANCE`, :data:`RADIUS_TOLERANCE`.)
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import math
import os
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BeforeValidator, Field

from eval.axes import _Axis, _canonical, _claim_keys, _Ctx, _draw, _flatten
from eval.policy_spec import toml_value
from eval.scenarios import Scenario, env_keywords, load_scenario
from eval.schema import Distribution, Int, Number, Schema, Tables, Text, Value, did_you_mean, validate
from rfac_gym.io import read_table_file

__all__ = [
    "Suite",
    "SuiteMember",
    "load_suite",
    "suite_names",
    "list_suites",
    "check_disjoint",
    "overlaps",
    "steady_torque_fraction",
    "layer_overrides",
    "fold_overrides",
    "TOP_LEVEL_KEYS",
    "MEMBER_KEYS",
    "FAMILY_KEYS",
    "SUITE_METRICS",
    "MAX_TRIES",
    "MAX_COUNT",
    "RATE_TOLERANCE",
    "CENTER_TOLERANCE",
    "RADIUS_TOLERANCE",
]

#: Keys :meth:`Suite.to_dict` writes for information only; ignored on load.
_INFO_KEYS = ("origin", "digest", "resolved")
#: Draws of one member before its family is refused.
MAX_TRIES = 200
#: Most members of one family.
MAX_COUNT = 1000
#: Speed-like parameters of near references differ by at most this fraction (max / min <= 1 + tolerance).
RATE_TOLERANCE = 0.10
#: Circle centres of near references are at most this far apart [m].
CENTER_TOLERANCE = 0.01
#: Circle radii of near references differ by at most this fraction (max / min <= 1 + tolerance).
RADIUS_TOLERANCE = 0.10
#: The metrics of :func:`eval.sweep.suite_runs.suite_summary` (means over the members and their 95 % intervals).
SUITE_METRICS: tuple[str, ...] = ("ee_rms_mm", "ee_max_mm", "current_chatter_a", "saturation_fraction")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+-]*$")


# -- the format ------------------------------------------------------------------------------------------
_Keys = Annotated[dict[str, Value], BeforeValidator(_flatten), Field(description="a table of dotted scenario keys")]
_MemberName = Annotated[
    Text,
    Field(
        pattern=_NAME.pattern,
        description="a non-empty name of letters, digits and . _ + - (starting with a letter or digit)",
    ),
]


class _Entry(Schema):
    @classmethod
    def item_label(cls, n: int, item: Any) -> str:
        name = item.get("name") if isinstance(item, Mapping) else None
        return repr(name) if isinstance(name, str) and _NAME.match(name) else f"#{n + 1}"


class _Member(_Entry):
    name: _MemberName
    overrides: _Keys = {}


class _Family(_Entry):
    name: _MemberName
    count: Annotated[Int, Field(ge=1, le=MAX_COUNT, description=f"an integer in 1 .. {MAX_COUNT} (members drawn)")]
    fixed: _Keys = {}
    ranges: Annotated[dict[str, Distribution], BeforeValidator(_flatten)] = {}


class _SuiteFile(Schema):
    name: Annotated[Text, Field(pattern=r"\S", description="a non-empty string (required)")]
    description: Text = ""
    seed: Annotated[Int, Field(ge=0, le=2**63 - 1, description="an integer in 0 .. 2**63 - 1")] = 0
    base: Annotated[Text, Field(min_length=1, description="a shipped scenario name or a .toml/.json file")] = "paper"
    duration: Annotated[Number, Field(gt=0, description="a number of seconds > 0")] | None = None
    transient: (
        Annotated[
            Literal["period"] | Annotated[Number, Field(ge=0)],
            Field(description='a number of seconds >= 0 or "period"'),
        ]
        | None
    ) = None
    torque_margin: Annotated[Number, Field(gt=0, description="a fraction of tau_max > 0 (e.g. 0.8)")] = 1.0
    members: Annotated[Tables[_Member], Field(description="a list of [[members]] tables")] = []
    families: Annotated[Tables[_Family], Field(description="a list of [[families]] tables")] = []


TOP_LEVEL_KEYS: tuple[str, ...] = tuple(_SuiteFile.model_fields)
MEMBER_KEYS: tuple[str, ...] = tuple(_Member.model_fields)
FAMILY_KEYS: tuple[str, ...] = tuple(_Family.model_fields)


# -- the suite -------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SuiteMember:
    """One scenario of a suite.

    Attributes:
        name: unique within the suite (``"paper"``, ``"circle-3"``).
        scenario: the member's scenario, fully built (the base with :attr:`overrides`), named ``<suite>/<name>``.
        seed: the env seed of the member's episode.
        family: the name of the ``[[families]]`` entry it was drawn from; a fixed member (a ``[[members]]``
            entry) is its own family (its name).
        overrides: the dotted keys applied to the base (the suite's duration and transient included), for tables
            and for sweeps (the base with these overrides is :attr:`scenario`).
    """

    name: str
    scenario: Scenario
    seed: int
    family: str
    overrides: Mapping[str, Any]


@dataclass(frozen=True)
class Suite:
    """A validated suite. Build with :func:`load_suite`.

    Attributes:
        name, description: from the file.
        seed: the suite seed (draws and member seeds derive from it).
        origin: ``builtin:<name>``, the file path or ``<dict>``.
        members: fixed members (file order), then every family's members (file order).
        base: the base scenario: a shipped name or a resolved path.
        torque_margin: the torque check's fraction of ``tau_max``.
    """

    name: str
    description: str
    seed: int
    origin: str
    members: tuple[SuiteMember, ...]
    base: str = "paper"
    torque_margin: float = 1.0
    _spec: Mapping[str, Any] = field(default_factory=dict, repr=False, compare=False)
    _base: Scenario | None = field(default=None, repr=False, compare=False)

    def base_scenario(self) -> Scenario:
        """The base scenario of every member (before the members' overrides)."""
        if self._base is None:
            object.__setattr__(self, "_base", load_scenario(self.base))
        assert self._base is not None
        return self._base

    def member(self, name: str) -> SuiteMember:
        """The member called ``name`` (``KeyError`` listing the names if there is none)."""
        for m in self.members:
            if m.name == name:
                return m
        raise KeyError(f"suite {self.name!r} has no member {name!r}; members: {', '.join(self.names())}")

    def names(self) -> list[str]:
        """The member names, in order."""
        return [m.name for m in self.members]

    def digest(self) -> str:
        """16 hex digits of the SHA-256 of every member's scenario digest and seed, in order (names and
        descriptions do not count)."""
        payload = [[m.scenario.digest(), m.seed] for m in self.members]
        return hashlib.sha256(_canonical(payload).encode("ascii")).hexdigest()[:16]

    def to_dict(self) -> dict[str, Any]:
        """The suite as plain JSON-able data: the normalised spec (loads again with :func:`load_suite` into the
        same members) plus, for information, ``origin``, ``digest`` and ``resolved`` (per member: name, family,
        seed, scenario digest and overrides)."""
        out = copy.deepcopy(dict(self._spec))
        out.update(
            origin=self.origin,
            digest=self.digest(),
            resolved=[
                {
                    "name": m.name,
                    "family": m.family,
                    "seed": m.seed,
                    "scenario_digest": m.scenario.digest(),
                    "overrides": copy.deepcopy(dict(m.overrides)),
                }
                for m in self.members
            ],
        )
        return out

    def table(self) -> str:
        """The members as a Markdown table: name, family, seed and the overrides of each."""
        lines = ["| member | family | seed | overrides |", "|---|---|---:|---|"]
        for m in self.members:
            over = ", ".join(f"`{k} = {toml_value(v)}`" for k, v in m.overrides.items()) or "(the base)"
            lines.append(f"| {m.name} | {m.family} | {m.seed} | {over} |")
        return "\n".join(lines) + "\n"


# -- shipped suites --------------------------------------------------------------------------------------
def _suite_dir() -> Path:
    # next to this module (package data "suites/*.toml"), as the shipped scenarios are
    return Path(__file__).resolve().parent / "suites"


def suite_names() -> list[str]:
    """Names of the suites shipped with the package (``eval/suites/*.toml``)."""
    return sorted(p.name[:-5] for p in _suite_dir().iterdir() if p.name.endswith(".toml"))


def list_suites() -> dict[str, str]:
    """Name -> description of the shipped suites."""
    out = {}
    for name in suite_names():
        data = tomllib.loads(_suite_dir().joinpath(f"{name}.toml").read_text(encoding="utf-8"))
        out[name] = str(data.get("description", ""))
    return out


def _looks_like_file(text: str) -> bool:
    return Path(text).suffix.lower() in (".toml", ".json") or "/" in text or os.sep in text


def _read(source: Any) -> tuple[dict[str, Any], _Ctx]:
    if isinstance(source, Mapping):
        return copy.deepcopy(dict(source)), _Ctx("<dict>", None, "suite")
    if not isinstance(source, (str, os.PathLike)):
        raise TypeError(f"a suite must be a name, a path or a dict; got {type(source).__name__}")
    text = os.fspath(source)
    if not _looks_like_file(text):
        names = suite_names()
        if text not in names:
            raise ValueError(
                f"unknown suite {text!r}{did_you_mean(text, names)}; shipped suites: {', '.join(names)} (or a "
                f".toml/.json file)"
            )
        raw = tomllib.loads(_suite_dir().joinpath(f"{text}.toml").read_text(encoding="utf-8"))
        return raw, _Ctx(f"builtin:{text}", _suite_dir(), "suite")
    path = Path(text)
    raw = read_table_file(path, "suite file")
    raw.setdefault("name", path.stem)
    return raw, _Ctx(text, path.parent, "suite")


def layer_overrides(*layers: Mapping[str, Any]) -> dict[str, Any]:
    """Dotted-key overrides merged in order into one dict: a later key replaces an earlier one and every key under
    it (``{"env.disturbance.frequency": 1}`` then ``{"env.disturbance": {...}}`` keeps only the table)."""
    out: dict[str, Any] = {}
    for layer in layers:
        for key, value in layer.items():
            for old in [k for k in out if k == key or k.startswith(key + ".")]:
                del out[old]
            out[key] = copy.deepcopy(value)
    return out


#: Env keywords whose value is a table that a dotted key reaches into (``env.arm.m1``, ``env.disturbance.amplitude``).
_NESTED_ENV = ("arm", "disturbance")


def fold_overrides(base: Scenario, overrides: Mapping[str, Any]) -> dict[str, Any]:
    """The same overrides with every ``env.arm.<field>`` / ``env.disturbance.<key>`` folded into one full table
    (``env.arm = {...}``: the base's table, or the table the overrides set, with the fields set on top), so that
    ``base.with_overrides(fold_overrides(base, o))`` is the scenario of ``base.with_overrides(o)`` (same digest).

    :meth:`Scenario.with_overrides` writes a dotted key three levels deep into the nested table it shares with the
    scenario it starts from, so that scenario (a sweep's base, a suite member) would keep the value and pass it to
    every later scenario built from it; folded overrides replace the whole table instead and leave ``base`` as it
    was. A value that is not a table there (the scenario refuses it) is left as it is.
    """
    out: dict[str, Any] = {}
    for key, value in overrides.items():
        parts = key.split(".")
        if len(parts) == 3 and parts[0] == "env" and parts[1] in _NESTED_ENV:
            head = f"env.{parts[1]}"
            if head not in out:
                start = dict(base.env).get(parts[1])
                start = {} if start is None else start
                if not isinstance(start, Mapping):
                    out[key] = copy.deepcopy(value)
                    continue
                out[head] = copy.deepcopy(dict(start))
            table = out[head]
            if not isinstance(table, dict):
                out[key] = copy.deepcopy(value)
                continue
            table[parts[2]] = copy.deepcopy(value)
        elif len(parts) == 2 and parts[0] == "env" and parts[1] in _NESTED_ENV and isinstance(value, Mapping):
            out[key] = copy.deepcopy(dict(value))  # a later table replaces the fields folded so far
        else:
            out[key] = copy.deepcopy(value)
    return out


def _member_seed(suite_seed: int, name: str) -> int:
    digest = hashlib.sha256(f"{suite_seed}:{name}".encode()).digest()
    return int.from_bytes(digest[:4], "big") & 0x7FFFFFFF


def _family_stream(suite_seed: int, name: str) -> np.random.Generator:
    h = int.from_bytes(hashlib.sha256(f"family:{name}".encode()).digest()[:8], "big")
    return np.random.default_rng([suite_seed, h])


def steady_torque_fraction(scenario: Scenario) -> NDArray[np.float64]:
    """Peak ``|tau_j| / tau_max_j`` per joint (shape ``(2,)``) needed to follow the scenario's reference after its
    transient: the TRUE arm's inverse dynamics (``M qdd_d + N + F qd_d + tau_c``, payload included) along the
    reference plus the disturbance torque ``tau_a(t)``, at every control step of the after-transient window (the
    whole episode if the transient is not shorter than it)."""
    from rfac_gym.env import make_disturbance
    from rfac_gym.trajectories import evaluate_trajectory

    env = scenario.make_env()
    try:
        u = env.unwrapped
        t = np.arange(u.n_steps + 1, dtype=np.float64) * u.dt
        window = t[t >= scenario.transient - 1e-12]
        t = window if window.size else t
        q, qd, qdd = evaluate_trajectory(u.trajectory, t)
        tau = np.asarray(u.model.inverse_dynamics(q, qd, qdd), dtype=np.float64)
        disturbance = make_disturbance(dict(scenario.env).get("disturbance"))
        if disturbance is not None:
            tau = tau + np.array([disturbance(float(x)) for x in t], dtype=np.float64)
        return np.asarray(np.max(np.abs(tau), axis=0) / np.asarray(u.tau_max, dtype=np.float64), dtype=np.float64)
    finally:
        env.close()


def _build(base: Scenario, overrides: Mapping[str, Any], margin: float, label: str) -> tuple[Scenario | None, str]:
    """The member's scenario, or None and why it is refused (a bad value, or the torque check)."""
    try:
        scen = base.with_overrides(fold_overrides(base, overrides)) if overrides else base
    except ValueError as exc:
        return None, str(exc)
    frac = steady_torque_fraction(scen)
    if float(np.max(frac)) > margin:
        return None, (
            f"its reference needs up to {frac[0]:.3g} and {frac[1]:.3g} of tau_max on joints 1 and 2 after the "
            f"transient, beyond torque_margin = {margin:g}"
        )
    return dataclasses.replace(scen, name=label), ""


def load_suite(source: str | os.PathLike[str] | Mapping[str, Any] | Suite) -> Suite:
    """Load, validate and draw a suite (the format is in the module docstring).

    Args:
        source: a shipped suite name (:func:`suite_names`: ``"tune"``, ``"test"``), a ``.toml``/``.json`` file,
            a dict of the same content (e.g. :meth:`Suite.to_dict`), or a :class:`Suite` (returned as it is).

    Raises:
        ValueError: an unknown name or key (named, with a "did you mean" hint and the valid keys), a bad value
            (named, with what is allowed), a member the base scenario refuses, a fixed member beyond the torque
            margin, a family without an acceptable draw in :data:`MAX_TRIES`, duplicate member names, a missing
            or malformed file; every message names the suite.
        TypeError: ``source`` of the wrong type.
    """
    if isinstance(source, Suite):
        return source
    raw, ctx = _read(source)
    for key in _INFO_KEYS:
        raw.pop(key, None)
    spec = validate(_SuiteFile, raw, ctx.label)
    base_name = ctx.path(spec.base) if _looks_like_file(spec.base) else spec.base
    try:
        base = load_scenario(base_name)
    except ValueError as exc:
        raise ctx.error(f"base = {spec.base!r}: {exc}") from None
    top = {k: v for k, v in (("env.duration", spec.duration), ("metrics.transient", spec.transient)) if v is not None}
    margin, name, seed = float(spec.torque_margin), spec.name.strip(), spec.seed
    if not spec.members and not spec.families:
        raise ctx.error("has no member: give [[members]] (fixed) or [[families]] (drawn) entries")

    members: list[SuiteMember] = []
    taken: dict[str, str] = {}

    def claim(member: str, where: str) -> None:
        if member in taken:
            raise ctx.error(f"{where}: member name {member!r} is already used by {taken[member]}; names must be unique")
        taken[member] = where

    for m in spec.members:
        where = f"[[members]] {m.name!r}"
        claim(m.name, where)
        _claim_keys({"overrides": m.overrides}, where, ctx)
        overrides = layer_overrides(top, m.overrides)
        scen, why = _build(base, overrides, margin, f"{name}/{m.name}")
        if scen is None:
            raise ctx.error(f"{where}: {why}")
        members.append(SuiteMember(m.name, scen, _member_seed(seed, m.name), m.name, overrides))

    for i, f in enumerate(spec.families):
        where = f"[[families]] {f.name!r}"
        if f.name in {g.name for g in spec.families[:i]} or f.name in taken:
            raise ctx.error(f"{where}: the family name is already used by a family or a fixed member")
        _claim_keys({"fixed": f.fixed, "ranges": f.ranges}, where, ctx)
        if not f.ranges:
            raise ctx.error(
                f"{where} has no ranges: give ranges = {{ KEY = {{ uniform = [lo, hi] }} }} (or use [[members]])"
            )
        ranges = [_Axis.random(k, d) for k, d in f.ranges.items()]
        rng = _family_stream(seed, f.name)
        for j in range(1, f.count + 1):
            mname = f"{f.name}-{j}"
            claim(mname, where)
            why = ""
            for _ in range(MAX_TRIES):
                overrides = layer_overrides(top, f.fixed, {r.column: _draw(r, rng) for r in ranges})
                scen, why = _build(base, overrides, margin, f"{name}/{mname}")
                if scen is not None:
                    members.append(SuiteMember(mname, scen, _member_seed(seed, mname), f.name, overrides))
                    break
            else:
                raise ctx.error(
                    f"{where}: no draw of member {mname!r} was acceptable in {MAX_TRIES} tries (narrow the ranges); "
                    f"the last: {why}"
                )

    norm = spec.model_dump(exclude_none=True)
    norm.update(name=name, base=base_name, torque_margin=margin)
    for fam, f in zip(norm["families"], spec.families):
        fam["ranges"] = {k: d.spec() for k, d in f.ranges.items()}
    return Suite(name, spec.description, int(seed), ctx.origin, tuple(members), base_name, margin, norm, base)


# -- disjointness ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Reference:
    """What identifies a member's reference trajectory (see the module docstring)."""

    kind: str
    other: str  # canonical JSON of the trajectory spec's remaining entries
    rates: Mapping[str, float]  # speed-like parameters
    circle: tuple[float, float, float, int, int] | None  # centre x, y [m], radius [m], direction, elbow

    def describe(self) -> str:
        parts = [self.kind]
        units = {"circle_rate": "rad/s", "fourier_pace": "x"}
        parts += [f"{k} {v:.4g} {units.get(k, '')}".strip() for k, v in self.rates.items()]
        if self.circle is not None:
            parts.append(f"centre ({self.circle[0]:.4g}, {self.circle[1]:.4g}) m, radius {self.circle[2]:.4g} m")
        return ", ".join(parts)


def _reference(scenario: Scenario) -> _Reference:
    env = {**env_keywords(), **dict(scenario.env)}
    traj = env.get("trajectory", "circle")
    speed = float(env.get("trajectory_speed", 1.0))
    circle_opts: dict[str, Any] = {
        "omega": env.get("omega"),
        "center": env.get("circle_center"),
        "radius": env.get("circle_radius"),
        "elbow": env.get("elbow"),
    }
    if isinstance(traj, str):
        kind, rest = traj, {}
    elif isinstance(traj, Mapping):
        rest = copy.deepcopy(dict(traj))
        kind = str(rest.pop("type", "circle"))
        own = rest if kind == "circle" else rest.get("circle", {}) if kind == "circle+fourier" else {}
        for k in ("omega", "center", "radius", "elbow"):
            if isinstance(own, dict) and k in own:
                circle_opts[k] = own.pop(k)
    else:
        kind, rest = f"custom:{traj!r}", {}
    rates: dict[str, float] = {}
    circle = None
    if kind in ("circle", "circle+fourier"):
        omega = float(circle_opts["omega"])
        rates["circle_rate"] = abs(omega) * speed
        cx, cy = (float(x) for x in circle_opts["center"])
        circle = (cx, cy, float(circle_opts["radius"]), 1 if omega > 0 else -1, int(circle_opts["elbow"]))
    if kind in ("fourier", "circle+fourier"):
        rates["fourier_pace"] = speed
    if not rates:
        rates["trajectory_speed"] = speed
    return _Reference(kind, _canonical(rest), rates, circle)


def _within(a: float, b: float, tolerance: float) -> bool:
    lo, hi = sorted((abs(a), abs(b)))
    return hi <= lo * (1.0 + tolerance) + 1e-12


def _near(a: _Reference, b: _Reference) -> bool:
    if a.kind != b.kind or a.other != b.other or set(a.rates) != set(b.rates):
        return False
    if not all(_within(a.rates[k], b.rates[k], RATE_TOLERANCE) for k in a.rates):
        return False
    if a.circle is None or b.circle is None:
        return a.circle is None and b.circle is None
    (ax, ay, ar, ad, ae), (bx, by, br, bd, be) = a.circle, b.circle
    return (
        ad == bd
        and ae == be
        and math.hypot(ax - bx, ay - by) <= CENTER_TOLERANCE + 1e-12
        and _within(ar, br, RADIUS_TOLERANCE)
    )


def overlaps(a: Suite, b: Suite) -> list[tuple[str, str, str]]:
    """Every pair of members (one of ``a``, one of ``b``) that makes the suites overlap (see the module docstring),
    as ``(member of a, member of b, why)``; empty if they are disjoint."""
    refs_b = [(m, m.scenario.digest(), _reference(m.scenario)) for m in b.members]
    out = []
    for ma in a.members:
        da, ra = ma.scenario.digest(), _reference(ma.scenario)
        for mb, db, rb in refs_b:
            if da == db:
                out.append((ma.name, mb.name, f"identical scenarios (digest {da})"))
            elif _near(ra, rb):
                out.append((ma.name, mb.name, f"near references: {ra.describe()} against {rb.describe()}"))
    return out


def check_disjoint(a: Suite, b: Suite) -> None:
    """Raise unless the suites are disjoint (no identical scenario, no near references: the module docstring).

    Raises:
        ValueError: naming every overlapping pair of members and why they overlap.
    """
    pairs = overlaps(a, b)
    if pairs:
        lines = [f"{a.name}/{x} and {b.name}/{y}: {why}" for x, y, why in pairs]
        raise ValueError(
            f"suites {a.name!r} and {b.name!r} are not disjoint: {len(pairs)} overlapping pair(s) of members:\n  "
            + "\n  ".join(lines)
        )

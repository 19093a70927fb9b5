"""Scenario suites: named, seeded sets of scenarios (fixed members and drawn families) in TOML.

A suite is a list of *members*, each one a full scenario (:class:`~eval.scenarios.Scenario`) with its own env
seed: fixed members written out, and families of members drawn from ranges. Suites are what controllers are
tuned on and tested on: the shipped ``tune`` suite (``eval/suites/tune.toml``) and the disjoint ``test`` suite
(``eval/suites/test.toml``), or a user's own file. ``rfac-bench compare --suite NAME|FILE`` runs policies on
every member, and a sweep spec takes ``suite = "tune"`` instead of ``scenario`` and ``seeds``
(:mod:`eval.sweep.spec`).

A suite is a TOML file (read with :mod:`tomllib`), a JSON file or a dict; unknown keys raise ``ValueError`` naming
the file, the key (with a "did you mean" hint) and the valid keys; bad values raise ``ValueError`` naming the file
and where the value is.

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
               "env.circle_center" = { box = [[0.18, 0.16], [0.26, 0.22]] } }   # m: a pair drawn in a box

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

**Ranges** are distributions as in a sweep spec (:mod:`eval.sweep.spec`): ``uniform = [lo, hi]``, ``log_uniform
= [lo, hi]`` (0 < lo < hi), ``int_uniform = [lo, hi]`` (integers, both ends included), ``choice = [v1, v2, ...]``;
and, for a pair-valued key (``env.circle_center``, ``env.disturbance.amplitude``, ``env.initial_q``), ``box =
[[lo1, lo2], [hi1, hi2]]`` (each coordinate uniform in its interval, lo < hi). Continuous draws are rounded to 6
significant digits (``float(f"{x:.6g}")``, clipped to the range), as in a sweep spec.

**Seeds and draws.** Member ``NAME``'s env seed (the ``seed`` of its episode) is the first 31 bits of the SHA-256
of ``"<suite seed>:<NAME>"``; the draws of family ``F`` come from ``numpy.random.default_rng([seed, h(F)])`` with
``h(F)`` the first 64 bits of the SHA-256 of ``"family:<F>"``. So the same file and seed give the same members
(values and seeds) on every platform, another ``seed`` gives other draws and other seeds, editing one family does
not change the others, and raising ``count`` keeps the earlier members. A candidate takes one ``u =
rng.random()`` per range in the order written (two for a ``box``), mapped as in a sweep spec (``uniform``: ``lo +
(hi - lo) u``, ...).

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
import difflib
import hashlib
import math
import os
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from eval.axes import (
    DISTRIBUTIONS,
    _Axis,
    _canonical,
    _check_dotted,
    _Ctx,
    _distribution,
    _draw,
    _flatten,
    _is_int,
    _is_number,
    _plain,
    _toml_value,
)
from eval.scenarios import Scenario, env_keywords, load_scenario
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

TOP_LEVEL_KEYS: tuple[str, ...] = (
    "name",
    "description",
    "seed",
    "base",
    "duration",
    "transient",
    "torque_margin",
    "members",
    "families",
)
#: Keys :meth:`Suite.to_dict` writes for information only; ignored on load.
_INFO_KEYS = ("origin", "digest", "resolved")
MEMBER_KEYS: tuple[str, ...] = ("name", "overrides")
FAMILY_KEYS: tuple[str, ...] = ("name", "count", "fixed", "ranges")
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


class _SuiteCtx(_Ctx):
    """The suite's origin (for messages) and folder (for relative paths); the sweep spec's checks reused."""

    def error(self, text: str) -> ValueError:
        return ValueError(f"suite {self.origin!r}: {text}")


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
            over = ", ".join(f"`{k} = {_toml_value(v)}`" for k, v in m.overrides.items()) or "(the base)"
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


def _read(source: Any) -> tuple[dict[str, Any], _SuiteCtx]:
    if isinstance(source, Mapping):
        return copy.deepcopy(dict(source)), _SuiteCtx("<dict>", None)
    if not isinstance(source, (str, os.PathLike)):
        raise TypeError(f"a suite must be a name, a path or a dict; got {type(source).__name__}")
    text = os.fspath(source)
    if not _looks_like_file(text):
        names = suite_names()
        if text not in names:
            close = difflib.get_close_matches(text, names, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ValueError(
                f"unknown suite {text!r}{hint}; shipped suites: {', '.join(names)} (or a .toml/.json file)"
            )
        raw = tomllib.loads(_suite_dir().joinpath(f"{text}.toml").read_text(encoding="utf-8"))
        return raw, _SuiteCtx(f"builtin:{text}", _suite_dir())
    path = Path(text)
    raw = read_table_file(path, "suite file")
    raw.setdefault("name", path.stem)
    return raw, _SuiteCtx(text, path.parent)


# -- parsing ---------------------------------------------------------------------------------------------
def _keys_table(raw: Any, where: str, ctx: _SuiteCtx) -> list[tuple[str, Any]]:
    """A table of dotted scenario keys (quoted or nested) as checked ``(key, value)`` pairs."""
    if raw is None:
        return []
    if not isinstance(raw, Mapping):
        raise ctx.error(f"{where} must be a table of dotted scenario keys, got {raw!r}")
    out: list[tuple[str, Any]] = []
    for key, value in _flatten(raw):
        _check_dotted(key, where, ctx)
        for other, _ in out:
            if other == key or other.startswith(key + ".") or key.startswith(other + "."):
                raise ctx.error(f"{where}: scenario key {key!r} overlaps {other!r}; set each key once")
        out.append((key, value))
    return out


@dataclass(frozen=True)
class _Range:
    key: str
    axes: tuple[_Axis, ...]  # one axis, or two uniform axes for a box
    box: bool

    def draw(self, rng: np.random.Generator) -> Any:
        values = [_draw(a, float(rng.random())) for a in self.axes]
        return values if self.box else values[0]

    def spec(self) -> dict[str, Any]:
        if self.box:
            return {"box": [[float(a.args[0]) for a in self.axes], [float(a.args[1]) for a in self.axes]]}
        a = self.axes[0]
        return {str(a.dist): list(a.args)}


def _range(key: str, raw: Any, where: str, ctx: _SuiteCtx) -> _Range:
    if isinstance(raw, Mapping) and set(raw) == {"box"}:
        box = raw["box"]
        ok = (
            isinstance(box, list)
            and len(box) == 2
            and all(isinstance(c, list) and len(c) == 2 and all(_is_number(x) for x in c) for c in box)
        )
        if not ok:
            raise ctx.error(f"{where}: box needs [[lo1, lo2], [hi1, hi2]] (finite numbers), got {box!r}")
        (lo1, lo2), (hi1, hi2) = box
        if not (lo1 < hi1 and lo2 < hi2):
            raise ctx.error(f"{where}: box needs lo < hi in each coordinate, got {box!r}")
        axes = tuple(_Axis("random", key, (key,), dist="uniform", args=(lo, hi)) for lo, hi in ((lo1, hi1), (lo2, hi2)))
        return _Range(key, axes, True)
    if isinstance(raw, Mapping) and len(raw) == 1 and next(iter(raw)) not in DISTRIBUTIONS:
        valid = (*DISTRIBUTIONS, "box")
        ctx.unknown(raw, valid, where, "distribution")
    dist, args = _distribution(raw, where, ctx)
    return _Range(key, (_Axis("random", key, (key,), dist=dist, args=args),), False)


def _name(raw: Any, where: str, ctx: _SuiteCtx) -> str:
    if not isinstance(raw, str) or not _NAME.match(raw):
        raise ctx.error(
            f"{where}: name must be a non-empty name of letters, digits and . _ + - (starting with a letter or "
            f"digit), got {raw!r}"
        )
    return raw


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
    ctx.unknown(raw, TOP_LEVEL_KEYS, "the top level")
    name = raw.get("name")
    if not isinstance(name, str) or not name.strip():
        raise ctx.error(f"name must be a non-empty string (required), got {name!r}")
    name = name.strip()
    description = raw.get("description", "")
    if not isinstance(description, str):
        raise ctx.error(f"description must be a string, got {description!r}")
    seed = raw.get("seed", 0)
    if not _is_int(seed) or not 0 <= seed <= 2**63 - 1:
        raise ctx.error(f"seed must be an integer in 0 .. 2**63 - 1, got {seed!r}")
    base_name = raw.get("base", "paper")
    if not isinstance(base_name, str) or not base_name:
        raise ctx.error(f"base must be a shipped scenario name or a .toml/.json file, got {base_name!r}")
    if _looks_like_file(base_name):
        base_name = ctx.path(base_name)
    try:
        base = load_scenario(base_name)
    except ValueError as exc:
        raise ctx.error(f"base = {raw.get('base')!r}: {exc}") from None

    top: dict[str, Any] = {}
    duration = raw.get("duration")
    if duration is not None:
        if not _is_number(duration) or duration <= 0:
            raise ctx.error(f"duration must be a number of seconds > 0, got {duration!r}")
        top["env.duration"] = duration
    transient = raw.get("transient")
    if transient is not None:
        if transient != "period" and (not _is_number(transient) or transient < 0):
            raise ctx.error(f'transient must be a number of seconds >= 0 or "period", got {transient!r}')
        top["metrics.transient"] = transient
    margin = raw.get("torque_margin", 1.0)
    if not _is_number(margin) or margin <= 0:
        raise ctx.error(f"torque_margin must be a fraction of tau_max > 0 (e.g. 0.8), got {margin!r}")
    margin = float(margin)

    members_raw = _list_of_tables(raw.get("members", []), "members", ctx)
    families_raw = _list_of_tables(raw.get("families", []), "families", ctx)
    if not members_raw and not families_raw:
        raise ctx.error("has no member: give [[members]] (fixed) or [[families]] (drawn) entries")

    members: list[SuiteMember] = []
    taken: dict[str, str] = {}

    def claim(member: str, where: str) -> None:
        if member in taken:
            raise ctx.error(f"{where}: member name {member!r} is already used by {taken[member]}; names must be unique")
        taken[member] = where

    norm_members: list[dict[str, Any]] = []
    for i, m in enumerate(members_raw):
        where = f"[[members]] #{i + 1}"
        if "name" not in m:
            raise ctx.error(f'{where} needs name = "..."')
        mname = _name(m["name"], where, ctx)
        where = f"[[members]] {mname!r}"
        ctx.unknown(m, MEMBER_KEYS, where)
        claim(mname, where)
        over = {
            k: _plain(v, f"{where} overrides {k!r}", ctx)
            for k, v in _keys_table(m.get("overrides"), f"{where} overrides", ctx)
        }
        overrides = layer_overrides(top, over)
        scen, why = _build(base, overrides, margin, f"{name}/{mname}")
        if scen is None:
            raise ctx.error(f"{where}: {why}")
        members.append(SuiteMember(mname, scen, _member_seed(seed, mname), mname, overrides))
        norm_members.append({"name": mname, "overrides": over})

    norm_families: list[dict[str, Any]] = []
    fam_names: set[str] = set()
    for i, f in enumerate(families_raw):
        where = f"[[families]] #{i + 1}"
        if "name" not in f:
            raise ctx.error(f'{where} needs name = "..."')
        fname = _name(f["name"], where, ctx)
        where = f"[[families]] {fname!r}"
        ctx.unknown(f, FAMILY_KEYS, where)
        if fname in fam_names or fname in taken:
            raise ctx.error(f"{where}: the family name is already used by a family or a fixed member")
        fam_names.add(fname)
        count: Any = f.get("count")
        if not _is_int(count) or not 1 <= count <= MAX_COUNT:
            raise ctx.error(f"{where}: count must be an integer in 1 .. {MAX_COUNT} (members drawn), got {count!r}")
        fixed = {
            k: _plain(v, f"{where} fixed {k!r}", ctx) for k, v in _keys_table(f.get("fixed"), f"{where} fixed", ctx)
        }
        ranges = [
            _range(k, v, f"{where} ranges {k!r}", ctx) for k, v in _keys_table(f.get("ranges"), f"{where} ranges", ctx)
        ]
        for r in ranges:
            for k in fixed:
                if k == r.key or k.startswith(r.key + ".") or r.key.startswith(k + "."):
                    raise ctx.error(
                        f"{where}: scenario key {r.key!r} is in both fixed ({k!r}) and ranges; give it once"
                    )
        if not ranges:
            raise ctx.error(
                f"{where} has no ranges: give ranges = {{ KEY = {{ uniform = [lo, hi] }} }} (or use [[members]])"
            )
        rng = _family_stream(seed, fname)
        for j in range(1, count + 1):
            mname = f"{fname}-{j}"
            claim(mname, where)
            why = ""
            for _ in range(MAX_TRIES):
                drawn = {r.key: r.draw(rng) for r in ranges}
                overrides = layer_overrides(top, fixed, drawn)
                scen, why = _build(base, overrides, margin, f"{name}/{mname}")
                if scen is not None:
                    members.append(SuiteMember(mname, scen, _member_seed(seed, mname), fname, overrides))
                    break
            else:
                raise ctx.error(
                    f"{where}: no draw of member {mname!r} was acceptable in {MAX_TRIES} tries (narrow the ranges); "
                    f"the last: {why}"
                )
        norm_families.append(
            {"name": fname, "count": count, "fixed": fixed, "ranges": {r.key: r.spec() for r in ranges}}
        )

    spec: dict[str, Any] = {"name": name, "description": description, "seed": seed, "base": base_name}
    if duration is not None:
        spec["duration"] = duration
    if transient is not None:
        spec["transient"] = transient
    spec.update(torque_margin=margin, members=norm_members, families=norm_families)
    return Suite(name, description, int(seed), ctx.origin, tuple(members), base_name, margin, spec, base)


def _list_of_tables(raw: Any, key: str, ctx: _SuiteCtx) -> list[Mapping[str, Any]]:
    if isinstance(raw, Mapping):
        raw = [raw]
    if not isinstance(raw, list) or not all(isinstance(x, Mapping) for x in raw):
        raise ctx.error(f"{key} must be a list of [[{key}]] tables, got {raw!r}")
    return raw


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

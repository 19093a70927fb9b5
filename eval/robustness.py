"""Robustness margins per law (``rfac-bench robustness``): the largest perturbation each law's gains tolerate.

A law tuned to the edge of stability can win a verdict and fail on the first arm that differs from the model.
This module measures, for every law at its tuned gains (``tuned-<law>.toml`` of ``rfac-bench tune --out DIR``)
and at its paper gains (its defaults, :func:`eval.tuning.paper_gains`), how far it can be pushed along each axis
below before it **fails**, one axis at a time, everything else at the scenario's values. This is the question
Rohrs, Valavani, Athans and Stein (1985) raised for adaptive control: does the law stay stable under unmodelled
dynamics? The input delay margin is the usual single number.

Axes (:data:`AXES`; each the scenario with one perturbation, the search range in brackets)
-------------------------------------------------------------------------------------------
``inertia-down`` / ``inertia-up``  [x1 .. x1/8] / [x1 .. x8]
    every inertial field of the *true* arm (``m1``, ``m2``, ``I1``, ``I2``, ``rotor_inertia1``, ``rotor_inertia2``
    and ``payload``) times the scale ``s``: the inertia matrix ``M(q)`` and ``N(q, qd)`` scale exactly by ``s``
    (links and rotors together; the rotors dominate the joint inertia of this arm), friction does not. The nominal
    model the model-based laws receive stays the scenario's (pinned with ``nominal.arm``), so the change is
    unmodelled for every law. The margin is the smallest (down) or largest (up) scale tolerated.
``velocity-noise``  [the scenario's ``qd_noise_std`` .. 1 rad/s]
    ``env.qd_noise_std`` [rad/s], the Gaussian noise of the measured joint velocities; the largest tolerated.
``model-error``  [the scenario's inertial error .. +700 %] (model-based laws only: those with a ``model=``)
    the relative error ``e`` of the nominal model's six inertial fields (``nominal.relative_error`` of ``m1``,
    ``m2``, ``I1``, ``I2``, ``rotor_inertia1``, ``rotor_inertia2``; nominal = true x (1 + e)), the model
    overestimating the arm; the other errors of the scenario (friction) stay. The largest ``e`` tolerated, in %.
``action-delay``  [0 .. 64 control steps]
    ``env.action_delay`` (:mod:`rfac_gym.actuator`): whole control steps between ``predict`` and the applied
    current; the largest tolerated (the delay margin, ``d dt`` seconds).
``current-bandwidth``  [off, then 1 / dt .. 1 / (1000 dt) Hz]
    ``env.current_bandwidth`` [Hz], a first-order current-loop lag; the lowest bandwidth tolerated.

Failure (:class:`Criteria`)
---------------------------
An episode fails if it diverges (the env's divergence test, a non-finite metric or an episode error), if its mean
current chatter (``current_chatter_a``, the RMS step-to-step change of the applied current) exceeds
``chatter_max`` (default 1 A: a limit cycle or noise amplification no drive would accept; the tuning allowed 0.3
A), or if its RMS error after the transient (``ee_rms_mm``) exceeds ``error_factor`` (default 10) times the same
law's at the same gains on the unperturbed scenario. A law that fails on the unperturbed scenario has no margins.

Search
------
Every (law, gain point, axis) is a bracket ``[last pass, first fail]`` searched by bisection: first the far end of
the range (a law that passes there has a margin "at least" the end), then ``steps`` midpoints (default 6),
geometric on the continuous axes (the scale, the noise, ``1 + e`` and the bandwidth on log scales) and on whole
steps for the delay (exact after 6 steps over 0 .. 64). Bisection assumes one crossing: a law that failed below its
margin and passed again would not be seen (the figures show every probe). Every episode of a law at a gain point
uses the same env seed (``seed``), so the noise is the same realisation at every perturbation.

Each step's episodes, for every law, gain point and axis at once, are one sweep through the sweep engine
(:func:`eval.sweep.engine.run_sweep`: lockstep batches, Ray, a process pool or in-process): 1 + ``steps`` sweeps in
all, each in ``OUT/steps/step-NN`` (finished chunks are kept: ``resume`` continues an interrupted run, and the
deterministic bisection asks the same probes again).

Cost (the defaults: 8 laws x 2 gain points, 6 axes, 6 steps, the ``paper`` scenario shortened to 4 s): 7 sweeps,
about 560 episodes of 4000 steps, 98 s on 2 shared CPUs with a process pool (``robustness.json`` records the
episodes and the wall time).

Outputs in ``out``: ``robustness.json`` (schema :data:`SCHEMA`: settings, every probe, every margin),
``margins.md`` (:func:`margins_markdown`: law x gain point x axis, the margin and the first failing value) and
``figures/<axis>.png`` (RMS error against the perturbation, one line per law, one panel per gain point).
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as _dt
import functools
import json
import math
import os
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rfac_gym.io import atomic_write_text, to_jsonable

__all__ = [
    "SCHEMA",
    "ROBUSTNESS_FILE",
    "MARGINS_FILE",
    "AXES",
    "GAIN_POINTS",
    "Axis",
    "Criteria",
    "GainPoint",
    "RobustnessResult",
    "robustness",
    "gain_points",
    "load_robustness",
    "margins_markdown",
    "margins_table",
    "add_arguments",
    "run",
]

#: ``schema`` of ``robustness.json``.
SCHEMA = "rfac-bench-robustness/1"
ROBUSTNESS_FILE = "robustness.json"
MARGINS_FILE = "margins.md"
#: The gain points, in table order.
GAIN_POINTS: tuple[str, ...] = ("tuned", "paper")
#: The default scenario and the episode length it is shortened to [s].
DEFAULT_SCENARIO = "paper"
DEFAULT_DURATION = 4.0
DEFAULT_STEPS = 6
#: Fields of ``ArmParams`` scaled by the inertia axes (every inertial one: M(q) and N(q, qd) scale exactly).
INERTIA_FIELDS: tuple[str, ...] = ("m1", "m2", "I1", "I2", "rotor_inertia1", "rotor_inertia2", "payload")
#: Fields of the nominal model given the relative error of the model-error axis.
MODEL_ERROR_FIELDS: tuple[str, ...] = ("m1", "m2", "I1", "I2", "rotor_inertia1", "rotor_inertia2")
#: Drawn instead of a non-finite error in the figures [mm] (as a diverged tuning trial).
_PENALTY_MM = 1e3


@dataclass(frozen=True)
class Axis:
    """One perturbation axis (see the module docstring).

    Attributes:
        name: the ``--axes`` name; title: the table header; unit: of the values shown.
        decreasing: the perturbation grows as the value falls (the margin is the smallest value tolerated).
        integer: whole values (the delay); else a log-scale search.
        model_only: only for laws that take a nominal model (``model=``).
        what: what it changes.
    """

    name: str
    title: str
    unit: str
    decreasing: bool
    integer: bool
    model_only: bool
    what: str


#: The axes, in table order.
AXES: dict[str, Axis] = {
    a.name: a
    for a in (
        Axis(
            "inertia-down",
            "inertia scale, down",
            "x",
            True,
            False,
            False,
            "true arm's m1, m2, I1, I2, rotor inertias, payload x scale (nominal model unchanged)",
        ),
        Axis(
            "inertia-up",
            "inertia scale, up",
            "x",
            False,
            False,
            False,
            "true arm's m1, m2, I1, I2, rotor inertias, payload x scale (nominal model unchanged)",
        ),
        Axis("velocity-noise", "velocity noise", "rad/s", False, False, False, "env.qd_noise_std"),
        Axis(
            "model-error",
            "model inertia error",
            "%",
            False,
            False,
            True,
            "nominal.relative_error of the six inertial fields (nominal = true x (1 + e))",
        ),
        Axis("action-delay", "input delay", "steps", False, True, False, "env.action_delay"),
        Axis("current-bandwidth", "current-loop bandwidth", "Hz", True, False, False, "env.current_bandwidth"),
    )
}


@dataclass(frozen=True)
class Criteria:
    """When an episode counts as failed (module docstring).

    Attributes:
        chatter_max: largest mean current chatter [A] (``current_chatter_a``), default 1.
        error_factor: largest RMS error as a multiple of the law's own on the unperturbed scenario [-], default 10.
    """

    chatter_max: float = 1.0
    error_factor: float = 10.0

    def __post_init__(self) -> None:
        for name, v in (("chatter_max", self.chatter_max), ("error_factor", self.error_factor)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        if self.error_factor <= 1.0:
            raise ValueError(f"error_factor must be > 1 (a multiple of the nominal error), got {self.error_factor!r}")

    def judge(self, row: Mapping[str, Any], nominal_mm: float | None) -> str:
        """``""`` if the episode ``row`` (a sweep row) passes, else the reason: ``"failed"`` (the episode raised),
        ``"diverged"``, ``"chatter"`` or ``"error"``. ``nominal_mm`` None: the unperturbed episode itself."""
        err = row.get("error")
        if isinstance(err, str) and err:
            return "failed"
        e, c = _num(row.get("ee_rms_mm")), _num(row.get("current_chatter_a"))
        if _num(row.get("diverged")) > 0 or not (math.isfinite(e) and math.isfinite(c)):
            return "diverged"
        if c > self.chatter_max:
            return "chatter"
        if nominal_mm is not None and e > self.error_factor * nominal_mm:
            return "error"
        return ""


@dataclass(frozen=True)
class GainPoint:
    """A law at one gain point: ``gains`` is ``"tuned"`` or ``"paper"``; ``keywords`` its ``policies.make``
    keywords; ``source`` the tuned file (None for the paper's)."""

    law: str
    gains: str
    keywords: Mapping[str, Any]
    source: str | None = None

    @property
    def label(self) -> str:
        return f"{self.law}/{self.gains}"


def _num(v: Any) -> float:
    if v is None or isinstance(v, (bool, str)):
        return math.nan
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def _round(x: float) -> float:
    """6 significant digits (as a sweep's drawn values): stable configuration keys and table values."""
    return float(f"{x:.6g}")


# -- the search ranges ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Range:
    """An axis on one base scenario: the ``nominal`` value (the scenario's), the ``near`` and ``far`` ends of the
    search (for a log axis ``value(x) = (near + off) ((far + off) / (near + off))^x - off``, x in (0, 1]; x = 0 is
    the nominal); an integer axis searches whole values from ``nominal`` to ``far``."""

    axis: Axis
    nominal: float | None
    near: float
    far: float
    offset: float = 0.0

    def value(self, x: float) -> float | None:
        """The perturbation at search coordinate ``x`` (x = 0: the nominal)."""
        if x == 0:
            return self.nominal
        if self.axis.integer:
            return float(int(x))
        n, f, o = self.near + self.offset, self.far + self.offset, self.offset
        return _round(n * (f / n) ** x - o)

    @property
    def top(self) -> float:
        """The coordinate of the far end."""
        return float(self.far) if self.axis.integer else 1.0


def _nominal_arm(base: Any) -> Any:
    """The nominal model as an ``ArmParams`` (the true arm for an oracle ``source = "true"``), or None (a file)."""
    from rfac_gym.model import ArmParams

    model = base.nominal_model()
    if isinstance(model, ArmParams):
        return model
    if model == "true":
        return base.true_arm()
    return None


def _ranges(base: Any, axes: Sequence[str]) -> dict[str, _Range]:
    from .scenarios import env_keywords

    dt = float(base.env_kwargs().get("dt", env_keywords()["dt"]))
    sigma = float(base.env.get("qd_noise_std", 0.0) or 0.0)
    rel = dict(base.nominal.get("relative_error", {}) or {})
    e0 = max([float(rel.get(f, 0.0)) for f in MODEL_ERROR_FIELDS] + [0.0])
    out = {}
    for name in axes:
        a = AXES[name]
        if name == "inertia-down":
            out[name] = _Range(a, 1.0, 1.0, 0.125)
        elif name == "inertia-up":
            out[name] = _Range(a, 1.0, 1.0, 8.0)
        elif name == "velocity-noise":
            near = sigma if sigma > 0 else 1e-3
            out[name] = _Range(a, sigma, near, max(1.0, 10.0 * near))
        elif name == "model-error":
            out[name] = _Range(a, e0, e0, max(7.0, 2.0 * (1.0 + e0) - 1.0), offset=1.0)
        elif name == "action-delay":
            out[name] = _Range(a, 0.0, 0.0, 64.0)
        else:  # current-bandwidth: off at the nominal, then from the sampling rate down three decades
            out[name] = _Range(a, None, _round(1.0 / dt), _round(1e-3 / dt))
    return out


def _overrides(rng: _Range, value: Any, base: Any) -> dict[str, Any]:
    """The scenario overrides of one probe (dotted keys, as a sweep configuration's)."""
    name = rng.axis.name
    if name in ("inertia-down", "inertia-up"):
        true = base.true_arm().to_dict()
        out: dict[str, Any] = {f"env.arm.{f}": value * true[f] for f in INERTIA_FIELDS if true[f] != 0.0}
        nominal = _nominal_arm(base)
        if nominal is not None:  # the designer's model stays what it was: the change is unmodelled
            out["nominal.source"] = "arm"
            out["nominal.relative_error"] = {}
            out["nominal.arm"] = nominal.to_dict()
        return out
    if name == "velocity-noise":
        return {"env.qd_noise_std": value}
    if name == "model-error":
        return {f"nominal.relative_error.{f}": value for f in MODEL_ERROR_FIELDS}
    if name == "action-delay":
        return {"env.action_delay": int(value)}
    return {"env.current_bandwidth": value}


def _applies(axis: Axis, law: str, base: Any) -> str:
    """``""`` if ``axis`` applies to ``law`` on ``base``, else why not."""
    if not axis.model_only:
        return ""
    from .harness import takes_model

    if not takes_model(law):
        return f"{law} takes no model"
    if base.nominal.get("source", "arm") != "arm":
        return "the scenario's nominal model is not an arm with relative errors (source = 'arm')"
    return ""


# -- gain points ------------------------------------------------------------------------------------------------
def gain_points(
    laws: Sequence[str], tuned: str | os.PathLike[str] | None, which: Sequence[str] = GAIN_POINTS
) -> tuple[list[GainPoint], dict[str, str]]:
    """Every law's gain points: ``tuned`` (its ``tuned-<law>.toml`` in ``tuned``) and ``paper`` (its defaults).

    Returns:
        the points (law order, tuned before paper) and ``{"law/gains": why it is missing}``.

    Raises:
        ValueError: a tuned file that does not load or holds another law.
    """
    from .policy_files import load_tuned
    from .tuning import law_file_name, paper_gains

    points: list[GainPoint] = []
    skipped: dict[str, str] = {}
    for law in laws:
        for g in which:
            if g == "paper":
                points.append(GainPoint(law, "paper", paper_gains(law)))
                continue
            if tuned is None:
                skipped[f"{law}/tuned"] = "no --tuned folder given"
                continue
            path = Path(tuned) / f"tuned-{law_file_name(law)}.toml"
            if not path.is_file():
                skipped[f"{law}/tuned"] = f"no {path.name} in {str(tuned)!r}"
                continue
            name, kw = load_tuned(path)
            if name != law:
                raise ValueError(f"tuned policy file {str(path)!r} holds a tuned {name!r}, not {law!r}")
            points.append(GainPoint(law, "tuned", kw, str(path)))
    return points, skipped


# -- the sweep of one step --------------------------------------------------------------------------------------
@functools.cache
def _probe_spec_class() -> type[Any]:
    from .sweep.spec import SweepSpec

    @dataclass(frozen=True)
    class ProbeSweep(SweepSpec):
        """A sweep of explicit configurations: the probes of one bisection step (a probe's scenario values belong
        to its law and axis, so they are no grid over the policies)."""

        probes: tuple[Any, ...] = ()

        def configs(self) -> list[Any]:
            return list(self.probes)

        def to_dict(self) -> dict[str, Any]:
            out = super().to_dict()
            out["configurations"] = [c.to_dict() for c in self.probes]
            return out

    return ProbeSweep


@dataclass
class _Search:
    """The bracket of one (gain point, axis): ``lo`` the coordinate of the last pass, ``hi`` of the first fail."""

    point: GainPoint
    rng: _Range
    status: str = "open"  # open, bracketed, not reached, nominal failed, n/a
    why: str = ""
    lo: float = 0.0
    hi: float | None = None
    hi_reason: str = ""
    probes: list[dict[str, Any]] = field(default_factory=list)
    steps: int = 0

    def next_x(self) -> float | None:
        if self.status != "open":
            return None
        if self.hi is None:
            return self.rng.top
        if self.rng.axis.integer:
            mid = float((int(self.lo) + int(self.hi)) // 2)
            return None if mid in (self.lo, self.hi) else mid
        return (self.lo + self.hi) / 2.0


@dataclass
class RobustnessResult:
    """The margins: ``data`` is the content of ``robustness.json``; ``path`` the output folder."""

    data: dict[str, Any]
    path: Path | None = None

    def markdown(self) -> str:
        """The margins table (:func:`margins_table`)."""
        return margins_table(self.data)

    def plot(self, folder: str | os.PathLike[str]) -> list[Path]:
        """One figure per axis (``<axis>.png`` in ``folder``); returns the files written."""
        return plot_margins(self.data, folder)


def _check_int(name: str, v: Any, lo: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
    return int(v)


def prepare_scenario(scenario: Any = DEFAULT_SCENARIO, duration: float | None = DEFAULT_DURATION) -> Any:
    """The base scenario: ``scenario`` (a name, file, dict or Scenario) with ``env.duration = duration`` [s]
    (None: its own). Raises ``ValueError`` naming a bad scenario or duration."""
    from .scenarios import Scenario, load_scenario

    scen = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    if duration is not None:
        if isinstance(duration, bool) or not isinstance(duration, (int, float)) or not (0 < duration < math.inf):
            raise ValueError(f"duration must be a positive number of seconds, got {duration!r}")
        try:
            scen = scen.with_overrides({"env.duration": float(duration)})
        except ValueError as exc:
            raise ValueError(f"--duration {duration!r}: {exc}") from None
    if not scen.transient < scen.duration:
        raise ValueError(
            f"scenario {scen.name!r}: its transient ({scen.transient:g} s) is not shorter than the episode "
            f"({scen.duration:g} s), so no error would be scored; give a longer --duration"
        )
    return scen


def _engine_session(engine: str | None, jobs: int | None) -> Any:
    """One embedded Ray for every step (as ``rfac-bench tune``), when Ray is the engine; nothing otherwise."""
    from .sweep.engine import ray_session

    return ray_session(engine, jobs)


def robustness(
    tuned: str | os.PathLike[str] | None,
    out: str | os.PathLike[str] = "rfac-bench-runs/robustness",
    *,
    laws: Sequence[str] | None = None,
    scenario: Any = DEFAULT_SCENARIO,
    duration: float | None = DEFAULT_DURATION,
    axes: Sequence[str] | None = None,
    gains: Sequence[str] = GAIN_POINTS,
    steps: int = DEFAULT_STEPS,
    seed: int = 0,
    criteria: Criteria | None = None,
    jobs: int | None = None,
    engine: str | None = None,
    resume: bool = False,
    progress: bool = False,
    plots: bool = True,
) -> RobustnessResult:
    """Every law's margins along every axis at its tuned and paper gains (module docstring).

    Args:
        tuned: a folder of ``tuned-<law>.toml`` (``rfac-bench tune --out``), or None (paper gains only).
        out: the output folder (one holding a robustness run is refused unless ``resume``).
        laws: default every law with a search space (:func:`eval.tuning.tunable_laws`).
        scenario: the base scenario (a name, file, dict or Scenario; default ``paper``); duration: its episode
            length [s] (default 4; None keeps the scenario's).
        axes: names of :data:`AXES` (default all); gains: which gain points (``tuned``, ``paper``).
        steps: bisection midpoints per axis after the far end (>= 1); seed: the env seed of every episode.
        criteria: the failure limits (default :class:`Criteria`).
        jobs, engine, resume, progress: as :func:`eval.sweep.engine.run_sweep`; plots: draw the figures.

    Raises:
        ValueError: a bad law, axis, gain point, tuned file, scenario, number or output folder (before any
            episode runs).
        RuntimeError: a step's sweep left episodes without a result (a failed chunk): rerun with ``resume``.
        KeyboardInterrupt: after the finished chunks are saved (continue with ``resume``).
    """
    from .sweep.engine import ENGINES
    from .tuning import check_laws, require_sweep_extra, tunable_laws

    require_sweep_extra("pandas", "pyarrow")
    t0 = time.perf_counter()
    crit = criteria or Criteria()
    names = list(laws) if laws is not None else tunable_laws()
    check_laws(names)
    axis_names = list(axes) if axes is not None else list(AXES)
    _check_names("axis", axis_names, list(AXES))
    _check_names("gain point", list(gains), list(GAIN_POINTS))
    steps = _check_int("steps", steps, 1)
    seed = _check_int("seed", seed, 0)
    if jobs is not None:
        _check_int("jobs", jobs, 1)
        if jobs > (os.cpu_count() or 1):
            raise ValueError(f"--jobs {jobs} is more than this machine's {os.cpu_count() or 1} CPUs")
    if engine is not None and engine not in ENGINES:
        raise ValueError(f"--engine {engine!r} is not an engine; valid engines: {', '.join(ENGINES)}")
    if tuned is not None and not Path(tuned).is_dir():
        raise ValueError(f"--tuned {str(tuned)!r} is not a folder (give the --out of rfac-bench tune)")
    base = prepare_scenario(scenario, duration)
    points, skipped = gain_points(names, tuned, [g for g in GAIN_POINTS if g in gains])
    if tuned is not None and "tuned" in gains and not any(p.gains == "tuned" for p in points):
        from .tuning import law_file_name

        raise ValueError(
            f"--tuned {str(tuned)!r} holds no tuned file of these laws (expected e.g. "
            f"tuned-{law_file_name(names[0])}.toml, written by rfac-bench tune --out)"
        )
    if not points:
        raise ValueError("no gain point to measure: give --tuned DIR or include the paper gains")
    _check_points(points, base)
    ranges = _ranges(base, axis_names)
    searches: list[_Search] = []
    for p in points:
        for name in axis_names:
            why = _applies(AXES[name], p.law, base)
            searches.append(_Search(p, ranges[name], status="n/a" if why else "open", why=why))
    config = {
        "schema": SCHEMA,
        "scenario_digest": base.digest(),
        "points": {p.label: dict(p.keywords) for p in points},
        "axes": axis_names,
        "steps": steps,
        "seed": seed,
        "chatter_max": crit.chatter_max,
        "error_factor": crit.error_factor,
    }
    from .runs import LOCK_FILE, RUN_FILE, claim_output_dir, config_digest, folder_kind, lock_output_dir

    existed = Path(out).is_dir()
    fresh = not existed or folder_kind(out) == (None, None)
    folder = claim_output_dir(
        out, "robustness", resume=resume, digest=config_digest(config), config=config, argv=sys.argv
    )
    started = _dt.datetime.now().isoformat(timespec="seconds")
    nominal: dict[str, dict[str, Any]] = {}
    episodes, episode_s = 0, 0.0
    session = contextlib.ExitStack()
    session.enter_context(lock_output_dir(folder))  # one writer at a time (another process: refused at once)
    try:
        session.enter_context(_engine_session(engine, jobs))
    except Exception as exc:  # nothing ran: leave the folder as it was, so the corrected command needs no --resume
        session.close()
        if fresh:
            for name in (RUN_FILE, LOCK_FILE):
                with contextlib.suppress(OSError):
                    (folder / name).unlink()
            if not existed:
                with contextlib.suppress(OSError):
                    folder.rmdir()
        raise ValueError(
            f"the engine {engine or 'ray'} could not start ({type(exc).__name__}: {exc}); try --engine process"
        ) from None
    with session:
        for step in range(steps + 1):
            # step 0: the unperturbed episode of every point and the far end of every axis; then one midpoint each
            probes: list[tuple[_Search | None, GainPoint, float, Any, dict[str, Any]]] = []
            if step == 0:
                probes += [(None, p, 0.0, None, {}) for p in points]
            for s in searches:
                x = s.next_x()
                if x is not None:
                    value = s.rng.value(x)
                    probes.append((s, s.point, x, value, _overrides(s.rng, value, base)))
            if not probes:
                break
            rows, n_run, wall = _run_step(step, probes, base, seed, folder, jobs, engine, resume, progress)
            episodes += n_run
            episode_s += wall
            for search, p, x, value, over in probes:
                row = rows[_key(base, p, over, seed)]
                if search is None:
                    nominal[p.label] = _probe_record(row, None, 0.0, crit.judge(row, None))
                    continue
                nom = nominal[p.label]
                reason = crit.judge(row, nom["ee_rms_mm"]) if not nom["reason"] else crit.judge(row, None)
                search.probes.append(_probe_record(row, value, x, reason))
                if nom["reason"]:  # no margin without a working nominal (the far end is kept for the figure)
                    search.status, search.why = "nominal failed", f"fails on the unperturbed scenario ({nom['reason']})"
                    continue
                if reason:
                    search.hi, search.hi_reason = x, reason
                else:
                    search.lo = x
                if step == 0:
                    search.status = "open" if reason else "not reached"  # passing the far end: at least the range
                    continue
                search.steps += 1
                if search.steps >= steps or search.next_x() is None:
                    search.status = "bracketed"
    data = {
        "schema": SCHEMA,
        "scenario": base.resolved(),
        "scenario_name": base.name,
        "scenario_digest": base.digest(),
        "duration_s": base.duration,
        "transient_s": base.transient,
        "dt_s": float(base.env_kwargs().get("dt", 0.001)),
        "seed": seed,
        "steps": steps,
        "criteria": {"chatter_max": crit.chatter_max, "error_factor": crit.error_factor},
        "tuned": None if tuned is None else str(tuned),
        "laws": names,
        "axes": {
            n: {
                "title": AXES[n].title,
                "unit": AXES[n].unit,
                "decreasing": AXES[n].decreasing,
                "integer": AXES[n].integer,
                "model_only": AXES[n].model_only,
                "what": AXES[n].what,
                "nominal": ranges[n].nominal,
                "near": ranges[n].near,
                "far": ranges[n].far,
            }
            for n in axis_names
        },
        "points": [
            {
                "law": p.law,
                "gains": p.gains,
                "keywords": dict(p.keywords),
                "source": p.source,
                "nominal": nominal[p.label],
            }
            for p in points
        ],
        "skipped": skipped,
        "margins": [_margin_record(s) for s in searches],
        "episodes": sum(len(s.probes) for s in searches) + len(points),
        "episodes_run": episodes,
        "sweeps_wall_s": episode_s,
        "started": started,
        "wall_s": time.perf_counter() - t0,
        "engine": engine,
        "jobs": jobs,
    }
    result = RobustnessResult(to_jsonable(data), folder)
    atomic_write_text(folder / ROBUSTNESS_FILE, json.dumps(result.data, indent=1, allow_nan=False) + "\n")
    atomic_write_text(folder / MARGINS_FILE, result.markdown())
    if plots:
        result.plot(folder / "figures")
    return result


def _check_names(what: str, given: Sequence[str], valid: Sequence[str]) -> None:
    import difflib

    for name in given:
        if name not in valid:
            close = difflib.get_close_matches(str(name), list(valid), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ValueError(f"unknown {what} {name!r}{hint}; valid: {', '.join(valid)}")
    if len(set(given)) != len(given):
        raise ValueError(f"a {what} is given twice: {list(given)}")
    if not given:
        raise ValueError(f"give at least one {what}; valid: {', '.join(valid)}")


def _keywords(p: GainPoint) -> dict[str, Any]:
    from .tuning import _quiet

    return {**dict(p.keywords), **_quiet(p.law)}  # the searches visit unstable points on purpose


def _check_points(points: Sequence[GainPoint], base: Any) -> None:
    """Build every gain point once on the base scenario's env (a bad tuned keyword fails now, all listed)."""
    import warnings

    from .harness import check_policy_specs
    from .policy_spec import PolicySpec

    env = base.make_env()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            problems = []
            for p in points:
                try:
                    check_policy_specs([PolicySpec(p.law, dict(_keywords(p))).text], base, env=env)
                except ValueError as exc:
                    problems.append(f"{p.label}{f' ({p.source})' if p.source else ''}: {exc}")
    finally:
        env.close()
    if problems:
        raise ValueError("\n  ".join([f"{len(problems)} gain point(s) do not build:", *problems]))


def _key(base: Any, p: GainPoint, overrides: Mapping[str, Any], seed: int) -> str:
    from .sweep.spec import config_key

    return config_key(base.digest(), p.law, _keywords(p), overrides, seed)


def _run_step(
    step: int,
    probes: Sequence[tuple[_Search | None, GainPoint, float, Any, dict[str, Any]]],
    base: Any,
    seed: int,
    folder: Path,
    jobs: int | None,
    engine: str | None,
    resume: bool,
    progress: bool,
) -> tuple[dict[str, dict[str, Any]], int, float]:
    """Run one step's probes as one sweep in ``folder/steps/step-NN``; rows by configuration key, the number of
    episodes run now (not found done by ``resume``) and the sweep's wall time [s]."""
    import warnings

    from .sweep.engine import run_sweep
    from .sweep.spec import SweepConfig

    configs: dict[str, Any] = {}
    for s, p, _, value, over in probes:
        key = _key(base, p, over, seed)
        if key in configs:  # two gain points with the same keywords share their episodes
            continue
        cols = {
            "policy": p.law,
            "gains": p.gains,
            "axis": "nominal" if s is None else s.rng.axis.name,
            "value": None if value is None else float(value),
            "seed": seed,
        }
        configs[key] = SweepConfig(p.law, _keywords(p), dict(over), seed, cols, key)
    what = "the unperturbed scenario and the far end of every axis" if step == 0 else f"bisection step {step}"
    spec = _probe_spec_class()(
        name=f"robustness-{step:02d}",
        description=f"rfac-bench robustness: {what}",
        scenario=base.name,
        seeds=(seed,),
        origin="<rfac-bench robustness>",
        _base=base,
        probes=tuple(configs.values()),
    )
    sub = folder / "steps" / f"step-{step:02d}"
    if progress:
        print(f"rfac-bench robustness: {what}: {len(configs)} episodes", file=sys.stderr, flush=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = run_sweep(spec, sub, jobs=jobs, engine=engine, resume=resume and sub.exists(), progress=progress)
    if res.missing:
        raise RuntimeError(
            f"{len(res.missing)} episode(s) of {sub} have no result (a chunk failed: "
            f"{res.info.get('failed_chunks')}); rerun the same command with --resume"
        )
    rows = {str(r["key"]): r for r in res.table.to_dict("records")}
    return rows, int(res.info.get("counts", {}).get("computed", 0)), float(res.info.get("wall_s", 0.0))


def _probe_record(row: Mapping[str, Any], value: Any, x: float, reason: str) -> dict[str, Any]:
    err = row.get("error")
    return {
        "value": value,
        "x": x,
        "ee_rms_mm": _num(row.get("ee_rms_mm")),
        "ee_max_mm": _num(row.get("ee_max_mm")),
        "current_chatter_a": _num(row.get("current_chatter_a")),
        "saturation_fraction": _num(row.get("saturation_fraction")),
        "diverged": _num(row.get("diverged")) > 0,
        "failed": isinstance(err, str) and bool(err),
        "reason": reason,
    }


def _margin_record(s: _Search) -> dict[str, Any]:
    margin: Any = None
    if s.status in ("bracketed", "not reached"):
        margin = s.rng.value(s.lo)
    return {
        "law": s.point.law,
        "gains": s.point.gains,
        "axis": s.rng.axis.name,
        "status": s.status,
        "why": s.why,
        "margin": margin,
        "fails_at": None if s.hi is None or s.status not in ("bracketed",) else s.rng.value(s.hi),
        "reason": s.hi_reason if s.status == "bracketed" else "",
        "probes": sorted(s.probes, key=lambda r: r["x"]),
    }


# -- tables and figures -----------------------------------------------------------------------------------------
def load_robustness(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The content of a ``robustness.json`` (a robustness folder or the file itself).

    Raises:
        ValueError: the path holds no robustness run.
    """
    p = Path(path)
    file = p / ROBUSTNESS_FILE if p.is_dir() else p
    try:
        data = json.loads(file.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ValueError(f"{str(file)!r} is not a robustness run's {ROBUSTNESS_FILE}: {exc}") from None
    if not isinstance(data, dict) or data.get("schema") != SCHEMA:
        raise ValueError(f"{str(file)!r} is not a robustness run's {ROBUSTNESS_FILE} (schema {SCHEMA!r})")
    return data


def _fmt(axis: Mapping[str, Any], name: str, v: Any) -> str:
    """A perturbation value as the table shows it (the unit is in the header)."""
    if v is None:
        return "off" if name == "current-bandwidth" else "n/a"
    v = float(v)
    if name == "model-error":
        return f"{100 * v:+.3g}"
    if axis.get("integer"):
        return str(int(v))
    return f"{v:.3g}"


def _header(name: str, axis: Mapping[str, Any], dt: float) -> str:
    unit = axis.get("unit", "")
    if name == "action-delay":
        unit = f"steps of {1e3 * dt:g} ms"
    side = "smallest" if axis.get("decreasing") else "largest"
    return f"{axis.get('title', name)} [{unit}] ({side} tolerated)"


def margins_table(data: Mapping[str, Any]) -> str:
    """The margins of a robustness run (the content of its ``robustness.json``) as Markdown: one row per law and
    gain point, one column per axis; each cell the margin (the last value that passed) and the first value that
    failed with the reason, ``>= END`` if the law passed the whole range, ``n/a`` where the axis does not apply."""
    axes: Mapping[str, Any] = data.get("axes", {})
    crit = data.get("criteria", {})
    dt = float(data.get("dt_s", 0.001))
    by = {(m["law"], m["gains"], m["axis"]): m for m in data.get("margins", [])}
    lines = [
        f"Scenario `{data.get('scenario_name')}` ({_num(data.get('duration_s')):g} s episodes, error after "
        f"{_num(data.get('transient_s')):.3g} s, env seed {data.get('seed')}), one axis perturbed at a time. "
        f"Failure: divergence, mean current chatter above {crit.get('chatter_max')} A, or RMS error above "
        f"{crit.get('error_factor')}x the law's own on the unperturbed scenario. Each cell: the margin (the last "
        f"value that passed; bisection, {data.get('steps')} steps after the far end) and, in brackets, the first "
        f"value that failed and why; `>= X`: passed up to the end of the range X.",
        "",
        "| law | gains | nominal RMS error [mm] | chatter [A] | "
        + " | ".join(_header(n, a, dt) for n, a in axes.items())
        + " |",
        "|---|---|---:|---:|" + "---:|" * len(axes),
    ]
    for pt in data.get("points", []):
        law, gains, nom = pt["law"], pt["gains"], pt.get("nominal", {})
        cells = [f"`{law}`", gains, f"{_num(nom.get('ee_rms_mm')):.3g}", f"{_num(nom.get('current_chatter_a')):.3g}"]
        if nom.get("reason"):
            cells[2] += f" (fails: {nom['reason']})"
        for name, axis in axes.items():
            m = by.get((law, gains, name))
            if m is None or m["status"] == "n/a":
                cells.append("n/a")
            elif m["status"] == "nominal failed":
                cells.append("-")
            elif m["status"] == "not reached":
                cells.append(f">= {_fmt(axis, name, m['margin'])}")
            elif m["status"] == "bracketed":
                cells.append(f"{_fmt(axis, name, m['margin'])} ({_fmt(axis, name, m['fails_at'])}: {m['reason']})")
            else:
                cells.append(f"incomplete ({m['status']})")
        lines.append("| " + " | ".join(cells) + " |")
    skipped = data.get("skipped") or {}
    if skipped:
        lines += ["", "Not measured: " + "; ".join(f"`{k}` ({v})" for k, v in skipped.items()) + "."]
    return "\n".join(lines) + "\n"


def margins_markdown(path: str | os.PathLike[str]) -> str:
    """The margins table (:func:`margins_table`) of the robustness run in ``path`` (its folder, the ``--out`` of
    ``rfac-bench robustness``, or its ``robustness.json``), for pages and reports that embed it.

    Raises:
        ValueError: the path holds no robustness run.
    """
    return margins_table(load_robustness(path))


def plot_margins(data: Mapping[str, Any], folder: str | os.PathLike[str]) -> list[Path]:
    """One figure per axis, ``<axis>.png`` in ``folder``: the RMS error [mm] of every probe against the
    perturbation, one line per law, one panel per gain point; failing probes as crosses (diverged ones at
    1e3 mm), the unperturbed episode included where the axis can draw it."""
    from matplotlib.ticker import NullFormatter

    from .plots import _color, _figure, _save

    out = Path(folder)
    paths: list[Path] = []
    laws = list(dict.fromkeys(p["law"] for p in data.get("points", [])))
    gains = [g for g in GAIN_POINTS if any(p["gains"] == g for p in data.get("points", []))]
    nominal = {(p["law"], p["gains"]): p.get("nominal", {}) for p in data.get("points", [])}
    dt = float(data.get("dt_s", 0.001))
    for name, axis in data.get("axes", {}).items():
        ms = [m for m in data.get("margins", []) if m["axis"] == name and m["status"] != "n/a"]
        if not ms:
            continue
        width = 5.4 * len(gains)
        fig = _figure((width, 4.0), left=0.7 / width, right=0.98, bottom=0.13, top=0.85, wspace=0.22)
        log_x = not axis.get("integer")
        for j, g in enumerate(gains):
            ax = fig.add_subplot(1, len(gains), j + 1)
            for i, law in enumerate(laws):
                m = next((m for m in ms if m["law"] == law and m["gains"] == g), None)
                if m is None:
                    continue
                # a law that fails unperturbed has no curve: its unperturbed point only
                pts = (
                    []
                    if m["status"] == "nominal failed"
                    else [(r["value"], r["ee_rms_mm"], r["reason"]) for r in m["probes"]]
                )
                nom = nominal.get((law, g), {})
                if axis.get("nominal") is not None and (not log_x or float(axis["nominal"]) > 0):
                    pts.append((axis["nominal"], nom.get("ee_rms_mm"), nom.get("reason", "")))
                pts = [p for p in pts if p[0] is not None and (not log_x or float(p[0]) > 0)]
                if not pts:
                    continue
                pts.sort(key=lambda p: float(p[0]))
                xs = [float(p[0]) * (100.0 if name == "model-error" else 1.0) for p in pts]
                ys = [_PENALTY_MM if not math.isfinite(_num(p[1])) else _num(p[1]) for p in pts]
                ax.plot(xs, ys, "-", color=_color(i), lw=1.2, label=law)
                ok = [k for k, p in enumerate(pts) if not p[2]]
                bad = [k for k, p in enumerate(pts) if p[2]]
                ax.plot([xs[k] for k in ok], [ys[k] for k in ok], "o", color=_color(i), ms=3.5)
                ax.plot([xs[k] for k in bad], [ys[k] for k in bad], "x", color=_color(i), ms=6, mew=1.5)
            if axis.get("integer"):
                ax.set_xscale("symlog", linthresh=1.0)  # 0, 1, 2, 4 ... 64 steps
                ticks = [0.0] + [2.0**k for k in range(0, 16) if 2.0**k <= float(axis["far"])]
                ax.set_xticks(ticks, [f"{t:g}" for t in ticks])
                ax.xaxis.set_minor_formatter(NullFormatter())
            elif log_x and name != "model-error":
                ax.set_xscale("log")
                ax.xaxis.set_minor_formatter(NullFormatter())
                if name.startswith("inertia"):
                    lo, hi = sorted((float(axis["near"]), float(axis["far"])))
                    ticks = [t for t in (2.0**k for k in range(-6, 7)) if lo <= t <= hi]
                    ax.set_xticks(ticks, [f"{t:g}" for t in ticks])
            ax.set_yscale("log")
            if axis.get("decreasing"):
                ax.invert_xaxis()  # to the right: more perturbation
            ax.set_xlabel(_header(name, axis, dt).rsplit(" (", 1)[0])
            ax.set_ylabel("RMS error after the transient [mm]")
            ax.set_title(f"{g} gains", fontsize=10)
            ax.grid(True, which="both", alpha=0.25)
            if j == 0:
                ax.legend(fontsize=7, ncol=2)
        fig.suptitle(f"{axis.get('title', name)}: error against the perturbation (x: failed)", fontsize=11)
        path = out / f"{name}.png"
        paths.append(Path(_save(fig, path, 110)))
    return paths


# -- the command line -------------------------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``rfac-bench robustness``."""
    p.description = (
        "Each law's robustness margins at its tuned (--tuned: the --out of rfac-bench tune) and paper gains: the "
        "largest perturbation it tolerates before it diverges, chatters above --chatter-max or its error exceeds "
        "--error-factor times its own unperturbed error, found by bisection along each axis (inertia scale down "
        "and up, velocity noise, nominal-model error, input delay, current-loop bandwidth). Every bisection step "
        "runs as one sweep. Writes margins.md, robustness.json and figures/<axis>.png into --out."
    )
    p.add_argument(
        "--tuned", default=None, metavar="DIR", help="folder of tuned-<law>.toml files (default: paper gains only)"
    )
    p.add_argument(
        "--laws", nargs="+", default=None, metavar="LAW", help="laws (default: every law with a search space)"
    )
    p.add_argument(
        "--scenario",
        default=DEFAULT_SCENARIO,
        metavar="NAME|FILE",
        help=f"base scenario: a shipped name or a file (default: {DEFAULT_SCENARIO})",
    )
    p.add_argument(
        "--duration",
        type=float,
        default=DEFAULT_DURATION,
        metavar="S",
        help=f"episode length [s] replacing the scenario's (default: {DEFAULT_DURATION:g}; 0 keeps the scenario's)",
    )
    p.add_argument("--axes", nargs="+", default=None, metavar="AXIS", help=f"axes (default all: {', '.join(AXES)})")
    p.add_argument(
        "--gains", nargs="+", default=list(GAIN_POINTS), metavar="G", help="gain points: tuned, paper (default both)"
    )
    p.add_argument(
        "--steps", type=int, default=DEFAULT_STEPS, help=f"bisection steps per axis (default: {DEFAULT_STEPS})"
    )
    p.add_argument("--seed", type=int, default=0, help="env seed of every episode (default: 0)")
    d = Criteria()
    p.add_argument(
        "--chatter-max", type=float, default=d.chatter_max, metavar="A", help="failing mean current chatter [A] (1)"
    )
    p.add_argument(
        "--error-factor",
        type=float,
        default=d.error_factor,
        metavar="F",
        help="failing RMS error as a multiple of the law's unperturbed one (10)",
    )
    p.add_argument("--out", default="rfac-bench-runs/robustness", metavar="DIR", help="output folder")
    p.add_argument(
        "--engine",
        choices=("ray", "process", "serial"),
        default=None,
        help="ray (default when installed), process or serial",
    )
    p.add_argument("--jobs", type=int, default=None, metavar="N", help="CPUs of the engine (default: all)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run in --out (the same settings)")
    p.add_argument("--no-plots", action="store_true", help="no figures")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def _split(values: Sequence[str] | None) -> list[str] | None:
    if values is None:
        return None
    return [x.strip() for v in values for x in v.split(",") if x.strip()]


def run(args: argparse.Namespace) -> int:
    """``rfac-bench robustness``: run, print the table; 0 on success, 130 when interrupted (bad usage raises
    ``ValueError``, which ``rfac-bench`` turns into exit code 2)."""
    laws = _split(args.laws)
    if laws == ["all"]:
        laws = None
    if not math.isfinite(args.duration) or args.duration < 0:
        raise ValueError(f"--duration must be a number of seconds > 0 (or 0: the scenario's), got {args.duration!r}")
    try:
        crit = Criteria(args.chatter_max, args.error_factor)
    except ValueError as exc:
        raise ValueError(f"--{str(exc).replace('_', '-')}") from None
    res = robustness(
        args.tuned,
        args.out,
        laws=laws,
        scenario=args.scenario,
        duration=args.duration or None,
        axes=_split(args.axes),
        gains=_split(args.gains) or [],
        steps=args.steps,
        seed=args.seed,
        criteria=crit,
        jobs=args.jobs,
        engine=args.engine,
        resume=args.resume,
        progress=not args.no_progress,
        plots=not args.no_plots,
    )
    print(res.markdown())
    d, folder = res.data, Path(args.out)
    print(
        f"rfac-bench robustness: {d['episodes']} episodes ({d['episodes_run']} run now) in {d['wall_s']:.0f} s; wrote "
        f"{folder / MARGINS_FILE}, {folder / ROBUSTNESS_FILE}"
        + ("" if args.no_plots else f", {folder / 'figures'}/<axis>.png")
    )
    return 0

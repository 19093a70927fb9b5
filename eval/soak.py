"""Soak test: every controller on every shipped scenario for a long episode, judged window by window.

``soak()`` (and ``rfac-bench soak``) runs each policy on each scenario for ``duration`` simulated seconds (default 60,
six times the paper's episode) through the harness (:func:`eval.evaluation.evaluate`, ``jobs`` processes) and cuts
every episode into windows of ``window`` seconds (default 10). Per window it reports:

* ``ee_rms_mm``: RMS Cartesian end-effector error [mm];
* ``tau_peak``: peak ``|tau_cmd|`` per joint, the torque the controller *commanded* before saturation [N m], and
  ``tau_ratio``, the same as a multiple of the joint's torque limit ``tau_max``;
* ``model_peak`` / ``model_ratio``: peak ``|model_term|`` per joint (the law's estimated model term: ``Y p_hat``,
  ``W^T Z``, ``phi_hat``, ``h_hat``, ...; NaN for laws without one, such as ``pd``) [N m] and as a multiple of
  ``tau_max``;
* ``saturated``: fraction of steps with a saturated motor;
* ``nonfinite``: number of non-finite values of the command, the action, the error, the joint state and (for laws
  that have one) the model term.

Criteria (:class:`SoakCriteria`; every threshold is a keyword and a command-line option)
----------------------------------------------------------------------------------------
A case (policy x scenario) **passes** when it is finite, bounded and its error does not grow:

``finite``
    no non-finite value in any window, the episode ran to its end (the env did not cut it short as diverged) and
    no exception was raised.
``bounded``
    in every window ``tau_ratio <= torque_bound`` (default 1000) and ``model_ratio <= model_bound`` (default 100),
    and the peak command does not grow: the mean over the later half of the windows after the first of the
    per-window peak ratio is at most ``1 + torque_growth_tol`` (default 25 %) times the mean over the earlier
    half. The bounds are runaway detectors, not statements that a command is reasonable: a *static* law commands
    its gain times the error, and on the ``fast`` scenario (a reference the motors cannot follow) the static
    feedback of the paper's Slotine-Li gains (position gain ``K_D Lambda`` = 2000 N m/rad times joint errors of
    1.5 rad) reaches 380 times the limit, PD's 29 times; the windup this detects gave 2700 times (command) and
    2600 times (model term). Peaks are extremes, noisy under sensor noise (their window-to-window spread reaches
    16 % on ``paper-noisy``), hence the larger growth tolerance for them.
``error does not grow``
    (a) *trend*: the mean RMS error over the later half of the windows after the first is at most
    ``1 + growth_tol`` (default 10 %) times the mean over the earlier half, plus ``abs_tol_mm`` (default 0.01 mm);
    (b) *recovery*: the last window's RMS error is at most ``1 + growth_tol`` times the first window's (the one
    with the starting transient), plus ``abs_tol_mm``. The first window is excluded from (a) because it holds the
    transient from rest; halves rather than consecutive windows because a 10 s window is not a whole number of
    periods and sensor noise moves single windows by up to 18 % (``tdc`` on ``paper-noisy``) without any trend.
    (a) needs at least two windows after the first.

:func:`soak` also builds every controller once per scenario and records what its construction-time stability check
found (``stability_problems``, :class:`policies.base.StabilityWarning`): a setting that is predictably unstable is
reported even where its episode happens to pass.

Output: a :class:`SoakResult` (``passed``, ``format_table()``, ``to_markdown()``, ``to_dict()``) and, with ``out``,
``out/soak.json`` (schema :data:`SCHEMA`, read by ``rfac-bench report`` as a ``soak`` run) and ``out/soak.md``.
``rfac-bench soak`` exits 0 if every case passes, 1 if any fails (or an episode raised), 2 on bad usage and 130 when
interrupted.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import os
import sys
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rfac_gym.io import atomic_write_text, to_jsonable

from .runs import DEFAULT_RUNS_DIR
from .tables import ReportError, Run

__all__ = [
    "SCHEMA",
    "SOAK_FILE",
    "DEFAULT_DURATION",
    "DEFAULT_WINDOW",
    "SoakCriteria",
    "WindowStats",
    "SoakCase",
    "SoakResult",
    "window_stats",
    "judge",
    "soak",
    "default_policies",
    "add_arguments",
    "run",
]

#: ``schema`` of ``soak.json``.
SCHEMA = "rfac-bench-soak/1"
#: The results file a soak folder holds.
SOAK_FILE = "soak.json"
#: Default simulated length of every episode [s] and of the windows [s].
DEFAULT_DURATION = 60.0
DEFAULT_WINDOW = 10.0


@dataclass(frozen=True)
class SoakCriteria:
    """The thresholds of the verdict (see the module docstring).

    Attributes:
        torque_bound: largest allowed peak ``|tau_cmd| / tau_max`` in any window [-].
        model_bound: largest allowed peak ``|model_term| / tau_max`` in any window [-].
        growth_tol: allowed relative growth of the RMS error (trend and recovery checks) [-].
        abs_tol_mm: allowed absolute growth of the RMS error on top of ``growth_tol`` [mm].
        torque_growth_tol: allowed relative growth of the per-window peak command ratio [-].
    """

    torque_bound: float = 1000.0
    model_bound: float = 100.0
    growth_tol: float = 0.10
    abs_tol_mm: float = 0.01
    torque_growth_tol: float = 0.25

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"soak criterion {name} must be a finite number >= 0, got {value!r}")
        if self.torque_bound <= 0 or self.model_bound <= 0:
            raise ValueError("soak criteria torque_bound and model_bound must be > 0")


@dataclass
class WindowStats:
    """One window of one episode (see the module docstring for the fields; per-joint values are pairs)."""

    start: float
    end: float
    steps: int
    ee_rms_mm: float
    tau_peak: list[float]
    tau_ratio: list[float]
    model_peak: list[float]
    model_ratio: list[float]
    saturated: float
    nonfinite: int


@dataclass
class SoakCase:
    """One policy on one scenario: its windows and its verdict.

    Attributes:
        policy, scenario, seed: what ran.
        windows: the per-window statistics (fewer than expected if the episode stopped early).
        expected_windows: how many windows a complete episode has.
        steps, expected_steps: control steps run and expected.
        diverged: the env cut the episode short.
        error: the traceback text if the episode raised, else None.
        stability_problems: what the controller's construction-time stability check found.
        finite, bounded, error_stable, passed: the verdict.
        reasons: one line per failed criterion.
    """

    policy: str
    scenario: str
    seed: int
    windows: list[WindowStats]
    expected_windows: int
    steps: int = 0
    expected_steps: int = 0
    diverged: bool = False
    error: str | None = None
    stability_problems: list[str] = field(default_factory=list)
    finite: bool = False
    bounded: bool = False
    error_stable: bool = False
    passed: bool = False
    reasons: list[str] = field(default_factory=list)

    @property
    def verdict(self) -> str:
        """``"ok"`` or the failed criteria, comma separated."""
        if self.passed:
            return "ok"
        failed = [n for n, ok in (("non-finite", self.finite), ("unbounded", self.bounded)) if not ok]
        if not self.error_stable:
            failed.append("error grows")
        return ", ".join(failed) or "failed"


def _halves(values: Sequence[float]) -> tuple[float, float] | None:
    """Means of the earlier and the later half (the middle value of an odd count is in neither), None if < 2."""
    v = [x for x in values if math.isfinite(x)]
    if len(v) < 2:
        return None
    h = len(v) // 2
    return float(np.mean(v[:h])), float(np.mean(v[-h:]))


def _peak(x: NDArray) -> list[float]:
    """Peak of ``|x|`` per column, NaN for an all-NaN column (no warning)."""
    a = np.abs(np.asarray(x, dtype=np.float64).reshape(len(x), -1))
    out = []
    for j in range(a.shape[1]):
        col = a[:, j]
        col = col[np.isfinite(col)]
        out.append(float(col.max()) if col.size else math.nan)
    return out


def window_stats(data: Mapping[str, NDArray], tau_max: Any, duration: float, window: float) -> list[WindowStats]:
    """Cut one recorded episode into windows ``(k window, (k + 1) window]`` of its time ``t`` and summarise each.

    Args:
        data: the trace arrays of :func:`eval.lockstep.run_episode` (``t``, ``ee_error``, ``tau_cmd``, ``model_term``,
            ``action``, ``saturated``, ``q``, ``qd``).
        tau_max: torque limit per joint [N m].
        duration: the scenario's duration [s] (the last window ends there).
        window: window length [s].
    """
    t = np.asarray(data["t"], dtype=np.float64)
    limit = np.broadcast_to(np.asarray(tau_max, dtype=np.float64).reshape(-1), (2,))
    model = np.asarray(data["model_term"], dtype=np.float64)
    has_model = bool(np.any(np.isfinite(model)))
    n_windows = max(1, math.ceil(duration / window - 1e-9))
    eps = 1e-9 * window  # t accumulates rounding: 10 000 steps of 1 ms end at 10 s +- 1e-12
    out = []
    for k in range(n_windows):
        start, end = k * window, min((k + 1) * window, duration)
        m = (t <= end + eps) if k == 0 else ((t > start + eps) & (t <= end + eps))
        if k == n_windows - 1:
            m |= t > end + eps  # nothing is left out
        if not m.any():
            break
        checked = [data[key][m] for key in ("tau_cmd", "action", "ee_error", "q", "qd") if key in data]
        if has_model:
            checked.append(model[m])
        nonfinite = int(sum(np.count_nonzero(~np.isfinite(np.asarray(c, dtype=np.float64))) for c in checked))
        ee = np.asarray(data["ee_error"], dtype=np.float64)[m]
        tau_peak = _peak(data["tau_cmd"][m])
        model_peak = _peak(model[m]) if has_model else [math.nan, math.nan]
        out.append(
            WindowStats(
                start=start,
                end=end,
                steps=int(m.sum()),
                ee_rms_mm=float(1e3 * np.sqrt(np.mean(ee**2))) if np.all(np.isfinite(ee)) else math.nan,
                tau_peak=tau_peak,
                tau_ratio=[p / lim for p, lim in zip(tau_peak, limit)],
                model_peak=model_peak,
                model_ratio=[p / lim for p, lim in zip(model_peak, limit)],
                saturated=float(np.mean(np.any(np.asarray(data["saturated"][m]), axis=1))),
                nonfinite=nonfinite,
            )
        )
    return out


def judge(case: SoakCase, criteria: SoakCriteria) -> SoakCase:
    """Fill in the verdict of ``case`` (``finite``, ``bounded``, ``error_stable``, ``passed``, ``reasons``)."""
    c, w = criteria, case.windows
    reasons: list[str] = []
    finite = case.error is None and not case.diverged and len(w) == case.expected_windows
    if case.error is not None:
        reasons.append("the episode raised: " + (case.error.strip().splitlines() or ["?"])[-1])
    if case.diverged:
        reasons.append(f"the simulation diverged after {case.steps} of {case.expected_steps} steps")
    elif case.error is None and len(w) != case.expected_windows:
        reasons.append(f"only {len(w)} of {case.expected_windows} windows were recorded")
    bad = [(x.start, x.nonfinite) for x in w if x.nonfinite]
    if bad:
        finite = False
        reasons.append(f"{sum(n for _, n in bad)} non-finite values (first in the window from {bad[0][0]:g} s)")
    bounded = True
    for x in w:
        r = max((v for v in x.tau_ratio if not math.isnan(v)), default=math.nan)
        mr = max((v for v in x.model_ratio if not math.isnan(v)), default=math.nan)
        if r > c.torque_bound:  # (NaN: no command recorded, not judged)
            bounded = False
            reasons.append(
                f"peak |tau_cmd| {max(x.tau_peak):.3g} N m = {r:.3g} x the limit > {c.torque_bound:g} x "
                f"(window {x.start:g}-{x.end:g} s)"
            )
            break
        if mr > c.model_bound:
            bounded = False
            reasons.append(
                f"peak |model_term| = {mr:.3g} x the limit > {c.model_bound:g} x (window {x.start:g}-{x.end:g} s)"
            )
            break
    halves = _halves([max(x.tau_ratio) for x in w[1:]])
    if halves is not None and halves[1] > (1.0 + c.torque_growth_tol) * halves[0]:
        bounded = False
        reasons.append(
            f"the peak command grows: {halves[0]:.3g} -> {halves[1]:.3g} x the limit (earlier / later half of the "
            f"windows after the first, > {100 * c.torque_growth_tol:g} %)"
        )
    error_stable = True
    rms = [x.ee_rms_mm for x in w]
    halves = _halves(rms[1:])
    if halves is not None and halves[1] > (1.0 + c.growth_tol) * halves[0] + c.abs_tol_mm:
        error_stable = False
        reasons.append(
            f"the error grows: {halves[0]:.4g} -> {halves[1]:.4g} mm RMS (earlier / later half of the windows after "
            f"the first, > {100 * c.growth_tol:g} % + {c.abs_tol_mm:g} mm)"
        )
    if len(rms) >= 2 and math.isfinite(rms[0]) and rms[-1] > (1.0 + c.growth_tol) * rms[0] + c.abs_tol_mm:
        error_stable = False
        reasons.append(
            f"no recovery: the last window's error {rms[-1]:.4g} mm RMS exceeds the first window's {rms[0]:.4g} mm "
            f"(> {100 * c.growth_tol:g} % + {c.abs_tol_mm:g} mm)"
        )
    if any(not math.isfinite(v) for v in rms):
        error_stable = False
    case.finite, case.bounded, case.error_stable = finite, bounded, error_stable
    case.passed = finite and bounded and error_stable
    case.reasons = reasons
    return case


# -- results -------------------------------------------------------------------------------------------------
def _fmt(v: float, fmt: str) -> str:
    return fmt.format(v) if math.isfinite(v) else "n/a"


def _ratio(v: float) -> str:
    if not math.isfinite(v):
        return "n/a"
    return f"{v:.2g}" if v < 10 else f"{v:.0f}"


def _torque_cell(x: WindowStats) -> str:
    return (
        f"{_fmt(x.tau_peak[0], '{:.3g}')} / {_fmt(x.tau_peak[1], '{:.3g}')} "
        f"({_ratio(x.tau_ratio[0])} / {_ratio(x.tau_ratio[1])} x)"
    )


def _later_peak(case: SoakCase) -> WindowStats | None:
    """The window after the first with the largest peak command ratio (the first window if there is only one)."""
    later = case.windows[1:] or case.windows[:1]
    return max(later, key=lambda x: max(x.tau_ratio)) if later else None


@dataclass
class SoakResult:
    """All cases of a soak run and its settings; ``passed`` when every case passed."""

    cases: list[SoakCase]
    settings: dict[str, Any]
    criteria: SoakCriteria
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def passed(self) -> bool:
        return bool(self.cases) and all(c.passed for c in self.cases)

    @property
    def failures(self) -> list[SoakCase]:
        return [c for c in self.cases if not c.passed]

    def case(self, policy: str, scenario: str) -> SoakCase:
        for c in self.cases:
            if c.policy == policy and c.scenario == scenario:
                return c
        raise KeyError(f"no soak case {policy!r} on {scenario!r}")

    def to_dict(self) -> dict[str, Any]:
        return to_jsonable(
            {
                "schema": SCHEMA,
                "settings": self.settings,
                "criteria": asdict(self.criteria),
                "passed": self.passed,
                "cases": [{**asdict(c), "verdict": c.verdict} for c in self.cases],
                "info": self.info,
            }
        )

    def to_json(self, path: str | os.PathLike[str] | None = None) -> str:
        text = json.dumps(self.to_dict(), indent=1, allow_nan=False) + "\n"
        if path is not None:
            atomic_write_text(Path(path), text)
        return text

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> SoakResult:
        if data.get("schema") != SCHEMA:
            raise ValueError(f"not a soak result (schema {data.get('schema')!r}, expected {SCHEMA!r})")
        crit = SoakCriteria(**data.get("criteria", {}))

        def num(v: Any) -> float:
            return math.nan if v is None else float(v)

        def window(w: Mapping[str, Any]) -> WindowStats:
            pairs = {k: [num(v) for v in w[k]] for k in ("tau_peak", "tau_ratio", "model_peak", "model_ratio")}
            return WindowStats(
                start=num(w["start"]),
                end=num(w["end"]),
                steps=int(w["steps"]),
                ee_rms_mm=num(w["ee_rms_mm"]),
                saturated=num(w["saturated"]),
                nonfinite=int(w["nonfinite"]),
                **pairs,
            )

        cases = []
        for c in data.get("cases", []):
            c = dict(c)
            c.pop("verdict", None)
            wins = [window(w) for w in c.pop("windows")]
            cases.append(SoakCase(windows=wins, **c))
        return cls(cases=cases, settings=dict(data.get("settings", {})), criteria=crit, info=dict(data.get("info", {})))

    def format_table(self) -> str:
        """Plain text: one line per window of every case, then the verdicts."""
        lines = []
        head = (
            f"{'policy':<22} {'scenario':<12} {'window [s]':>11} {'ee RMS [mm]':>12} "
            f"{'peak |tau_cmd| j1 / j2 [N m] (x limit)':>40} {'model x limit':>14} {'sat [%]':>8} {'non-finite':>10}"
        )
        lines += [head, "-" * len(head)]
        for c in self.cases:
            for i, x in enumerate(c.windows):
                mr = max((v for v in x.model_ratio if math.isfinite(v)), default=math.nan)
                lines.append(
                    f"{c.policy if i == 0 else '':<22} {c.scenario if i == 0 else '':<12} "
                    f"{f'{x.start:g}-{x.end:g}':>11} {_fmt(x.ee_rms_mm, '{:.3f}'):>12} {_torque_cell(x):>40} "
                    f"{_ratio(mr):>14} {100 * x.saturated:>8.1f} {x.nonfinite:>10d}"
                )
            if not c.windows:
                lines.append(f"{c.policy:<22} {c.scenario:<12} (no windows)")
        lines.append("")
        n_fail = len(self.failures)
        lines.append(f"{len(self.cases) - n_fail} of {len(self.cases)} cases passed")
        for c in self.cases:
            for r in c.reasons:
                lines.append(f"FAIL {c.policy} on {c.scenario}: {r}")
            for p in c.stability_problems:
                lines.append(f"note {c.policy} on {c.scenario}: construction-time check: {p}")
        return "\n".join(lines) + "\n"

    def to_markdown(self, path: str | os.PathLike[str] | None = None) -> str:
        """One row per case: the RMS error and saturation of every window, the peak command of the first window and
        the largest of the later ones, the largest model term, the non-finite count and the verdict."""
        s = self.settings
        head = [
            "policy",
            "scenario",
            f"ee RMS per {s.get('window', DEFAULT_WINDOW):g} s window [mm]",
            "peak \\|tau_cmd\\| joint 1 / 2 [N m] (x limit): first window",
            "largest later window",
            "peak \\|model term\\| [x limit]",
            "saturated per window [%]",
            "non-finite",
            "verdict",
        ]
        rows = []
        for c in self.cases:
            later = _later_peak(c)
            mr = max((v for x in c.windows for v in x.model_ratio if math.isfinite(v)), default=math.nan)
            verdict = c.verdict + (" (stability warning)" if c.stability_problems else "")
            rows.append(
                [
                    f"`{c.policy}`",
                    f"`{c.scenario}`",
                    ", ".join(_fmt(x.ee_rms_mm, "{:.3g}") for x in c.windows) or "-",
                    _torque_cell(c.windows[0]) if c.windows else "-",
                    _torque_cell(later) if later is not None else "-",
                    _ratio(mr),
                    ", ".join(f"{100 * x.saturated:.0f}" for x in c.windows) or "-",
                    str(sum(x.nonfinite for x in c.windows)),
                    verdict,
                ]
            )
        lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---", "---"] + ["---:"] * 6 + ["---"]) + "|"]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
        crit = self.criteria
        caption = (
            f"`{s.get('command', 'rfac-bench soak')}`: {len(s.get('policies', []))} policies x "
            f"{len(s.get('scenarios', []))} scenarios, {s.get('duration', DEFAULT_DURATION):g} s each (seed "
            f"{s.get('seed', 0)}); {len(self.cases) - len(self.failures)} of {len(self.cases)} cases pass. Criteria: "
            f"peak command <= {crit.torque_bound:g} x and model term <= {crit.model_bound:g} x the limit, peak command "
            f"growth <= {100 * crit.torque_growth_tol:g} %, error trend and recovery <= {100 * crit.growth_tol:g} % + "
            f"{crit.abs_tol_mm:g} mm (`eval/soak.py`)."
        )
        text = caption + "\n\n" + "\n".join(lines) + "\n"
        if path is not None:
            atomic_write_text(Path(path), text)
        return text


# -- running -------------------------------------------------------------------------------------------------
def default_policies() -> list[str]:
    """The policies of ``rfac-bench compare``'s default comparison (:func:`eval.harness.default_policies`)."""
    from .harness import default_policies as _default

    return _default()


def _construction_problems(spec: Any, scenario: Any) -> list[str]:
    """Build ``spec`` once for ``scenario`` and return what its stability check found (warnings included)."""
    from policies.base import StabilityWarning

    from .harness import resolve_policy

    env = scenario.make_env()
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", StabilityWarning)
            pol = resolve_policy(spec, env, scenario)
        found = list(getattr(pol, "stability_problems", []) or [])
        if not found:
            found = [str(w.message) for w in caught if issubclass(w.category, StabilityWarning)]
        return found
    finally:
        env.close()


def soak(
    controllers: Sequence[Any] | None = None,
    scenarios: Sequence[str] | None = None,
    duration: float = DEFAULT_DURATION,
    window: float = DEFAULT_WINDOW,
    out: str | os.PathLike[str] | None = None,
    *,
    jobs: int | None = None,
    seed: int = 0,
    criteria: SoakCriteria | None = None,
    progress: bool = False,
    command: str | None = None,
) -> SoakResult:
    """Run the soak test (module docstring) and return its result; with ``out`` also write ``soak.json`` and
    ``soak.md`` there.

    Args:
        controllers: policy specs (``"rfac"``, ``"rfac:order=2"``, ...; default :func:`default_policies`).
        scenarios: scenario names or files (default: every shipped scenario, :func:`eval.scenarios.scenario_names`).
        duration: simulated length of every episode [s] (overrides ``env.duration``).
        window: window length [s]; ``duration / window`` windows (the last one may be shorter).
        out: folder for ``soak.json`` and ``soak.md`` (created), or None.
        jobs: parallel episodes (default: ``min(2, os.cpu_count())``).
        seed: the env seed of every episode.
        criteria: the thresholds (default :class:`SoakCriteria`).
        progress: show the harness's progress bar.
        command: the command line recorded in the settings.

    Raises:
        ValueError: bad duration, window, jobs, scenario or policy name.
    """
    from .evaluation import evaluate
    from .harness import check_policy_specs
    from .scenarios import load_scenario, scenario_names

    specs = list(controllers) if controllers is not None else default_policies()
    names = list(scenarios) if scenarios is not None else scenario_names()
    if not specs:
        raise ValueError("soak needs at least one controller")
    if not names:
        raise ValueError("soak needs at least one scenario")
    labels = [s if isinstance(s, str) else getattr(s, "name", type(s).__name__) for s in specs]
    if len(set(labels)) != len(labels):
        raise ValueError(f"soak: a controller is listed twice: {labels}")
    if len(set(names)) != len(names):
        raise ValueError(f"soak: a scenario is listed twice: {names}")
    for name, value in (("duration", duration), ("window", window)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
            raise ValueError(f"soak {name} must be a positive number of seconds, got {value!r}")
    if window > duration:
        raise ValueError(f"soak window ({window:g} s) must not be longer than the duration ({duration:g} s)")
    if jobs is None:
        jobs = max(1, min(2, os.cpu_count() or 1))
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ValueError(f"soak jobs must be an integer >= 1, got {jobs!r}")
    crit = criteria or SoakCriteria()
    check_policy_specs([s for s in specs if isinstance(s, str)])
    loaded = [load_scenario(n, overrides=[f"env.duration={float(duration)!r}"]) for n in names]
    expected_windows = max(1, math.ceil(duration / window - 1e-9))

    from policies.base import StabilityWarning

    t0 = time.perf_counter()
    cases: list[SoakCase] = []
    for scen in loaded:
        problems = {label: _construction_problems(spec, scen) for spec, label in zip(specs, labels)}
        env = scen.make_env()
        try:
            u = env.unwrapped
            tau_max = np.asarray(u.tau_max, dtype=np.float64)
            n_steps = int(getattr(u, "n_steps", round(u.duration / u.dt)))
        finally:
            env.close()
        found: dict[str, SoakCase] = {}

        def done(pr: Any, scen: Any = scen, tau_max: NDArray = tau_max, n_steps: int = n_steps) -> None:
            for ep in pr.episodes:
                tr = ep.get_trace()
                wins = [] if tr is None else window_stats(tr.data, tau_max, duration, window)
                diverged = bool(tr.meta.get("diverged", False)) if tr is not None else False
                found[pr.policy] = SoakCase(
                    policy=pr.policy,
                    scenario=scen.name,
                    seed=ep.seed,
                    windows=wins,
                    expected_windows=expected_windows,
                    steps=int(ep.steps),
                    expected_steps=n_steps,
                    diverged=diverged,
                )
                ep.trace = None  # the windows are all the soak keeps

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", StabilityWarning)  # reported per case instead (inherited by the workers)
            results = evaluate(specs, scen, [seed], jobs=jobs, progress=progress, on_policy_done=done, keep_traces=True)
        errors = results.info.get("errors", {})
        for label in labels:
            case = found.get(label)
            if case is None:
                err = errors.get(f"{label} seed {seed}", "the episode did not finish")
                case = SoakCase(label, scen.name, seed, [], expected_windows, expected_steps=n_steps, error=err)
            case.stability_problems = problems.get(label, [])
            cases.append(judge(case, crit))
    settings = {
        "policies": labels,
        "scenarios": [s.name for s in loaded],
        "duration": float(duration),
        "window": float(window),
        "seed": int(seed),
        "jobs": jobs,
        "command": command or "soak()",
    }
    result = SoakResult(cases=cases, settings=settings, criteria=crit, info={"wall_s": time.perf_counter() - t0})
    if out is not None:
        folder = Path(out)
        folder.mkdir(parents=True, exist_ok=True)
        result.to_json(folder / SOAK_FILE)
        result.to_markdown(folder / "soak.md")
    return result


# -- command line (registered in eval.cli.SUBCOMMANDS) ---------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``rfac-bench soak``."""
    p.description = (
        "Run every controller on every shipped scenario for a long episode and check, per window, that the "
        "commanded torque stays bounded, every value finite and the error does not grow (eval/soak.py). "
        "Exit code 0: every case passes; 1: some case fails or an episode raised; 2: bad usage."
    )
    p.add_argument(
        "--policies",
        nargs="+",
        metavar="POLICY",
        default=None,
        help="controller names or NAME:KEY=VALUE specs, comma or space separated (default: those of "
        "'rfac-bench compare', i.e. every controller plus ctc:model=true and rfac:order=2)",
    )
    p.add_argument(
        "--scenarios",
        nargs="+",
        metavar="NAME|FILE",
        default=None,
        help="scenario names or files (default: every shipped scenario)",
    )
    p.add_argument("--duration", type=float, default=DEFAULT_DURATION, metavar="S", help="episode length [s] (60)")
    p.add_argument("--window", type=float, default=DEFAULT_WINDOW, metavar="S", help="window length [s] (10)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="env seed of every episode (0)")
    p.add_argument("--jobs", type=int, default=None, metavar="N", help="parallel episodes (default: 2 or the cores)")
    p.add_argument(
        "--out",
        default=None,
        metavar="DIR",
        help="folder for soak.json and soak.md (default: rfac-bench-runs/soak-<date>-<time>)",
    )
    p.add_argument("--json", default=None, metavar="FILE", help="also write the JSON to FILE ('-' for standard output)")
    d = SoakCriteria()
    p.add_argument(
        "--torque-bound", type=float, default=d.torque_bound, metavar="X", help="peak command bound [x limit]"
    )
    p.add_argument("--model-bound", type=float, default=d.model_bound, metavar="X", help="model term bound [x limit]")
    p.add_argument("--growth-tol", type=float, default=d.growth_tol, metavar="F", help="allowed error growth (0.10)")
    p.add_argument("--abs-tol", type=float, default=d.abs_tol_mm, metavar="MM", help="absolute error tolerance [mm]")
    p.add_argument(
        "--torque-growth-tol", type=float, default=d.torque_growth_tol, metavar="F", help="allowed peak growth (0.25)"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """``rfac-bench soak``: run, print the table, write the JSON; 0 if every case passes, else 1 (bad usage raises
    ``ValueError``, which ``rfac-bench`` turns into exit code 2)."""
    from .harness import check_policy_specs

    def split(values: Sequence[str] | None) -> list[str]:
        return [p.strip() for v in values or [] for p in v.split(",") if p.strip()]

    specs = split(args.policies) or None
    scen = split(args.scenarios) or None
    for name, value in (("--duration", args.duration), ("--window", args.window)):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive number of seconds, got {value!r}")
    if args.window > args.duration:
        raise ValueError(f"--window ({args.window:g} s) must not be longer than --duration ({args.duration:g} s)")
    if args.jobs is not None and args.jobs < 1:
        raise ValueError(f"--jobs must be >= 1, got {args.jobs}")
    if specs is not None:
        check_policy_specs(specs)
    crit = SoakCriteria(
        torque_bound=args.torque_bound,
        model_bound=args.model_bound,
        growth_tol=args.growth_tol,
        abs_tol_mm=args.abs_tol,
        torque_growth_tol=args.torque_growth_tol,
    )
    if args.out is not None:
        out = Path(args.out)
    else:
        out = Path(DEFAULT_RUNS_DIR) / f"soak-{_dt.datetime.now().strftime('%Y%m%d-%H%M%S')}"
    from .runs import claim_output_dir

    # another command's folder, or an earlier soak (soak does not resume), is refused before any episode
    claim_output_dir(out, "soak", resume=False, write=False, create=False)
    human = sys.stderr if args.json == "-" else sys.stdout
    command = "rfac-bench soak" + ("" if len(sys.argv) < 3 else " " + " ".join(sys.argv[2:]))
    print(f"rfac-bench soak: output folder {out}", file=human, flush=True)
    try:
        result = soak(
            specs,
            scen,
            args.duration,
            args.window,
            out,
            jobs=args.jobs,
            seed=args.seed,
            criteria=crit,
            progress=not args.quiet,
            command=command,
        )
    except KeyboardInterrupt:
        print("\ninterrupted: nothing was written (the soak keeps its windows in memory)", file=sys.stderr)
        return 130
    print(result.format_table(), file=human, flush=True)
    if args.json == "-":
        sys.stdout.write(result.to_json())
    elif args.json:
        result.to_json(args.json)
    print(f"wrote {out / SOAK_FILE} and {out / 'soak.md'} ({result.info['wall_s']:.0f} s)", file=human)
    if not result.passed:
        print(f"{len(result.failures)} case(s) FAILED", file=sys.stderr)
        return 1
    return 0


# -- the tables of rfac-bench report (eval.report.TABLES) ----------------------------------------
def render_soak(run: Run) -> str:
    """``soak``: soak test: per-window error, peak command, saturation and verdict."""
    from .soak import SoakResult

    try:
        res = SoakResult.from_dict(run.data)
    except (KeyError, TypeError, ValueError) as exc:
        raise ReportError(f"{str(run.path)!r}: cannot read the soak result ({exc})") from exc
    return res.to_markdown()

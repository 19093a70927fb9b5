"""Equal-budget tuning of every law's gains (``rfac-bench tune``), and the gains it is compared against.

A fair verdict scores every law at its best gains, found the same way with the same budget, on scenarios it was not
tuned on. :func:`tune` searches a law's keywords (its class's ``search_space``, :func:`search_space`) with Optuna's
TPE sampler on a scenario suite
(:mod:`eval.suites`, default ``tune``), ``budget`` trials for every law. Each trial runs the law with the trial's
gains on every member of the suite; trials are asked from Optuna ``batch`` at a time (TPE's constant liar keeps a
batch diverse) and each batch runs as one sweep (:func:`eval.sweep.engine.run_sweep`: lockstep batches, Ray or a
process pool), so tuning costs what the episodes cost.

Objective and constraints, the same for every law:

* minimise the mean over the suite's members of the RMS Cartesian error after the transient (``ee_rms_mm``) [mm]
  (``objective="mean"``, the default), or a robust statistic of the same per-member errors (:data:`OBJECTIVES`:
  ``"p90"``, the 90th percentile over the members; ``"max"``, the worst member; ``"gmean"``, the geometric mean,
  which weighs every member's relative error alike), so that a user can ask for gains that do not trade a few
  members' failure for the others' accuracy;
* subject to the mean current chatter (``current_chatter_a``, the RMS step-to-step change of the current, under the
  suite's noisy sensors) at most ``chatter_max`` [A] and the largest saturated fraction of steps
  (``saturation_fraction``) at most ``saturation_max`` [-] (Optuna's ``Trial.set_constraint``: TPE never prefers an
  infeasible trial to a feasible one);
* a trial whose episode diverges, fails or leaves NaN is infeasible with the error :data:`PENALTY_MM`.

**Trial 0 is the law at its defaults** (the paper's gains where it gives them): it runs with no keywords at all, so
it is exactly :func:`paper_gains`, and since the best trial is chosen among all trials, tuning never returns gains
worse on the tuning objective than the defaults when the defaults are feasible. The sampler is told trial 0 as a
point of the search space (``study.enqueue_trial``, :func:`default_point`): a keyword whose default is a number
inside its range (or one of its choices) as it is; a default the scalar search space cannot hold is told as the
nearest such point: a per-joint default (Slotine-Li's ``kd = (200, 150)``) as its geometric mean (mean for a
``uniform`` range), clipped into the range, and a derived default (``None``, e.g. ``rfac``'s pole ``a``) as the
value the law's class declares in ``derived_defaults`` when it does, or else the range's (geometric)
centre. What ran and what ``trials.csv`` records (``keywords``: ``{}``; ``defaults``: true) are the defaults
themselves.

Outputs in ``out``: ``tuned-<law>.toml`` (the best feasible trial's keywords, a policy file that ``compare``, sweeps
and :func:`load_tuned` accept), ``trials.csv`` (every trial of every law: keywords, the objective, the mean chatter,
the largest peak current, the saturation, feasibility), ``tune.json`` and one sweep folder per batch under
``<law>/`` (what ``--resume`` reuses: the sampler is seeded, so a resumed run asks the same trials again and finds
their episodes done).

The other two gain points of the verdict: :func:`paper_gains` (each law's defaults, the paper's where it gives
them) and :func:`matched_gains` (each law's feedback set to the same error-dynamics natural frequency and damping
where its structure allows: the law's own classmethod ``matched_gains``, whose docstring states the mapping; a law
without one has no matched point).
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rfac_gym.io import atomic_write_text, to_jsonable

from .policy_files import is_tuned_file, load_tuned, write_tuned
from .tables import Run, cell, markdown_table, number

__all__ = [
    "PENALTY_MM",
    "OBJECTIVES",
    "default_point",
    "Constraints",
    "search_space",
    "tunable_laws",
    "check_laws",
    "matched_description",
    "TuneResult",
    "tune",
    "paper_gains",
    "matched_gains",
    "write_tuned",
    "load_tuned",
    "is_tuned_file",
]

#: Objective of a trial that diverged, failed or gave NaN [mm] (far above any working gain point's error).
PENALTY_MM: float = 1e3


def _p90(err: np.ndarray) -> float:
    return float(np.percentile(err, 90.0))


def _gmean(err: np.ndarray) -> float:
    return float(np.exp(np.mean(np.log(np.maximum(err, 1e-12)))))


#: ``tune --objective``: name -> (statistic of the per-member RMS errors [mm] -> objective [mm], description).
OBJECTIVES: dict[str, tuple[Any, str]] = {
    "mean": (lambda e: float(np.mean(e)), "mean ee_rms_mm over the suite's members"),
    "p90": (_p90, "90th percentile of ee_rms_mm over the suite's members (numpy's linear interpolation)"),
    "max": (lambda e: float(np.max(e)), "largest ee_rms_mm of a member"),
    "gmean": (_gmean, "geometric mean of ee_rms_mm over the suite's members"),
}


@dataclass(frozen=True)
class Constraints:
    """The effort limits every law is tuned under.

    The defaults admit the paper's gains of every law but Slotine-Li on the ``tune`` suite (mean chatter 0.008 A for
    ``ctc`` .. 0.27 A for ``adrc``, ``rfac`` 0.19 A; at most 6.6 % saturated steps on a member; Slotine-Li at
    K_D = 200 / 150: 1.27 A and 12 %).

    Attributes:
        chatter_max: largest mean current chatter over the suite [A] (``current_chatter_a``), default 0.3.
        saturation_max: largest saturated fraction of steps of any member [-], default 0.1.
    """

    chatter_max: float = 0.3
    saturation_max: float = 0.1

    def __post_init__(self) -> None:
        for name, v, hi in (("chatter_max", self.chatter_max, math.inf), ("saturation_max", self.saturation_max, 1.0)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (0.0 < float(v) <= hi):
                raise ValueError(f"{name} must be a number in (0, {hi:g}], got {v!r}")


def require_sweep_extra(*modules: str) -> None:
    """Raise ``ValueError`` naming the missing modules and the extra that installs them (before any work)."""
    import importlib.util

    missing = [m for m in modules if importlib.util.find_spec(m) is None]
    if missing:
        raise ValueError(
            f'{", ".join(missing)} not installed: pip install -e ".[sweep]" (Optuna, Ray, pandas, pyarrow)'
        )


def suite_reference(suite: Any) -> Any:
    """What a sweep spec's ``suite`` key takes for a loaded suite: its shipped name, its file, or its data."""
    origin = str(suite.origin)
    if origin.startswith("builtin:"):
        return suite.name
    if Path(origin).is_file():
        return origin
    return suite.to_dict()


def tunable_laws() -> list[str]:
    """Every registered law that declares a ``search_space`` (built-ins, :func:`policies.register`, plugins that load;
    a plugin that does not load is warned about by name and left out)."""
    from policies.registry import plugin_errors, tunable

    laws = tunable(load=True)
    for name, problem in plugin_errors().items():
        warnings.warn(f"plugin {name!r} left out: {problem}", stacklevel=2)
    return laws


def search_space(law: str) -> dict[str, dict[str, Any]]:
    """The law's tuning search space (its class's ``search_space``: keyword -> distribution).

    Raises:
        ValueError: an unknown law, a plugin that does not load or is malformed, or a law without a search space.
    """
    from policies.registry import get_class

    cls = get_class(law)
    if not cls.search_space:
        raise ValueError(
            f"law {law!r} declares no search_space, so it cannot be tuned; laws with one: {', '.join(tunable_laws())}"
        )
    return {k: dict(v) for k, v in cls.search_space.items()}


def default_point(law: str) -> tuple[dict[str, Any], bool]:
    """Where the law's defaults lie in its search space: ``(point, exact)`` (the module docstring).

    ``point`` maps every searched keyword to a value the search space holds (what the sampler is told about trial
    0); ``exact`` is whether the law with ``point`` is the law at its defaults (every default a number inside its
    range, one of its choices, or a derived default the class declares in ``derived_defaults``). Trial 0 itself always runs with
    no keywords.

    Raises:
        ValueError: as :func:`search_space`.
    """
    import inspect

    from policies.registry import get_class

    space = search_space(law)
    params = inspect.signature(get_class(law).__init__).parameters
    derived = dict(get_class(law).derived_defaults)
    point: dict[str, Any] = {}
    exact = True
    for k, dist in space.items():
        ((kind, value),) = dist.items()
        d = params[k].default if k in params else None
        if d is inspect.Parameter.empty:
            d = None
        if d is None and k in derived:
            d = derived[k]
        if kind == "choice":
            choices = list(value)
            hit = [c for c in choices if _same(c, d)]
            point[k] = hit[0] if hit else choices[0]
            exact = exact and bool(hit)
            continue
        lo, hi = float(value[0]), float(value[1])
        if not isinstance(d, bool) and isinstance(d, (int, float, np.integer, np.floating)):
            x = float(d)
            if lo <= x <= hi and (kind != "int_uniform" or x.is_integer()):
                point[k] = int(x) if kind == "int_uniform" else x
                continue
        exact = False
        log = kind == "log_uniform"
        try:
            arr = np.asarray(d, dtype=np.float64).reshape(-1) if d is not None else np.empty(0)
        except (TypeError, ValueError):
            arr = np.empty(0)
        if arr.size and np.all(np.isfinite(arr)) and (not log or np.all(arr > 0)):
            v = float(np.exp(np.mean(np.log(arr)))) if log else float(np.mean(arr))
        else:
            v = math.sqrt(lo * hi) if log else (lo + hi) / 2.0
        v = min(max(v, lo), hi)
        point[k] = int(round(v)) if kind == "int_uniform" else float(f"{v:.6g}")
    return point, exact


def check_laws(laws: Sequence[str]) -> None:
    """Every law resolves and has a search space (checked before any work); one ``ValueError`` listing each bad one."""
    if not laws:
        raise ValueError(f"give at least one law to tune; laws with a search space: {', '.join(tunable_laws())}")
    problems = []
    for law in laws:
        try:
            search_space(law)
        except ValueError as exc:
            problems.append(str(exc))
    if len(set(laws)) != len(laws):
        problems.append(f"a law is given twice: {list(laws)}")
    if problems:
        raise ValueError(problems[0] if len(problems) == 1 else "\n  ".join([f"{len(problems)} bad laws:", *problems]))


def _check_law(law: str) -> None:
    search_space(law)


def check_objective(objective: Any) -> None:
    """Raise ``ValueError`` naming ``objective`` and the valid ones unless it is a name of :data:`OBJECTIVES`."""
    if not isinstance(objective, str) or objective not in OBJECTIVES:
        raise ValueError(f"unknown objective {objective!r}; valid: {', '.join(OBJECTIVES)}")


def law_file_name(law: str) -> str:
    """``law`` as one safe path component (``mypkg.smc:SMC`` -> ``mypkg.smc_SMC``)."""
    import re

    return re.sub(r"[^A-Za-z0-9_.+-]", "_", law)


# -- the gain points of the verdict ------------------------------------------------------------------------------
def paper_gains(law: str) -> dict[str, Any]:
    """The law at its defaults (the paper's gains where the paper gives them: Kp = 100, Kv = 10, a = 80, Slotine-Li
    K_D = 200 / 150, Lambda = 10): no keywords."""
    from policies.registry import get_class

    get_class(law)
    return {}


def matched_description(law: str) -> str | None:
    """How the law's feedback is set for a target error dynamics (its ``matched_gains`` docstring), or None."""
    from policies.registry import get_class
    from policies.registry import matched_description as _describe

    return _describe(get_class(law))


def matched_gains(law: str, omega: float = 20.0, zeta: float = 1.0, nominal: Any = None) -> dict[str, Any] | None:
    """The law's own ``matched_gains`` for the error dynamics ``s^2 + 2 zeta omega s + omega^2``; None for a law that
    declares none (the verdict shows "n/a", never another law's mapping).

    Args:
        law: a registered name or ``module:Class``.
        omega: natural frequency [rad/s]; zeta: damping [-] (laws with two real poles need ``zeta = 1``).
        nominal: the nominal arm (an ``ArmParams``, default the paper scenario's nominal arm) for the inertia of the
            laws whose gains are torques (``pd``, ``slotine-li``, ``fat``).

    Raises:
        ValueError: an unknown law, a non-positive omega or zeta, or ``zeta != 1`` for a law that cannot realise it.
    """
    from policies.registry import get_class
    from policies.registry import matched_gains as _matched

    cls = get_class(law)
    if getattr(cls, "matched_gains", None) is None:
        return None
    if nominal is None:
        from .scenarios import load_scenario

        nominal = load_scenario("paper").nominal_model()
    return _matched(cls, omega, zeta, nominal)


# -- tuning -----------------------------------------------------------------------------------------------------
@dataclass
class TuneResult:
    """What :func:`tune` found for one law.

    Attributes:
        law: the law; best: the best feasible trial's keywords (``{}``: the defaults, trial 0; None if no trial was
            feasible); value: its objective [mm]; trials: one row per trial (a list of dicts, ``trials.csv``'s
            rows); path: the tuned file.
    """

    law: str
    best: dict[str, Any] | None
    value: float
    trials: list[dict[str, Any]] = field(default_factory=list)
    path: Path | None = None
    wall_s: float = math.nan

    def plot(self, path: str | os.PathLike[str]) -> Path:
        """The tuning history: every trial's objective [mm] in order, feasible and infeasible, and the running best."""
        from .plots import _figure, _save

        fig = _figure((6.4, 3.8))
        ax = fig.add_subplot(1, 1, 1)
        xs = [t["trial"] for t in self.trials]
        ys = [t.get("objective", t["ee_rms_mm"]) for t in self.trials]
        ok = [bool(t["feasible"]) for t in self.trials]
        ax.scatter([x for x, o in zip(xs, ok) if o], [y for y, o in zip(ys, ok) if o], s=12, label="feasible")
        ax.scatter(
            [x for x, o in zip(xs, ok) if not o],
            [y for y, o in zip(ys, ok) if not o],
            s=12,
            marker="x",
            label="infeasible",
        )
        best, run = math.inf, []
        for y, o in zip(ys, ok):
            best = min(best, y) if o else best
            run.append(best)
        ax.step(xs, run, where="post", color="k", label="best feasible")
        ax.set_yscale("log")
        ax.set_xlabel("trial")
        ax.set_ylabel("objective: RMS error [mm]")
        ax.set_title(f"tuning {self.law}")
        ax.legend(fontsize=8)
        return Path(_save(fig, Path(path), 110))


def _suggest(trial: Any, space: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """One trial's keywords from a search space in the sweep vocabulary (Optuna's suggest_* per distribution)."""
    out: dict[str, Any] = {}
    for k, dist in space.items():
        ((kind, value),) = dist.items()
        if kind == "choice":
            out[k] = trial.suggest_categorical(k, list(value))
        elif kind == "int_uniform":
            out[k] = int(trial.suggest_int(k, int(value[0]), int(value[1])))
        else:
            lo, hi = float(value[0]), float(value[1])
            out[k] = float(f"{trial.suggest_float(k, lo, hi, log=kind == 'log_uniform'):.6g}")
    return out


def _quiet(law: str) -> dict[str, Any]:
    """``check_stability="off"`` for laws that have the check (the search visits unstable points on purpose)."""
    import inspect

    from policies.registry import get_class

    params = inspect.signature(get_class(law).__init__).parameters
    return {"check_stability": "off"} if "check_stability" in params else {}


def _failed(row: Mapping[str, Any]) -> bool:
    """Whether a sweep row is a failed episode (its ``error`` holds the traceback text; NaN/None: it ran)."""
    err = row.get("error")
    return isinstance(err, str) and bool(err)


def _same(a: Any, b: Any) -> bool:
    try:
        return bool(float(a) == float(b))
    except (TypeError, ValueError):
        return bool(a == b)


def _missing(v: Any) -> bool:
    return v is None or (isinstance(v, float) and math.isnan(v))


def _trial_row(
    law: str,
    number: int,
    params: Mapping[str, Any],
    rows: Sequence[Mapping[str, Any]],
    constraints: Constraints,
    objective: str = "mean",
    keywords: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """A trial's objective, effort and feasibility from its episodes' rows (one per suite member).

    ``params`` are the trial's point in the search space (the ``kw.*`` columns); ``keywords`` what ran (default
    ``params``; trial 0: ``{}``, the defaults). ``ee_rms_mm`` is the mean error over the members [mm] and
    ``objective`` the tuning objective (:data:`OBJECTIVES`) [mm], both :data:`PENALTY_MM` for a broken trial.
    """

    def col(key: str) -> np.ndarray:
        return np.array([float(r.get(key, math.nan)) if r.get(key) is not None else math.nan for r in rows])

    err, chat, sat = col("ee_rms_mm"), col("current_chatter_a"), col("saturation_fraction")
    peak = np.fmax(col("current_peak_a_1"), col("current_peak_a_2"))
    div = col("diverged")
    failed = any(_failed(r) for r in rows) or not rows
    broken = failed or bool(np.any(div > 0)) or not np.all(np.isfinite(err)) or not np.all(np.isfinite(chat))
    value = PENALTY_MM if broken else float(np.mean(err))
    goal = PENALTY_MM if broken else float(OBJECTIVES[objective][0](err))
    chatter = float(np.mean(chat)) if np.all(np.isfinite(chat)) else math.inf
    saturation = float(np.max(sat)) if np.all(np.isfinite(sat)) else 1.0
    feasible = (not broken) and chatter <= constraints.chatter_max and saturation <= constraints.saturation_max
    return {
        "law": law,
        "trial": number,
        **{f"kw.{k}": v for k, v in params.items()},
        "keywords": dict(params if keywords is None else keywords),
        "defaults": keywords is not None and not keywords,
        "objective": goal,
        "ee_rms_mm": value,
        "ee_rms_mm_worst": float(np.max(err)) if not broken else PENALTY_MM,
        "current_chatter_a": chatter,
        "current_peak_a": float(np.max(peak)) if np.all(np.isfinite(peak)) else math.inf,
        "saturation_fraction": saturation,
        "broken": broken,
        "feasible": feasible,
    }


def tune(
    law: str,
    suite: Any = "tune",
    budget: int = 100,
    out: str | os.PathLike[str] = "rfac-bench-runs/tune",
    *,
    batch: int = 10,
    seed: int = 0,
    constraints: Constraints | None = None,
    objective: str = "mean",
    jobs: int | None = None,
    address: str | None = None,
    engine: str | None = None,
    resume: bool = False,
    progress: bool = False,
) -> TuneResult:
    """Tune ``law``'s keywords (:func:`search_space`) on ``suite`` with ``budget`` Optuna TPE trials (module docstring).

    Args:
        law: a registered law with a search space, or ``module:Class``; suite: a suite name or file (:func:`eval.suites.load_suite`).
        budget: trials, >= 1 (the same for every law of a comparison); batch: trials per sweep (>= 1).
        out: the tuning folder (``tuned-<law>.toml``, ``<law>/``); seed: the sampler's seed.
        constraints: the shared effort limits (default :class:`Constraints`).
        objective: what is minimised, a name of :data:`OBJECTIVES` (default ``"mean"``).
        jobs, address, engine: as :func:`eval.sweep.engine.run_sweep`.
        resume: reuse the finished batches in ``out/<law>/`` (same suite, seed, budget and batch).

    Trial 0 is the law at its defaults (module docstring), so the result is never worse on the objective than the
    defaults when they are feasible.

    Raises:
        ValueError: an unknown law, a bad budget / batch / seed / objective, a bad suite.
    """
    require_sweep_extra("optuna", "pandas", "pyarrow")
    import optuna

    from .suites import load_suite
    from .sweep.engine import run_sweep

    _check_law(law)
    check_objective(objective)
    for name, v, lo in (("budget", budget, 1), ("batch", batch, 1), ("seed", seed, 0)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
            raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
    cons = constraints or Constraints()
    the_suite = load_suite(suite)
    folder = Path(out)
    law_dir = folder / law_file_name(law)
    start = _dt.datetime.now()
    t0 = _dt.datetime.now().timestamp()
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    sampler = optuna.samplers.TPESampler(
        seed=int(seed),
        multivariate=True,
        constant_liar=True,
        n_startup_trials=min(20, max(1, budget // 5)),
    )
    study = optuna.create_study(direction="minimize", sampler=sampler)
    space = search_space(law)
    point, _ = default_point(law)
    study.enqueue_trial(point)  # trial 0: the defaults (it runs with no keywords; the sampler is told this point)
    trials: list[dict[str, Any]] = []
    number = 0
    b = 0
    while number < budget:
        k = min(batch, budget - number)
        asked = [study.ask() for _ in range(k)]
        params = [_suggest(t, space) for t in asked]
        runs = [{} if number + i == 0 else p for i, p in enumerate(params)]  # what each trial runs with
        spec = {
            "name": f"tune-{law_file_name(law)}-{b:03d}",
            "description": f"rfac-bench tune {law}: trials {number} .. {number + k - 1}",
            "suite": suite_reference(the_suite),
            "policies": [{"name": law, "fixed": {**p, **_quiet(law)}} for p in runs],
        }
        sub = law_dir / f"batch-{b:03d}"
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = run_sweep(
                spec, sub, jobs=jobs, address=address, engine=engine, resume=resume and sub.exists(), progress=progress
            )
        records = res.table.to_dict("records")
        for i, (t, p, ran) in enumerate(zip(asked, params, runs)):
            # a trial's episodes: the rows with its keyword values (identical trials share their rows); the
            # defaults' rows are those without any searched keyword
            if ran:
                rows = [r for r in records if all(_same(r.get(kname), v) for kname, v in ran.items())]
            else:
                rows = [r for r in records if all(_missing(r.get(kname)) for kname in space)]
            row = _trial_row(law, number + i, p, rows, cons, objective, ran)
            t.set_constraint("chatter", row["current_chatter_a"] - cons.chatter_max)
            t.set_constraint("saturation", row["saturation_fraction"] - cons.saturation_max)
            study.tell(t, row["objective"])
            trials.append(row)
        number += k
        b += 1
    feasible = [r for r in trials if r["feasible"]]
    best_row = min(feasible, key=lambda r: (r["objective"], r["trial"])) if feasible else None
    best = None if best_row is None else dict(best_row["keywords"])
    wall = _dt.datetime.now().timestamp() - t0
    result = TuneResult(law, best, math.nan if best_row is None else float(best_row["objective"]), trials, None, wall)
    if best is not None:
        info = {
            "suite": the_suite.name,
            "suite_digest": the_suite.digest(),
            "budget": int(budget),
            "batch": int(batch),
            "seed": int(seed),
            "sampler": f"optuna {optuna.__version__} TPESampler(multivariate, constant_liar)",
            "objective": objective,
            "objective_description": OBJECTIVES[objective][1],
            "objective_mm": float(best_row["objective"]),  # type: ignore[index]
            "defaults": bool(best_row["defaults"]),  # type: ignore[index]
            "ee_rms_mm": float(best_row["ee_rms_mm"]),  # type: ignore[index]
            "current_chatter_a": float(best_row["current_chatter_a"]),  # type: ignore[index]
            "saturation_fraction": float(best_row["saturation_fraction"]),  # type: ignore[index]
            "chatter_max": cons.chatter_max,
            "saturation_max": cons.saturation_max,
            "trial": int(best_row["trial"]),  # type: ignore[index]
            "started": start.isoformat(timespec="seconds"),
        }
        result.path = write_tuned(folder / f"tuned-{law_file_name(law)}.toml", law, best, info)
    atomic_write_text(law_dir / "trials.json", json.dumps(to_jsonable(trials), indent=1) + "\n")
    return result


def _best_mean(r: TuneResult) -> float:
    """The mean RMS error over the members [mm] of the trial :func:`tune` chose (NaN without one)."""
    best = [t for t in r.trials if t["feasible"] and t["objective"] == r.value]
    return float(min(best, key=lambda t: t["trial"])["ee_rms_mm"]) if best else math.nan


def _defaults_row(r: TuneResult) -> dict[str, Any] | None:
    """Trial 0 (the defaults) of a tuning: its objective, mean error, effort and feasibility."""
    for t in r.trials:
        if t.get("defaults"):
            keep = ("objective", "ee_rms_mm", "current_chatter_a", "saturation_fraction", "feasible")
            return {k: t[k] for k in keep}
    return None


def tune_all(
    laws: Sequence[str],
    suite: Any = "tune",
    budget: int = 100,
    out: str | os.PathLike[str] = "rfac-bench-runs/tune",
    *,
    batch: int = 10,
    seed: int = 0,
    constraints: Constraints | None = None,
    objective: str = "mean",
    jobs: int | None = None,
    address: str | None = None,
    engine: str | None = None,
    resume: bool = False,
    progress: bool = False,
) -> dict[str, TuneResult]:
    """:func:`tune` every law of ``laws`` with the same budget, suite, seed and constraints (one engine start for
    all), then write ``out/trials.csv`` (every trial of every law), ``out/tune.json`` and ``out/history-<law>.png``.

    Raises:
        ValueError: an unknown law (all names are checked before anything runs), or as :func:`tune`.
    """
    check_laws(laws)
    check_objective(objective)
    require_sweep_extra("optuna", "pandas", "pyarrow")
    from .suites import load_suite

    the_suite = load_suite(suite)  # a bad suite fails here, before any engine starts
    cons = constraints or Constraints()
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    from .sweep.engine import ray_session

    results: dict[str, TuneResult] = {}
    t0 = _dt.datetime.now().timestamp()
    with ray_session(engine, jobs, address):  # one engine start for every law's batches
        for law in laws:
            results[law] = tune(
                law,
                the_suite,
                budget,
                folder,
                batch=batch,
                seed=seed,
                constraints=cons,
                objective=objective,
                jobs=jobs,
                address=address,
                engine=engine,
                resume=resume,
                progress=progress,
            )
            results[law].plot(folder / f"history-{law_file_name(law)}.png")
    import pandas as pd

    rows = [{**t, "keywords": json.dumps(to_jsonable(t["keywords"]))} for r in results.values() for t in r.trials]
    atomic_write_text(folder / "trials.csv", pd.DataFrame(rows).to_csv(index=False))
    info = {
        "suite": the_suite.name,
        "suite_digest": the_suite.digest(),
        "suite_data": the_suite.to_dict(),  # the suite itself: verdict checks against it (a file may move)
        "members": len(the_suite.members),
        "budget": budget,
        "batch": batch,
        "seed": seed,
        "objective": objective,
        "objective_description": OBJECTIVES[objective][1],
        "constraints": {"chatter_max": cons.chatter_max, "saturation_max": cons.saturation_max},
        "wall_s": _dt.datetime.now().timestamp() - t0,
        "laws": {
            law: {
                "best": r.best,
                "objective_mm": r.value,
                "ee_rms_mm": _best_mean(r),
                "defaults_best": bool(r.best is not None and not r.best),
                "defaults": _defaults_row(r),
                "wall_s": r.wall_s,
                "tuned": None if r.path is None else r.path.name,
                "feasible_trials": sum(1 for t in r.trials if t["feasible"]),
            }
            for law, r in results.items()
        },
    }
    atomic_write_text(folder / "tune.json", json.dumps(to_jsonable(info), indent=1) + "\n")
    return results


# -- the tables of rfac-bench report (eval.report.TABLES) ----------------------------------------
def render_tuned(run: Run) -> str:
    """``tuned``: rfac-bench tune: each law's tuned keywords, error, feasible trials."""
    d = run.data
    with_defaults = any(isinstance(r, Mapping) and r.get("defaults") for r in d.get("laws", {}).values())
    head = ["law", "tuned keywords", "mean RMS error [mm]", "feasible trials", "wall [s]"]
    if with_defaults:
        head.insert(3, "defaults (trial 0) [mm]")
    body = []
    for law, r in d.get("laws", {}).items():
        best = r.get("best")
        if best is None:
            kw = "none feasible"
        else:
            kw = ", ".join(f"{k}={_kw(v)}" for k, v in best.items()) or "the defaults (trial 0)"
        d0 = r.get("defaults") or {}
        dcell = "" if not d0 else cell(d0.get("ee_rms_mm"), "{:.3g}") + ("" if d0.get("feasible") else " (infeasible)")
        cells = [
            f"`{law}`",
            kw,
            cell(r.get("ee_rms_mm"), "{:.3g}"),
            f"{r.get('feasible_trials')} of {d.get('budget')}",
            cell(r.get("wall_s"), "{:.0f}"),
        ]
        if with_defaults:
            cells.insert(3, dcell)
        body.append(cells)
    c = d.get("constraints", {})
    cap = (
        f"Suite `{d.get('suite')}` ({d.get('members')} members), {d.get('budget')} trials per law in batches of "
        f"{d.get('batch')}, sampler seed {d.get('seed')}; constraints: mean current chatter <= "
        f"{c.get('chatter_max')} A, saturated steps <= {100 * number(c.get('saturation_max')):g} % on every member; "
        f"{cell(d.get('wall_s'), '{:.0f}')} s in all."
    )
    if d.get("objective_description"):  # tune.json of a version that starts every study at the defaults
        cap += f" Objective: the {d['objective_description']}; trial 0 of every law is the law at its defaults."
    cap += "\n\n"
    return cap + markdown_table(head, body, ["---", "---"] + ["---:"] * (len(head) - 2))


def _kw(v: Any) -> str:
    if isinstance(v, list):
        return "[" + ", ".join(_kw(x) for x in v) + "]"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)

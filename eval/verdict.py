"""The fair verdict (``rfac-bench verdict``): every law at several gain points on a held-out suite, compared in pairs.

Every law runs on the same members of a suite the tuning never saw (default ``test``: 88 members in 11 families),
one episode per member with the member's own seed, at these gain points:

1. ``paper``: the paper's gains (its defaults, :func:`eval.tuning.paper_gains`);
2. ``matched``: at matched error-dynamics bandwidth, each law's feedback set to the same natural frequency ``omega``
   and damping ``zeta`` where its structure allows (:func:`eval.tuning.matched_gains`, the mapping per law in each
   law's ``matched_gains`` docstring; "n/a" for a law without one);
3. ``tuned``: its tuned gains (the ``tuned-<law>.toml`` files of ``rfac-bench tune``, found on the ``tune`` suite
   under the same budget and effort constraints);
4. ``effort``: its tuned gains **held to the effort limits on the test suite**: the tuning's effort limits
   (``tune.json``: the mean current chatter over the members at most ``chatter_max``, and the saturated fraction
   of steps at most ``saturation_max``) are checked on the test suite too. The chatter limit applies as it is. The
   tuning bounds the *largest* saturated fraction of its ``n`` members (8 for ``tune``), which estimates the
   ``1 - 1/(n + 1)`` quantile (0.89) of the members' distribution; over the test suite's 88 members the largest
   is a far more extreme statistic (members where every law saturates, the heaviest rotors and the noisiest
   sensors, would exclude every gain), so on the test suite the same quantile of the members' saturated
   fractions is bounded instead (:func:`saturation_quantile`; the largest member is shown beside it). The
   ``effort_trials`` (default :data:`EFFORT_TRIALS`, 4) feasible tuning trials with the lowest tuning objective
   among those on the tuning trials' front of objective against chatter (so that gains of lower effort are among
   them) are re-scored on the test suite; the one with the lowest tuning objective *on the test suite* among those
   within the limits there is this gain point (none within: "n/a", and the table says so). Choosing among ``k``
   candidates on the test suite is a selection on it, mild for small ``k``; it costs ``(k - 1)`` x members
   episodes per law (the first candidate is the tuned gains).

Statistics (:mod:`eval.stats`): per law and gain point the mean over the members with a 95 % bootstrap interval
stratified by the suite's families, the median and the interquartile mean; and, because every law runs on the
same members, **paired** comparisons: per pair the per-member log ratio of the RMS error, its geometric-mean ratio
with a stratified bootstrap interval, the median ratio, the probability of improvement, the decision (better /
worse / not distinguishable at this suite size) and the smallest ratio the suite could have detected, overall and
per family. The reference law (default ``rfac``) is compared with every other law at every gain point (overall and
per family); at the tuned gains every pair is (a matrix).

All episodes run as one sweep (:func:`eval.sweep.engine.run_sweep`: lockstep batches, Ray or a process pool).
:func:`pareto_fronts` adds, from the tuning trials (``trials.csv``), each law's front of tracking error against
control effort (current chatter, and peak current) over its searched gain space (:mod:`eval.pareto`). With
``robustness`` (a folder of ``rfac-bench robustness``) the verdict embeds its margins table
(:func:`eval.robustness.margins_markdown`).

Outputs in ``out``: ``verdict.md`` and ``verdict.json`` (every table's data, per-member values included), the
sweep's files under ``episodes/``, and with trials ``pareto-chatter.png``, ``pareto-peak.png``, ``pareto.md``.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rfac_gym.io import atomic_write_text, to_jsonable

from .policy_files import load_tuned
from .stats import (
    BETTER,
    LEVEL,
    METHOD,
    MIN_N,
    N_RESAMPLES,
    TOO_FEW,
    UNDECIDED,
    WORSE,
    Paired,
    Summary,
    paired,
    summarize,
)
from .tables import ReportError, Run
from .tuning import (
    _failed,
    _quiet,
    check_laws,
    law_file_name,
    matched_description,
    matched_gains,
    paper_gains,
    suite_reference,
    tunable_laws,
)

__all__ = [
    "GAIN_POINTS",
    "EFFORT_TRIALS",
    "saturation_quantile",
    "VerdictResult",
    "verdict",
    "pareto_fronts",
    "effort_candidates",
    "SHORT",
]

#: The gain points of the verdict, in table order (``effort``: the tuned gains within the effort limits on test).
GAIN_POINTS: tuple[str, ...] = ("paper", "matched", "tuned", "effort")
#: Tuning trials per law re-scored on the test suite for the ``effort`` gain point (module docstring).
EFFORT_TRIALS: int = 4


def saturation_quantile(tune_members: int) -> float:
    """The quantile of the members' saturated fractions bounded on the test suite: ``1 - 1/(n + 1)`` for a tuning
    suite of ``n`` members, whose largest member's fraction the tuning bounded (module docstring) [-]."""
    return 1.0 - 1.0 / (max(1, int(tune_members)) + 1.0)


#: Short forms of the decisions in the wide tables.
SHORT: dict[str, str] = {BETTER: "better", WORSE: "worse", UNDECIDED: "~", TOO_FEW: "few"}
_LABELS = {
    "paper": "paper gains",
    "matched": "matched bandwidth",
    "tuned": "tuned gains",
    "effort": "tuned, within the effort limits on the test suite",
}


def _f(v: Any, fmt: str = "{:.3g}") -> str:
    try:
        x = float(v)
    except (TypeError, ValueError):
        return "n/a"
    return fmt.format(x) if math.isfinite(x) else "n/a"


def _kw_text(kw: Mapping[str, Any] | None) -> str:
    if kw is None:
        return "n/a"
    if not kw:
        return "the defaults"

    def one(v: Any) -> str:
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(one(x) for x in v) + "]"
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)

    return ", ".join(f"{k}={one(v)}" for k, v in kw.items())


@dataclass
class VerdictResult:
    """Everything the verdict found (also ``verdict.json``; :meth:`from_json` reads it back).

    Attributes:
        suite: the held-out suite's name; omega [rad/s], zeta: the matched error dynamics.
        rows: one per law and gain point: ``law``, ``gains``, ``keywords``, ``members`` (run), ``broken``
            (diverged or failed), ``failed`` (could not run), ``ee_rms`` (a :class:`eval.stats.Summary` dict of the
            RMS error [mm]), ``ee_rms_mm`` / ``_low`` / ``_high`` (its mean and interval), ``current_chatter_a``
            (mean [A]), ``current_peak_a`` (largest [A]), ``saturation_fraction`` (largest of a member [-]), and
            ``per_member`` (the members' values, in :attr:`member_names` order).
        pairs: :class:`eval.stats.Paired` dicts with ``gains`` and ``family`` (``"all"`` or a family).
        effort: per law, the re-scored tuning trials and the one chosen (module docstring).
        reference: the law compared with every other; families: the suite's families in order; member_names,
            member_families: the members; robustness: the embedded margins table (Markdown) or None.
    """

    suite: str
    omega: float
    zeta: float
    rows: list[dict[str, Any]] = field(default_factory=list)
    pairs: list[dict[str, Any]] = field(default_factory=list)
    effort: dict[str, Any] = field(default_factory=dict)
    reference: str | None = None
    families: list[str] = field(default_factory=list)
    member_names: list[str] = field(default_factory=list)
    member_families: list[str] = field(default_factory=list)
    limits: dict[str, float] = field(default_factory=dict)
    robustness: str | None = None
    path: Path | None = None

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> VerdictResult:
        """The result of a ``verdict.json`` (older files without pairs or effort give only the three-way table)."""
        return cls(
            str(data.get("suite")),
            float(data.get("omega", math.nan)),
            float(data.get("zeta", math.nan)),
            list(data.get("rows", [])),
            list(data.get("pairs", [])),
            dict(data.get("effort", {})),
            data.get("reference"),
            list(data.get("families", [])),
            list(data.get("member_names", [])),
            list(data.get("member_families", [])),
            dict(data.get("limits", {})),
            (data.get("robustness") or {}).get("markdown") if isinstance(data.get("robustness"), Mapping) else None,
        )

    # -- tables ------------------------------------------------------------------------------------------------
    def laws(self) -> list[str]:
        """The laws, in table order."""
        return list(dict.fromkeys(r["law"] for r in self.rows))

    def _row(self, law: str, gains: str) -> dict[str, Any] | None:
        for r in self.rows:
            if r["law"] == law and r["gains"] == gains:
                return r
        return None

    def three_way(self) -> str:
        """Per law and gain point: the mean RMS error with its interval, median and IQM, chatter and saturation."""
        points = [g for g in GAIN_POINTS if any(r["gains"] == g for r in self.rows)]
        n = max((int(r.get("members", 0)) for r in self.rows), default=0)
        head = (
            "| law | "
            + " | ".join(f"{_LABELS[g]}: RMS error [mm] | chatter [A] | saturated [%]" for g in points)
            + " |"
        )
        lines = [
            f"Suite `{self.suite}` ({n} members), one episode per member; matched bandwidth: omega = {self.omega:g} "
            f"rad/s, zeta = {self.zeta:g}. RMS error: the mean over the members with its {METHOD}, then the median "
            "and the interquartile mean (IQM); chatter: the mean RMS step-to-step change of the current; saturated: "
            "the largest fraction of saturated steps of a member.",
            "",
            head,
            "|---|" + "---:|---:|---:|" * len(points),
        ]
        for law in self.laws():
            cells = []
            for g in points:
                r = self._row(law, g)
                if r is None:
                    cells += ["n/a", "", ""]
                    continue
                cells += [
                    _error_cell(r),
                    _f(r.get("current_chatter_a")),
                    _f(100 * float(r["saturation_fraction"]), "{:.1f}"),
                ]
            lines.append(f"| `{law}` | " + " | ".join(cells) + " |")
        return "\n".join(lines) + "\n"

    def _pair(self, a: str, b: str, gains: str, family: str = "all") -> Paired | None:
        for p in self.pairs:
            if p["gains"] == gains and p["family"] == family:
                if p["a"] == a and p["b"] == b:
                    return Paired.from_dict(p)
                if p["a"] == b and p["b"] == a:
                    return _flip(Paired.from_dict(p))
        return None

    def paired_table(self) -> str:
        """The reference law against every other law at every gain point, over all members."""
        ref = self.reference
        if ref is None or not self.pairs:
            return ""
        lines = [
            f"`{ref}` against every other law on the same {len(self.member_names)} members of `{self.suite}`: "
            f"ratio = {ref}'s RMS error / the other's, per member; the geometric-mean ratio with its {METHOD}; "
            f"below 1 `{ref}` is better. P(better): the fraction of members where `{ref}`'s error is smaller. "
            "Decision from the interval; detectable: the smallest ratio (or its inverse) this suite could have told "
            "from 1 under the spread observed (eval.stats).",
            "",
            "| gains | against | members | ratio (95 % CI) | median ratio | P(better) | wins / losses | decision | "
            "detectable |",
            "|---|---|---:|---:|---:|---:|---:|---|---:|",
        ]
        for g in GAIN_POINTS:
            for law in self.laws():
                if law == ref:
                    continue
                p = self._pair(ref, law, g)
                if p is None:
                    continue
                out = f", {len(p.left_out)} left out" if p.left_out else ""
                lines.append(
                    f"| {_LABELS[g]} | `{law}` | {p.n}{out} | {p.cell()} | {_f(p.median_ratio)} | "
                    f"{_f(p.p_better, '{:.2f}')} | {p.wins} / {p.losses} | {p.decision} | {_f(p.detectable)} |"
                )
        return "\n".join(lines) + "\n"

    def families_table(self, gains: str = "tuned") -> str:
        """Per family at one gain point: each law's mean RMS error, and the reference law's ratio to each other."""
        ref = self.reference
        if not self.families or ref is None:
            return ""
        fams = [f for f in self.families]
        counts = {f: sum(1 for x in self.member_families if x == f) for f in fams}
        lines = [
            f"Per family of `{self.suite}`, at the {_LABELS[gains]}: the mean RMS error [mm] of each law over the "
            f"family's members, then `{ref}`'s geometric-mean ratio to each other law there (below 1: `{ref}` is "
            f"better) with the decision of its {100 * LEVEL:.0f} % bootstrap interval (better / worse / ~ not "
            f"distinguishable / few: fewer than {MIN_N} members compared).",
            "",
            "| | " + " | ".join(f"{f} ({counts[f]})" for f in fams) + " | all |",
            "|---|" + "---:|" * (len(fams) + 1),
        ]
        idx = {f: [i for i, x in enumerate(self.member_families) if x == f] for f in fams}
        for law in self.laws():
            r = self._row(law, gains)
            if r is None:
                continue
            vals = np.asarray(r.get("per_member", {}).get("ee_rms_mm", []), dtype=np.float64)
            cells = [
                _f(np.nanmean(vals[idx[f]])) if vals.size and np.any(np.isfinite(vals[idx[f]])) else "n/a" for f in fams
            ]
            lines.append(f"| `{law}` [mm] | " + " | ".join(cells) + f" | {_f(r.get('ee_rms_mm'))} |")
        for law in self.laws():
            if law == ref:
                continue
            cells = []
            for f in [*fams, "all"]:
                p = self._pair(ref, law, gains, f)
                cells.append("n/a" if p is None or p.n == 0 else f"{_f(p.ratio, '{:.2g}')} {SHORT[p.decision]}")
            lines.append(f"| {ref} / `{law}` | " + " | ".join(cells) + " |")
        return "\n".join(lines) + "\n"

    def matrix(self, gains: str = "tuned") -> str:
        """Every pair at one gain point: the row law's geometric-mean ratio to the column law's, and the decision."""
        laws = [law for law in self.laws() if self._row(law, gains) is not None]
        if len(laws) < 2 or not self.pairs:
            return ""
        lines = [
            f"Every pair at the {_LABELS[gains]} on all members of `{self.suite}`: the row law's RMS error over the "
            "column law's, geometric mean over the members, and the decision of its interval (better: the row law "
            "is better; ~: not distinguishable at this suite size).",
            "",
            "| | " + " | ".join(f"`{b}`" for b in laws) + " |",
            "|---|" + "---:|" * len(laws),
        ]
        for a in laws:
            cells = []
            for b in laws:
                p = None if a == b else self._pair(a, b, gains)
                cells.append("" if p is None else f"{_f(p.ratio, '{:.2g}')} {SHORT[p.decision]}")
            lines.append(f"| `{a}` | " + " | ".join(cells) + " |")
        return "\n".join(lines) + "\n"

    def effort_table(self) -> str:
        """Per law: the tuned gains on the tuning suite and on the test suite, and the re-scored trial within the
        effort limits on the test suite."""
        if not self.effort:
            return ""
        lim = self.limits
        k = max((len(v.get("candidates", [])) for v in self.effort.values()), default=0)
        q = float(lim.get("saturation_quantile", 1.0))
        lines = [
            f"Effort held on the test suite: the tuning's limits checked on `{self.suite}`: mean chatter <= "
            f"{_f(lim.get('chatter_max'))} A, and saturated steps <= "
            f"{_f(100 * float(lim.get('saturation_max', math.nan)), '{:.0f}')} % at the {100 * q:.0f}th percentile "
            "of the members (the tuning bounded the largest of its members, which estimates that quantile; "
            "eval.verdict). Up to "
            f"{k} feasible tuning trials per law (the lowest tuning objective on the tuning trials' front of "
            "objective against chatter; the first is the tuned gains) re-scored there; the chosen one has the lowest "
            "objective on the test suite among those within the limits. Saturated: that percentile (the largest "
            "member in brackets).",
            "",
            "| law | tuned on tune: RMS [mm], chatter [A], saturated [%] | tuned on test: RMS [mm], chatter [A], "
            "saturated [%] | within the limits on test | chosen trial | its keywords | its RMS error on test [mm] |",
            "|---|---:|---:|---|---:|---|---:|",
        ]
        for law, e in self.effort.items():
            cands = e.get("candidates", [])
            if not cands:
                lines.append(f"| `{law}` | n/a | n/a | {e.get('note', 'no tuning trials')} | | | |")
                continue
            best = cands[0]
            tune_cell = (
                f"{_f(best['tune']['ee_rms_mm'])}, {_f(best['tune']['current_chatter_a'])}, "
                f"{_f(100 * float(best['tune']['saturation_fraction']), '{:.1f}')}"
            )
            test_cell = (
                f"{_f(best['test']['ee_rms_mm'])}, {_f(best['test']['current_chatter_a'])}, "
                f"{_f(100 * float(best['test']['saturation_fraction']), '{:.1f}')} "
                f"({_f(100 * float(best['test'].get('saturation_max_member', math.nan)), '{:.0f}')})"
            )
            n_ok = sum(1 for c in cands if c["test"]["within"])
            chosen = e.get("chosen")
            r = self._row(law, "effort")
            if chosen is None or r is None:
                lines.append(f"| `{law}` | {tune_cell} | {test_cell} | 0 of {len(cands)} | none | | n/a |")
                continue
            lines.append(
                f"| `{law}` | {tune_cell} | {test_cell} | {n_ok} of {len(cands)} | {chosen['trial']} | "
                f"{_kw_text(chosen['keywords'])} | {_error_cell(r, brief=True)} |"
            )
        return "\n".join(lines) + "\n"

    def markdown(self) -> str:
        """``verdict.md``: every table, then the robustness margins if embedded."""
        parts = [self.three_way(), self.effort_table(), self.paired_table(), self.families_table(), self.matrix()]
        if self.robustness:
            parts.append("Robustness margins (rfac-bench robustness):\n\n" + self.robustness.strip() + "\n")
        return "\n".join(p for p in parts if p)


def _flip(p: Paired) -> Paired:
    """``b`` against ``a``: the ratios inverted, wins and losses swapped."""
    inv = {BETTER: WORSE, WORSE: BETTER}
    return Paired(
        p.b,
        p.a,
        p.n,
        p.left_out,
        1.0 / p.ratio if p.ratio else math.inf,
        1.0 / p.high if p.high else math.nan,
        1.0 / p.low if p.low else math.nan,
        1.0 / p.median_ratio if p.median_ratio else math.inf,
        1.0 - p.p_better,
        1.0 - p.p_high,
        1.0 - p.p_low,
        p.losses,
        p.wins,
        p.ties,
        p.detectable,
        inv.get(p.decision, p.decision),
        p.level,
    )


def _error_cell(r: Mapping[str, Any], brief: bool = False) -> str:
    """A row's RMS error: ``mean (low .. high)<br>median M, IQM Q``, and how many members broke."""
    if "ee_rms" in r:
        s = Summary.from_dict(r["ee_rms"])
        text = s.cell()
        if not brief and s.n:
            text += f"<br>median {_f(s.median)}, IQM {_f(s.iqm)}"
    else:  # a verdict.json of an older version
        text = _f(r.get("ee_rms_mm"))
        if math.isfinite(float(r.get("ee_rms_mm_low", math.nan))):
            text += f" ({_f(r['ee_rms_mm_low'])} .. {_f(r['ee_rms_mm_high'])})"
    if r.get("broken"):
        text += f", {r['broken']} of {r['members']} diverged or failed"
    return text


def _tuned(tuned: str | os.PathLike[str] | None, law: str) -> dict[str, Any] | None:
    if tuned is None:
        return None
    path = Path(tuned) / f"tuned-{law_file_name(law)}.toml"
    if not path.is_file():
        return None
    name, kw = load_tuned(path)
    if name != law:
        raise ValueError(f"{str(path)!r} holds a tuned {name!r}, not {law!r}")
    return kw


def _tune_info(tuned: str | os.PathLike[str] | None) -> dict[str, Any]:
    if tuned is None:
        return {}
    path = Path(tuned) / "tune.json"
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def _law_trials(tuned: str | os.PathLike[str], law: str) -> list[dict[str, Any]]:
    """The tuning trials of one law: ``<law>/trials.json`` (or its rows of ``trials.csv``), each with its exact
    ``keywords`` (older runs: rebuilt from the ``kw.*`` columns)."""
    folder = Path(tuned)
    rows: list[dict[str, Any]] = []
    path = folder / law_file_name(law) / "trials.json"
    if path.is_file():
        rows = json.loads(path.read_text(encoding="utf-8"))
    elif (folder / "trials.csv").is_file():
        import pandas as pd

        table = pd.read_csv(folder / "trials.csv")
        rows = [r for r in table.to_dict("records") if r.get("law") == law]
    out = []
    for r in rows:
        kw = r.get("keywords")
        if isinstance(kw, str):
            kw = json.loads(kw)
        if not isinstance(kw, dict):
            kw = {k[3:]: v for k, v in r.items() if k.startswith("kw.") and not _nan(v)}
        out.append({**r, "keywords": kw, "objective": float(r.get("objective", r.get("ee_rms_mm", math.nan)))})
    return out


def _nan(v: Any) -> bool:
    return v is None or (isinstance(v, float) and math.isnan(v))


def effort_candidates(trials: Sequence[Mapping[str, Any]], k: int = EFFORT_TRIALS) -> list[Mapping[str, Any]]:
    """The tuning trials re-scored on the test suite (module docstring): among the feasible trials those on the
    front of objective against mean chatter (no other feasible trial has both a lower objective and lower chatter),
    the ``k`` with the lowest objective, in that order (the tuned trial first); identical keywords once."""
    ok = [t for t in trials if t.get("feasible") and math.isfinite(float(t["objective"]))]
    front = [
        t
        for t in ok
        if not any(
            o["objective"] <= t["objective"]
            and o["current_chatter_a"] <= t["current_chatter_a"]
            and (o["objective"] < t["objective"] or o["current_chatter_a"] < t["current_chatter_a"])
            for o in ok
        )
    ]
    out: list[Mapping[str, Any]] = []
    seen: set[str] = set()
    for t in sorted(front, key=lambda t: (t["objective"], t["trial"])):
        key = json.dumps(to_jsonable(t["keywords"]), sort_keys=True)
        if key not in seen:
            seen.add(key)
            out.append(t)
        if len(out) >= k:
            break
    return out


def _member_values(records: Sequence[Mapping[str, Any]], names: Sequence[str]) -> dict[str, list[Any]]:
    """Per member (in ``names`` order): RMS and max error [mm], chatter [A], peak current [A], saturation [-],
    diverged and failed flags (a member without a row counts as failed)."""
    by = {str(r.get("member")): r for r in records}

    def num(r: Mapping[str, Any] | None, key: str) -> float:
        if r is None or _failed(r):
            return math.nan
        v = r.get(key)
        try:
            return float(v) if v is not None else math.nan
        except (TypeError, ValueError):
            return math.nan

    out: dict[str, list[Any]] = {
        k: []
        for k in (
            "ee_rms_mm",
            "ee_max_mm",
            "current_chatter_a",
            "current_peak_a",
            "saturation_fraction",
            "diverged",
            "failed",
        )
    }
    for name in names:
        r = by.get(name)
        failed = r is None or _failed(r)
        out["ee_rms_mm"].append(num(r, "ee_rms_mm"))
        out["ee_max_mm"].append(num(r, "ee_max_mm"))
        out["current_chatter_a"].append(num(r, "current_chatter_a"))
        out["current_peak_a"].append(float(np.fmax(num(r, "current_peak_a_1"), num(r, "current_peak_a_2"))))
        out["saturation_fraction"].append(num(r, "saturation_fraction"))
        div = num(r, "diverged")
        out["diverged"].append(bool(not failed and (div > 0 or not math.isfinite(num(r, "ee_rms_mm")))))
        out["failed"].append(bool(failed))
    return out


def _test_score(values: Mapping[str, Sequence[Any]], limits: Mapping[str, float], objective: str) -> dict[str, Any]:
    """A candidate's objective and effort on the test suite, as the tuning scores a trial (broken: infeasible)."""
    from .tuning import OBJECTIVES, PENALTY_MM

    err = np.asarray(values["ee_rms_mm"], dtype=np.float64)
    chat = np.asarray(values["current_chatter_a"], dtype=np.float64)
    sat = np.asarray(values["saturation_fraction"], dtype=np.float64)
    ran = ~np.asarray(values["failed"], dtype=bool)
    broken = bool(np.any(np.asarray(values["diverged"], dtype=bool)) or not np.all(np.isfinite(err[ran])))
    e = err[ran & np.isfinite(err)]
    goal = PENALTY_MM if broken or not e.size else float(OBJECTIVES.get(objective, OBJECTIVES["mean"])[0](e))
    chatter = float(np.nanmean(chat[ran])) if np.any(ran) else math.inf
    q = float(limits.get("saturation_quantile", 1.0))
    saturation = float(np.nanquantile(sat[ran], q)) if np.any(ran) else 1.0
    within = (
        not broken
        and chatter <= float(limits.get("chatter_max", math.inf))
        and saturation <= float(limits.get("saturation_max", 1.0))
    )
    return {
        "objective": goal,
        "ee_rms_mm": float(np.mean(e)) if e.size else math.nan,
        "current_chatter_a": chatter,
        "saturation_fraction": saturation,
        "saturation_max_member": float(np.nanmax(sat[ran])) if np.any(ran) else 1.0,
        "broken": broken,
        "within": bool(within),
    }


def verdict(
    tuned: str | os.PathLike[str] | None,
    suite: Any = "test",
    out: str | os.PathLike[str] = "rfac-bench-runs/verdict",
    *,
    laws: Sequence[str] | None = None,
    omega: float = 20.0,
    zeta: float = 1.0,
    reference: str | None = None,
    effort_trials: int = EFFORT_TRIALS,
    robustness: str | os.PathLike[str] | None = None,
    n_resamples: int = N_RESAMPLES,
    seed: int = 0,
    jobs: int | None = None,
    address: str | None = None,
    engine: str | None = None,
    resume: bool = False,
    progress: bool = False,
) -> VerdictResult:
    """Run the comparisons (module docstring) and write ``out/verdict.md`` and ``verdict.json``.

    Args:
        tuned: a folder of ``rfac-bench tune`` (``tuned-<law>.toml``, ``tune.json``, ``<law>/trials.json``), or
            None (no tuned and effort gain points).
        suite: the held-out suite (name or file); laws: which laws (default every registered law with a
            ``search_space``, :func:`eval.tuning.tunable_laws`: built-ins and plugins).
        omega [rad/s], zeta: the matched error dynamics (laws that cannot realise ``zeta`` are left out of that
            column, with the reason in ``verdict.json``).
        reference: the law compared with every other (default ``rfac`` if compared, else the first law).
        effort_trials: tuning trials per law re-scored on the suite for the ``effort`` gain point (0: none).
        robustness: a folder of ``rfac-bench robustness`` whose margins table is embedded (or None).
        n_resamples, seed: of every bootstrap (:mod:`eval.stats`).
        jobs, address, engine, resume, progress: as :func:`eval.sweep.engine.run_sweep`.

    Raises:
        ValueError: before any episode: an unknown law or reference, a bad tuned file, a bad suite, a bad
            ``effort_trials``, a robustness folder that cannot be read (or :mod:`eval.robustness` missing).
    """
    from .axes import _canonical
    from .suites import load_suite
    from .sweep.engine import run_sweep
    from .sweep.spec import load_sweep
    from .tuning import require_sweep_extra

    require_sweep_extra("pandas", "pyarrow")
    if isinstance(effort_trials, bool) or not isinstance(effort_trials, (int, np.integer)) or effort_trials < 0:
        raise ValueError(f"effort_trials must be an integer >= 0, got {effort_trials!r}")
    the_suite = load_suite(suite)
    names = list(laws) if laws is not None else tunable_laws()
    check_laws(names)
    ref = reference if reference is not None else ("rfac" if "rfac" in names else names[0])
    if ref not in names:
        raise ValueError(f"reference {ref!r} is not among the laws compared: {', '.join(names)}")
    robust_md = None
    if robustness is not None:
        robust_md = _robustness_markdown(robustness)
    info = _tune_info(tuned)
    cons = info.get("constraints", {})
    limits = {
        "chatter_max": float(cons.get("chatter_max", 0.3)),
        "saturation_max": float(cons.get("saturation_max", 0.1)),
        "saturation_quantile": saturation_quantile(int(info.get("members", 8))),
    }
    objective = str(info.get("objective", "mean"))
    suite_ref = suite_reference(the_suite)
    member_names = the_suite.names()
    member_families = [m.family for m in the_suite.members]

    # every (law, gain point) and every candidate of the effort point, deduplicated by its keywords
    points: list[tuple[str, str, dict[str, Any]]] = []
    skipped: dict[str, str] = {}
    candidates: dict[str, list[Mapping[str, Any]]] = {}
    for law in names:
        points.append((law, "paper", paper_gains(law)))
        try:
            matched = matched_gains(law, omega, zeta)
        except ValueError as exc:
            skipped[f"{law}/matched"] = str(exc)
        else:
            if matched is None:
                skipped[f"{law}/matched"] = f"{law} declares no matched_gains"
            else:
                points.append((law, "matched", matched))
        kw = _tuned(tuned, law)
        if kw is not None:
            points.append((law, "tuned", kw))
            if effort_trials:
                candidates[law] = effort_candidates(_law_trials(tuned, law), int(effort_trials))  # type: ignore[arg-type]
                for c in candidates[law]:
                    points.append((law, f"trial-{int(c['trial'])}", dict(c["keywords"])))
        elif tuned is not None:
            skipped[f"{law}/tuned"] = f"no tuned-{law_file_name(law)}.toml in {str(tuned)!r}"
    blocks: dict[tuple[str, str], dict[str, Any]] = {}
    ident: dict[tuple[str, str], tuple[str, str]] = {}
    for law, gains, kw in points:
        fixed = to_jsonable({**kw, **_quiet(law)})
        key = (law, _canonical(fixed))
        blocks.setdefault(key, {"name": law, "fixed": fixed})
        ident[(law, gains)] = key
    spec = load_sweep(
        {
            "name": "verdict",
            "description": f"every law at the paper's, matched ({omega:g} rad/s, zeta {zeta:g}) and tuned gains",
            "suite": suite_ref,
            "policies": list(blocks.values()),
        }
    )
    owner = {c.key: (c.policy, _canonical(dict(c.policy_kwargs))) for c in spec.configs()}
    res = run_sweep(
        spec, Path(out) / "episodes", jobs=jobs, address=address, engine=engine, resume=resume, progress=progress
    )
    records: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    for r in res.table.to_dict("records"):
        k = owner.get(str(r["key"]))
        if k is not None:
            records.setdefault(k, []).append(r)
    values = {lg: _member_values(records.get(key, []), member_names) for lg, key in ident.items()}

    # the effort point: the candidates re-scored here, the best within the limits
    effort: dict[str, Any] = {}
    for law, cands in candidates.items():
        scored = []
        for c in cands:
            test = _test_score(values[(law, f"trial-{int(c['trial'])}")], limits, objective)
            tune_part = {k: float(c[k]) for k in ("objective", "ee_rms_mm", "current_chatter_a", "saturation_fraction")}
            scored.append({"trial": int(c["trial"]), "keywords": c["keywords"], "tune": tune_part, "test": test})
        ok = [s for s in scored if s["test"]["within"]]
        chosen = min(ok, key=lambda s: (s["test"]["objective"], s["trial"])) if ok else None
        effort[law] = {"candidates": scored, "chosen": chosen}
        if not scored:
            effort[law]["note"] = "no feasible tuning trial"
        if chosen is not None:
            points.append((law, "effort", dict(chosen["keywords"])))
            values[(law, "effort")] = values[(law, f"trial-{chosen['trial']}")]

    result = VerdictResult(
        the_suite.name,
        float(omega),
        float(zeta),
        reference=ref,
        families=list(dict.fromkeys(member_families)),
        member_names=member_names,
        member_families=member_families,
        effort=effort,
        limits=limits,
        robustness=robust_md,
    )
    for law, gains, kw in points:
        if gains not in GAIN_POINTS:
            continue
        v = values[(law, gains)]
        ran = [not f for f in v["failed"]]
        summ = summarize(v["ee_rms_mm"], member_families, n_resamples=n_resamples, seed=seed)
        result.rows.append(
            {
                "law": law,
                "gains": gains,
                "keywords": kw,
                "members": len(member_names),
                "ran": int(sum(ran)),
                "broken": int(sum(1 for f, d in zip(v["failed"], v["diverged"]) if f or d)),
                "failed": [n for n, f in zip(member_names, v["failed"]) if f],
                "ee_rms": summ.to_dict(),
                "ee_rms_mm": summ.mean,
                "ee_rms_mm_low": summ.low,
                "ee_rms_mm_high": summ.high,
                "ee_max_mm": float(np.nanmax(v["ee_max_mm"])) if any(ran) else math.nan,
                "current_chatter_a": float(np.nanmean(v["current_chatter_a"])) if any(ran) else math.nan,
                "current_peak_a": float(np.nanmax(v["current_peak_a"])) if any(ran) else math.nan,
                "saturation_fraction": float(np.nanmax(v["saturation_fraction"])) if any(ran) else math.nan,
                "per_member": v,
            }
        )
    result.pairs = _pairs(result, values, ref, names, n_resamples, seed)
    folder = Path(out)
    result.path = folder / "verdict.md"
    atomic_write_text(result.path, result.markdown())
    data = {
        "suite": the_suite.name,
        "suite_digest": the_suite.digest(),
        "omega": omega,
        "zeta": zeta,
        "tuned": None if tuned is None else str(tuned),
        "reference": ref,
        "objective": objective,
        "limits": limits,
        "effort_trials": int(effort_trials),
        "statistics": {"level": LEVEL, "n_resamples": int(n_resamples), "seed": int(seed), "min_n": MIN_N},
        "families": result.families,
        "member_names": member_names,
        "member_families": member_families,
        "matched_mapping": {law: matched_description(law) for law in names},
        "skipped": skipped,
        "rows": result.rows,
        "pairs": result.pairs,
        "effort": effort,
        "robustness": None if robustness is None else {"dir": str(robustness), "markdown": robust_md},
    }
    atomic_write_text(folder / "verdict.json", json.dumps(to_jsonable(data), indent=1) + "\n")
    return result


def _robustness_markdown(path: str | os.PathLike[str]) -> str:
    """The margins table of a robustness run (:func:`eval.robustness.margins_markdown`), checked before any work."""
    try:
        from .robustness import margins_markdown
    except ImportError as exc:
        raise ValueError(
            f"--robustness needs eval.robustness (rfac-bench robustness), which is not available: {exc}"
        ) from None
    if not Path(path).exists():
        raise ValueError(f"robustness folder {str(path)!r} does not exist; give the --out of rfac-bench robustness")
    try:
        return str(margins_markdown(path))
    except (OSError, KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"robustness folder {str(path)!r} cannot be read: {exc}") from exc


def _pairs(
    result: VerdictResult,
    values: Mapping[tuple[str, str], Mapping[str, Sequence[Any]]],
    ref: str,
    laws: Sequence[str],
    n_resamples: int,
    seed: int,
) -> list[dict[str, Any]]:
    """The paired comparisons: the reference against every law at every gain point, overall and per family; and
    every pair at the tuned gains (or the paper's without a tuned column) overall."""
    names, fams = result.member_names, result.member_families
    out: list[dict[str, Any]] = []

    def add(a: str, b: str, gains: str, family: str) -> None:
        va, vb = values[(a, gains)], values[(b, gains)]
        idx = [i for i, f in enumerate(fams) if family == "all" or f == family]

        def pick(key: str, v: Mapping[str, Sequence[Any]]) -> list[Any]:
            col = v[key]
            return [col[i] for i in idx]

        p = paired(
            pick("ee_rms_mm", va),
            pick("ee_rms_mm", vb),
            [fams[i] for i in idx] if family == "all" else None,
            names=[names[i] for i in idx],
            broken_a=pick("diverged", va),
            broken_b=pick("diverged", vb),
            labels=(a, b),
            n_resamples=n_resamples,
            seed=seed,
        )
        out.append({**p.to_dict(), "gains": gains, "family": family})

    for gains in GAIN_POINTS:
        if (ref, gains) not in values:
            continue
        for law in laws:
            if law == ref or (law, gains) not in values:
                continue
            for family in ["all", *result.families]:
                add(ref, law, gains, family)
    grid = "tuned" if any((law, "tuned") in values for law in laws) else "paper"
    present = [law for law in laws if (law, grid) in values]
    for i, a in enumerate(present):
        for b in present[i + 1 :]:
            if ref in (a, b):
                continue  # already there
            add(a, b, grid, "all")
    return out


def pareto_fronts(trials_csv: str | os.PathLike[str], out: str | os.PathLike[str]) -> dict[str, Any]:
    """Each law's Pareto front of mean RMS error [mm] against effort (mean current chatter [A]; largest peak current
    [A]) over its tuning trials (``trials.csv`` of ``rfac-bench tune``; diverged or failed trials left out).

    Writes ``pareto-chatter.png``, ``pareto-peak.png`` and ``pareto.md`` (the fronts' points, which front dominates
    which, and where fronts cross) into ``out``; returns ``{"fronts": ..., "dominance": ..., "crossings": ...}`` for
    the chatter fronts.
    """
    import pandas as pd

    from .pareto import crossings, dominance, front, front_table, plot_fronts

    table = pd.read_csv(trials_csv)
    ok = table[~table["broken"].astype(bool)]
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    text = ["# Pareto fronts of the tuning trials", ""]
    summary: dict[str, Any] = {}
    for effort, fname, label in (
        ("current_chatter_a", "pareto-chatter.png", "current chatter [A]"),
        ("current_peak_a", "pareto-peak.png", "peak current [A]"),
    ):
        fronts = front(ok, effort, "ee_rms_mm", group="law")
        plot_fronts(fronts, effort, "ee_rms_mm", folder / fname, title=f"RMS error [mm] against {label}", logx=True)
        dom = dominance(fronts, effort, "ee_rms_mm")
        cross = {
            f"{a} / {b}": crossings(fronts[a], fronts[b], effort, "ee_rms_mm")
            for (a, b), rel in dom.items()
            if rel == "crosses" and a < b
        }
        kw_cols = [c for c in ok.columns if c.startswith("kw.")]
        text += [f"## Error against {label}", "", front_table(fronts, effort, "ee_rms_mm", kw_cols), ""]
        doms = sorted(f"`{a}` dominates `{b}`" for (a, b), rel in dom.items() if rel == "dominates")
        text += ["Dominance: " + ("; ".join(doms) if doms else "no front dominates another") + ".", ""]
        if cross:
            text += [
                "Crossings (effort where the better law changes): "
                + "; ".join(f"{k} at {', '.join(f'{x:.3g}' for x in v)}" for k, v in cross.items())
                + ".",
                "",
            ]
        if effort == "current_chatter_a":
            summary = {
                "fronts": {k: v.to_dict("records") for k, v in fronts.items()},
                "dominance": {f"{a} / {b}": rel for (a, b), rel in dom.items()},
                "crossings": cross,
            }
    atomic_write_text(folder / "pareto.md", "\n".join(text) + "\n")
    return summary


# -- the tables of rfac-bench report (eval.report.TABLES) ----------------------------------------
def _part(run: Run, method: str, what: str) -> str:
    text = str(getattr(VerdictResult.from_json(run.data), method)())
    if not text:
        raise ReportError(f"verdict run {str(run.path)!r} has no {what} (made by an older rfac-bench verdict?)")
    return text


def render_three_way(run: Run) -> str:
    """``three-way``: every law at paper, matched and tuned gains (:meth:`VerdictResult.three_way`)."""
    return str(VerdictResult.from_json(run.data).three_way())


def render_effort(run: Run) -> str:
    """``effort``: :meth:`VerdictResult.effort_table`."""
    return _part(run, "effort_table", "effort table")


def render_paired(run: Run) -> str:
    """``paired``: :meth:`VerdictResult.paired_table`."""
    return _part(run, "paired_table", "paired comparisons")


def render_families(run: Run) -> str:
    """``families``: :meth:`VerdictResult.families_table`."""
    return _part(run, "families_table", "per-family table")


def render_matrix(run: Run) -> str:
    """``matrix``: :meth:`VerdictResult.matrix`."""
    return _part(run, "matrix", "pair matrix")


def render_robustness(run: Run) -> str:
    """``robustness``: the robustness margins embedded with ``verdict --robustness``."""
    text = VerdictResult.from_json(run.data).robustness
    if not text:
        raise ReportError(f"verdict run {str(run.path)!r} embeds no robustness margins (run it with --robustness DIR)")
    return str(text).strip() + "\n"


def render_pareto(run: Run) -> str:
    """``pareto``: the run's ``pareto.md`` (written with ``--tuned``), its headings in bold."""
    path = run.path.parent / "pareto.md"
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ReportError(f"verdict folder {str(run.path.parent)!r} has no pareto.md (run it with --tuned)") from exc
    lines = [f"**{ln[3:]}**" if ln.startswith("## ") else ln for ln in text.splitlines() if not ln.startswith("# ")]
    return "\n".join(lines).strip() + "\n"

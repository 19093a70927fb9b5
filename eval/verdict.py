"""The fair verdict (``rfac-bench verdict``): every law at three gain points on a held-out suite, and Pareto fronts.

Three comparisons in one table, on a suite the tuning never saw (default ``test``), with 95 % Student-t intervals
over the suite's members (one episode per member, each with its own seed):

1. every law at the paper's gains (its defaults, :func:`eval.tuning.paper_gains`);
2. at matched error-dynamics bandwidth: each law's feedback set to the same natural frequency ``omega`` and damping
   ``zeta`` where its structure allows (:func:`eval.tuning.matched_gains`, the mapping per law in
   each law's ``matched_gains`` docstring; "n/a" for a law without one);
3. at its tuned gains (the ``tuned-<law>.toml`` files of ``rfac-bench tune``, found on the ``tune`` suite under the
   same budget and effort constraints).

All of it runs as one sweep (:func:`eval.sweep.engine.run_sweep`). :func:`pareto_fronts` adds, from the tuning
trials (``trials.csv``), each law's front of tracking error against control effort (current chatter, and peak
current) over its searched gain space, which law's front dominates which, and where fronts cross
(:mod:`eval.pareto`).

Outputs in ``out``: ``verdict.md`` and ``verdict.json`` (the table), the sweep's files, and with trials
``pareto-chatter.png``, ``pareto-peak.png``, ``pareto.md``.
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

__all__ = ["GAIN_POINTS", "VerdictResult", "verdict", "pareto_fronts", "interval"]

#: The three gain points of the verdict, in table order.
GAIN_POINTS: tuple[str, ...] = ("paper", "matched", "tuned")


def interval(values: Sequence[float], level: float = 0.95) -> tuple[float, float, float]:
    """``(mean, low, high)``: :func:`eval.metrics.mean_interval` flattened (no interval: low = high = NaN)."""
    from .metrics import mean_interval

    m, ci, _ = mean_interval(np.asarray(values, dtype=np.float64), level)
    return (m, ci[0], ci[1]) if ci is not None else (m, math.nan, math.nan)


@dataclass
class VerdictResult:
    """The three-way table: ``rows`` (one per law and gain point: keywords, mean and interval of the RMS error [mm],
    mean chatter [A], largest peak current [A] and saturation [-] over the suite's members), ``path`` (verdict.md)."""

    suite: str
    omega: float
    zeta: float
    rows: list[dict[str, Any]] = field(default_factory=list)
    path: Path | None = None

    def markdown(self) -> str:
        """The table as Markdown: per law, each gain point's mean RMS error with its 95 % interval, chatter and
        saturation."""
        laws = list(dict.fromkeys(r["law"] for r in self.rows))
        by = {(r["law"], r["gains"]): r for r in self.rows}
        head = (
            "| law | "
            + " | ".join(f"{g} gains: RMS error [mm] (95 % CI) | chatter [A] | saturated [%]" for g in GAIN_POINTS)
            + " |"
        )
        lines = [
            f"Suite `{self.suite}`, one episode per member; matched bandwidth: omega = {self.omega:g} rad/s, "
            f"zeta = {self.zeta:g}. Mean over the members, 95 % Student-t interval over them; chatter = mean "
            "RMS step-to-step change of the current; saturated = the largest fraction of saturated steps of a member.",
            "",
            head,
            "|---|" + "---:|---:|---:|" * len(GAIN_POINTS),
        ]
        for law in laws:
            cells = []
            for g in GAIN_POINTS:
                r = by.get((law, g))
                if r is None:
                    cells += ["n/a", "", ""]
                    continue
                ci = (
                    ""
                    if not math.isfinite(r["ee_rms_mm_low"])
                    else f" ({r['ee_rms_mm_low']:.3g} .. {r['ee_rms_mm_high']:.3g})"
                )
                bad = f", {r['broken']} of {r['members']} diverged or failed" if r["broken"] else ""
                cells += [
                    f"{r['ee_rms_mm']:.3g}{ci}{bad}",
                    f"{r['current_chatter_a']:.3g}",
                    f"{100 * r['saturation_fraction']:.1f}",
                ]
            lines.append(f"| `{law}` | " + " | ".join(cells) + " |")
        return "\n".join(lines) + "\n"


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


def verdict(
    tuned: str | os.PathLike[str] | None,
    suite: Any = "test",
    out: str | os.PathLike[str] = "rfac-bench-runs/verdict",
    *,
    laws: Sequence[str] | None = None,
    omega: float = 20.0,
    zeta: float = 1.0,
    jobs: int | None = None,
    address: str | None = None,
    engine: str | None = None,
    resume: bool = False,
    progress: bool = False,
) -> VerdictResult:
    """Run the three comparisons (module docstring) and write ``out/verdict.md`` and ``verdict.json``.

    Args:
        tuned: a folder of ``tuned-<law>.toml`` files (``rfac-bench tune --out``), or None (no tuned column).
        suite: the held-out suite (name or file); laws: which laws (default every registered law with a
            ``search_space``, :func:`eval.tuning.tunable_laws`: built-ins and plugins).
        omega [rad/s], zeta: the matched error dynamics (laws that cannot realise ``zeta`` are left out of that
            column, with the reason in ``verdict.json``).
        jobs, address, engine, resume, progress: as :func:`eval.sweep.engine.run_sweep`.

    Raises:
        ValueError: an unknown law, a bad tuned file, a bad suite.
    """
    from .suites import load_suite
    from .sweep.engine import run_sweep
    from .sweep.spec import load_sweep
    from .tuning import require_sweep_extra

    require_sweep_extra("pandas", "pyarrow")
    the_suite = load_suite(suite)
    names = list(laws) if laws is not None else tunable_laws()
    check_laws(names)
    suite_ref = suite_reference(the_suite)
    blocks: list[tuple[str, str, dict[str, Any]]] = []
    skipped: dict[str, str] = {}
    for law in names:
        blocks.append((law, "paper", paper_gains(law)))
        try:
            matched = matched_gains(law, omega, zeta)
        except ValueError as exc:
            skipped[f"{law}/matched"] = str(exc)
        else:
            if matched is None:
                skipped[f"{law}/matched"] = f"{law} declares no matched_gains"
            else:
                blocks.append((law, "matched", matched))
        kw = _tuned(tuned, law)
        if kw is not None:
            blocks.append((law, "tuned", kw))
        elif tuned is not None:
            skipped[f"{law}/tuned"] = f"no tuned-{law_file_name(law)}.toml in {str(tuned)!r}"
    # each block's episodes, found by its configuration keys (a block is its own one-policy spec)
    keys: dict[str, tuple[str, str]] = {}
    policies = []
    for law, gains, kw in blocks:
        block = {"name": law, "fixed": {**kw, **_quiet(law)}}
        policies.append(block)
        one = load_sweep({"name": "verdict-block", "suite": suite_ref, "policies": [block]})
        for c in one.configs():
            keys[c.key] = (law, gains)
    spec = {
        "name": "verdict",
        "description": f"every law at the paper's, matched ({omega:g} rad/s, zeta {zeta:g}) and tuned gains",
        "suite": suite_ref,
        "policies": policies,
    }
    res = run_sweep(
        spec, Path(out) / "episodes", jobs=jobs, address=address, engine=engine, resume=resume, progress=progress
    )
    groups: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    for r in res.table.to_dict("records"):
        k = keys.get(str(r["key"]))
        if k is not None:
            groups.setdefault(k, []).append(r)
    result = VerdictResult(the_suite.name, float(omega), float(zeta))
    for law, gains, kw in blocks:
        rows = groups.get((law, gains), [])

        def col(name: str, rows: Sequence[Mapping[str, Any]] = rows) -> list[float]:
            return [float(r[name]) if r.get(name) is not None else math.nan for r in rows]

        broken = sum(1 for r in rows if _failed(r) or float(r.get("diverged") or 0) > 0)
        m, lo, hi = interval(col("ee_rms_mm"))
        peaks = [max(a, b) for a, b in zip(col("current_peak_a_1"), col("current_peak_a_2"))]
        result.rows.append(
            {
                "law": law,
                "gains": gains,
                "keywords": kw,
                "members": len(rows),
                "broken": broken,
                "ee_rms_mm": m,
                "ee_rms_mm_low": lo,
                "ee_rms_mm_high": hi,
                "ee_max_mm": max(col("ee_max_mm"), default=math.nan),
                "current_chatter_a": float(np.nanmean(col("current_chatter_a"))) if rows else math.nan,
                "current_peak_a": max(peaks, default=math.nan),
                "saturation_fraction": max(col("saturation_fraction"), default=math.nan),
            }
        )
    folder = Path(out)
    result.path = folder / "verdict.md"
    atomic_write_text(result.path, result.markdown())
    info = {
        "suite": the_suite.name,
        "suite_digest": the_suite.digest(),
        "omega": omega,
        "zeta": zeta,
        "tuned": None if tuned is None else str(tuned),
        "matched_mapping": {law: matched_description(law) for law in names},
        "skipped": skipped,
        "rows": result.rows,
    }
    atomic_write_text(folder / "verdict.json", json.dumps(to_jsonable(info), indent=1) + "\n")
    return result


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

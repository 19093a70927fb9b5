"""What the producers' Markdown tables share: the run a table is rendered from, its error, and cell formatting.

Each command that writes results owns the tables of its results, beside its result type (``eval.results`` for
``compare``, ``eval.identification`` for ``identify``, ``eval.perf``, ``eval.soak``, ``eval.sweep.table``,
``eval.sweep.bench``, ``eval.tuning``, ``eval.verdict``, ``eval.robustness``, ``eval.training.baselines``);
:mod:`eval.report` only finds the marked blocks of the pages and asks the producer for each table
(:data:`eval.report.TABLES`). A renderer takes a :class:`Run` (or a list of them, for a table across runs, or the
run's data alone) and returns Markdown; it raises :class:`ReportError` when the run lacks what the table shows.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["Run", "ReportError", "number", "cell", "markdown_table"]


class ReportError(ValueError):
    """Bad input of the report: the message names the folder, file, page, run or table at fault."""


@dataclass(frozen=True)
class Run:
    """One run folder, read.

    Attributes:
        name: the name blocks refer to it by.
        kind: ``compare``, ``identify``, ``perf``, ``soak``, ``sweep``, ... (see :data:`eval.report.RUN_FILES`).
        path: the results file that was read.
        data: its parsed JSON.
    """

    name: str
    kind: str
    path: Path
    data: Mapping[str, Any]


def number(v: Any) -> float:
    """``v`` as a float; NaN for None, a boolean or anything that is not a number."""
    if v is None or isinstance(v, bool):
        return math.nan
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def cell(v: Any, fmt: str, scale: float = 1.0) -> str:
    """``fmt.format(v * scale)``, or ``n/a`` where that is not a finite number."""
    x = number(v) * scale
    return "n/a" if not math.isfinite(x) else fmt.format(x)


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[str]], align: Sequence[str] | None = None) -> str:
    """A Markdown table ending in a newline; ``align`` per column (default: the first left, the rest right)."""
    align = align or ["---"] + ["---:"] * (len(headers) - 1)
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join(align) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"

"""Pareto fronts of tracking error against control effort: a fair comparison of control laws over their gains.

A single gain setting says little about a law: more gain buys less tracking error for more control effort.
The fair comparison (issue 12, item 3) sweeps each law over its gain space, measures for every gain point a
tracking error (e.g. ``ee_rms_mm`` [mm]) and a control effort (``current_chatter_a`` [A], the current chatter
under measurement noise, or a peak current ``current_peak_a_1`` [A]), and compares the laws' *fronts*: the gain
points no other gain point of the same law beats in both. Every objective is minimised.

Definitions used throughout (points ``p, q`` in objective space, e.g. ``(effort, error)``):

* ``q`` **weakly dominates** ``p`` if ``q <= p`` in every objective; ``q`` **dominates** ``p`` if, in addition,
  ``q < p`` in at least one. A point is on the **front** (non-dominated) if no point of the set dominates it.
  Identical points do not dominate each other, so ties are all kept on the front. A row with a NaN objective
  (a failed or diverged episode that produced no metric) is never on the front and dominates nothing.
* The **attainment curve** of a set of ``(x, y)`` points is the step function ``f(t) = min{y_i : x_i <= t}``:
  the best error reachable with an effort of at most ``t`` (``+inf`` below the smallest effort of the set). It
  is non-increasing, right-continuous, steps down at the front's points, and the same for a set and its front.
* Front ``A`` **dominates** front ``B`` if every point of ``B`` is weakly dominated by some point of ``A`` and
  not the other way round; equivalently ``f_A(t) <= f_B(t)`` for every effort ``t``, strictly for some. Then
  law ``A`` is better: whatever effort one is willing to pay, ``A`` tracks at least as well. If both fronts
  weakly dominate each other they are **equal** (same attainment curve).
* Otherwise the fronts **cross**: each has a point the other does not weakly dominate, so each law is strictly
  better over some range of efforts. The *crossings* are the efforts ``t`` at which the strict order of the
  two attainment curves swaps (ranges where the curves tie are skipped; a crossing is reported at the first
  effort where the other law is strictly better). Below the smallest effort a law reaches, its curve is
  ``+inf``, so a law that alone reaches low efforts is the better one there.

Input tables: one row per gain point, the objectives as columns, and a ``policy`` column naming the law. A
sweep table has one row per *episode*; average over the seeds first, e.g. with
:func:`eval.sweep.table.summary_table` (columns ``<metric>_mean``) or ``table.groupby(config).mean()``.

Everything here is a pure function; only numpy is imported with the module (pandas is used through the
table's own methods, matplotlib is imported by :func:`plot_fronts` only).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:
    import pandas as pd

__all__ = ["pareto_mask", "front", "dominance", "crossings", "front_table", "plot_fronts", "attainment"]

#: Rows compared at once by the O(n^2) path (memory ~ block * n * k booleans).
_BLOCK = 256


# -- the front of a point set -----------------------------------------------------------------------------
def _front_2d(p: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Front mask of finite-or-infinite, NaN-free ``(n, 2)`` points in O(n log n)."""
    n = p.shape[0]
    out = np.zeros(n, dtype=bool)
    if n == 0:
        return out
    order = np.lexsort((p[:, 1], p[:, 0]))  # by x, then y
    xs, ys = p[order, 0], p[order, 1]
    start = np.ones(n, dtype=bool)
    start[1:] = xs[1:] != xs[:-1]
    group = np.cumsum(start) - 1  # index of each point's equal-x group
    group_min = ys[start]  # smallest y of each group (sorted by y within a group)
    # best y over every strictly smaller x, per group
    best_before = np.empty_like(group_min)
    best_before[0] = np.inf
    best_before[1:] = np.minimum.accumulate(group_min)[:-1]
    m = group_min[group]
    # on the front: the smallest y of its x group, and strictly below every point of smaller x
    # (a point of smaller x and y <= its y would dominate it: strictly smaller in x)
    # (the first group has no smaller x: its smallest y is on the front even if it is +inf)
    on = (ys == m) & ((group == 0) | (m < best_before[group]))
    out[order] = on
    return out


def _front_nd(p: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Front mask of NaN-free ``(n, k)`` points in O(n^2 k) time, O(block n k) memory."""
    n = p.shape[0]
    dominated = np.zeros(n, dtype=bool)
    for lo in range(0, n, _BLOCK):
        blk = p[lo : lo + _BLOCK]  # candidates, (b, k)
        le = np.all(p[None, :, :] <= blk[:, None, :], axis=2)  # (b, n): point j weakly dominates candidate i
        lt = np.any(p[None, :, :] < blk[:, None, :], axis=2)
        dominated[lo : lo + _BLOCK] = np.any(le & lt, axis=1)
    return ~dominated


def pareto_mask(points: ArrayLike) -> NDArray[np.bool_]:
    """Non-dominated rows of ``points``, every objective minimised.

    ``points`` is ``(n, k)`` (``n`` points, ``k`` objectives, in any units; a 1-D array is ``k = 1``). Row ``i``
    is True if no other row is ``<=`` in every objective and ``<`` in at least one. Identical rows do not
    dominate each other (all kept); a row with a NaN is never on the front and dominates nothing; ``+-inf``
    compare as usual. O(n log n) for ``k <= 2``, O(n^2 k) otherwise.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim == 1:
        p = p[:, None]
    if p.ndim != 2:
        raise ValueError(f"pareto_mask: points must be (n, k), got shape {p.shape}")
    n, k = p.shape
    out = np.zeros(n, dtype=bool)
    ok = ~np.any(np.isnan(p), axis=1)
    q = p[ok]
    if k == 1:
        out[ok] = q[:, 0] == q[:, 0].min() if q.shape[0] else np.zeros(0, dtype=bool)
    elif k == 2:
        out[ok] = _front_2d(q)
    else:
        out[ok] = _front_nd(q)
    return out


# -- fronts of a table ------------------------------------------------------------------------------------
def _xy(df: pd.DataFrame, x: str, y: str) -> NDArray[np.float64]:
    for c in (x, y):
        if c not in df.columns:
            raise KeyError(f"no column {c!r}; columns: {', '.join(map(str, df.columns))}")
    return np.column_stack([df[x].to_numpy(dtype=np.float64), df[y].to_numpy(dtype=np.float64)]).reshape(-1, 2)


def _sorted_front(df: pd.DataFrame, x: str, y: str) -> pd.DataFrame:
    mask = pareto_mask(_xy(df, x, y))
    return df[mask].sort_values([x, y], kind="stable")


def front(table: pd.DataFrame, x: str, y: str, group: str | None = "policy") -> dict[str, pd.DataFrame]:
    """The Pareto front of ``(x, y)`` of each group of ``table`` (e.g. effort ``current_chatter_a`` [A] against
    error ``ee_rms_mm`` [mm], per law ``policy``), both minimised.

    Returns group value (as ``str``) -> the front rows (every column kept, original index, ties kept), sorted by
    ``x`` then ``y``; groups in order of first appearance. Rows with NaN in ``x`` or ``y`` are ignored; a group
    without any finite row gets an empty front. ``group=None`` treats the table as one group named ``"all"``.
    The table should hold one row per gain point (see the module docstring: average seeds first).
    """
    _xy(table, x, y)  # column check
    if group is None:
        return {"all": _sorted_front(table, x, y)}
    if group not in table.columns:
        raise KeyError(f"no group column {group!r}; columns: {', '.join(map(str, table.columns))}")
    return {str(name): _sorted_front(sub, x, y) for name, sub in table.groupby(group, sort=False, dropna=False)}


def _points(df: Any, x: str, y: str) -> NDArray[np.float64]:
    """The NaN-free ``(x, y)`` points of a front (a DataFrame, or an ``(n, 2)`` array)."""
    if hasattr(df, "columns"):
        p = _xy(df, x, y)
    else:
        p = np.asarray(df, dtype=np.float64).reshape(-1, 2)
    return p[~np.any(np.isnan(p), axis=1)]


def _covers(a: NDArray[np.float64], b: NDArray[np.float64]) -> bool:
    """Every point of ``b`` is weakly dominated by some point of ``a``."""
    if b.shape[0] == 0:
        return True
    if a.shape[0] == 0:
        return False
    # attainment of a at each b's x is <= b's y  <=>  some a point has xa <= xb and ya <= yb
    return bool(np.all(attainment(a, b[:, 0]) <= b[:, 1]))


def dominance(fronts: Mapping[str, Any], x: str, y: str) -> dict[tuple[str, str], str]:
    """The relation of every ordered pair ``(A, B)`` of distinct fronts (DataFrames with columns ``x``, ``y``):

    * ``"dominates"``: every point of ``B`` is weakly dominated by a point of ``A``, not vice versa (``A`` is the
      better law at every effort, strictly at some);
    * ``"dominated"``: the reverse;
    * ``"equal"``: each weakly dominates the other (same attainment curve);
    * ``"crosses"``: each front has a point the other does not weakly dominate (see :func:`crossings`).

    An empty front is weakly dominated by any front (two empty fronts are equal). Works on any point sets,
    fronts or not (a set and its front have the same relations).
    """
    pts = {name: _points(f, x, y) for name, f in fronts.items()}
    out: dict[tuple[str, str], str] = {}
    names = list(pts)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            ab, ba = _covers(pts[a], pts[b]), _covers(pts[b], pts[a])
            if ab and ba:
                rel, rev = "equal", "equal"
            elif ab:
                rel, rev = "dominates", "dominated"
            elif ba:
                rel, rev = "dominated", "dominates"
            else:
                rel, rev = "crosses", "crosses"
            out[(a, b)], out[(b, a)] = rel, rev
    return out


def attainment(points: Any, at: ArrayLike, x: str = "", y: str = "") -> NDArray[np.float64]:
    """The attainment curve ``f(t) = min{y_i : x_i <= t}`` of a point set at the efforts ``at`` (units of ``x``):
    the best ``y`` reachable with ``x <= t``; ``+inf`` where no point has ``x <= t``.

    ``points`` is an ``(n, 2)`` array of ``(x, y)``, or a DataFrame with columns ``x`` and ``y``. NaN rows are
    ignored.
    """
    p = _points(points, x, y)
    t = np.asarray(at, dtype=np.float64)
    if p.shape[0] == 0:
        return np.full(t.shape, np.inf)
    order = np.argsort(p[:, 0], kind="stable")
    xs, best = p[order, 0], np.minimum.accumulate(p[order, 1])
    idx = np.searchsorted(xs, t, side="right") - 1
    return np.where(idx >= 0, best[np.clip(idx, 0, None)], np.inf)


def crossings(front_a: Any, front_b: Any, x: str, y: str) -> list[float]:
    """The efforts (values of ``x``, e.g. [A]) where the attainment curves of two fronts swap order.

    Each returned ``t`` is a point where the law strictly better just below ``t`` stops being so and the other
    becomes strictly better (at ``t`` itself and up to the next crossing); ranges where the curves tie are
    skipped over, so the crossing is the first effort where the other law is strictly better. Empty if one
    front dominates the other or they are equal; at least one crossing if :func:`dominance` says ``"crosses"``.
    The fronts are DataFrames with columns ``x`` and ``y`` (or ``(n, 2)`` arrays); sorted ascending.
    """
    a, b = _points(front_a, x, y), _points(front_b, x, y)
    ts = np.unique(np.concatenate([a[:, 0], b[:, 0]]))
    # both curves are constant on [ts[i], ts[i+1]): their order there is that at ts[i]
    fa, fb = attainment(a, ts), attainment(b, ts)
    with np.errstate(invalid="ignore"):
        sign = np.where(fa < fb, -1, np.where(fa > fb, 1, 0))
    out: list[float] = []
    prev = 0
    for t, s in zip(ts, sign):
        if s == 0:
            continue
        if prev != 0 and s != prev:
            out.append(float(t))
        prev = int(s)
    return out


# -- reporting --------------------------------------------------------------------------------------------
def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, (float, np.floating)):
        return "" if math.isnan(value) else f"{float(value):.4g}"
    if isinstance(value, np.integer):
        return str(int(value))
    return str(value).replace("|", "\\|")


def front_table(fronts: Mapping[str, Any], x: str, y: str, extra_columns: Sequence[str] = ()) -> str:
    """Every front's points as a Markdown table, one row per point, grouped by law (in the order of ``fronts``)
    and sorted by ``x`` within a law: columns ``law``, ``x``, ``y`` (e.g. ``current_chatter_a`` [A],
    ``ee_rms_mm`` [mm]) and ``extra_columns`` (the gains, say). Numbers to 4 significant digits; a cell is empty
    where the law's table has no such column or a NaN (a gain the law does not have). A law with an empty front
    gets one row saying so.
    """
    head = ["law", x, y, *extra_columns]
    lines = ["| " + " | ".join(_cell(h) for h in head) + " |", "|" + "---|" * len(head)]
    for name, f in fronts.items():
        if len(f) == 0:
            lines.append("| " + " | ".join([_cell(name), "(no finite point)"] + [""] * (len(head) - 2)) + " |")
            continue
        df = f.sort_values([x, y], kind="stable")
        for rec in df.to_dict("records"):
            cells = [_cell(name)] + [_cell(rec[c]) if c in rec else "" for c in head[1:]]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_fronts(
    fronts: Mapping[str, Any],
    x: str,
    y: str,
    path: str | os.PathLike[str],
    title: str = "",
    logx: bool = False,
    logy: bool = True,
    dpi: int = 110,
) -> Path:
    """One figure with every law's front: its points (markers) joined by its attainment curve (a step line,
    extended at its last error to the largest effort of all fronts, so the curves can be compared everywhere).
    ``x`` (effort, e.g. [A]) on the horizontal axis, ``y`` (error, e.g. [mm]) on the vertical one (log by
    default); legend with the number of points per law. Written to ``path`` (format from its suffix, e.g.
    ``.png``; parent folders created); returns the path. Headless (Agg), no pyplot state.
    """
    from eval.plots import _color, _figure, _save

    path = Path(path)
    pts = {name: _points(f, x, y) for name, f in fronts.items()}
    nonempty = [p for p in pts.values() if p.shape[0]]
    x_end = max((float(p[:, 0].max()) for p in nonempty), default=0.0)
    fig = _figure((8.0, 5.5), left=0.11, right=0.97, bottom=0.11, top=0.92 if title else 0.96)
    ax = fig.add_subplot(1, 1, 1)
    markers = "osD^v<>pPX*h"
    for i, (name, p) in enumerate(pts.items()):
        if p.shape[0] == 0:
            continue
        p = p[np.lexsort((p[:, 1], p[:, 0]))]
        best = np.minimum.accumulate(p[:, 1])
        keep = np.ones(len(p), dtype=bool)
        keep[1:] = best[1:] < best[:-1]  # the curve's corners (a front's points, minus ties)
        sx, sy = p[keep, 0], best[keep]
        if x_end > sx[-1]:
            sx, sy = np.append(sx, x_end), np.append(sy, sy[-1])
        c = _color(i)
        ax.step(sx, sy, where="post", color=c, lw=1.6, label=f"{name} ({p.shape[0]} point{'s' * (p.shape[0] != 1)})")
        ax.plot(p[:, 0], p[:, 1], ls="none", marker=markers[i % len(markers)], ms=5, color=c)
    if logx:
        ax.set_xscale("log")
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel(f"{x}  (effort, lower is better)")
    ax.set_ylabel(f"{y}  (error, lower is better)")
    ax.grid(True, which="both", alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper right", fontsize=9)
    if title:
        fig.suptitle(title)
    _save(fig, path, dpi)
    return path

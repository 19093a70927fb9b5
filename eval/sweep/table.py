"""The sweep's table: chunk files, the assembled results, the summary and the figures.

Everything a sweep folder holds besides ``sweep.json`` is written here, atomically (:mod:`rfac_gym.io`)::

    DIR/chunks/<chunk-id>.parquet   the rows of one finished chunk (written by the engine as each chunk finishes)
    DIR/results.parquet             one row per episode: configuration columns, every metric, steps, wall_s,
    DIR/results.csv                 error, key (rows in the order of SweepSpec.configs())
    DIR/summary.csv                 per configuration without the seed: n, failed, and for each main metric
    DIR/summary.md                  (SUMMARY_METRICS) the mean and its 95 % Student-t interval over the seeds
    DIR/figures/<n>-<kind>.png      the spec's [[figures]] (heatmap, line)

Configuration columns get one Arrow type for the whole sweep (:func:`column_types`), so every chunk file has the
same schema: ``bool``, ``int`` (int64), ``float`` (float64; ints mixed with floats), ``string``, or ``json``
(anything else, e.g. lists, stored as its JSON text). Metric columns are float64 (NaN where undefined).
pandas, pyarrow and matplotlib are imported lazily (the ``sweep`` extra: ``pip install -e ".[sweep]"``).
"""

from __future__ import annotations

import io
import json
import math
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from rfac_gym.io import atomic_write_bytes, atomic_write_text

from ..tables import ReportError, Run, cell, markdown_table, number
from .tasks import RESERVED_COLUMNS, metric_columns

__all__ = [
    "CHUNKS_DIR",
    "FIGURES_DIR",
    "RESULT_FILES",
    "SUMMARY_METRICS",
    "column_types",
    "encode_rows",
    "write_chunk",
    "read_chunks",
    "assemble",
    "order_columns",
    "summary_table",
    "summary_markdown",
    "draw_figures",
    "write_results",
]

CHUNKS_DIR = "chunks"
FIGURES_DIR = "figures"
#: key -> file name of the assembled results.
RESULT_FILES: dict[str, str] = {
    "parquet": "results.parquet",
    "csv": "results.csv",
    "summary_csv": "summary.csv",
    "summary_md": "summary.md",
}
#: The metrics the summary reports (those present in the table; any other ``*chatter*`` column is added after them).
SUMMARY_METRICS: tuple[str, ...] = (
    "ee_rms_mm",
    "ee_max_mm",
    "current_chatter_a",
    "saturation_fraction",
    "ident_inertial_rel_err",
)


# -- chunk files ---------------------------------------------------------------------------------------
def _kind(value: Any) -> str:
    if isinstance(value, bool):
        return "bool"
    if isinstance(value, int):
        return "int"
    if isinstance(value, float):
        return "float"
    if isinstance(value, str):
        return "string"
    return "json"


def column_types(columns: Iterable[Mapping[str, Any]]) -> dict[str, str]:
    """Configuration column -> type (``bool``, ``int``, ``float``, ``string`` or ``json``) over every config's
    columns, in order of first appearance. ``None`` fits any type; ints mixed with floats are ``float``."""
    kinds: dict[str, set[str]] = {}
    for cols in columns:
        for name, value in cols.items():
            seen = kinds.setdefault(name, set())
            if value is not None:
                seen.add(_kind(value))
    out: dict[str, str] = {}
    for name, seen in kinds.items():
        if len(seen) == 1:
            out[name] = next(iter(seen))
        elif seen == {"int", "float"}:
            out[name] = "float"
        elif not seen:
            out[name] = "string"
        else:
            out[name] = "json"
    return out


def _encode(value: Any, kind: str) -> Any:
    if value is None:
        return None
    if kind == "float":
        return float(value)
    if kind == "json":
        return value if isinstance(value, str) else json.dumps(value, sort_keys=True, default=str)
    return value


def encode_rows(rows: Sequence[Mapping[str, Any]], types: Mapping[str, str]) -> Any:
    """Rows as a ``pyarrow.Table``: configuration columns with their :func:`column_types`, ``steps`` int64,
    ``error`` and ``key`` strings, every other column float64."""
    import pyarrow as pa

    arrow = {"bool": pa.bool_(), "int": pa.int64(), "float": pa.float64(), "string": pa.string(), "json": pa.string()}
    names: list[str] = list(types)
    for row in rows:
        names.extend(k for k in row if k not in names)
    fields = []
    for name in names:
        if name in types:
            fields.append(pa.field(name, arrow[types[name]]))
        elif name == "steps":
            fields.append(pa.field(name, pa.int64()))
        elif name in ("error", "key"):
            fields.append(pa.field(name, pa.string()))
        else:
            fields.append(pa.field(name, pa.float64()))
    data = {
        f.name: [_encode(r.get(f.name), types[f.name]) if f.name in types else r.get(f.name) for r in rows]
        for f in fields
    }
    return pa.Table.from_pydict(data, schema=pa.schema(fields))


def _parquet_bytes(table: Any) -> bytes:
    import pyarrow.parquet as pq

    sink = io.BytesIO()
    pq.write_table(table, sink)
    return sink.getvalue()


def write_chunk(path: str | os.PathLike[str], rows: Sequence[Mapping[str, Any]], types: Mapping[str, str]) -> Path:
    """Write one finished chunk's rows as a Parquet file, atomically."""
    path = Path(path)
    atomic_write_bytes(path, _parquet_bytes(encode_rows(rows, types)))
    return path


def read_chunks(
    folder: str | os.PathLike[str], required: Iterable[str] = ()
) -> tuple[list[tuple[Path, Any]], list[tuple[Path, str]]]:
    """``([(path, DataFrame)], [(path, problem)])``: every readable chunk file of ``folder`` (sorted by name) and
    the unreadable ones (cannot happen with atomic writes; their configurations are simply run again). A chunk that
    lacks a column of ``required`` (the columns its configurations produce) is not done: it counts as unreadable."""
    need = list(required)
    import pandas as pd

    good: list[tuple[Path, Any]] = []
    bad: list[tuple[Path, str]] = []
    folder = Path(folder)
    if not folder.is_dir():
        return good, bad
    for path in sorted(folder.glob("*.parquet")):
        if path.name.startswith("."):
            continue
        try:
            df = pd.read_parquet(path)
            if "key" not in df.columns:
                raise ValueError("no 'key' column")
            lacking = [c for c in need if c not in df.columns]
            if lacking:
                raise ValueError(
                    f"incomplete: no column(s) {', '.join(lacking[:5])}{' ...' if len(lacking) > 5 else ''}"
                )
        except Exception as exc:
            bad.append((path, f"{type(exc).__name__}: {exc}"))
            continue
        good.append((path, df))
    return good, bad


def order_columns(columns: Iterable[str], config_columns: Sequence[str]) -> list[str]:
    """Configuration columns, the metrics (in :func:`eval.sweep.tasks.metric_columns` order, then any others),
    ``steps``, ``wall_s``, ``error``, ``key``."""
    cols = list(columns)
    known = set(config_columns) | set(RESERVED_COLUMNS)
    metrics = [c for c in metric_columns() if c in cols]
    extra = [c for c in cols if c not in known and c not in metrics]
    return [c for c in config_columns if c in cols] + metrics + extra + [c for c in RESERVED_COLUMNS if c in cols]


def assemble(
    frames: Sequence[tuple[Path, Any]], keys: Sequence[str], config_columns: Sequence[str], types: Mapping[str, str]
) -> Any:
    """The results table: the rows of ``frames`` whose key is in ``keys``, in the order of ``keys``.

    Raises:
        RuntimeError: a key appears in more than one row (a finished configuration is never computed twice).
    """
    import pandas as pd

    wanted = set(keys)
    parts = [df[df["key"].isin(wanted)] for _, df in frames]
    parts = [p for p in parts if len(p)]
    if parts:
        table = pd.concat(parts, ignore_index=True)
    else:  # nothing finished: an empty table with the right columns
        empty = encode_rows([], types).to_pandas()
        table = empty.reindex(columns=[*empty.columns, *metric_columns(), *RESERVED_COLUMNS])
    twice = table["key"][table["key"].duplicated()].unique().tolist()
    if twice:
        where = [str(p) for p, df in frames if df["key"].isin(twice).any()]
        raise RuntimeError(f"configuration key(s) {twice[:5]} appear in more than one row (chunk files {where[:5]})")
    rank = {k: i for i, k in enumerate(keys)}
    table = table.iloc[table["key"].map(rank).argsort(kind="stable")].reset_index(drop=True)
    table = table[order_columns(table.columns, config_columns)]
    assert table["key"].is_unique
    return table


# -- summary -------------------------------------------------------------------------------------------
def summary_metrics(table: Any) -> list[str]:
    """The metric columns the summary reports (:data:`SUMMARY_METRICS` present in ``table``, then chatter)."""
    cols = list(table.columns)
    return [m for m in SUMMARY_METRICS if m in cols] + [c for c in cols if "chatter" in c and c not in SUMMARY_METRICS]


def summary_table(table: Any, config_columns: Sequence[str], metrics: Sequence[str] | None = None) -> Any:
    """One row per configuration without the seed (grouped by every configuration column but ``seed``, in table
    order): ``n`` episodes, ``failed`` (``error`` set), then per metric ``<m>_mean``, ``<m>_ci_low``,
    ``<m>_ci_high`` (95 % Student-t interval of the mean over the finite values; NaN for fewer than two)."""
    import pandas as pd

    from eval.metrics import mean_interval

    metrics = list(summary_metrics(table) if metrics is None else metrics)
    group = [c for c in config_columns if c != "seed" and c in table.columns]
    records: list[dict[str, Any]] = []
    if len(table):
        grouped = table.groupby(group, dropna=False, sort=False) if group else [((), table)]
        for values, part in grouped:
            values = values if isinstance(values, tuple) else (values,)
            rec: dict[str, Any] = dict(zip(group, values))
            rec["n"] = len(part)
            rec["failed"] = int(part["error"].notna().sum()) if "error" in part else 0
            for m in metrics:
                mean, interval, _ = mean_interval(part[m].to_numpy(dtype=float))
                lo, hi = interval if interval is not None else (math.nan, math.nan)
                rec.update({f"{m}_mean": mean, f"{m}_ci_low": lo, f"{m}_ci_high": hi})
            records.append(rec)
    columns = group + ["n", "failed"] + [f"{m}_{s}" for m in metrics for s in ("mean", "ci_low", "ci_high")]
    return pd.DataFrame.from_records(records, columns=columns)


def _cell(value: Any) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return ""
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value).replace("|", "\\|")


def summary_markdown(summary: Any, config_columns: Sequence[str], title: str = "") -> str:
    """The summary as a Markdown table: each metric as ``mean [low, high]``."""
    from eval.metrics import METRIC_UNITS

    group = [c for c in config_columns if c in summary.columns]
    metrics = [c[: -len("_mean")] for c in summary.columns if c.endswith("_mean")]
    head = group + ["n", "failed"] + [f"{m} [{METRIC_UNITS.get(m, '-')}]" for m in metrics]
    lines = [f"# {title}", ""] if title else []
    lines += [
        "Mean over the seeds and its 95 % Student-t interval [low, high] (one configuration per row).",
        "",
        "| " + " | ".join(h.replace("|", "\\|") for h in head) + " |",
        "|" + "---|" * len(head),
    ]
    for rec in summary.to_dict("records"):
        cells = [_cell(rec[c]) for c in group] + [str(rec["n"]), str(rec["failed"])]
        for m in metrics:
            mean, lo, hi = rec[f"{m}_mean"], rec[f"{m}_ci_low"], rec[f"{m}_ci_high"]
            text = _cell(mean) or "n/a"
            if not (math.isnan(lo) or math.isnan(hi)):
                text += f" [{lo:.4g}, {hi:.4g}]"
            cells.append(text)
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# -- figures -------------------------------------------------------------------------------------------
def _label(value: Any) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def _levels(series: Any) -> list[Any]:
    """The distinct values of a column: numbers sorted, anything else in table order; a missing value last."""
    values = list(dict.fromkeys(series.tolist()))
    present = [v for v in values if not (v is None or (isinstance(v, float) and math.isnan(v)))]
    missing = [v for v in values if v not in present][:1]
    if _numeric(present):
        present = sorted(present)
    return present + missing


def _select(df: Any, column: str, value: Any) -> Any:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return df[df[column].isna()]
    return df[df[column] == value]


def _where(df: Any, rows: Mapping[str, Any]) -> Any:
    """The rows of ``df`` whose column equals the value (or one of the listed values) for every ``rows`` entry."""
    for column, value in rows.items():
        values = value if isinstance(value, list) else [value]
        df = df[df[column].isin(values)]
    if df.empty:
        raise ValueError(f"no finished row matches where = {dict(rows)}")
    return df


def _reduce(values: Any, how: str) -> float:
    import numpy as np

    a = np.asarray(values, dtype=float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return math.nan
    return float(np.median(a) if how == "median" else np.mean(a))


def _unit(metric: str) -> str:
    from eval.metrics import METRIC_UNITS

    unit = METRIC_UNITS.get(metric)
    return f"{metric} [{unit}]" if unit else metric


def _panels(n: int) -> tuple[int, int]:
    cols = min(n, 3)
    return math.ceil(n / cols), cols


def _heatmap(table: Any, fig_spec: Mapping[str, Any]) -> Any:
    import numpy as np
    from matplotlib.colors import LogNorm, Normalize

    from ..plots import _figure

    x, y, value = fig_spec["x"], fig_spec["y"], fig_spec["value"]
    facet, how, log = fig_spec.get("facet"), fig_spec.get("reduce", "mean"), bool(fig_spec.get("log", False))
    xs, ys = _levels(table[x]), _levels(table[y])
    facets = _levels(table[facet]) if facet else [None]
    grids = []
    for f in facets:
        part = _select(table, facet, f) if facet else table
        grid = np.full((len(ys), len(xs)), np.nan)
        for i, yv in enumerate(ys):
            row = _select(part, y, yv)
            for j, xv in enumerate(xs):
                grid[i, j] = _reduce(_select(row, x, xv)[value], how)
        grids.append(grid)
    finite = np.concatenate([g[np.isfinite(g)] for g in grids]) if grids else np.array([])
    positive = finite[finite > 0]
    norm: Any
    if log and positive.size:
        norm = LogNorm(vmin=float(positive.min()), vmax=float(max(positive.max(), positive.min() * 1.0001)))
    elif finite.size:
        norm = Normalize(vmin=float(finite.min()), vmax=float(finite.max()))
    else:
        norm = Normalize(0.0, 1.0)
    rows, cols = _panels(len(facets))
    width = 1.8 + 4.2 * cols
    fig = _figure((width, 0.8 + 3.6 * rows), left=0.9 / width + 0.04, right=1 - 1.6 / width, bottom=0.14, top=0.88)
    fig.subplots_adjust(wspace=0.35, hspace=0.45)
    image = None
    for k, (f, grid) in enumerate(zip(facets, grids)):
        ax = fig.add_subplot(rows, cols, k + 1)
        shown = np.where(grid > 0, grid, np.nan) if isinstance(norm, LogNorm) else grid
        image = ax.imshow(shown, origin="lower", aspect="auto", norm=norm, cmap="viridis")
        ax.set_xticks(range(len(xs)), [_label(v) for v in xs], rotation=45 if len(xs) > 6 else 0)
        ax.set_yticks(range(len(ys)), [_label(v) for v in ys])
        ax.set_xlabel(x)
        ax.set_ylabel(y)
        if facet:
            ax.set_title(f"{facet} = {_label(f)}", fontsize=10)
        if len(xs) * len(ys) <= 144:
            for i in range(len(ys)):
                for j in range(len(xs)):
                    v = grid[i, j]
                    if np.isfinite(v) and (v > 0 or not isinstance(norm, LogNorm)):
                        dark = float(norm(v)) < 0.6  # viridis: white text on the dark end, black on the light
                        ax.text(j, i, f"{v:.3g}", ha="center", va="center", fontsize=7, color="w" if dark else "k")
    if image is not None:
        cax = fig.add_axes((1 - 1.35 / width, 0.14, 0.18 / width, 0.74))
        _plain_ticks(fig.colorbar(image, cax=cax, label=_unit(value)).ax.yaxis)
    fig.suptitle(fig_spec.get("title") or f"{value}: {how} over seeds and the other columns")
    return fig


def _numeric(values: Sequence[Any]) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)


def _plain_ticks(axis: Any) -> None:
    """Log-axis tick labels as plain numbers (``150``, not ``1.5 x 10^2``); the minor ticks are labelled only over
    a range of less than a decade (wider ranges have enough major ticks)."""
    from matplotlib.ticker import FuncFormatter

    def minor(x: float, pos: Any = None) -> str:
        lo, hi = sorted(axis.get_view_interval())
        return f"{x:.3g}" if lo > 0 and hi / lo <= 10 else ""

    axis.set_major_formatter(FuncFormatter(lambda x, pos=None: f"{x:.3g}"))
    axis.set_minor_formatter(FuncFormatter(minor))


def _line(table: Any, fig_spec: Mapping[str, Any]) -> Any:
    from ..plots import _color, _figure

    x, y = fig_spec["x"], fig_spec["y"]
    hue, facet = fig_spec.get("hue"), fig_spec.get("facet")
    how, log = fig_spec.get("reduce", "mean"), bool(fig_spec.get("log", False))
    xs = _levels(table[x])
    numeric = _numeric([v for v in xs if v is not None and not (isinstance(v, float) and math.isnan(v))])
    hues = _levels(table[hue]) if hue else [None]
    facets = _levels(table[facet]) if facet else [None]
    rows, cols = _panels(len(facets))
    fig = _figure((1.0 + 4.6 * cols, 0.8 + 3.4 * rows), left=0.1, right=0.97, bottom=0.13, top=0.88, wspace=0.3)
    if rows > 1:
        fig.subplots_adjust(hspace=0.45, bottom=0.08, top=0.92)
    for k, f in enumerate(facets):
        ax = fig.add_subplot(rows, cols, k + 1)
        part = _select(table, facet, f) if facet else table
        for h_i, h in enumerate(hues):
            sub = _select(part, hue, h) if hue else part
            pts = [(xv, _reduce(_select(sub, x, xv)[y], how)) for xv in xs]
            pts = [(xv, v) for xv, v in pts if math.isfinite(v)]
            if not pts:
                continue
            px = [p[0] for p in pts] if numeric else [xs.index(p[0]) for p in pts]
            ax.plot(px, [p[1] for p in pts], "o-", color=_color(h_i), label=f"{hue} = {_label(h)}" if hue else None)
        if not numeric:
            ax.set_xticks(range(len(xs)), [_label(v) for v in xs])
        elif fig_spec.get("logx"):
            ax.set_xscale("log")
            _plain_ticks(ax.xaxis)
        if log:
            ax.set_yscale("log")
            _plain_ticks(ax.yaxis)
        ax.set_xlabel(x)
        ax.set_ylabel(_unit(y))
        ax.grid(True, alpha=0.3)
        if facet:
            ax.set_title(f"{facet} = {_label(f)}", fontsize=10)
        if hue and ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.suptitle(fig_spec.get("title") or f"{y}: {how} over seeds and the other columns")
    return fig


_DRAW = {"heatmap": _heatmap, "line": _line}


def draw_figures(
    table: Any, figures: Sequence[Mapping[str, Any]], folder: str | os.PathLike[str], dpi: int = 110
) -> tuple[list[Path], list[str]]:
    """Draw each figure spec (``[[figures]]``) from the finished rows of ``table`` into
    ``folder/<n>-<kind>.png`` (n from 1). Returns ``(paths, problems)``: a figure that cannot be drawn is named in
    ``problems`` and does not stop the others."""
    from ..plots import _save

    folder = Path(folder)
    ok = table[table["error"].isna()] if "error" in table.columns else table
    paths: list[Path] = []
    problems: list[str] = []
    for n, fig_spec in enumerate(figures, start=1):
        kind = str(fig_spec.get("kind", ""))
        stem = re.sub(r"[^A-Za-z0-9._=-]+", "_", str(fig_spec.get("name") or kind)).strip("._") or kind
        path = folder / f"{n}-{stem}.png"
        try:
            draw = _DRAW.get(kind)
            if draw is None:
                raise ValueError(f"unknown figure kind {kind!r}; valid kinds: {', '.join(_DRAW)}")
            need = [fig_spec.get(k) for k in ("x", "y", "value", "hue", "facet") if fig_spec.get(k)]
            missing = [c for c in need + list(fig_spec.get("where") or {}) if c not in table.columns]
            if missing:
                raise ValueError(f"no column(s) {missing} in the table")
            _save(draw(_where(ok, fig_spec.get("where") or {}), fig_spec), path, dpi)
            paths.append(path)
        except Exception as exc:
            problems.append(f"figure {n} ({kind}): {type(exc).__name__}: {exc}")
    return paths, problems


# -- the whole folder -------------------------------------------------------------------------------------
def write_results(
    folder: str | os.PathLike[str],
    table: Any,
    config_columns: Sequence[str],
    types: Mapping[str, str],
    title: str = "",
) -> dict[str, Path]:
    """Write ``results.parquet``, ``results.csv``, ``summary.csv`` and ``summary.md``; returns key -> path."""
    folder = Path(folder)
    paths = {k: folder / name for k, name in RESULT_FILES.items()}
    atomic_write_bytes(paths["parquet"], _parquet_bytes(_arrow_table(table, types)))
    atomic_write_text(paths["csv"], table.to_csv(index=False))
    summary = summary_table(table, config_columns)
    atomic_write_text(paths["summary_csv"], summary.to_csv(index=False))
    atomic_write_text(paths["summary_md"], summary_markdown(summary, config_columns, title))
    return paths


def _arrow_table(table: Any, types: Mapping[str, str]) -> Any:
    """The assembled DataFrame as an Arrow table (reads back as the same DataFrame)."""
    import pyarrow as pa

    return pa.Table.from_pandas(table, preserve_index=False)


# -- the tables of rfac-bench report (eval.report.TABLES) ----------------------------------------
def _summary_rows(run: Run) -> tuple[Path, list[dict[str, str]]]:
    """The rows of a sweep folder's ``summary.csv``, as strings."""
    import csv

    path = run.path.parent / "summary.csv"
    try:
        with path.open(encoding="utf-8", newline="") as fh:
            return path, list(csv.DictReader(fh))
    except OSError as exc:
        raise ReportError(f"sweep folder {str(run.path.parent)!r} has no readable summary.csv ({exc})") from exc


def _sweep_best(run: Run, metric: str, n: int = 10) -> str:
    """The ``n`` configurations of a sweep with the lowest mean ``metric`` (its ``summary.csv``)."""
    path, rows = _summary_rows(run)
    config = (
        [c for c in run.data.get("columns", {}) if c != "seed"] if isinstance(run.data.get("columns"), Mapping) else []
    )
    if not rows:
        raise ReportError(f"{str(path)!r} has no rows")
    config = [c for c in config if c in rows[0]] or [c for c in rows[0] if c not in ("n", "failed") and "[" not in c]
    shown = ("ee_rms_mm", "ee_max_mm", "current_chatter_a", "saturation_fraction", "ident_inertial_rel_err")
    if f"{metric}_mean" not in rows[0]:
        raise ReportError(f"{str(path)!r} has no column {metric}_mean")
    good = [r for r in rows if math.isfinite(number(r.get(f"{metric}_mean")))]
    good.sort(key=lambda r: number(r[f"{metric}_mean"]))
    units = {"ee_rms_mm": "mm", "ee_max_mm": "mm", "current_chatter_a": "A"}
    cols = [m for m in shown if f"{m}_mean" in rows[0]]
    head = [*config, "seeds", *(f"{m} [{units.get(m, '-')}]" for m in cols)]
    body = [
        [*(r.get(c, "") for c in config), r.get("n", ""), *(cell(r.get(f"{m}_mean"), "{:.3g}") for m in cols)]
        for r in good[:n]
    ]
    title = f"Sweep `{run.data.get('name')}`: the {min(n, len(good))} of {len(rows)} configurations with the lowest mean {metric}.\n\n"
    return title + markdown_table(head, body, ["---"] * len(config) + ["---:"] * (1 + len(cols)))


def render_best(run: Run) -> str:
    """``best``: the 10 configurations with the lowest mean RMS error."""
    return _sweep_best(run, "ee_rms_mm")


def render_best_ident(run: Run) -> str:
    """``best-ident``: the 10 configurations with the lowest mean inertial identification error."""
    return _sweep_best(run, "ident_inertial_rel_err")


def render_by_policy(run: Run) -> str:
    """Per policy of a sweep: the spread of its mean RMS error over its configurations, and its median effort."""
    import statistics

    _, rows = _summary_rows(run)
    groups: dict[str, list[Mapping[str, str]]] = {}
    for r in rows:
        groups.setdefault(str(r.get("policy")), []).append(r)

    def col(rs: Sequence[Mapping[str, str]], key: str) -> list[float]:
        return [v for v in (number(r.get(key)) for r in rs) if math.isfinite(v)]

    head = [
        "policy",
        "configurations",
        "ee_rms_mm min [mm]",
        "median [mm]",
        "max [mm]",
        "current_chatter_a median [A]",
        "saturation_fraction median [-]",
    ]
    body = []
    for pol, rs in groups.items():
        e, c, sat = col(rs, "ee_rms_mm_mean"), col(rs, "current_chatter_a_mean"), col(rs, "saturation_fraction_mean")
        body.append(
            [
                f"`{pol}`",
                str(len(rs)),
                cell(min(e) if e else math.nan, "{:.3g}"),
                cell(statistics.median(e) if e else math.nan, "{:.3g}"),
                cell(max(e) if e else math.nan, "{:.3g}"),
                cell(statistics.median(c) if c else math.nan, "{:.3g}"),
                cell(statistics.median(sat) if sat else math.nan, "{:.3g}"),
            ]
        )
    title = f"Sweep `{run.data.get('name')}`: each policy over its {len(rows) // max(1, len(groups))} configurations (means over seeds).\n\n"
    return title + markdown_table(head, body, ["---"] + ["---:"] * 6)

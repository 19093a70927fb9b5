"""Regenerate the tables of the documentation from run folders (``rfac-bench report``).

A page marks every generated table with a pair of HTML comments, which Markdown renderers do not show::

    <!-- report:paper/summary -->

    | policy | ee RMS [mm] | ...        (everything between the markers is rewritten)

    <!-- /report:paper/summary -->

The key is ``RUNS/TABLE``: ``RUNS`` names one run, or several joined by ``+`` for a table across runs
(``paper+unmodeled+paper-noisy/ee_rms``), and ``TABLE`` is one of :data:`TABLES`. :func:`update_docs` reads the
given runs, renders every block whose runs were all given, and rewrites the pages; text outside the markers is
never touched, a block whose runs were not given is left as it is, and running it twice changes nothing.

A run is a folder (or its results file) written by one of the package's commands; its kind is recognised from the
file it holds:

================  ===========================  =====================================  ============================
kind              file                         written by                             default name
================  ===========================  =====================================  ============================
``compare``       ``results.json``             ``rfac-bench compare --out DIR``       the scenario's name
``identify``      ``identification.json``      ``rfac-bench identify --out DIR``      ``identify-<arm/scenario>``
``perf``          ``perf.json`` (or the file)  ``rfac-bench perf --json FILE``        ``perf``
``soak``          ``soak.json``                ``rfac-bench soak --out DIR``          ``soak``
``sweep``         ``sweep.json``               ``rfac-bench sweep SPEC --out DIR``    ``sweep-<spec name>``
``sweep-bench``   ``sweep-bench.json``         ``python -m eval.sweep.bench --out F`` ``sweep-bench``
``tune``          ``tune.json``                ``rfac-bench tune ... --out DIR``      ``tune``
``verdict``       ``verdict.json``             ``rfac-bench verdict ... --out DIR``   ``verdict``
``residual-``     ``verdict.json`` (schema     ``rfac-bench residual-verdict ...``    ``residual-verdict``
``verdict``       ``rfac-bench-residual-...``)
``robustness``    ``robustness.json``          ``rfac-bench robustness --out DIR``    ``robustness``
================  ===========================  =====================================  ============================

``NAME=PATH`` gives a run another name (two runs of the same scenario, or one page block per variant).

Every problem with the input (a missing folder, a folder without a results file, an unknown table, a page given
by name without a block, a run that no block uses, an unclosed block) raises :class:`ReportError` (a
``ValueError``) whose message names the bad value; the command line turns it into exit code 2.
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rfac_gym.io import atomic_write_text

__all__ = [
    "ReportError",
    "Run",
    "Block",
    "ReportSummary",
    "TABLES",
    "RUN_FILES",
    "load_run",
    "parse_run_argument",
    "render",
    "render_page",
    "find_pages",
    "update_docs",
]


class ReportError(ValueError):
    """Bad input of the report: the message names the folder, file, page, run or table at fault."""


#: kind -> the results file a run folder of that kind holds.
RUN_FILES: dict[str, str] = {
    "compare": "results.json",
    "identify": "identification.json",
    "perf": "perf.json",
    "soak": "soak.json",
    "sweep": "sweep.json",
    "sweep-bench": "sweep-bench.json",
    "tune": "tune.json",
    "verdict": "verdict.json",
    "robustness": "robustness.json",
}

_NAME = re.compile(r"^[A-Za-z0-9_.-]+$")
_OPEN = re.compile(r"^\s*<!--\s*report:(?P<key>\S+?)\s*-->\s*$")
_CLOSE = re.compile(r"^\s*<!--\s*/report:(?P<key>\S+?)\s*-->\s*$")
_ANY_MARKER = re.compile(r"^\s*<!--\s*/?report:")
_FENCE = re.compile(r"^\s*(```|~~~)")


@dataclass(frozen=True)
class Run:
    """One run folder, read.

    Attributes:
        name: the name blocks refer to it by.
        kind: ``compare``, ``identify``, ``perf``, ``soak``, ``sweep``, ... (see :data:`RUN_FILES`).
        path: the results file that was read.
        data: its parsed JSON.
    """

    name: str
    kind: str
    path: Path
    data: Mapping[str, Any]


@dataclass(frozen=True)
class Block:
    """One generated block of a page: lines ``start`` (opening marker) to ``end`` (closing marker), 0-based."""

    page: Path
    key: str
    runs: tuple[str, ...]
    table: str
    start: int
    end: int


@dataclass
class ReportSummary:
    """What :func:`update_docs` did.

    Attributes:
        rewritten: ``(page, key)`` of every block whose content changed (or would change, with ``check``).
        unchanged: ``(page, key)`` of every block rendered to the text it already had.
        skipped: ``(page, key, missing runs)`` of the blocks left alone because not all their runs were given.
        pages_written: the pages written to disk (none with ``check``).
    """

    rewritten: list[tuple[Path, str]] = field(default_factory=list)
    unchanged: list[tuple[Path, str]] = field(default_factory=list)
    skipped: list[tuple[Path, str, tuple[str, ...]]] = field(default_factory=list)
    pages_written: list[Path] = field(default_factory=list)

    @property
    def changed(self) -> bool:
        """Whether any block's content differed from its rendering."""
        return bool(self.rewritten)

    def lines(self, check: bool = False) -> list[str]:
        """Human-readable lines, one per block."""
        verb = "out of date" if check else "rewritten"
        out = [f"{page}: {key}: {verb}" for page, key in self.rewritten]
        out += [f"{page}: {key}: up to date" for page, key in self.unchanged]
        out += [f"{page}: {key}: skipped (not given: {', '.join(missing)})" for page, key, missing in self.skipped]
        return out


# -- runs ----------------------------------------------------------------------------------------------------
def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise ReportError(f"cannot read results file {str(path)!r}: {exc}") from exc
    except json.JSONDecodeError as exc:
        raise ReportError(f"results file {str(path)!r} is not valid JSON: {exc}") from exc


def _kind_of(data: Any) -> str | None:
    """The kind of a results file from its content (None: not one of ours)."""
    if not isinstance(data, Mapping):
        return None
    if data.get("schema") == "rfac-bench/1" and isinstance(data.get("results"), list):
        return "compare"
    if isinstance(data.get("coefficients"), Mapping) and isinstance(data.get("relative_error"), Mapping):
        return "identify"
    if isinstance(data.get("env"), Mapping) and "machine" in data:
        return "perf"
    if data.get("schema") == "rfac-bench-soak/1" and isinstance(data.get("cases"), list):
        return "soak"
    if isinstance(data.get("spec"), Mapping) and isinstance(data.get("keys"), list) and "digest" in data:
        return "sweep"
    if "machine" in data and any(k in data for k in ("lockstep", "engines", "large")):
        return "sweep-bench"
    if isinstance(data.get("laws"), Mapping) and "budget" in data and "suite_digest" in data:
        return "tune"
    if isinstance(data.get("rows"), list) and "matched_mapping" in data:
        return "verdict"
    if data.get("schema") == "rfac-bench-residual-verdict/1":
        return "residual-verdict"
    if data.get("schema") == "rfac-bench-robustness/1":
        return "robustness"
    return None


def _default_name(kind: str, data: Mapping[str, Any]) -> str:
    if kind == "compare":
        return str(data.get("scenario", {}).get("name") or "compare")
    if kind == "identify":
        return "identify-" + str(data.get("settings", {}).get("scenario") or "default")
    if kind == "soak":
        return "soak"
    if kind == "sweep":
        return "sweep-" + str(data.get("name") or "sweep")
    if kind in ("sweep-bench", "tune", "verdict", "residual-verdict", "robustness"):
        return kind
    return "perf"


def load_run(path: str | os.PathLike[str], name: str | None = None) -> Run:
    """Read a run folder (or its results file) and recognise its kind.

    Args:
        path: a folder holding one of the files of :data:`RUN_FILES`, or such a file itself.
        name: the name blocks use for it (default: from the content, see the module docstring).

    Raises:
        ReportError: the path does not exist, holds no results file, or the file is not one of ours.
    """
    p = Path(path)
    if not p.exists():
        raise ReportError(f"run folder {str(path)!r} does not exist")
    if p.is_dir():
        found = [(kind, p / f) for kind, f in RUN_FILES.items() if (p / f).is_file()]
        if not found:
            raise ReportError(
                f"run folder {str(path)!r} holds no results file (one of "
                f"{', '.join(RUN_FILES.values())}); is it the --out folder of a finished run?"
            )
        file = found[0][1]
    else:
        file = p
    data = _read_json(file)
    kind = _kind_of(data)
    if kind is None:
        raise ReportError(
            f"{str(file)!r} is not a results file of rfac-bench compare, identify, perf, soak, sweep, tune, verdict, "
            "residual-verdict or robustness"
        )
    run_name = name if name is not None else _default_name(kind, data)
    if not _NAME.match(run_name):
        raise ReportError(
            f"run name {run_name!r} (of {str(path)!r}) may only contain letters, digits, '_', '.' "
            f"and '-'; give another with NAME={path}"
        )
    return Run(name=run_name, kind=kind, path=file, data=data)


def parse_run_argument(text: str) -> Run:
    """``PATH`` or ``NAME=PATH`` (a path that exists as written is never split) -> :func:`load_run`."""
    name, sep, rest = text.partition("=")
    if sep and not Path(text).exists() and _NAME.match(name):
        return load_run(rest, name=name)
    return load_run(text)


# -- formatting helpers --------------------------------------------------------------------------------------
def _num(v: Any) -> float:
    if v is None or isinstance(v, bool):
        return math.nan
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def _f(v: Any, fmt: str, scale: float = 1.0) -> str:
    x = _num(v) * scale
    return "n/a" if not math.isfinite(x) else fmt.format(x)


def _joint(v: Any, j: int | None) -> Any:
    if j is None:
        return v
    return v[j] if isinstance(v, (list, tuple)) and len(v) > j else None


def _sig(x: Any) -> str:
    """Two or three significant digits, as a percentage table wants them."""
    v = _num(x)
    if not math.isfinite(v):
        return "n/a"
    a = abs(v)
    return f"{v:.0f}" if a >= 10 else (f"{v:.1f}" if a >= 1 else f"{v:.2f}")


def _table(headers: Sequence[str], rows: Sequence[Sequence[str]], align: Sequence[str] | None = None) -> str:
    align = align or ["---"] + ["---:"] * (len(headers) - 1)
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join(align) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


# -- compare -------------------------------------------------------------------------------------------------
def _results(run: Run) -> list[Mapping[str, Any]]:
    return [r for r in run.data.get("results", []) if isinstance(r, Mapping)]


def _n_seeds(run: Run) -> int:
    seeds = run.data.get("seeds") or []
    return len(seeds) or max((int(r.get("n_episodes", 1)) for r in _results(run)), default=1)


def _caption(run: Run) -> str:
    sc = run.data.get("scenario", {})
    n = _n_seeds(run)
    seeds = f"{n} seeds; mean ± 95 % interval half-width" if n > 1 else "one seed"
    t = _num(sc.get("metrics", {}).get("transient_s"))
    return f"Scenario `{sc.get('name', '?')}`, {seeds}; errors after the transient (t > {t:.3f} s)."


def _flags(r: Mapping[str, Any]) -> str:
    eps = r.get("episodes") or []
    nd = sum(1 for e in eps if _num(e.get("metrics", {}).get("diverged")) > 0)
    parts = [f"diverged {nd}/{len(eps)}"] if nd else []
    if r.get("failed_seeds"):
        parts.append(f"{len(r['failed_seeds'])} failed")
    return f" ({', '.join(parts)})" if parts else ""


def _cell(r: Mapping[str, Any], key: str, j: int | None, fmt: str, scale: float = 1.0) -> str:
    """Mean over seeds, with `` ± half-width`` of the 95 % interval when there is one."""
    m = _num(_joint(r.get("metrics", {}).get(key), j)) * scale
    text = _f(m, fmt)
    ci = r.get("interval95", {}).get(key)
    if ci is not None and math.isfinite(m):
        lo_hi = ci if j is None else _joint(ci, j)
        if isinstance(lo_hi, (list, tuple)) and len(lo_hi) == 2:
            text += " ± " + _f((_num(lo_hi[1]) - _num(lo_hi[0])) / 2, fmt, scale)
    return text


def _pair(r: Mapping[str, Any], key: str, fmt: str, scale: float = 1.0) -> str:
    a, b = _cell(r, key, 0, fmt, scale), _cell(r, key, 1, fmt, scale)
    return "n/a" if a == b == "n/a" else f"{a} / {b}"


def _compare_summary(run: Run) -> str:
    from .results import Results

    try:
        res = Results.from_dict(run.data)
    except (KeyError, TypeError, ValueError) as exc:
        raise ReportError(f"{str(run.path)!r}: cannot read the results ({exc})") from exc
    return res.to_markdown()


def _compare_headline(run: Run) -> str:
    rows = [
        [
            f"`{r['policy']}`{_flags(r)}",
            _cell(r, "ee_rms_mm", None, "{:.3f}"),
            _cell(r, "ee_max_mm", None, "{:.3f}"),
            _pair(r, "phi_tilde_rms", "{:.3f}"),
            _cell(r, "saturation_fraction", None, "{:.1f}", 100.0),
            _cell(r, "compute_us", None, "{:.1f}"),
        ]
        for r in _results(run)
    ]
    head = [
        "policy",
        "ee RMS [mm]",
        "ee max [mm]",
        "phi~ RMS, joint 1 / 2 [N m]",
        "saturated steps [%]",
        "predict [us]",
    ]
    return _caption(run) + "\n\n" + _table(head, rows)


def _compare_mismatch(run: Run) -> str:
    rows = [
        [
            f"`{r['policy']}`{_flags(r)}",
            _pair(r, "phi_tilde_rms", "{:.3f}"),
            _pair(r, "phi_tilde_rms_final", "{:.3f}"),
            _pair(r, "phi_tilde_rel", "{:.1f}", 100.0),
            _pair(r, "model_tilde_rms", "{:.3f}"),
        ]
        for r in _results(run)
    ]
    head = [
        "policy",
        "phi~ RMS [N m]",
        "phi~ RMS, last period [N m]",
        "phi~ RMS / phi RMS [%]",
        "own model-term mismatch RMS [N m]",
    ]
    return _caption(run) + " Joint 1 / joint 2.\n\n" + _table(head, rows)


def _compare_identification(run: Run) -> str:
    """Per law: worst relative error of the identifiable inertial / viscous coefficients at the end of the episode
    (the law's own estimate, or eq. 25 on its phi_hat), the lag-modelled and torque (IDIM-LS) regressions beside
    it, the row condition numbers and how many of the 12 coefficients the episode identifies."""
    rows = [
        [
            f"`{r['policy']}`{_flags(r)}",
            _cell(r, "ident_inertial_rel_err", None, "{:.2f}", 100.0),
            _cell(r, "ident_viscous_rel_err", None, "{:.1f}", 100.0),
            _cell(r, "ident_inertial_rel_err_mean", None, "{:.2f}", 100.0),
            _cell(r, "ident_inertial_rel_err_phi_lag", None, "{:.2f}", 100.0),
            _cell(r, "ident_inertial_rel_err_torque", None, "{:.3f}", 100.0),
            _pair(r, "ident_condition", "{:.3g}"),
            _cell(r, "ident_n_identifiable", None, "{:.0f}"),
        ]
        for r in _results(run)
    ]
    head = [
        "policy",
        "inertial err, end [%]",
        "viscous err, end [%]",
        "inertial err, mean after transient [%]",
        "inertial err, phi_lag [%]",
        "inertial err, torque IDIM-LS [%]",
        "condition, row 1 / 2",
        "identified of 12",
    ]
    note = (
        " Worst relative error over the identifiable coefficients of each group; n/a: the law identifies nothing "
        "(pd, ctc's fixed model, fat's time-domain weights)."
    )
    return _caption(run) + note + "\n\n" + _table(head, rows)


def _compare_episode(run: Run) -> str:
    rows = [
        [
            f"`{r['policy']}`{_flags(r)}",
            _cell(r, "ee_rms_mm_total", None, "{:.2f}"),
            _cell(r, "ee_max_mm_total", None, "{:.1f}"),
            _pair(r, "current_peak_a", "{:.2f}"),
            _pair(r, "current_rms_a", "{:.3f}"),
            _cell(r, "saturation_fraction", None, "{:.1f}", 100.0),
        ]
        for r in _results(run)
    ]
    head = [
        "policy",
        "ee RMS, whole episode [mm]",
        "ee max, whole episode [mm]",
        "peak current, joint 1 / 2 [A]",
        "RMS current, joint 1 / 2 [A]",
        "saturated steps [%]",
    ]
    sc = run.data.get("scenario", {})
    n = _n_seeds(run)
    seeds = "one seed" if n == 1 else f"{n} seeds"
    cap = f"Scenario `{sc.get('name', '?')}`, {seeds}; the whole episode, transient included."
    return cap + "\n\n" + _table(head, rows)


def _compare_ee_rms(runs: Sequence[Run]) -> str:
    order: list[str] = []
    for run in runs:
        for r in _results(run):
            if r["policy"] not in order:
                order.append(r["policy"])
    by_run = [{r["policy"]: r for r in _results(run)} for run in runs]
    head = ["policy"] + [f"`{run.name}`" + (f" ({_n_seeds(run)} seeds)" if _n_seeds(run) > 1 else "") for run in runs]
    rows = []
    for pol in order:
        row = [f"`{pol}`"]
        for table in by_run:
            found = table.get(pol)
            row.append("-" if found is None else _cell(found, "ee_rms_mm", None, "{:.3f}") + _flags(found))
        rows.append(row)
    starts = [_num(run.data.get("scenario", {}).get("metrics", {}).get("transient_s")) for run in runs]
    window = (
        f"t > {starts[0]:.3f} s"
        if len(set(starts)) == 1
        else ", ".join(f"`{run.name}` t > {t:.3f} s" for run, t in zip(runs, starts))
    )
    cap = (
        f"RMS Cartesian error after the transient ({window}) [mm]"
        + ("; mean ± 95 % interval half-width over the seeds" if any(_n_seeds(r) > 1 for r in runs) else "")
        + "."
    )
    return cap + "\n\n" + _table(head, rows)


# -- identify ------------------------------------------------------------------------------------------------
#: The paper's Table I, columns "Cal." and "Sim." (coefficient names of ``rfac_gym.COEFFICIENTS``).
PAPER_TABLE_I: dict[str, tuple[float, float]] = {
    "m11": (0.442, 0.442),
    "m11p": (0.028, 0.027),
    "m12": (0.009, 0.008),
    "m12p": (0.014, 0.015),
    "n11": (0.014, 0.014),
    "n12": (0.030, 0.028),
    "f11": (0.001, 0.004),
    "m21": (0.009, 0.009),
    "m21p": (0.014, 0.015),
    "m22": (0.222, 0.222),
    "n21": (0.014, 0.013),
    "f22": (0.001, 0.006),
}


def _methods(run: Run) -> list[str]:
    methods = run.data.get("settings", {}).get("methods")
    if not methods:
        methods = list(run.data.get("relative_error", {}))
    return [str(m) for m in methods]


def _identify_table1(run: Run) -> str:
    coeffs = run.data["coefficients"]
    rel = run.data.get("relative_error", {})
    worst = run.data.get("max_relative_error", {})
    methods = _methods(run)
    head = ["Var.", "paper's formula", "this arm", "paper Cal. / Sim.", "true"] + [f"`{m}`" for m in methods]
    rows = []
    for name, c in coeffs.items():
        paper = PAPER_TABLE_I.get(name)
        row = [
            f"`{name}`",
            str(c.get("formula_paper", "")),
            str(c.get("formula_arm", "")),
            f"{paper[0]:.3f} / {paper[1]:.3f}" if paper else "",
            _f(c.get("true"), "{:.5g}"),
        ]
        for m in methods:
            e = _num(rel.get(m, {}).get(name))
            row.append(_f(c.get(m), "{:.5g}") + (f" ({100 * e:+.2f} %)" if math.isfinite(e) else ""))
        rows.append(row)
    for group, fmt in (("inertial", "{:.2f} %"), ("viscous", "{:.1f} %")):
        rows.append(
            [f"**max \\|err\\| {group}**", "", "", "", ""]
            + [_f(worst.get(m, {}).get(group), fmt, 100.0) for m in methods]
        )
    return _table(head, rows, ["---"] * len(head))


def _pair_text(v: Any, fmt: str = "{:.3g}") -> str:
    if isinstance(v, (list, tuple)):
        return "(" + ", ".join(_f(x, fmt) for x in v) + ")"
    return _f(v, fmt)


def _slash(v: Any, fmt: str) -> str:
    """``"a / b"`` for a pair, the number for a scalar, ``n/a`` for nothing."""
    if isinstance(v, (list, tuple)):
        return " / ".join(_f(x, fmt) for x in v) if v else "n/a"
    return _f(v, fmt)


def _identify_experiment(run: Run) -> str:
    s = run.data.get("settings", {})
    ex = run.data.get("excitation") or {}
    dt = _num(s.get("dt_s"))
    rate = _f(1.0 / dt if dt > 0 else math.nan, "{:g}")
    lines = [
        (
            f"- arm: `{s.get('scenario', 'default')}`; controller `{s.get('controller')}` "
            f"{json.dumps(s.get('controller_kwargs', {}), sort_keys=True)}; {_f(s.get('duration_s'), '{:g}')} s "
            f"at {rate} Hz, the first {_f(s.get('transient_s'), '{:g}')} s discarded; filter: {s.get('filter')}"
        )
    ]
    if ex:
        start = _num(ex.get("initial_condition_number"))
        lines.append(
            f"- excitation `{ex.get('kind')}`: condition number {_f(ex.get('condition_number'), '{:.0f}')}"
            + (f" (random start: {start:.3g})" if math.isfinite(start) else "")
            + f"; peak feed-forward current {_pair_text((ex.get('usage_run') or ex.get('usage') or {}).get('current'), '{:.2f}')}"
            f" of the limit {_f((ex.get('limits') or {}).get('current_fraction'), '{:g}')} i_max"
            + (" over the whole run" if ex.get("usage_run") else "")
        )
    for src, sel in (run.data.get("selection") or {}).items():
        thr = sel.get("x_threshold_nm")
        regime = f"|X| <= {_f(thr, '{:g}')} N m" if thr is not None else "all samples after the transient"
        lines.append(
            f"- `{src}` methods: {sel.get('selected')} of the {sel.get('after_transient')} samples after "
            f"the transient ({regime}); measured "
            f"|X| RMS {_pair_text(sel.get('x_rms_nm'))} N m; right-hand side RMS "
            f"{_pair_text(sel.get('b_rms_nm'))} N m"
        )
    sat = ((run.data.get("selection") or {}).get("torque") or {}).get("saturated_fraction")
    if sat is not None:
        lines.append(
            f"- current saturated after the transient: {_slash([100 * _num(v) for v in sat], '{:.2g}')} % of the steps"
        )
    lines.extend(f"- warning: {w}" for w in run.data.get("warnings") or [])
    return "\n".join(lines) + "\n"


#: identify options that do not change the experiment (left out of the row labels of ``accuracy``).
_NOT_SETTINGS = frozenset(
    {"methods", "out", "json", "save_method", "command"}
    | {"export", "export_log", "export_rate", "export_columns", "export_digits"}  # files written beside the run
)


def _identify_defaults() -> dict[str, Any] | None:
    """The defaults of ``rfac-bench identify``'s options, from its own parser (None if it cannot be built)."""
    import argparse

    try:
        from .identification import add_arguments

        parser = argparse.ArgumentParser()
        add_arguments(parser)
        return dict(vars(parser.parse_args([])))
    except (Exception, SystemExit):  # labels fall back to the first run's options
        return None


def _options_label(args: Mapping[str, Any], defaults: Mapping[str, Any]) -> str:
    parts = []
    for key, value in args.items():
        if key in _NOT_SETTINGS or key.startswith("_") or key not in defaults or value == defaults[key]:
            continue
        opt = "--" + key.replace("_", "-")
        if value is True:
            parts.append(opt)
        elif value is False or value is None:
            continue
        elif key == "arm":
            parts.append(f"{opt} {Path(str(value)).name}")
        elif isinstance(value, float):
            parts.append(f"{opt} {value:g}")
        else:
            parts.append(f"{opt} {value}")
    return f"`{' '.join(parts)}`" if parts else "(no options)"


def _identify_accuracy(runs: Sequence[Run]) -> str:
    methods = _methods(runs[0])
    for run in runs[1:]:
        methods = [m for m in methods if m in _methods(run)]
    defaults = _identify_defaults() or dict(runs[0].data.get("settings", {}).get("cli_args", {}))
    head = ["options", "cond", "torque RMS [N m]", "\\|X\\| RMS [N m]"] + [f"`{m}`" for m in methods]
    rows = []
    for run in runs:
        args = run.data.get("settings", {}).get("cli_args", {})
        worst = run.data.get("max_relative_error", {})
        cond = (run.data.get("excitation") or {}).get("condition_number")
        sel = run.data.get("selection") or {}
        torque = (sel.get("torque") or {}).get("b_rms_nm")
        x = next((v.get("x_rms_nm") for v in sel.values() if v.get("x_rms_nm") is not None), None)
        row = [_options_label(args, defaults), _f(cond, "{:.0f}"), _slash(torque, "{:.2g}"), _slash(x, "{:.2g}")]
        for m in methods:
            w = worst.get(m, {})
            row.append(f"{_sig(100 * _num(w.get('inertial')))} / {_sig(100 * _num(w.get('viscous')))}")
        rows.append(row)
    return (
        "Largest \\|relative error\\| of the inertial / viscous coefficients [%] of each method; `cond` is the "
        "excitation's condition number, torque and \\|X\\| the RMS applied torque and measured mismatch "
        "`X = phi_hat - phi` after the transient (joint 1 / 2).\n\n" + _table(head, rows)
    )


def _identify_validation(run: Run) -> str:
    """Per method: worst errors, physical consistency and the cross-validation error (``--validate LOG2``)."""
    worst = run.data.get("max_relative_error", {})
    cons = run.data.get("physical_consistency") or {}
    val = run.data.get("validation") or {}
    rows = []
    for m in _methods(run):
        w, c = worst.get(m, {}), cons.get(m) or {}
        v = (val.get("methods") or {}).get(m) or {}
        ok = c.get("consistent")
        rows.append(
            [
                f"`{m}`",
                f"{_sig(100 * _num(w.get('inertial')))} / {_sig(100 * _num(w.get('viscous')))}",
                "n/a" if ok is None else ("yes" if ok else "no: " + "; ".join(c.get("problems") or [])),
                _f(c.get("min_eigenvalue"), "{:.3g}"),
                _slash(v.get("rms_error_nm"), "{:.3g}"),
                _slash([100 * _num(x) for x in v.get("relative_rms_error") or []], "{:.2f}"),
            ]
        )
    head = ["method", "max \\|err\\| inertial / viscous [%]", "physically consistent", "min eig M [kg m^2]"]
    head += ["validation RMS error [N m]", "[% of torque RMS]"]
    caption = (
        f"Cross-validation on `{Path(str(val.get('data'))).name}` ({val.get('samples')} samples): torque prediction "
        "error per joint (1 / 2)."
        if val
        else "No validation log (`--validate LOG2`)."
    )
    return (
        caption
        + " Physically consistent: mass matrix positive definite over the elbow range, friction >= 0.\n\n"
        + _table(head, rows, ["---", "---:", "---", "---:", "---:", "---:"])
    )


# -- perf ----------------------------------------------------------------------------------------------------
def _perf_env(run: Run) -> str:
    env = run.data.get("env", {})
    m = run.data.get("machine", {})
    rows = [["`RFAC-Arm2-v0`", _f(env.get("RFAC-Arm2-v0"), "{:,.0f}")]]
    if env.get("Reacher-v5"):
        rows.append(["`Reacher-v5` (MuJoCo)", _f(env.get("Reacher-v5"), "{:,.0f}")])
        rows.append(["ratio RFAC / Reacher", _f(env.get("ratio"), "{:.2f}")])
    else:
        note = str(env.get("reacher_note") or "mujoco is not installed")
        note = note.removeprefix("not measured: ")
        rows.append(["`Reacher-v5` (MuJoCo)", f"not measured ({note})"])
    cap = (
        f"`gymnasium.make`, random actions, {env.get('steps')} steps per measurement; {m.get('cpus')} CPUs, "
        f"Python {m.get('python')}."
    )
    return cap + "\n\n" + _table(["environment", "steps/s"], rows)


def _perf_controllers(run: Run) -> str:
    ctrl = run.data.get("controllers") or {}
    if not ctrl:
        raise ReportError(f"{str(run.path)!r} has no controller timings (was it run with a failing import?)")
    sizes = list(ctrl)
    names = list(ctrl[sizes[0]])
    first, last = sizes[0], sizes[-1]
    pd = _num(ctrl[first].get("pd", {}).get("us_per_env"))
    head = ["controller"] + [f"n_envs = {s} [us/env]" for s in sizes]
    if len(sizes) > 1:
        head.append(f"batching speed-up ({first} -> {last})")
    if math.isfinite(pd):
        head.append(f"x `pd` (n_envs = {first})")
    rows = []
    for name in names:
        v = [_num(ctrl[s].get(name, {}).get("us_per_env")) for s in sizes]
        row = [f"`{name}`"] + [_f(x, "{:.2f}") for x in v]
        if len(sizes) > 1:
            row.append(_f(v[0] / v[-1] if v[-1] > 0 else math.nan, "{:.0f}"))
        if math.isfinite(pd):
            row.append(_f(v[0] / pd, "{:.2f}"))
        rows.append(row)
    return "Microseconds per `predict` per env (best of 3 x 2000 calls on observations near the circle).\n\n" + _table(
        head, rows
    )


def _perf_compare(run: Run) -> str:
    c = run.data.get("compare")
    if not c:
        raise ReportError(f"{str(run.path)!r} has no compare timing (it was run with --no-compare)")
    row = [
        f"`{c.get('command')}`",
        _f(c.get("wall_s"), "{:.1f}"),
        _f(c.get("wall_s_episodes"), "{:.1f}"),
        _f(c.get("wall_s_figures"), "{:.1f}"),
        "ok" if c.get("returncode") == 0 else f"exit {c.get('returncode')}",
    ]
    return _table(["command", "wall time [s]", "episodes [s]", "figures [s]", "status"], [row])


# -- soak ----------------------------------------------------------------------------------------------------
def _soak_table(run: Run) -> str:
    from .soak import SoakResult

    try:
        res = SoakResult.from_dict(run.data)
    except (KeyError, TypeError, ValueError) as exc:
        raise ReportError(f"{str(run.path)!r}: cannot read the soak result ({exc})") from exc
    return res.to_markdown()


# -- sweep ---------------------------------------------------------------------------------------------------
def _sweep_best(run: Run, metric: str, n: int = 10) -> str:
    """The ``n`` configurations of a sweep with the lowest mean ``metric`` (its ``summary.csv``)."""
    import csv

    path = run.path.parent / "summary.csv"
    try:
        with path.open(encoding="utf-8", newline="") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as exc:
        raise ReportError(f"sweep folder {str(run.path.parent)!r} has no readable summary.csv ({exc})") from exc
    config = (
        [c for c in run.data.get("columns", {}) if c != "seed"] if isinstance(run.data.get("columns"), Mapping) else []
    )
    if not rows:
        raise ReportError(f"{str(path)!r} has no rows")
    config = [c for c in config if c in rows[0]] or [c for c in rows[0] if c not in ("n", "failed") and "[" not in c]
    shown = ("ee_rms_mm", "ee_max_mm", "current_chatter_a", "saturation_fraction", "ident_inertial_rel_err")
    if f"{metric}_mean" not in rows[0]:
        raise ReportError(f"{str(path)!r} has no column {metric}_mean")
    good = [r for r in rows if math.isfinite(_num(r.get(f"{metric}_mean")))]
    good.sort(key=lambda r: _num(r[f"{metric}_mean"]))
    units = {"ee_rms_mm": "mm", "ee_max_mm": "mm", "current_chatter_a": "A"}
    cols = [m for m in shown if f"{m}_mean" in rows[0]]
    head = [*config, "seeds", *(f"{m} [{units.get(m, '-')}]" for m in cols)]
    body = [
        [*(r.get(c, "") for c in config), r.get("n", ""), *(_f(r.get(f"{m}_mean"), "{:.3g}") for m in cols)]
        for r in good[:n]
    ]
    title = f"Sweep `{run.data.get('name')}`: the {min(n, len(good))} of {len(rows)} configurations with the lowest mean {metric}.\n\n"
    return title + _table(head, body, ["---"] * len(config) + ["---:"] * (1 + len(cols)))


def _bench_lockstep(run: Run) -> str:
    rows = run.data.get("lockstep")
    if not isinstance(rows, list) or not rows:
        raise ReportError(f"{str(run.path)!r} has no lockstep part (python -m eval.sweep.bench --parts lockstep)")
    r0 = rows[0]
    batches = [int(b) for b in r0.get("batches") or [r0.get("batch")]]
    one = len(batches) == 1 and "lockstep" in r0  # a file of the one-batch bench

    def speed(r: Mapping[str, Any], b: int) -> float:
        return _num(r.get("lockstep" if one else f"lockstep_{b}"))

    last = batches[-1]
    head = ["law", "one at a time [steps/s]"]
    for b in batches:
        head += [f"lockstep {b} [arm steps/s]", f"ratio {b}"]
    head += [f"per arm {last} [us]", "ArmSimulation.step floor [us]", "Space.step floor [us]", f"{last} / Space.step"]
    body = []
    for r in rows:
        cells = [f"`{r.get('law')}`", _f(r.get("single"), "{:,.0f}")]
        for b in batches:
            cells += [_f(speed(r, b), "{:,.0f}"), _f(speed(r, b) / _num(r.get("single")), "{:.1f}")]
        cells += [
            _f(1e6 / speed(r, last), "{:.2f}"),
            _f(1e6 / _num(r.get("sim_step_floor")), "{:.2f}"),
            _f(1e6 / _num(r.get("space_step_floor")), "{:.2f}"),
            _f(_num(r.get("space_step_floor")) / speed(r, last), "{:.1f}"),
        ]
        body.append(cells)
    command = re.sub(r"\s--out\s+\S+", "", str(run.data.get("command")))
    cap = (
        f"`{command}`: episodes of {_f(r0.get('duration_s'), '{:g}')} s on the paper scenario, one "
        f"process, best of the repeats; the last column is the per arm-step cost of the {last}-episode batch over "
        "pymunk's `Space.step` of one arm in its own space.\n\n"
    )
    return cap + _table(head, body, ["---"] + ["---:"] * (len(head) - 1))


def _bench_engines(run: Run) -> str:
    e, g = run.data.get("engines"), run.data.get("large")
    if not isinstance(e, Mapping) and not isinstance(g, Mapping):
        raise ReportError(f"{str(run.path)!r} has no engines or large part (python -m eval.sweep.bench)")
    head = ["sweep", "engine", "wall [s]", "of which engine start-up [s]"]
    body = []
    if isinstance(e, Mapping):
        j = e.get("jobs")
        what = f"{e.get('episodes')} x {_f(e.get('duration_s'), '{:g}')} s"
        for key, label in (
            ("ray_1", "Ray, 1 CPU"),
            (f"ray_{j}", f"Ray, {j} CPUs"),
            (f"process_{j}", f"process pool, {j}"),
        ):
            body.append([what, label, _f(e.get(key), "{:.1f}"), _f(e.get(key + "_start"), "{:.1f}")])
    if isinstance(g, Mapping):
        body.append(
            [
                f"{g.get('episodes')} x {_f(g.get('duration_s'), '{:g}')} s",
                f"Ray, {g.get('jobs')} CPUs",
                _f(g.get("wall_s"), "{:.0f}"),
                "",
            ]
        )
    text = _table(head, body, ["---", "---", "---:", "---:"])
    if isinstance(e, Mapping):
        text += (
            f"\nRay {e.get('jobs')} CPUs against 1: x{_f(e.get('speedup_ray'), '{:.2f}')} end to end, "
            f"x{_f(e.get('speedup_ray_after_start'), '{:.2f}')} after start-up; Ray against the process pool: "
            f"{_f(100 * _num(e.get('ray_overhead')), '{:+.0f}')} % end to end, "
            f"{_f(100 * _num(e.get('ray_overhead_after_start')), '{:+.0f}')} % after start-up.\n"
        )
    return text


def _sweep_by_policy(run: Run) -> str:
    """Per policy of a sweep: the spread of its mean RMS error over its configurations, and its median effort."""
    import csv
    import statistics

    path = run.path.parent / "summary.csv"
    try:
        with path.open(encoding="utf-8", newline="") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as exc:
        raise ReportError(f"sweep folder {str(run.path.parent)!r} has no readable summary.csv ({exc})") from exc
    groups: dict[str, list[Mapping[str, str]]] = {}
    for r in rows:
        groups.setdefault(str(r.get("policy")), []).append(r)

    def col(rs: Sequence[Mapping[str, str]], key: str) -> list[float]:
        return [v for v in (_num(r.get(key)) for r in rs) if math.isfinite(v)]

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
                _f(min(e) if e else math.nan, "{:.3g}"),
                _f(statistics.median(e) if e else math.nan, "{:.3g}"),
                _f(max(e) if e else math.nan, "{:.3g}"),
                _f(statistics.median(c) if c else math.nan, "{:.3g}"),
                _f(statistics.median(sat) if sat else math.nan, "{:.3g}"),
            ]
        )
    title = f"Sweep `{run.data.get('name')}`: each policy over its {len(rows) // max(1, len(groups))} configurations (means over seeds).\n\n"
    return title + _table(head, body, ["---"] + ["---:"] * 6)


def _tune_table(run: Run) -> str:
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
        dcell = "" if not d0 else _f(d0.get("ee_rms_mm"), "{:.3g}") + ("" if d0.get("feasible") else " (infeasible)")
        cells = [
            f"`{law}`",
            kw,
            _f(r.get("ee_rms_mm"), "{:.3g}"),
            f"{r.get('feasible_trials')} of {d.get('budget')}",
            _f(r.get("wall_s"), "{:.0f}"),
        ]
        if with_defaults:
            cells.insert(3, dcell)
        body.append(cells)
    c = d.get("constraints", {})
    cap = (
        f"Suite `{d.get('suite')}` ({d.get('members')} members), {d.get('budget')} trials per law in batches of "
        f"{d.get('batch')}, sampler seed {d.get('seed')}; constraints: mean current chatter <= "
        f"{c.get('chatter_max')} A, saturated steps <= {100 * _num(c.get('saturation_max')):g} % on every member; "
        f"{_f(d.get('wall_s'), '{:.0f}')} s in all."
    )
    if d.get("objective_description"):  # tune.json of a version that starts every study at the defaults
        cap += f" Objective: the {d['objective_description']}; trial 0 of every law is the law at its defaults."
    cap += "\n\n"
    return cap + _table(head, body, ["---", "---"] + ["---:"] * (len(head) - 2))


def _kw(v: Any) -> str:
    if isinstance(v, list):
        return "[" + ", ".join(_kw(x) for x in v) + "]"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _verdict(run: Run) -> Any:
    from .verdict import VerdictResult

    return VerdictResult.from_json(run.data)


def _verdict_table(run: Run) -> str:
    return str(_verdict(run).three_way())


def _verdict_part(method: str, what: str) -> Callable[[Run], str]:
    def render(run: Run) -> str:
        text = str(getattr(_verdict(run), method)())
        if not text:
            raise ReportError(f"verdict run {str(run.path)!r} has no {what} (made by an older rfac-bench verdict?)")
        return text

    return render


def _verdict_robustness(run: Run) -> str:
    text = _verdict(run).robustness
    if not text:
        raise ReportError(f"verdict run {str(run.path)!r} embeds no robustness margins (run it with --robustness DIR)")
    return str(text).strip() + "\n"


def _verdict_pareto(run: Run) -> str:
    path = run.path.parent / "pareto.md"
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ReportError(f"verdict folder {str(run.path.parent)!r} has no pareto.md (run it with --tuned)") from exc
    lines = [f"**{ln[3:]}**" if ln.startswith("## ") else ln for ln in text.splitlines() if not ln.startswith("# ")]
    return "\n".join(lines).strip() + "\n"


def _residual_baselines(run: Run) -> str:
    from .training.baselines import baseline_table

    return baseline_table(run.data)


def _residual_safety(run: Run) -> str:
    from .training.baselines import safety_table

    return safety_table(run.data)


def _residual_seen(run: Run) -> str:
    from .training.baselines import seen_table

    return seen_table(run.data)


def _robustness_margins(run: Run) -> str:
    from .robustness import margins_table

    return margins_table(run.data)


def _sweep_best_error(run: Run) -> str:
    return _sweep_best(run, "ee_rms_mm")


def _sweep_best_ident(run: Run) -> str:
    return _sweep_best(run, "ident_inertial_rel_err")


# -- registry ------------------------------------------------------------------------------------------------
#: table -> (run kind, takes several runs, renderer, description). A renderer of a single-run table gets a
#: :class:`Run`, one of a multi-run table a list of them.
TABLES: dict[str, tuple[str, bool, Callable[[Any], str], str]] = {
    "summary": ("compare", False, _compare_summary, "the run's results.md table (every column)"),
    "headline": ("compare", False, _compare_headline, "tracking error, phi-tilde, saturation and cost"),
    "mismatch": ("compare", False, _compare_mismatch, "phi-tilde and each law's own model-term mismatch (Fig. 8)"),
    "identification": (
        "compare",
        False,
        _compare_identification,
        "online identification accuracy and identifiability of every law (eval.identification.online)",
    ),
    "episode": ("compare", False, _compare_episode, "whole-episode errors and currents (transient included)"),
    "ee_rms": ("compare", True, _compare_ee_rms, "RMS error after the transient of every policy across runs"),
    "table1": ("identify", False, _identify_table1, "the paper's Table I with every method's estimates"),
    "experiment": ("identify", False, _identify_experiment, "excitation, samples and regime of the experiment"),
    "accuracy": ("identify", True, _identify_accuracy, "worst inertial / viscous error of each method across runs"),
    "validation": (
        "identify",
        False,
        _identify_validation,
        "each method's physical consistency and torque prediction error on the --validate log",
    ),
    "env": ("perf", False, _perf_env, "environment steps per second"),
    "controllers": ("perf", False, _perf_controllers, "per-step cost of every controller"),
    "compare": ("perf", False, _perf_compare, "wall time of rfac-bench compare with its defaults"),
    "soak": ("soak", False, _soak_table, "soak test: per-window error, peak command, saturation and verdict"),
    "best": ("sweep", False, _sweep_best_error, "sweep: the 10 configurations with the lowest RMS error"),
    "best-ident": ("sweep", False, _sweep_best_ident, "sweep: the 10 with the lowest inertial identification error"),
    "by-policy": (
        "sweep",
        False,
        _sweep_by_policy,
        "sweep: per policy, min / median / max RMS error and median effort",
    ),
    "tuned": ("tune", False, _tune_table, "rfac-bench tune: each law's tuned keywords, error, feasible trials"),
    "three-way": (
        "verdict",
        False,
        _verdict_table,
        "every law at paper, matched and tuned gains on the held-out suite",
    ),
    "pareto": ("verdict", False, _verdict_pareto, "each law's Pareto front of error against effort, dominance"),
    "effort": (
        "verdict",
        False,
        _verdict_part("effort_table", "effort table"),
        "each law's tuned gains held to the effort limits on the held-out suite (re-scored tuning trials)",
    ),
    "paired": (
        "verdict",
        False,
        _verdict_part("paired_table", "paired comparisons"),
        "the reference law against every other, paired per member: ratio, interval, decision, detectable ratio",
    ),
    "families": (
        "verdict",
        False,
        _verdict_part("families_table", "per-family table"),
        "per suite family at the tuned gains: each law's error and the reference law's ratio to each other",
    ),
    "matrix": (
        "verdict",
        False,
        _verdict_part("matrix", "pair matrix"),
        "every pair of laws at the tuned gains: geometric-mean ratio and decision",
    ),
    "robustness": ("verdict", False, _verdict_robustness, "the robustness margins embedded with verdict --robustness"),
    "residual-baselines": (
        "residual-verdict",
        False,
        _residual_baselines,
        "residual RL against the base at paper and tuned gains, oracle ctc, best tuned law, RL from scratch",
    ),
    "residual-safety": (
        "residual-verdict",
        False,
        _residual_safety,
        "residual RL: hybrid max error against the tuned base's on the test and beyond-the-limits suites",
    ),
    "residual-seen": (
        "residual-verdict",
        False,
        _residual_seen,
        "residual RL: the tuned base and each hybrid on the training suite's training and validation members",
    ),
    "lockstep": ("sweep-bench", False, _bench_lockstep, "lockstep batch against one episode at a time, per law"),
    "engines": ("sweep-bench", False, _bench_engines, "sweep wall time on Ray (1 and 2 CPUs) and a process pool"),
    "margins": ("robustness", False, _robustness_margins, "each law's robustness margins per axis and gain point"),
}


def render(table: str, runs: Sequence[Run]) -> str:
    """The Markdown of ``table`` for ``runs`` (one run, or several for a multi-run table), ending in a newline.

    Raises:
        ReportError: unknown table, wrong number of runs, or a run of the wrong kind.
    """
    if table not in TABLES:
        raise ReportError(f"unknown table {table!r}; valid tables: {', '.join(TABLES)}")
    kind, multi, fn, _ = TABLES[table]
    if not runs:
        raise ReportError(f"table {table!r} needs at least one run")
    for r in runs:
        if r.kind != kind:
            valid = ", ".join(t for t, v in TABLES.items() if v[0] == r.kind)
            raise ReportError(
                f"table {table!r} needs {kind} runs; {r.name!r} is a {r.kind} run (tables of {r.kind} runs: {valid})"
            )
    if not multi and len(runs) != 1:
        raise ReportError(f"table {table!r} takes one run, got {len(runs)} ({'+'.join(r.name for r in runs)})")
    try:
        text = fn(list(runs)) if multi else fn(runs[0])
    except ReportError:
        raise
    except (KeyError, TypeError, IndexError, AttributeError) as exc:
        names = ", ".join(str(r.path) for r in runs)
        raise ReportError(f"cannot render table {table!r} from {names}: missing or malformed field {exc}") from exc
    return text.rstrip("\n") + "\n"


# -- pages ---------------------------------------------------------------------------------------------------
def _parse_key(key: str, page: Path, line: int) -> tuple[tuple[str, ...], str]:
    names, sep, table = key.rpartition("/")
    runs = tuple(names.split("+")) if sep else ()
    if not sep or not table or not all(_NAME.match(n) for n in runs):
        raise ReportError(f"{page}:{line + 1}: bad report key {key!r}; expected RUN/TABLE or RUN+RUN/TABLE")
    return runs, table


def find_blocks(page: Path, lines: Sequence[str]) -> list[Block]:
    """The blocks of one page (lines split without their newline characters).

    A marker stands alone on its line; markers inside fenced code blocks (```` ``` ```` or ``~~~``) and inside
    running text (e.g. in backticks) are not blocks.

    Raises:
        ReportError: a closing marker without its opening one, a block not closed, or one inside another.
    """
    blocks = []
    open_at: tuple[int, str] | None = None
    fence: str | None = None
    for i, line in enumerate(lines):
        mf = _FENCE.match(line)
        if mf and open_at is None:
            fence = None if fence == mf[1] else (fence or mf[1])
            continue
        if fence is not None:  # markers inside a fenced code block are examples, not blocks
            continue
        mo, mc = _OPEN.match(line), _CLOSE.match(line)
        if mo:
            if open_at is not None:
                raise ReportError(
                    f"{page}:{i + 1}: block {mo['key']!r} starts inside block {open_at[1]!r} "
                    f"(opened on line {open_at[0] + 1}, not closed)"
                )
            open_at = (i, mo["key"])
        elif mc:
            if open_at is None or mc["key"] != open_at[1]:
                expected = f"; expected <!-- /report:{open_at[1]} -->" if open_at else ""
                raise ReportError(
                    f"{page}:{i + 1}: closing marker of {mc['key']!r} without its opening "
                    f"<!-- report:{mc['key']} -->{expected}"
                )
            runs, table = _parse_key(open_at[1], page, open_at[0])
            blocks.append(Block(page, open_at[1], runs, table, open_at[0], i))
            open_at = None
        elif _ANY_MARKER.search(line):
            raise ReportError(
                f"{page}:{i + 1}: a report marker must stand alone on its line as "
                f"<!-- report:RUN/TABLE --> or <!-- /report:RUN/TABLE -->: {line.strip()!r}"
            )
    if open_at is not None:
        raise ReportError(
            f"{page}:{open_at[0] + 1}: block {open_at[1]!r} is not closed (add <!-- /report:{open_at[1]} -->)"
        )
    return blocks


def render_page(
    page: Path, text: str, runs: Mapping[str, Run], summary: ReportSummary | None = None
) -> tuple[str, list[Block]]:
    """``text`` with every block whose runs are all in ``runs`` re-rendered; also returns those blocks.

    The content between the markers becomes a blank line, the table and a blank line; everything else, the
    markers included, is kept byte for byte.
    """
    lines = text.split("\n")
    blocks = find_blocks(page, lines)
    done: list[Block] = []
    out: list[str] = []
    pos = 0
    for b in blocks:
        out.extend(lines[pos : b.start + 1])
        missing = tuple(n for n in b.runs if n not in runs)
        old = lines[b.start + 1 : b.end]
        if missing:
            out.extend(old)
            if summary is not None and len(missing) < len(b.runs):
                summary.skipped.append((page, b.key, missing))
        else:
            try:
                body = render(b.table, [runs[n] for n in b.runs])
            except ReportError as exc:
                raise ReportError(f"{page}:{b.start + 1}: block {b.key!r}: {exc}") from None
            new = [""] + body.rstrip("\n").split("\n") + [""]
            out.extend(new)
            done.append(b)
            if summary is not None:
                (summary.unchanged if new == old else summary.rewritten).append((page, b.key))
        pos = b.end
    out.extend(lines[pos:])
    return "\n".join(out), done


def find_pages(docs: str | os.PathLike[str]) -> tuple[list[Path], bool]:
    """The pages to update and whether they were named explicitly.

    A folder gives its ``*.md`` files and the ``README.md`` beside it (in its parent folder), if there is one; a
    file gives itself.

    Raises:
        ReportError: the path does not exist, or is a file that is not Markdown.
    """
    p = Path(docs)
    if p.is_dir():
        pages = sorted(q for q in p.glob("*.md") if q.is_file())
        readme = Path(os.path.normpath(p / os.pardir / "README.md"))
        if readme.is_file() and readme.resolve() not in {q.resolve() for q in pages}:
            pages.append(readme)
        return pages, False
    if p.is_file():
        if p.suffix.lower() not in (".md", ".markdown"):
            raise ReportError(f"--docs {str(docs)!r} is not a Markdown page (.md) or a folder of them")
        return [p], True
    raise ReportError(f"--docs {str(docs)!r} does not exist")


def update_docs(
    runs: Sequence[str | os.PathLike[str] | Run], docs: str | os.PathLike[str] = "docs", check: bool = False
) -> ReportSummary:
    """Rewrite the generated blocks of the documentation from run folders.

    Args:
        runs: run folders or results files (``PATH`` or ``NAME=PATH``, see :func:`parse_run_argument`), or
            :class:`Run` objects.
        docs: a folder of pages (its ``*.md`` files and the ``README.md`` beside it) or one Markdown page.
        check: write nothing; the summary tells which blocks are out of date.

    Returns:
        a :class:`ReportSummary`; pages are written (atomically) only where a block changed.

    Raises:
        ReportError: a run cannot be read, two runs share a name, a page named by ``docs`` has no block for the
            given runs, a given run is used by no block that could be rendered, or a block is malformed or names
            an unknown table.
    """
    if not runs:
        raise ReportError("give at least one run folder")
    loaded: dict[str, Run] = {}
    for item in runs:
        run = item if isinstance(item, Run) else parse_run_argument(os.fspath(item))
        if run.name in loaded:
            raise ReportError(
                f"two runs are named {run.name!r} ({loaded[run.name].path} and {run.path}); name one with NAME=PATH"
            )
        loaded[run.name] = run
    pages, explicit = find_pages(docs)
    summary = ReportSummary()
    used: set[str] = set()
    mentioned: set[str] = set()
    new_texts: dict[Path, tuple[str, str]] = {}
    for page in pages:
        try:
            text = page.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise ReportError(f"cannot read page {str(page)!r}: {exc}") from exc
        new, done = render_page(page, text, loaded, summary)
        if explicit and not done:
            raise ReportError(
                f"page {str(page)!r} has no block for the given run(s) "
                f"{', '.join(loaded)} (add <!-- report:{next(iter(loaded))}/TABLE --> ... "
                f"<!-- /report:{next(iter(loaded))}/TABLE -->; tables: {', '.join(TABLES)})"
            )
        for b in find_blocks(page, text.split("\n")):
            mentioned.update(n for n in b.runs if n in loaded)
        for b in done:
            used.update(b.runs)
        new_texts[page] = (text, new)
    unused = [n for n in loaded if n not in used]
    if unused:
        where = str(docs)
        details = []
        for n in unused:
            if n in mentioned:
                details.append(f"{n!r} is only in blocks that also need runs that were not given")
            else:
                details.append(f"no page in {where!r} has a block <!-- report:{n}/TABLE --> for run {n!r}")
        raise ReportError("; ".join(details))
    if not check:
        changed = [page for page, (old, new) in new_texts.items() if new != old]
        # every page is checked before the first is written, so a page that cannot be written changes nothing
        blocked = [str(p) for p in changed if not (os.access(p, os.W_OK) and os.access(p.parent, os.W_OK | os.X_OK))]
        if blocked:
            raise ReportError(
                f"cannot write page(s) {', '.join(map(repr, blocked))} (no write permission on the file or its "
                "folder); nothing was written"
            )
        for page in changed:
            try:
                atomic_write_text(page, new_texts[page][1])
            except OSError as exc:
                raise ReportError(f"cannot write page {str(page)!r}: {exc.strerror or exc}") from None
            summary.pages_written.append(page)
    return summary

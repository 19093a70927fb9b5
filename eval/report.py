"""Regenerate the tables of the documentation from run folders (``rfac-bench report``).

A page marks every generated table with a pair of HTML comments, which Markdown renderers do not show::

    <!-- report:paper/summary -->

    | policy | ee RMS [mm] | ...        (everything between the markers is rewritten)

    <!-- /report:paper/summary -->

The key is ``RUNS/TABLE``: ``RUNS`` names one run, or several joined by ``+`` for a table across runs
(``paper+unmodeled+paper-noisy/ee_rms``), and ``TABLE`` is one of :data:`TABLES`. :func:`update_docs` reads the
given runs, renders every block whose runs were all given, and rewrites the pages; text outside the markers is
never touched, a block whose runs were not given is left as it is, and running it twice changes nothing.

The tables themselves belong to the commands that write the runs: each :class:`Table` of :data:`TABLES` names its
renderer as ``module:function`` beside the command's result type (:mod:`eval.tables`), imported when it renders.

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

import importlib
import json
import os
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from rfac_gym.io import atomic_write_text

from .tables import ReportError, Run

__all__ = [
    "ReportError",
    "Run",
    "Block",
    "ReportSummary",
    "Table",
    "TABLES",
    "RUN_FILES",
    "load_run",
    "parse_run_argument",
    "render",
    "render_page",
    "find_pages",
    "update_docs",
]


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


# -- registry ------------------------------------------------------------------------------------------------
class Table(NamedTuple):
    """A table of :data:`TABLES`: which runs it is rendered from, and the producer's renderer that does it."""

    kind: str  #: the kind of run it reads (:data:`RUN_FILES`)
    takes: str  #: what the renderer is given: "run" (a :class:`Run`), "runs" (a list: a table across runs), "data"
    renderer: str  #: ``module:function`` of the command that writes that kind of run (imported when rendered)
    description: str

    @property
    def multi(self) -> bool:
        """Whether it is a table across several runs."""
        return self.takes == "runs"


#: table -> its :class:`Table`. Each command renders the tables of its own results (:mod:`eval.tables`).
TABLES: dict[str, Table] = {
    name: Table(*spec)
    for name, spec in {
        "summary": ("compare", "run", "eval.results:render_summary", "the run's results.md table (every column)"),
        "headline": (
            "compare",
            "run",
            "eval.results:render_headline",
            "tracking error, phi-tilde, saturation and cost",
        ),
        "mismatch": (
            "compare",
            "run",
            "eval.results:render_mismatch",
            "phi-tilde and each law's own model-term mismatch (Fig. 8)",
        ),
        "identification": (
            "compare",
            "run",
            "eval.results:render_identification",
            "online identification accuracy and identifiability of every law (eval.identification.online)",
        ),
        "episode": (
            "compare",
            "run",
            "eval.results:render_episode",
            "whole-episode errors and currents (transient included)",
        ),
        "ee_rms": (
            "compare",
            "runs",
            "eval.results:render_ee_rms",
            "RMS error after the transient of every policy across runs",
        ),
        "table1": (
            "identify",
            "run",
            "eval.identification.report:render_table1",
            "the paper's Table I with every method's estimates",
        ),
        "experiment": (
            "identify",
            "run",
            "eval.identification.report:render_experiment",
            "excitation, samples and regime of the experiment",
        ),
        "accuracy": (
            "identify",
            "runs",
            "eval.identification.cli:render_accuracy",
            "worst inertial / viscous error of each method across runs",
        ),
        "validation": (
            "identify",
            "run",
            "eval.identification.report:render_validation",
            "each method's physical consistency and torque prediction error on the --validate log",
        ),
        "env": ("perf", "run", "eval.perf:render_env", "environment steps per second"),
        "controllers": ("perf", "run", "eval.perf:render_controllers", "per-step cost of every controller"),
        "compare": ("perf", "run", "eval.perf:render_compare", "wall time of rfac-bench compare with its defaults"),
        "soak": (
            "soak",
            "run",
            "eval.soak:render_soak",
            "soak test: per-window error, peak command, saturation and verdict",
        ),
        "best": (
            "sweep",
            "run",
            "eval.sweep.table:render_best",
            "sweep: the 10 configurations with the lowest RMS error",
        ),
        "best-ident": (
            "sweep",
            "run",
            "eval.sweep.table:render_best_ident",
            "sweep: the 10 with the lowest inertial identification error",
        ),
        "by-policy": (
            "sweep",
            "run",
            "eval.sweep.table:render_by_policy",
            "sweep: per policy, min / median / max RMS error and median effort",
        ),
        "tuned": (
            "tune",
            "run",
            "eval.tuning:render_tuned",
            "rfac-bench tune: each law's tuned keywords, error, feasible trials",
        ),
        "three-way": (
            "verdict",
            "run",
            "eval.verdict:render_three_way",
            "every law at paper, matched and tuned gains on the held-out suite",
        ),
        "pareto": (
            "verdict",
            "run",
            "eval.verdict:render_pareto",
            "each law's Pareto front of error against effort, dominance",
        ),
        "effort": (
            "verdict",
            "run",
            "eval.verdict:render_effort",
            "each law's tuned gains held to the effort limits on the held-out suite (re-scored tuning trials)",
        ),
        "paired": (
            "verdict",
            "run",
            "eval.verdict:render_paired",
            "the reference law against every other, paired per member: ratio, interval, decision, detectable ratio",
        ),
        "families": (
            "verdict",
            "run",
            "eval.verdict:render_families",
            "per suite family at the tuned gains: each law's error and the reference law's ratio to each other",
        ),
        "matrix": (
            "verdict",
            "run",
            "eval.verdict:render_matrix",
            "every pair of laws at the tuned gains: geometric-mean ratio and decision",
        ),
        "robustness": (
            "verdict",
            "run",
            "eval.verdict:render_robustness",
            "the robustness margins embedded with verdict --robustness",
        ),
        "residual-baselines": (
            "residual-verdict",
            "data",
            "eval.training.baselines:baseline_table",
            "residual RL against the base at paper and tuned gains, oracle ctc, best tuned law, RL from scratch",
        ),
        "residual-safety": (
            "residual-verdict",
            "data",
            "eval.training.baselines:safety_table",
            "residual RL: hybrid max error against the tuned base's on the test and beyond-the-limits suites",
        ),
        "residual-seen": (
            "residual-verdict",
            "data",
            "eval.training.baselines:seen_table",
            "residual RL: the tuned base and each hybrid on the training suite's training and validation members",
        ),
        "lockstep": (
            "sweep-bench",
            "run",
            "eval.sweep.bench:render_lockstep",
            "lockstep batch against one episode at a time, per law",
        ),
        "engines": (
            "sweep-bench",
            "run",
            "eval.sweep.bench:render_engines",
            "sweep wall time on Ray (1 and 2 CPUs) and a process pool",
        ),
        "margins": (
            "robustness",
            "data",
            "eval.robustness:margins_table",
            "each law's robustness margins per axis and gain point",
        ),
    }.items()
}


def _renderer(table: Table) -> Callable[[Any], str]:
    module, _, name = table.renderer.partition(":")
    fn: Callable[[Any], str] = getattr(importlib.import_module(module), name)
    return fn


def render(table: str, runs: Sequence[Run]) -> str:
    """The Markdown of ``table`` for ``runs`` (one run, or several for a multi-run table), ending in a newline.

    Raises:
        ReportError: unknown table, wrong number of runs, or a run of the wrong kind.
    """
    if table not in TABLES:
        raise ReportError(f"unknown table {table!r}; valid tables: {', '.join(TABLES)}")
    spec = TABLES[table]
    kind = spec.kind
    if not runs:
        raise ReportError(f"table {table!r} needs at least one run")
    for r in runs:
        if r.kind != kind:
            valid = ", ".join(t for t, v in TABLES.items() if v.kind == r.kind)
            raise ReportError(
                f"table {table!r} needs {kind} runs; {r.name!r} is a {r.kind} run (tables of {r.kind} runs: {valid})"
            )
    if not spec.multi and len(runs) != 1:
        raise ReportError(f"table {table!r} takes one run, got {len(runs)} ({'+'.join(r.name for r in runs)})")
    fn = _renderer(spec)
    try:
        text = fn(list(runs)) if spec.multi else fn(runs[0].data if spec.takes == "data" else runs[0])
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

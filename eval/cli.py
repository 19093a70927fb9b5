"""The ``rfac-bench`` command line (also ``python -m eval``): a thin layer over :mod:`eval`'s functions.

Subcommands are registered in :data:`SUBCOMMANDS`, one line each: a name, the module (or ``module:object``)
that provides ``add_arguments(parser)`` and ``run(args) -> int``, and a one-line help. A subcommand's module is
imported only when that subcommand runs, and a registered module that is not installed is simply not offered.

Exit codes: 0 success, 1 some episodes failed or an internal error, 2 bad usage (unknown name, bad
option or scenario), 130 interrupted (everything finished so far is saved; rerun with ``--resume``).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import importlib
import importlib.util
import json
import os
import sys
import time
import traceback
from collections.abc import Sequence
from pathlib import Path
from types import SimpleNamespace
from typing import Any

__all__ = ["main", "SUBCOMMANDS", "build_parser", "UsageError", "DEFAULT_RUNS_DIR"]

#: name -> (provider, help). ``provider`` is ``"module"`` or ``"module:attribute"``; it must have
#: ``add_arguments(parser)`` and ``run(args) -> int``. Adding a subcommand is one line here.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "compare": ("eval.cli:COMPARE", "run policies on a scenario; print and save the table and figures"),
    "list": ("eval.cli:LIST", "list controllers, scenarios and metrics"),
    "perf": ("eval.perf", "measure env steps/s, controller cost per step and compare wall time"),
    "identify": ("eval.identification", "identify the arm's model coefficients (paper Sec. IV)"),
    "train": ("eval.training", "train a residual RL agent on top of a controller"),
    "report": ("eval.cli:REPORT", "rewrite the generated tables of the docs from run folders"),
}

#: Parent folder of the run folders that ``compare`` names when ``--out`` is not given.
DEFAULT_RUNS_DIR = "rfac-bench-runs"


class UsageError(ValueError):
    """Bad command-line usage (exit code 2)."""


def _available(provider: str) -> bool:
    module = provider.split(":", 1)[0]
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def _load(provider: str) -> Any:
    module, _, attr = provider.partition(":")
    mod = importlib.import_module(module)
    return getattr(mod, attr) if attr else mod


def _split_list(values: Sequence[str] | None) -> list[str]:
    out: list[str] = []
    for v in values or []:
        out.extend(p.strip() for p in v.split(",") if p.strip())
    return out


# -- compare ---------------------------------------------------------------------------------------
def _compare_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--policies",
        nargs="+",
        metavar="POLICY",
        default=None,
        help="controller names (comma or space separated; 'all' = every controller), with optional "
        "keywords as NAME:KEY=VALUE (e.g. rfac:order=2, ctc:model=true for the oracle), or paths "
        "to saved agents (*.zip). Default: all controllers plus the oracle ctc:model=true and "
        "rfac:order=2",
    )
    p.add_argument(
        "--scenario",
        default="paper",
        metavar="NAME|FILE",
        help="a shipped scenario name (see 'rfac-bench list scenarios') or a .toml/.json file (default: paper)",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a scenario value, e.g. --set env.duration=2 --set metrics.transient=0.5 "
        "(repeatable; values are TOML)",
    )
    p.add_argument("--seeds", type=int, default=1, metavar="N", help="number of seeds per policy (default: 1)")
    p.add_argument("--first-seed", type=int, default=0, metavar="S", help="first seed (default: 0)")
    p.add_argument("--jobs", type=int, default=1, metavar="N", help="parallel episodes across processes (default: 1)")
    p.add_argument(
        "--out",
        default=None,
        metavar="DIR",
        help=f"output folder (default: {DEFAULT_RUNS_DIR}/<scenario>-<date>-<time>)",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="skip episodes already saved in the output folder (without --out: the newest run of the same scenario)",
    )
    p.add_argument("--no-plots", action="store_true", help="do not draw figures")
    p.add_argument(
        "--json", default=None, metavar="FILE", help="also write the results JSON to FILE ('-' for standard output)"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar or per-policy lines")


#: Added to every controller name in the default comparison: the oracle (computed torque with the true model,
#: the reference the others are measured against) and the paper's higher-order law (m = 2).
DEFAULT_EXTRA_POLICIES: tuple[str, ...] = ("ctc:model=true", "rfac:order=2")


def _default_policies() -> list[str]:
    from .harness import policy_names

    return list(policy_names()) + list(DEFAULT_EXTRA_POLICIES)


def _find_resume_dir(scenario: Any) -> Path:
    from .runs import run_file

    root = Path(DEFAULT_RUNS_DIR)
    digest = scenario.digest()
    candidates = (
        sorted(root.glob(f"{scenario.name}-*"), key=lambda p: p.stat().st_mtime, reverse=True) if root.is_dir() else []
    )
    for c in candidates:
        try:
            if json.loads(run_file(c).read_text(encoding="utf-8")).get("scenario_digest") == digest:
                return c
        except (OSError, ValueError):
            continue
    raise UsageError(
        f"--resume: no earlier run of scenario {scenario.name!r} with the same settings under {root}/; pass --out DIR"
    )


def run_compare(args: argparse.Namespace) -> int:
    """``rfac-bench compare``: evaluate, print the table, save JSON/CSV/Markdown/figures."""
    from .harness import check_policy_specs, evaluate
    from .results import summary_line
    from .runs import figures_dir
    from .scenarios import load_scenario

    try:
        if args.seeds < 1:
            raise UsageError(f"--seeds must be >= 1, got {args.seeds}")
        if args.jobs < 1:
            raise UsageError(f"--jobs must be >= 1, got {args.jobs}")
        scenario = load_scenario(args.scenario, overrides=args.overrides or None)
        specs = _split_list(args.policies) or ["all"]
        if "all" in specs:
            i = specs.index("all")
            specs[i : i + 1] = [n for n in _default_policies() if n not in specs]
        if len(set(specs)) != len(specs):
            raise UsageError(f"--policies lists a policy twice: {specs}")
        check_policy_specs(specs)
    except ValueError as exc:
        raise UsageError(str(exc)) from exc

    if args.out is not None:
        out = Path(args.out)
    elif args.resume:
        out = _find_resume_dir(scenario)
    else:
        stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        out = Path(DEFAULT_RUNS_DIR) / f"{scenario.name}-{stamp}"
        n = 1
        while out.exists():
            n += 1
            out = Path(DEFAULT_RUNS_DIR) / f"{scenario.name}-{stamp}-{n}"
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    progress = not args.quiet
    # with --json - the JSON owns standard output; the human-readable report goes to standard error
    human = sys.stderr if args.json == "-" else sys.stdout

    def say(text: str = "") -> None:
        print(text, file=human, flush=True)

    say(
        f"rfac-bench compare: scenario '{scenario.name}' ({scenario.origin}), {len(specs)} policies x "
        f"{len(seeds)} seed(s), {scenario.duration:g} s episodes; output folder {out}"
    )

    def done(pr: Any) -> None:
        if args.quiet:
            return
        from tqdm.auto import tqdm

        tqdm.write(summary_line(pr), file=human)

    t0 = time.perf_counter()
    try:
        results = evaluate(
            specs, scenario, seeds, jobs=args.jobs, out=out, resume=args.resume, progress=progress, on_policy_done=done
        )
    except KeyboardInterrupt:
        print(
            f"\ninterrupted: finished episodes are saved in {out}/episodes; rerun the same command with "
            f"--resume{'' if args.out else ' (or --out ' + str(out) + ' --resume)'} to continue",
            file=sys.stderr,
        )
        return 130
    except ValueError as exc:
        raise UsageError(str(exc)) from exc
    wall = time.perf_counter() - t0
    results.info["wall_s_episodes"] = wall
    paths = results.save(out, plots=False)
    t1 = time.perf_counter()
    figures: list[str] = []
    if not args.no_plots:
        figures = results.plot(figures_dir(out), jobs=args.jobs)
    total = time.perf_counter() - t0
    results.info.update({"wall_s_figures": time.perf_counter() - t1, "wall_s_total": total})
    results.to_json(paths["json"])
    say()
    say(results.format_table())
    say()
    if args.json:
        if args.json == "-":
            sys.stdout.write(results.to_json())
        else:
            results.to_json(args.json)
            paths["json_copy"] = args.json
    say(
        f"wrote {paths['json']}, {paths['csv']}, {paths['summary_csv']}, {paths['markdown']}, "
        f"{paths['scenario']}" + (f" and {len(figures)} figures in {figures_dir(out)}" if figures else "")
    )
    say(
        f"wall time {total:.1f} s (episodes {wall:.1f} s"
        + (f", figures {results.info['wall_s_figures']:.1f} s)" if figures else ")")
    )
    failed = sum(len(p.failed_seeds) for p in results.policies)
    if failed:
        print(
            f"{failed} episode(s) FAILED (tracebacks in {out}/episodes/*.error.txt); rerun with --resume to retry them",
            file=sys.stderr,
        )
        return 1
    return 0


COMPARE = SimpleNamespace(add_arguments=_compare_arguments, run=run_compare)


# -- list ------------------------------------------------------------------------------------------
def _list_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "what",
        nargs="?",
        default="all",
        choices=("all", "policies", "scenarios", "metrics"),
        help="what to list (default: all)",
    )


def _policy_descriptions() -> dict[str, str]:
    import policies

    out = {}
    describe = getattr(policies, "describe", None)
    for name in policies.NAMES:
        text = ""
        if callable(describe):
            try:
                text = str(describe(name))
            except Exception:
                text = ""
        if not text:
            cls = getattr(policies, "CONTROLLERS", {}).get(name) if hasattr(policies, "CONTROLLERS") else None
            doc = (getattr(cls, "__doc__", None) or "").strip()
            text = doc.splitlines()[0] if doc else ""
        out[name] = text
    return out


def run_list(args: argparse.Namespace) -> int:
    """``rfac-bench list``: controllers, scenarios, metric keys."""
    from .harness import takes_model
    from .metrics import METRICS
    from .scenarios import list_scenarios

    if args.what in ("all", "policies"):
        print(
            "policies (controllers; also NAME:KEY=VALUE and saved agents *.zip; [model] = gets the scenario's "
            "nominal model unless model= is given):"
        )
        for name, text in _policy_descriptions().items():
            print(f"  {name:<12} {'[model] ' if takes_model(name) else ''}{text}")
    if args.what in ("all", "scenarios"):
        print("scenarios (--scenario NAME, or a .toml/.json file):")
        for name, text in list_scenarios().items():
            print(f"  {name:<12} {text}")
    if args.what in ("all", "metrics"):
        print("metrics (JSON keys; per joint: shape (2,)):")
        for key, (shape, unit, text) in METRICS.items():
            print(f"  {key:<20} [{unit}]{' per joint' if shape else ''}: {text}")
    return 0


LIST = SimpleNamespace(add_arguments=_list_arguments, run=run_list)


# -- report ----------------------------------------------------------------------------------------
def _report_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Rewrite the blocks <!-- report:RUN/TABLE --> ... <!-- /report:RUN/TABLE --> of the docs "
        "from run folders (eval.report); text outside the blocks is never changed."
    )
    p.add_argument(
        "runs",
        nargs="+",
        metavar="RUN_DIR",
        help="a folder written by 'rfac-bench compare --out', 'rfac-bench identify --out', "
        "'rfac-bench perf --json' or 'python -m eval.residual_bench --out' (or its results file); "
        "NAME=RUN_DIR names it (default: the scenario for compare, identify-<arm> for identify, "
        "perf, residual-<scenario>)",
    )
    p.add_argument(
        "--docs",
        default="docs",
        metavar="PATH",
        help="a folder of pages (its *.md files and the README.md beside it) or one Markdown page (default: docs)",
    )
    p.add_argument(
        "--check", action="store_true", help="write nothing; exit 1 if a block differs from what the runs give"
    )


def run_report(args: argparse.Namespace) -> int:
    """``rfac-bench report``: re-render the docs' generated tables (:func:`eval.report.update_docs`)."""
    from .report import ReportError, update_docs

    try:
        summary = update_docs(args.runs, args.docs, check=args.check)
    except ReportError as exc:
        raise UsageError(str(exc)) from exc
    for line in summary.lines(check=args.check):
        print(line)
    return 1 if args.check and summary.changed else 0


REPORT = SimpleNamespace(add_arguments=_report_arguments, run=run_report)


# -- main ------------------------------------------------------------------------------------------
def _command_in(argv: Sequence[str]) -> str | None:
    for a in argv:
        if not a.startswith("-"):
            return a
    return None


def build_parser(argv: Sequence[str] = ()) -> argparse.ArgumentParser:
    """The top-level parser; only the subcommand named in ``argv`` gets its module imported."""
    parser = argparse.ArgumentParser(
        prog="rfac-bench",
        description="Benchmark of the paper's adaptive controllers (and any SB3 policy) on the RFAC-Arm2-v0 arm.",
        epilog="'rfac-bench compare' with no options runs every controller on the paper's scenario.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    wanted = _command_in(argv)
    for name, (provider, help_text) in SUBCOMMANDS.items():
        if not _available(provider):
            continue
        sp = sub.add_parser(name, help=help_text, description=help_text)
        if name == wanted:
            target = _load(provider)
            target.add_arguments(sp)
            sp.set_defaults(_run=target.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``rfac-bench``; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    os.environ.setdefault("MPLBACKEND", "Agg")
    parser = build_parser(argv)
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: 2 on bad usage, 0 for --help
        return int(exc.code or 0)
    if args.command is None or not hasattr(args, "_run"):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except (UsageError, ValueError) as exc:
        print(f"rfac-bench {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\nrfac-bench {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception:
        traceback.print_exc()
        return 1


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())

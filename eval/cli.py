"""The ``rfac-bench`` command line (also ``python -m eval``): a thin layer over :mod:`eval`'s functions.

Subcommands are registered in :data:`SUBCOMMANDS`, one line each: a name, the module (or ``module:object``)
that provides ``add_arguments(parser)`` and ``run(args) -> int``, and a one-line help. A subcommand's module is
imported only when that subcommand runs, and a registered module that is not installed is simply not offered.

Exit codes: 0 success, 1 some episodes failed or an internal error, 2 bad usage (unknown name, bad
option, policy spec, scenario or output folder; reported before any episode runs), 130 interrupted (everything
finished so far is saved; rerun with ``--resume``), 141 standard output closed early (``| head``).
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

from .runs import DEFAULT_RUNS_DIR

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
    "soak": ("eval.soak", "long run of every controller on every scenario: bounded, finite, error not growing"),
    "sweep": ("eval.cli:SWEEP", "run a sweep spec (grids/draws of gains, scenario keys, seeds) in chunks on Ray"),
    "tune": ("eval.cli:TUNE", "tune laws' gains with the same Optuna budget on a scenario suite"),
    "verdict": ("eval.cli:VERDICT", "every law at paper, matched and tuned gains on a held-out suite; Pareto fronts"),
    "robustness": ("eval.robustness", "each law's margins to inertia, noise, model error, delay, current lag"),
    "check-controller": (
        "eval.cli:CHECK_CONTROLLER",
        "check a controller class (a name or module:Class) against the contract every law meets",
    ),
    "residual-verdict": (
        "eval.cli:RESIDUAL_VERDICT",
        "residual RL against tuned baselines: train on a suite, score on held-out suites, safety near the limits",
    ),
}

#: Most seeds per policy ``compare`` accepts: ``eval.harness.MAX_SEEDS``, the bound of sweeps too (repeated here to
#: keep the command line's imports lazy; a test checks they agree).
MAX_SEEDS = 10_000
#: Choices of ``compare --save-traces`` (``eval.harness.SAVE_TRACES``; repeated here to keep imports lazy).
SAVE_TRACES_CHOICES: tuple[str, ...] = ("figures", "all", "none")
#: Exit code when the reader of standard output went away (``rfac-bench list | head -n 1``): 128 + SIGPIPE.
EXIT_BROKEN_PIPE = 141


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
    """Items of comma- or space-separated arguments; commas inside ``[...]``, ``{...}`` or quotes do not split
    (``sac:a.zip:net_arch=[64,64]`` is one item)."""
    out: list[str] = []
    for v in values or []:
        depth, quote = 0, ""
        item: list[str] = []
        for ch in v:
            if quote:
                quote = "" if ch == quote else quote
            elif ch in "\"'":
                quote = ch
            elif ch in "[{":
                depth += 1
            elif ch in "]}":
                depth = max(0, depth - 1)
            elif ch == "," and depth == 0:
                out.append("".join(item).strip())
                item = []
                continue
            item.append(ch)
        out.append("".join(item).strip())
    return [p for p in out if p]


# -- compare ---------------------------------------------------------------------------------------
def _compare_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--policies",
        nargs="+",
        metavar="POLICY",
        default=None,
        help="controller names (comma or space separated; 'all' = the default set and every law registered from "
        "outside the package), with optional keywords as NAME:KEY=VALUE (e.g. rfac:order=2, ctc:model=true for the "
        "oracle), any controller class as module:Class[:KEY=VALUE] (e.g. mypkg.smc:SMC:lam=30), paths "
        "to agents saved by 'rfac-bench train' (*.zip), or plain Stable-Baselines3 zips as ALGO:PATH "
        "(ALGO = sac, td3, ddpg, ppo, a2c; tensors only; e.g. sac:agent.zip:net_arch=[64,64]). Every spec "
        "is built once before the run; all bad ones are reported together (exit 2). Default: the "
        "built-in controllers plus the oracle ctc:model=true and rfac:order=2",
    )
    p.add_argument(
        "--scenario",
        default=None,
        metavar="NAME|FILE",
        help="a shipped scenario name (see 'rfac-bench list scenarios') or a .toml/.json file (default: paper)",
    )
    p.add_argument(
        "--suite",
        default=None,
        metavar="NAME|FILE",
        help="run every policy on every member of a scenario suite instead (a shipped suite: tune, test; or a "
        ".toml/.json suite file; see eval.suites) through the sweep engine, each member with its own seed; prints "
        "per policy the mean over the members with its 95 %% bootstrap interval stratified by family, and every "
        "policy against the first paired on the same members (eval.stats), also written to DIR/suite-table.md (the "
        "per-member rows are in DIR/results.csv). Not with --scenario, --seeds or --first-seed",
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
    p.add_argument(
        "--seeds",
        type=int,
        default=None,
        metavar="N",
        help=f"number of seeds per policy, 1 .. {MAX_SEEDS} (default: 1)",
    )
    p.add_argument("--first-seed", type=int, default=None, metavar="S", help="first seed, an integer >= 0 (default: 0)")
    p.add_argument(
        "--jobs",
        type=int,
        default=1,
        metavar="N",
        help="CPUs: lockstep chunks of episodes on N processes (default: 1, in this process)",
    )
    p.add_argument(
        "--chunk",
        type=int,
        default=256,
        metavar="N",
        help="episodes per lockstep batch, at most (default: 256; a finished batch is saved at once)",
    )
    p.add_argument(
        "--out",
        default=None,
        metavar="DIR",
        help=f"output folder (default: a new {DEFAULT_RUNS_DIR}/<scenario>-<date>-<time>). A folder that already "
        "holds a run (run.json) is refused unless --resume; a folder another rfac-bench process is writing to is "
        "refused (it is locked while a run writes to it)",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in the output folder: skip the episodes already saved there (the scenario must be "
        "the same; without --out: the newest run of the same scenario)",
    )
    p.add_argument("--no-plots", action="store_true", help="do not draw figures")
    p.add_argument(
        "--save-traces",
        nargs="?",
        const="all",
        default="figures",
        choices=SAVE_TRACES_CHOICES,
        metavar="WHICH",
        help="which per-step traces to keep in traces/<key>.npz: 'figures' (default) only the episodes the figures "
        "draw (first seed of each policy; float32, the plotted fields), 'all' (also the bare flag) the full "
        "float64 trace of every episode, 'none' none (and no figures)",
    )
    p.add_argument(
        "--unsafe-pickle",
        action="store_true",
        help="let ALGO:PATH agents be loaded with ALGO.load(PATH), which UNPICKLES the file and can run "
        "arbitrary code from it: only for files you trust (default: tensors only)",
    )
    p.add_argument(
        "--json", default=None, metavar="FILE", help="also write the results JSON to FILE ('-' for standard output)"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar or per-policy lines")


def _default_policies() -> list[str]:
    """Every built-in law and its ``default_variants`` (:func:`eval.harness.default_policies`)."""
    from .harness import default_policies

    return default_policies()


def _folder_name(name: str) -> str:
    """A scenario name as one safe path component (no separators, no ``..``)."""
    import re

    return re.sub(r"[^A-Za-z0-9._=+-]+", "_", name).strip("._") or "scenario"


def _find_resume_dir(scenario: Any) -> Path:
    from .runs import run_file

    root = Path(DEFAULT_RUNS_DIR)
    digest = scenario.digest()
    try:
        candidates = (
            sorted(
                (c for c in root.glob(f"{_folder_name(scenario.name)}-*") if c.is_dir()),
                key=lambda p: p.stat().st_mtime,
                reverse=True,
            )
            if root.is_dir()
            else []
        )
    except OSError as exc:
        raise UsageError(f"--resume: cannot look for earlier runs in {root}/: {exc.strerror or exc}") from None
    for c in candidates:
        try:
            if json.loads(run_file(c).read_text(encoding="utf-8")).get("digest") == digest:
                return c
        except (OSError, ValueError):
            continue
    raise UsageError(
        f"--resume: no earlier run of scenario {scenario.name!r} with the same settings under {root}/; pass --out DIR"
    )


def run_compare(args: argparse.Namespace) -> int:
    """``rfac-bench compare``: evaluate, print the table, save JSON/CSV/Markdown/figures."""
    from .harness import MAX_SEED, check_policy_specs
    from .runs import claim_output_dir
    from .scenarios import load_scenario

    if args.suite is not None:
        return _compare_suite(args)
    args.scenario = "paper" if args.scenario is None else args.scenario
    args.seeds = 1 if args.seeds is None else args.seeds
    args.first_seed = 0 if args.first_seed is None else args.first_seed
    # Every check of the command line runs here, before any folder is created or any episode starts.
    try:
        if not 1 <= args.seeds <= MAX_SEEDS:
            raise UsageError(f"--seeds must be between 1 and {MAX_SEEDS} (seeds per policy), got {args.seeds}")
        if args.first_seed < 0:
            raise UsageError(f"--first-seed must be an integer >= 0 (seeds are non-negative), got {args.first_seed}")
        if args.first_seed + args.seeds - 1 > MAX_SEED:
            raise UsageError(
                f"--first-seed {args.first_seed} with --seeds {args.seeds}: the last seed must be at most "
                f"2**63 - 1 = {MAX_SEED}"
            )
        if args.jobs < 1:
            raise UsageError(f"--jobs must be >= 1, got {args.jobs}")
        if args.jobs > (os.cpu_count() or 1):
            raise UsageError(f"--jobs {args.jobs} is more than this machine's {os.cpu_count() or 1} CPUs")
        if args.chunk < 1:
            raise UsageError(f"--chunk must be >= 1 (episodes per lockstep batch), got {args.chunk}")
        _check_json_target(args.json)
        scenario = load_scenario(args.scenario, overrides=args.overrides or None)
        specs = _policy_specs(args.policies)
        if args.unsafe_pickle:
            print(
                "rfac-bench compare: WARNING: --unsafe-pickle: ALGO:PATH agents are loaded with ALGO.load, which "
                "unpickles the file and can run arbitrary code from it; use it only for files you trust",
                file=sys.stderr,
            )
        check_policy_specs(specs, scenario, unsafe_pickle=args.unsafe_pickle)
    except ValueError as exc:
        raise UsageError(str(exc)) from exc
    if scenario.transient >= scenario.duration:
        print(
            f"rfac-bench compare: warning: the transient of scenario '{scenario.name}' ({scenario.transient:.4g} s, "
            f"derived: one reference period) is not shorter than its {scenario.duration:g} s episodes, so the after-transient "
            f"metrics will be n/a; set e.g. --set metrics.transient={scenario.duration / 3:.3g}",
            file=sys.stderr,
        )

    target: str | Path
    if args.out is not None:
        target = args.out  # the string itself: --out '' must not become '.'
    elif args.resume:
        target = _find_resume_dir(scenario)
    else:
        target = _new_run_dir(scenario.name)
    # another command's folder, or a compare run without --resume: RunFolderError (a ValueError), exit 2; the
    # engine claims and locks the folder itself (evaluate -> eval.sweep.engine.run_job)
    out = claim_output_dir(target, "compare", resume=args.resume, digest=scenario.digest(), create=False)
    return _compare_in(args, scenario, specs, out)


def _policy_specs(policies: Sequence[str] | None) -> list[str]:
    """The policy specs of ``--policies`` (default: :func:`_default_policies`; ``all``: that and every law registered
    from outside the package), each once."""
    specs = _split_list(policies)
    if policies is not None and not specs:
        raise UsageError(
            "--policies got no policy (an empty value, or '--', which ends the options); name controllers, e.g. "
            "--policies rfac,pd, or 'all'"
        )
    if not specs:
        specs = _default_policies()
    if "all" in specs:  # the default set and every law from outside the package (register(), plugins)
        from policies.registry import builtin_names, names

        i = specs.index("all")
        everything = _default_policies() + [n for n in names() if n not in builtin_names()]
        specs[i : i + 1] = [n for n in everything if n not in specs]
    twice = sorted({x for x in specs if specs.count(x) > 1})
    if twice:
        raise UsageError(f"--policies lists {', '.join(map(repr, twice))} twice")
    return specs


def _compare_suite(args: argparse.Namespace) -> int:
    """``rfac-bench compare --suite``: every policy on every member (:func:`eval.sweep.suite_runs.run_suite`), one table."""
    from .scenarios import parse_override
    from .suites import load_suite
    from .sweep.suite_runs import run_suite, suite_sweep

    given = [
        o
        for o, v in (("--scenario", args.scenario), ("--seeds", args.seeds), ("--first-seed", args.first_seed))
        if v is not None
    ]
    if given:
        raise UsageError(
            f"--suite and {' and '.join(given)} cannot be used together: a suite sets the scenario and the seed of "
            "each of its members"
        )
    unused = [
        o
        for o, used in (
            ("--json", args.json is not None),
            ("--save-traces", args.save_traces != "figures"),
            ("--unsafe-pickle", args.unsafe_pickle),
        )
        if used
    ]
    if unused:
        raise UsageError(
            f"{' and '.join(unused)} do(es) not apply with --suite (its results are a sweep table, DIR/results.csv)"
        )
    if args.jobs < 1:
        raise UsageError(f"--jobs must be >= 1, got {args.jobs}")
    if args.resume and args.out is None:
        raise UsageError("--resume with --suite needs --out DIR (the folder of the run to continue)")
    try:
        suite = load_suite(args.suite)
        specs = _policy_specs(args.policies)
        overrides = {".".join(path): value for path, value in map(parse_override, args.overrides)}
        sweep = suite_sweep(suite, specs, overrides)
    except ValueError as exc:
        raise UsageError(str(exc)) from exc
    out = Path(args.out) if args.out is not None else _new_run_dir(f"suite-{suite.name}")
    if args.resume:
        _check_suite_resume(out, specs, suite)
    human = sys.stdout
    print(
        f"rfac-bench compare: suite '{suite.name}' ({suite.origin}), {len(specs)} policies x {len(suite.members)} "
        f"members; output folder {out}",
        file=human,
        flush=True,
    )
    try:
        result, table = run_suite(
            suite,
            specs,
            out,
            jobs=args.jobs,
            engine="serial" if args.jobs == 1 else None,
            resume=args.resume,
            progress=not args.quiet,
            sweep=sweep,
        )
    except KeyboardInterrupt:
        args.out = str(out)  # main() prints the command line that resumes it
        raise
    print(file=human)
    print(table, file=human)
    print("wrote " + ", ".join(str(out / f) for f in [*result.info.get("files", []), "suite-table.md"]), file=human)
    if len(result.failed) or result.missing:
        print(
            f"{len(result.failed)} episode(s) FAILED, {len(result.missing)} without a result (the error column of "
            f"{out}/results.csv); rerun with --out {out} --resume",
            file=sys.stderr,
        )
    return result.exit_code


def _check_suite_resume(out: Path, specs: Sequence[str], suite: Any) -> None:
    """``compare --suite --resume`` continues the same policies on the same suite: say which differ (the sweep's
    own check only sees another spec digest)."""
    from .harness import parse_policy_spec

    def key(name: str, kw: Any) -> str:
        return json.dumps([name, kw], sort_keys=True, default=repr)

    try:
        info = json.loads((out / "sweep.json").read_text(encoding="utf-8"))
        old = {key(p["name"], p.get("fixed", {})): p["name"] for p in info["spec"]["policies"]}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return  # no earlier run there, or not readable: the sweep's checks name the problem
    before = set(old.values())
    added = [s for s in specs if not s.endswith(".toml") and key(*parse_policy_spec(s)) not in old]
    if added and before:
        raise UsageError(
            f"--resume continues the run in {str(out)!r} with its policies ({', '.join(sorted(before))}); "
            f"{', '.join(added)} {'is' if len(added) == 1 else 'are'} not among them: run "
            f"{'it' if len(added) == 1 else 'them'} into another --out (a suite run cannot grow)"
        )


def _check_json_target(target: str | None) -> None:
    """``--json FILE`` must be writable; checked before the run rather than failing after it."""
    if target is None or target == "-":
        return
    path = Path(target)
    try:
        if path.is_dir():
            raise UsageError(f"--json {target!r} is a folder; give a file name")
        parent = path.parent if str(path.parent) else Path(".")
        if not parent.is_dir():
            raise UsageError(f"--json {target!r}: folder {str(parent)!r} does not exist")
        if not os.access(parent, os.W_OK) or (path.exists() and not os.access(path, os.W_OK)):
            raise UsageError(f"--json {target!r} is not writable")
    except (OSError, ValueError) as exc:
        if isinstance(exc, UsageError):
            raise
        raise UsageError(f"--json {target!r} is not a valid file name: {exc}") from None


def _new_run_dir(name: str) -> Path:
    """A new, empty run folder ``rfac-bench-runs/<name>-<date>-<time>[-n]``, created atomically (two runs started
    in the same second get different folders)."""
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    root = Path(DEFAULT_RUNS_DIR)
    base = f"{_folder_name(name)}-{stamp}"
    try:
        root.mkdir(parents=True, exist_ok=True)
        for n in range(1, 10_000):
            out = root / (base if n == 1 else f"{base}-{n}")
            try:
                out.mkdir()
                return out
            except FileExistsError:
                continue
    except OSError as exc:
        raise UsageError(
            f"cannot create a run folder in {str(root)!r}: {exc.strerror or exc}; pass --out DIR"
        ) from None
    raise UsageError(f"cannot find a free run folder name {base}-N in {str(root)!r}; pass --out DIR")


def _compare_in(args: argparse.Namespace, scenario: Any, specs: list[str], out: Path) -> int:
    """The run itself, in the checked and locked output folder ``out``."""
    from .evaluation import evaluate
    from .results import summary_line
    from .runs import figures_dir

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
            specs,
            scenario,
            seeds,
            jobs=args.jobs,
            out=out,
            resume=args.resume,
            progress=progress,
            on_policy_done=done,
            keep_traces=False,  # the figures read the saved traces: the same for a fresh and a resumed run
            save_traces=args.save_traces,
            unsafe_pickle=args.unsafe_pickle,
            check=False,  # done above, before the folder was touched
            chunk=args.chunk,
        )
    except KeyboardInterrupt:
        args.out = str(out)  # main() prints the command line that resumes it
        raise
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
        f"wrote {out / 'results.parquet'}, {out / 'results.csv'}, {out / 'summary.csv'}, {paths['json']}, "
        f"{paths['csv']}, {paths['summary_csv']}, {paths['markdown']}, {paths['scenario']}"
        + (f" and {len(figures)} figures in {figures_dir(out)}" if figures else "")
    )
    say(
        f"wall time {total:.1f} s (episodes {wall:.1f} s"
        + (f", figures {results.info['wall_s_figures']:.1f} s)" if figures else ")")
    )
    failed = sum(len(p.failed_seeds) for p in results.policies)
    if failed:
        print(
            f"{failed} episode(s) FAILED (tracebacks in the error column of {out}/results.csv); fix the cause and "
            "run into a new --out (a failed episode is kept on --resume: episodes are deterministic)",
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
        choices=("all", "policies", "scenarios", "suites", "metrics"),
        help="what to list (default: all)",
    )


def _policy_descriptions() -> list[tuple[str, str, str, bool]]:
    """(name, the first line of its docstring or the plugin's problem, its origin, takes ``model=``), one per law,
    then one per entry point that was not loaded because its name is taken."""
    import inspect

    from policies.registry import entries, get_class, plugin_errors

    out = []
    for e in entries(load=True):
        if e.cls is None:
            out.append((e.name, f"BROKEN: {e.error}", f"{e.origin}, {e.target}", False))
            continue
        if e.origin != "built-in":
            try:
                get_class(e.name)  # its declarations (cheap; what every command checks before work)
            except ValueError as exc:
                out.append((e.name, f"INVALID: {' '.join(str(exc).split())}", f"{e.origin}, {e.target}", False))
                continue
        doc = (e.cls.__doc__ or "").strip()
        origin = e.origin if e.origin == "built-in" else f"{e.origin}, {e.target}"
        model = "model" in inspect.signature(e.cls.__init__).parameters
        out.append((e.name, doc.splitlines()[0] if doc else "", origin, model))
    for name, problems in plugin_errors().items():  # a taken name: the law of that name is listed above
        out += [(name, f"BROKEN: {p}", "", False) for p in problems.split("\n") if "is taken" in p]
    return out


def run_list(args: argparse.Namespace) -> int:
    """``rfac-bench list``: controllers, scenarios, suites, metric keys."""
    from .metrics import METRICS
    from .scenarios import list_scenarios

    if args.what in ("all", "policies"):
        print(
            "policies (controllers; also NAME:KEY=VALUE, module:Class[:KEY=VALUE], saved agents *.zip and plain SB3 "
            "zips ALGO:PATH; [model] = gets the scenario's nominal model unless model= is given; plugins with their "
            "origin):"
        )
        for name, text, origin, model in _policy_descriptions():
            where = "" if origin in ("built-in", "") else f" ({origin})"
            print(f"  {name:<12} {'[model] ' if model else ''}{text}{where}")
    if args.what in ("all", "scenarios"):
        print("scenarios (--scenario NAME, or a .toml/.json file):")
        for name, text in list_scenarios().items():
            print(f"  {name:<12} {text}")
    if args.what in ("all", "suites"):
        from .suites import list_suites, load_suite

        print("suites (--suite NAME, or a .toml file; members as name: trajectory overrides):")
        for name, text in list_suites().items():
            print(f"  {name:<12} {text}")
            for m in load_suite(name).members:
                over = ", ".join(
                    f"{k}={v}" for k, v in m.overrides.items() if k not in ("env.duration", "metrics.transient")
                )
                print(f"    {m.name:<20} {over}")
    if args.what in ("all", "metrics"):
        print("metrics (JSON keys; per joint: shape (2,); per coefficient: shape (12,), order of COEFFICIENTS):")
        for key, (shape, unit, text) in METRICS.items():
            where = "" if not shape else (" per joint" if shape[0] == 2 else " per coefficient")
            print(f"  {key:<20} [{unit}]{where}: {text}")
    return 0


LIST = SimpleNamespace(add_arguments=_list_arguments, run=run_list)


# -- check-controller ------------------------------------------------------------------------------
def _check_controller_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Run policies.check_controller on controller classes (like Gymnasium's check_env): documented keywords, "
        "unknown keywords raise, shapes and dtypes, bad observations raise, batched equals separate with per-env "
        "resets, per-env keywords, SB3 evaluate_policy, the search space and matched gains it declares, its "
        "identification outputs. Exit 0 if every class passes, 1 if one fails, 2 if a name does not resolve."
    )
    p.add_argument(
        "specs",
        nargs="+",
        metavar="SPEC",
        help="a registered name (rfac, a plugin's name) or module:Class, or all (every registered law)",
    )
    p.add_argument("--no-vec-env", action="store_true", help="skip the SB3 evaluate_policy check (the slowest)")


def run_check_controller(args: argparse.Namespace) -> int:
    """``rfac-bench check-controller``: :func:`policies.checks.check_controller` on each class, a report each."""
    import policies
    from policies.checks import check_controller
    from policies.registry import get_class

    specs = list(policies.names()) if args.specs == ["all"] else _split_list(args.specs)
    classes = []
    for spec in specs:  # every name resolves before any check runs
        classes.append(get_class(spec, validate=False))
    failed = 0
    for spec, cls in zip(specs, classes):
        report = check_controller(cls, raise_on_error=False, vec_env=not args.no_vec_env)
        print(f"{spec}:")
        print(report)
        failed += not report.ok
    print(f"{len(classes) - failed} of {len(classes)} passed")
    return 1 if failed else 0


CHECK_CONTROLLER = SimpleNamespace(add_arguments=_check_controller_arguments, run=run_check_controller)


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
        help="a folder written by 'rfac-bench compare --out', 'identify --out', 'perf --json', 'soak', 'sweep', "
        "'tune', 'verdict', 'residual-verdict' or 'robustness' (or its results file); NAME=RUN_DIR names it "
        "(default: the scenario for compare, identify-<arm> for identify, else the command)",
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


# -- sweep -----------------------------------------------------------------------------------------
#: Choices of ``sweep --engine`` (``eval.sweep.engine.ENGINES``; repeated here to keep imports lazy).
SWEEP_ENGINES: tuple[str, ...] = ("ray", "process", "serial")


def _sweep_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Run a sweep spec (TOML: grids and random draws over controller keywords, scenario keys and seeds; the "
        "format is described in the docstring of eval.sweep.spec) as chunks of lockstep batches, on an embedded "
        "Ray (default), an existing Ray cluster (--address), local processes or in this process. Writes "
        "DIR/results.parquet and results.csv (one row per episode: configuration columns, every metric), "
        "summary.csv/.md, figures/ and sweep.json; finished chunks (DIR/chunks/) are kept across Ctrl-C and "
        "failures and never recomputed by --resume. Needs pandas and pyarrow, and Ray for the default engine: "
        'pip install -e ".[sweep]".'
    )
    p.add_argument("spec", metavar="SPEC", help="the sweep spec: a .toml or .json file")
    p.add_argument(
        "--out",
        required=True,
        metavar="DIR",
        help="output folder; one that already holds a sweep (sweep.json) is refused unless --resume, one another "
        "rfac-bench process is writing to is refused (locked)",
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=None,
        metavar="N",
        help="CPUs of the embedded Ray or processes of the pool (default: all CPUs); with --address the most "
        "chunks in flight (default: the cluster's CPUs)",
    )
    p.add_argument(
        "--address",
        default=None,
        metavar="ADDR",
        help="run on an existing Ray cluster: HOST:PORT (the head's address, as 'ray start --head' prints), "
        "ray://HOST:PORT (Ray Client) or auto; every node needs the same rfac-gym installed",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the sweep in --out (same spec: its digest must match): only configurations without a "
        "finished chunk run",
    )
    p.add_argument(
        "--engine",
        choices=SWEEP_ENGINES,
        default=None,
        help="ray (default when installed), process (a local process pool; the default without Ray) or serial "
        "(in this process)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--suite",
        default=None,
        metavar="NAME|FILE",
        help="run the spec's policies on every member of this scenario suite (tune, test or a suite file) instead "
        "of its scenario and seeds",
    )


def run_sweep_command(args: argparse.Namespace) -> int:
    """``rfac-bench sweep``: :func:`eval.sweep.engine.run_sweep`, then one line per output and the exit code."""
    if args.jobs is not None and args.jobs < 1:
        raise UsageError(f"--jobs must be an integer >= 1 (CPUs / parallel chunks), got {args.jobs}")
    from .sweep.engine import run_sweep

    spec: Any = args.spec
    if args.suite is not None:  # the spec's policies and [scenarios] on the suite's members (load_sweep checks all)
        from .sweep.spec import load_sweep

        raw = load_sweep(args.spec).to_dict()
        raw.pop("scenario", None)
        raw.pop("seeds", None)
        raw["suite"] = args.suite
        spec = load_sweep(raw)
    result = run_sweep(
        spec,
        args.out,
        jobs=args.jobs,
        address=args.address,
        resume=args.resume,
        engine=args.engine,
        progress=not args.no_progress,
    )
    c = result.info.get("counts", {})
    print(
        f"rfac-bench sweep: {result.info.get('name')}: {c.get('rows', 0)} of {c.get('configs', 0)} episodes in "
        f"{result.path} ({c.get('resumed', 0)} from earlier runs, {c.get('computed', 0)} now; engine "
        f"{result.info.get('engine')}, {result.info.get('wall_s', 0.0):.1f} s)"
    )
    print("wrote " + ", ".join(str(result.path / f) for f in result.info.get("files", [])))
    if len(result.failed):
        print(
            f"{len(result.failed)} episode(s) FAILED (their traceback is in the error column of results.csv)",
            file=sys.stderr,
        )
    if result.missing:
        print(
            f"{len(result.missing)} episode(s) have no result (their chunk failed); rerun with --resume to run them",
            file=sys.stderr,
        )
    return result.exit_code


SWEEP = SimpleNamespace(add_arguments=_sweep_arguments, run=run_sweep_command)


# -- tune and verdict -------------------------------------------------------------------------------
def _engine_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--jobs",
        type=int,
        default=None,
        metavar="N",
        help="CPUs of the embedded Ray or processes of the pool (default: all CPUs)",
    )
    p.add_argument(
        "--address",
        default=None,
        metavar="ADDR",
        help="run on an existing Ray cluster (HOST:PORT, ray://HOST:PORT or auto)",
    )
    p.add_argument(
        "--engine", choices=SWEEP_ENGINES, default=None, help="ray (default when installed), process or serial"
    )
    p.add_argument("--resume", action="store_true", help="reuse the finished batches / episodes in --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _tune_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Tune each law's keywords (its class's search_space) with Optuna's TPE sampler on a scenario suite, the same budget "
        "and effort constraints for every law: minimise the mean RMS Cartesian error after the transient over the "
        "suite's members subject to the mean current chatter and the largest saturated fraction. Writes "
        "tuned-<law>.toml (a policy file compare accepts), trials.csv, tune.json and history-<law>.png into --out."
    )
    p.add_argument(
        "laws",
        nargs="+",
        metavar="LAW",
        help="laws to tune (a name of 'rfac-bench list policies' with a search space, or module:Class), or all (every "
        "registered law with a search space, plugins included)",
    )
    p.add_argument(
        "--suite", default="tune", help="the suite to tune on: a shipped name (tune, test) or a file (default: tune)"
    )
    p.add_argument("--budget", type=int, default=100, help="trials per law (default: 100)")
    p.add_argument("--batch", type=int, default=10, help="trials asked at once and run as one sweep (default: 10)")
    p.add_argument("--seed", type=int, default=0, help="seed of the sampler (default: 0)")
    p.add_argument(
        "--objective",
        default="mean",
        metavar="NAME",
        help="what is minimised over the members' RMS errors: mean (default), p90 (90th percentile), max (the worst "
        "member) or gmean (geometric mean); see eval.tuning.OBJECTIVES",
    )
    p.add_argument(
        "--chatter-max", type=float, default=0.3, metavar="A", help="largest mean current chatter [A] (default: 0.3)"
    )
    p.add_argument(
        "--saturation-max",
        type=float,
        default=0.1,
        metavar="F",
        help="largest saturated fraction of steps of a member (default: 0.1)",
    )
    p.add_argument(
        "--out", required=True, metavar="DIR", help="output folder (one holding tune.json is refused unless --resume)"
    )
    _engine_arguments(p)


def _check_jobs_option(args: argparse.Namespace) -> None:
    """``--jobs`` >= 1, and without ``--address`` at most this machine's CPUs (else Ray starts a worker per CPU asked
    for and never finishes starting)."""
    jobs, address = getattr(args, "jobs", None), getattr(args, "address", None)
    if jobs is None:
        return
    if jobs < 1:
        raise UsageError(f"--jobs must be an integer >= 1, got {jobs}")
    cpus = os.cpu_count() or 1
    if address is None and jobs > cpus:
        raise UsageError(
            f"--jobs {jobs} is more than this machine's {cpus} CPUs; without --address (a Ray cluster) give at most "
            f"--jobs {cpus}"
        )


def run_tune(args: argparse.Namespace) -> int:
    """``rfac-bench tune``: :func:`eval.tuning.tune_all`, then one line per law."""
    from .tuning import Constraints, check_laws, check_objective, tunable_laws, tune_all

    check_objective(args.objective)
    laws = tunable_laws() if args.laws == ["all"] else _split_list(args.laws)
    if "all" in laws:
        raise UsageError(f"'all' stands alone (every law with a search space); got {' '.join(args.laws)}")
    check_laws(laws)  # unknown names, broken plugins and laws without a search space: ValueError (exit 2)
    for name, v, lo in (("--budget", args.budget, 1), ("--batch", args.batch, 1), ("--seed", args.seed, 0)):
        if v < lo:
            raise UsageError(f"{name} must be an integer >= {lo}, got {v}")
    _check_jobs_option(args)
    cons = Constraints(args.chatter_max, args.saturation_max)
    from .runs import claim_output_dir, config_digest
    from .suites import load_suite

    suite = load_suite(args.suite)
    config = {
        "--suite": f"{suite.name} ({suite.digest()})",
        "--budget": args.budget,
        "--batch": args.batch,
        "--seed": args.seed,
        "--chatter-max": args.chatter_max,
        "--saturation-max": args.saturation_max,
        **{f"--{k.replace('_', '-')}": v for k, v in sorted(vars(args).items()) if k in ("objective",)},
    }
    out = claim_output_dir(args.out, "tune", resume=args.resume, digest=config_digest(config), config=config)
    results = tune_all(
        laws,
        args.suite,
        args.budget,
        out,
        batch=args.batch,
        seed=args.seed,
        constraints=cons,
        objective=args.objective,
        jobs=args.jobs,
        address=args.address,
        engine=args.engine,
        resume=args.resume,
        progress=not args.no_progress,
    )
    print(
        f"| law | best objective ({args.objective} RMS error) [mm] | chatter [A] | saturated | feasible trials | wall [s] | tuned file |"
    )
    print("|---|---:|---:|---:|---:|---:|---|")
    for law, r in results.items():
        best = [t for t in r.trials if t["feasible"] and t["objective"] == r.value]
        b = best[0] if best else None
        n_ok = sum(1 for t in r.trials if t["feasible"])
        cells = (
            ("n/a", "", "")
            if b is None
            else (f"{r.value:.4g}", f"{b['current_chatter_a']:.3g}", f"{100 * b['saturation_fraction']:.1f} %")
        )
        print(
            f"| {law} | {' | '.join(cells)} | {n_ok} of {len(r.trials)} | {r.wall_s:.0f} | {r.path or 'none (no feasible trial)'} |"
        )
    return 0 if all(r.best is not None for r in results.values()) else 1


TUNE = SimpleNamespace(add_arguments=_tune_arguments, run=run_tune)


def _verdict_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "The fair verdict: every law at the paper's gains, at matched error-dynamics bandwidth and at its tuned "
        "gains (--tuned: the --out of rfac-bench tune), and at the tuned gains held to the effort limits on the "
        "held-out suite, every law on the same members; paired comparisons (per-member log ratios, bootstrap "
        "intervals stratified by family: better / worse / not distinguishable, overall and per family; eval.stats); "
        "each law's Pareto front of error against effort over its tuning trials; with --robustness the margins "
        "table. Writes verdict.md, verdict.json, pareto-*.png and pareto.md into --out."
    )
    p.add_argument(
        "--tuned", default=None, metavar="DIR", help="the folder of rfac-bench tune (tuned-<law>.toml, trials.csv)"
    )
    p.add_argument(
        "--suite", default="test", help="the held-out suite (default: test); refused if it overlaps the tuning suite"
    )
    p.add_argument("--laws", nargs="+", default=None, metavar="LAW", help="laws to compare (default: all)")
    p.add_argument("--omega", type=float, default=20.0, help="matched natural frequency [rad/s] (default: 20)")
    p.add_argument("--zeta", type=float, default=1.0, help="matched damping [-] (default: 1)")
    p.add_argument(
        "--reference",
        default=None,
        metavar="LAW",
        help="the law compared in pairs with every other, overall and per family (default: rfac)",
    )
    p.add_argument(
        "--effort-trials",
        type=int,
        default=4,
        metavar="K",
        help="tuning trials per law re-scored on the suite to hold the effort limits there (default: 4; 0: none)",
    )
    p.add_argument(
        "--robustness",
        default=None,
        metavar="DIR",
        help="a folder of rfac-bench robustness: its margins table is embedded in verdict.md",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    _engine_arguments(p)


def _tuned_suite(info_path: Path) -> Any:
    """The suite a tuning run was made on, from its ``tune.json``: the suite stored there (checked against its
    digest), or for older runs the shipped suite of that name. Raises :class:`UsageError` naming the file."""
    import json as _json

    from .suites import load_suite

    try:
        info = _json.loads(info_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise UsageError(f"{str(info_path)!r} is not a tuning run's tune.json: {exc}") from None
    if not isinstance(info, dict) or not isinstance(info.get("suite"), str):
        raise UsageError(f"{str(info_path)!r} is not a tuning run's tune.json (no suite recorded)")
    try:
        suite = load_suite(info["suite_data"] if isinstance(info.get("suite_data"), dict) else info["suite"])
    except ValueError as exc:
        raise UsageError(f"{str(info_path)!r}: cannot load the suite the tuning used: {exc}") from None
    digest = info.get("suite_digest")
    if digest is not None and suite.digest() != digest:
        raise UsageError(
            f"{str(info_path)!r}: the suite {info['suite']!r} found for this tuning run is not the one it was tuned on "
            f"(digest {suite.digest()} != {digest})"
        )
    return suite


def run_verdict(args: argparse.Namespace) -> int:
    """``rfac-bench verdict``: :func:`eval.verdict.verdict` and :func:`eval.verdict.pareto_fronts`."""
    import math as _math

    from .suites import check_disjoint, load_suite
    from .verdict import pareto_fronts, verdict

    for name, v in (("--omega", args.omega), ("--zeta", args.zeta)):
        if not (_math.isfinite(v) and v > 0):
            raise UsageError(f"{name} must be a finite number > 0 (rad/s for --omega), got {v}")
    _check_jobs_option(args)
    held_out = load_suite(args.suite)
    trials = None
    if args.tuned is not None:
        tdir = Path(args.tuned)
        info_path = tdir / "tune.json"
        if not info_path.is_file():
            raise UsageError(
                f"--tuned {args.tuned!r} holds no tuning run (tune.json); give the --out of rfac-bench tune"
            )
        tuned_suite = _tuned_suite(info_path)
        try:
            check_disjoint(tuned_suite, held_out)
        except ValueError as exc:
            raise UsageError(f"the verdict must use a suite the tuning never saw: {exc}") from None
        trials = tdir / "trials.csv"
    from .policy_files import load_tuned
    from .runs import claim_output_dir, config_digest
    from .tuning import check_laws, law_file_name, tunable_laws

    laws = _split_list(args.laws) if args.laws else tunable_laws()
    check_laws(laws)  # before the folder is claimed: a refused command leaves nothing behind
    if args.reference is not None and args.reference not in laws:
        raise UsageError(f"--reference {args.reference!r} is not among the laws compared: {', '.join(laws)}")
    if args.effort_trials < 0:
        raise UsageError(f"--effort-trials must be an integer >= 0, got {args.effort_trials}")
    if args.robustness is not None:
        from .verdict import _robustness_markdown

        _robustness_markdown(args.robustness)  # a bad folder (or no eval.robustness) is refused before any work
    for law in laws if args.tuned is not None else []:
        f = Path(args.tuned) / f"tuned-{law_file_name(law)}.toml"
        if f.is_file():
            load_tuned(f)

    config = {
        "--suite": f"{held_out.name} ({held_out.digest()})",
        "--tuned": None if args.tuned is None else str(Path(args.tuned).resolve()),
        "--laws": args.laws,
        "--omega": args.omega,
        "--zeta": args.zeta,
        "--reference": args.reference,
        "--effort-trials": args.effort_trials,
    }
    claim_output_dir(
        args.out, "verdict", resume=args.resume, digest=config_digest(config), config=config, argv=sys.argv
    )
    res = verdict(
        args.tuned,
        args.suite,
        args.out,
        laws=_split_list(args.laws) if args.laws else None,
        omega=args.omega,
        zeta=args.zeta,
        reference=args.reference,
        effort_trials=args.effort_trials,
        robustness=args.robustness,
        jobs=args.jobs,
        address=args.address,
        engine=args.engine,
        resume=args.resume,
        progress=not args.no_progress,
    )
    print(res.markdown())
    if trials is not None and trials.is_file():
        pareto_fronts(trials, args.out)
        print(f"wrote {res.path}, {Path(args.out) / 'pareto.md'}, pareto-chatter.png, pareto-peak.png")
    return 0


VERDICT = SimpleNamespace(add_arguments=_verdict_arguments, run=run_verdict)


def _residual_verdict_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Residual RL against tuned baselines (eval.training.baselines): trains the residual on the base law at its "
        "tuned gains and RL from scratch at 100 Hz and 1 kHz, every seed with the same budget on --suite (a member "
        "per episode, checkpoints chosen on held-out validation members), as Ray tasks; scores them beside the base "
        "at paper and tuned gains, the oracle ctc and the best tuned law on --test-suite, and checks the hybrid's "
        "max error against the base's on --test-suite and --limits-suite. Writes verdict.md and verdict.json into "
        "--out (training runs in --out/runs, resumed when repeated)."
    )
    p.add_argument("--tuned", required=True, metavar="DIR", help="the --out of rfac-bench tune all on --suite")
    p.add_argument("--base", default="rfac", help="the law under the residual (default: rfac)")
    p.add_argument("--algo", choices=("sac", "td3", "ppo"), default="sac", help="RL algorithm (default: sac)")
    p.add_argument("--suite", default="tune", help="training suite (default: tune, the tuning suite)")
    p.add_argument("--test-suite", default="test", help="held-out suite of the reported numbers (default: test)")
    p.add_argument(
        "--limits-suite", default="limits", help="references beyond the current limits, for safety (default: limits)"
    )
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], metavar="S", help="training seeds (0 1 2)")
    p.add_argument(
        "--learners",
        nargs="+",
        default=None,
        metavar="NAME",
        help="learners to train: hybrid (required), scratch-100hz, scratch-1khz (default: all three)",
    )
    p.add_argument("--timesteps", type=int, default=50_000, metavar="N", help="agent steps per run (default 50000)")
    p.add_argument("--validation", type=int, default=2, metavar="K", help="validation members (default 2)")
    p.add_argument("--eval-freq", type=int, default=10_000, metavar="N", help="validate every N steps (10000)")
    p.add_argument(
        "--max-error-tolerance",
        type=float,
        default=0.10,
        metavar="F",
        help="the checkpoint rule of train --suite (default 0.10; negative: the RMS error alone picks best.zip)",
    )
    p.add_argument(
        "--hp", action="append", default=[], metavar="KEY=VALUE", help="hyperparameter override for every learner"
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--jobs", type=int, default=None, metavar="N", help="CPUs of the embedded Ray (default: all)")
    p.add_argument("--address", default=None, metavar="ADDR", help="an existing Ray cluster")
    p.add_argument("--engine", choices=SWEEP_ENGINES, default=None, help="ray (default), process or serial")


def run_residual_verdict(args: argparse.Namespace) -> int:
    """``rfac-bench residual-verdict``: :func:`eval.training.baselines.residual_verdict`."""
    from .training.baselines import LEARNERS, residual_verdict
    from .training.cli import hp_items

    _check_jobs_option(args)
    import math as _math

    for name, v, lo in (("--timesteps", args.timesteps, 1), ("--eval-freq", args.eval_freq, 1)):
        if v < lo:
            raise UsageError(f"{name} must be an integer >= {lo}, got {v}")
    if not _math.isfinite(args.max_error_tolerance):
        raise UsageError(
            f"--max-error-tolerance must be a finite number (negative: off), got {args.max_error_tolerance}"
        )
    if any(s < 0 for s in args.seeds) or len(set(args.seeds)) != len(args.seeds):
        raise UsageError(f"--seeds must be distinct integers >= 0, got {args.seeds}")
    hp = hp_items(args.hp)
    res = residual_verdict(
        args.tuned,
        args.out,
        base=args.base,
        algo=args.algo,
        suite=args.suite,
        test_suite=args.test_suite,
        limits_suite=args.limits_suite,
        seeds=args.seeds,
        timesteps=args.timesteps,
        validation=args.validation,
        hyperparams=hp or None,
        eval_freq=args.eval_freq,
        learners=args.learners or LEARNERS,
        max_error_tolerance=None if args.max_error_tolerance < 0 else args.max_error_tolerance,
        jobs=args.jobs,
        address=args.address,
        engine=args.engine,
    )
    print(res.markdown(), end="")
    print(f"wrote {Path(args.out) / 'verdict.md'} and verdict.json")
    return 0


RESIDUAL_VERDICT = SimpleNamespace(add_arguments=_residual_verdict_arguments, run=run_residual_verdict)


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
        if args.command is None or not hasattr(args, "_run"):
            parser.print_help()
            return 2
        sys.stdout.flush()
    except SystemExit as exc:  # argparse: 2 on bad usage, 0 for --help
        return int(exc.code or 0)
    except BrokenPipeError:
        return _broken_pipe()
    try:
        code = int(args._run(args) or 0)
        sys.stdout.flush()  # here, so that a closed pipe is seen now rather than at interpreter exit
        return code
    except BrokenPipeError:
        return _broken_pipe()
    except (UsageError, ValueError) as exc:
        print(f"rfac-bench {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\nrfac-bench {args.command}: interrupted{_resume_hint(args, argv)}", file=sys.stderr)
        return 130
    except Exception:
        traceback.print_exc()
        return 1


def _resume_hint(args: argparse.Namespace, argv: Sequence[str]) -> str:
    """How to continue an interrupted command: what it kept and the command line that resumes it."""
    out = getattr(args, "out", None)
    if out is None:
        return ""
    import shlex

    line = ["rfac-bench", *argv]
    if not any(a == "--out" or a.startswith("--out=") for a in argv):  # a folder the command chose itself
        line += ["--out", str(out)]
    repeats = args.command == "train" and getattr(args, "seeds", None) is not None  # train --seeds resumes by itself
    if hasattr(args, "resume") and not args.resume and not repeats:
        line.append("--resume")
    return f"; the finished work is kept in {out}; continue it with: {shlex.join(line)}"


def _broken_pipe() -> int:
    """The reader of standard output went away (``rfac-bench list | head -n 1``): stop quietly.

    As the Python docs' "Note on SIGPIPE" advises, standard output is pointed at ``os.devnull`` so that the
    interpreter's final flush does not fail again; the exit code is 141 (128 + SIGPIPE), what a shell reports for
    a program stopped by the closed pipe.
    """
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError, AttributeError):  # standard output without a file descriptor (tests, IDEs)
        pass
    return EXIT_BROKEN_PIPE


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())

"""``rfac-bench perf``: the project's speed numbers, measured in one run on this machine.

1. Environment steps per second of ``RFAC-Arm2-v0`` and, beside it, Gymnasium's MuJoCo ``Reacher-v5`` when
   mujoco is installed (both via ``gymnasium.make``, same pre-drawn random actions;
   :func:`rfac_gym.benchmark.env_steps_per_second`).
2. Per-step cost of every controller's ``predict`` at ``n_envs = 1`` and ``64``
   (``policies.bench.benchmark_predict``).
3. The wall time of ``rfac-bench compare`` with its defaults on the paper scenario (a separate process, so
   start-up and imports are included, as a user sees it).

Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rfac_gym.io import atomic_write_text, to_jsonable

from .runs import results_paths
from .tables import ReportError, Run, cell, markdown_table, number

__all__ = ["add_arguments", "run", "measure_env", "measure_controllers", "measure_compare"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--steps", type=int, default=20000, help="env steps per measurement (default: 20000)")
    p.add_argument(
        "--n-envs",
        type=int,
        nargs="+",
        default=[1, 64],
        metavar="N",
        help="batch sizes for the controller cost (default: 1 64)",
    )
    p.add_argument("--policies", nargs="+", default=None, metavar="NAME", help="controllers to time (default: all)")
    p.add_argument("--no-compare", action="store_true", help="skip the compare wall-time measurement")
    p.add_argument(
        "--compare-args",
        default="",
        metavar="ARGS",
        help="extra arguments for the timed 'rfac-bench compare' (quoted), e.g. '--jobs 2'",
    )
    p.add_argument(
        "--json",
        default=None,
        metavar="FILE",
        help="where to write the JSON (default: rfac-bench-runs/perf-<date>-<time>.json)",
    )


def measure_env(steps: int = 20000) -> dict[str, Any]:
    """Steps/s of RFAC-Arm2-v0 and Reacher-v5 (None with the reason when mujoco is missing)."""
    from rfac_gym.benchmark import env_steps_per_second

    out: dict[str, Any] = {"steps": steps, "RFAC-Arm2-v0": env_steps_per_second("RFAC-Arm2-v0", steps)}
    try:
        import mujoco  # noqa: F401

        out["Reacher-v5"] = env_steps_per_second("Reacher-v5", steps)
        out["ratio"] = out["RFAC-Arm2-v0"] / out["Reacher-v5"]
    except Exception as exc:
        out["Reacher-v5"] = None
        out["reacher_note"] = f"not measured: {type(exc).__name__}: {exc}"
    return out


def measure_controllers(names: Sequence[str] | None = None, n_envs: Sequence[int] = (1, 64)) -> dict[str, Any]:
    """Microseconds per ``predict`` call and per env of every controller at each batch size.

    Returns ``{str(n_envs): {name: {"us_per_env": ..., "us_per_call": ...}}}`` from
    ``policies.bench.benchmark_predict`` (best of 3 runs of 2000 calls on observations near the circle).
    """
    import policies
    from policies.bench import benchmark_predict

    names = list(names or policies.names())
    raw = benchmark_predict(names, n_envs)
    out: dict[str, Any] = {}
    for n in n_envs:
        out[str(n)] = {
            name: {"us_per_env": float(raw[name][n]), "us_per_call": float(raw[name][n]) * n} for name in names
        }
    return out


def measure_compare(extra: Sequence[str] = ()) -> dict[str, Any]:
    """Wall time [s] of ``python -m eval compare`` (defaults: all controllers, paper scenario, one seed,
    figures) into a temporary folder, as a separate process."""
    with tempfile.TemporaryDirectory(prefix="rfac-perf-") as tmp:
        cmd = [sys.executable, "-m", "eval", "compare", "--out", str(Path(tmp) / "run"), "--quiet", *extra]
        env = {**os.environ, "MPLBACKEND": "Agg"}
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
        wall = time.perf_counter() - t0
        result: dict[str, Any] = {
            "command": "rfac-bench compare " + " ".join(["--quiet", *extra]).strip(),
            "wall_s": wall,
            "returncode": proc.returncode,
        }
        rj = results_paths(Path(tmp) / "run")["json"]
        if rj.is_file():
            info = json.loads(rj.read_text(encoding="utf-8")).get("info", {})
            result.update({k: info[k] for k in ("wall_s_episodes", "wall_s_figures") if k in info})
        if proc.returncode != 0:
            result["stderr_tail"] = proc.stderr[-2000:]
    return result


def _table(report: dict[str, Any]) -> str:
    lines = []
    env = report.get("env", {})
    lines.append("environment (gymnasium.make, random actions)")
    lines.append(f"  RFAC-Arm2-v0     {env.get('RFAC-Arm2-v0', float('nan')):>10,.0f} steps/s")
    if env.get("Reacher-v5"):
        lines.append(f"  Reacher-v5       {env['Reacher-v5']:>10,.0f} steps/s   (RFAC / Reacher = {env['ratio']:.2f})")
    else:
        lines.append(f"  Reacher-v5       {env.get('reacher_note', 'not measured')}")
    ctrl = report.get("controllers")
    if ctrl:
        sizes = list(ctrl)
        head = (
            "  "
            + "controller".ljust(12)
            + "".join(f"{'n_envs=' + s + ' [us/call]':>24}{'[us/env]':>11}" for s in sizes)
        )
        lines += ["", "controller predict cost (policies.bench)", head]
        names = list(ctrl[sizes[0]])
        for name in names:
            row = "  " + name.ljust(12)
            for s in sizes:
                v = ctrl[s].get(name, {})
                row += f"{v.get('us_per_call', float('nan')):>24.1f}{v.get('us_per_env', float('nan')):>11.2f}"
            lines.append(row)
    elif "controllers_error" in report:
        lines += ["", f"controller cost: not measured ({report['controllers_error']})"]
    cmp_ = report.get("compare")
    if cmp_:
        lines += [
            "",
            f"compare wall time ({cmp_['command']}): {cmp_['wall_s']:.1f} s"
            + (
                f" (episodes {cmp_['wall_s_episodes']:.1f} s, figures {cmp_.get('wall_s_figures', 0):.1f} s)"
                if "wall_s_episodes" in cmp_
                else ""
            )
            + ("" if cmp_["returncode"] == 0 else f"  FAILED (exit {cmp_['returncode']})"),
        ]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """``rfac-bench perf``."""
    if args.steps < 100:
        raise ValueError(f"--steps must be >= 100, got {args.steps}")
    if any(n < 1 for n in args.n_envs):
        raise ValueError(f"--n-envs must be >= 1, got {args.n_envs}")
    names = None
    if args.policies:
        from policies.registry import get_class

        names = [p.strip() for v in args.policies for p in v.split(",") if p.strip()]  # "a,b c" -> [a, b, c]
        for n in names:
            get_class(n)  # an unknown name or a bad plugin: ValueError naming it (exit 2)
    report: dict[str, Any] = {
        "created": _dt.datetime.now().isoformat(timespec="seconds"),
        "machine": {"python": platform.python_version(), "platform": platform.platform(), "cpus": os.cpu_count()},
    }
    print("measuring env steps/s ...", file=sys.stderr, flush=True)
    report["env"] = measure_env(args.steps)
    print("measuring controller cost ...", file=sys.stderr, flush=True)
    try:
        report["controllers"] = measure_controllers(names, args.n_envs)
    except ImportError as exc:
        report["controllers_error"] = f"{type(exc).__name__}: {exc}"
    if not args.no_compare:
        print("timing 'rfac-bench compare' ...", file=sys.stderr, flush=True)
        report["compare"] = measure_compare(args.compare_args.split())
    print(_table(report))
    path = (
        Path(args.json)
        if args.json
        else Path("rfac-bench-runs") / f"perf-{_dt.datetime.now().strftime('%Y%m%d-%H%M%S')}.json"
    )
    atomic_write_text(path, json.dumps(to_jsonable(report), indent=2) + "\n")
    print(f"wrote {path}")
    return 0 if report.get("compare", {}).get("returncode", 0) == 0 else 1


# -- the tables of rfac-bench report (eval.report.TABLES) ----------------------------------------
def render_env(run: Run) -> str:
    """``env``: environment steps per second."""
    env = run.data.get("env", {})
    m = run.data.get("machine", {})
    rows = [["`RFAC-Arm2-v0`", cell(env.get("RFAC-Arm2-v0"), "{:,.0f}")]]
    if env.get("Reacher-v5"):
        rows.append(["`Reacher-v5` (MuJoCo)", cell(env.get("Reacher-v5"), "{:,.0f}")])
        rows.append(["ratio RFAC / Reacher", cell(env.get("ratio"), "{:.2f}")])
    else:
        note = str(env.get("reacher_note") or "mujoco is not installed")
        note = note.removeprefix("not measured: ")
        rows.append(["`Reacher-v5` (MuJoCo)", f"not measured ({note})"])
    cap = (
        f"`gymnasium.make`, random actions, {env.get('steps')} steps per measurement; {m.get('cpus')} CPUs, "
        f"Python {m.get('python')}."
    )
    return cap + "\n\n" + markdown_table(["environment", "steps/s"], rows)


def render_controllers(run: Run) -> str:
    """``controllers``: per-step cost of every controller."""
    ctrl = run.data.get("controllers") or {}
    if not ctrl:
        raise ReportError(f"{str(run.path)!r} has no controller timings (was it run with a failing import?)")
    sizes = list(ctrl)
    names = list(ctrl[sizes[0]])
    first, last = sizes[0], sizes[-1]
    pd = number(ctrl[first].get("pd", {}).get("us_per_env"))
    head = ["controller"] + [f"n_envs = {s} [us/env]" for s in sizes]
    if len(sizes) > 1:
        head.append(f"batching speed-up ({first} -> {last})")
    if math.isfinite(pd):
        head.append(f"x `pd` (n_envs = {first})")
    rows = []
    for name in names:
        v = [number(ctrl[s].get(name, {}).get("us_per_env")) for s in sizes]
        row = [f"`{name}`"] + [cell(x, "{:.2f}") for x in v]
        if len(sizes) > 1:
            row.append(cell(v[0] / v[-1] if v[-1] > 0 else math.nan, "{:.0f}"))
        if math.isfinite(pd):
            row.append(cell(v[0] / pd, "{:.2f}"))
        rows.append(row)
    return (
        "Microseconds per `predict` per env (best of 3 x 2000 calls on observations near the circle).\n\n"
        + markdown_table(head, rows)
    )


def render_compare(run: Run) -> str:
    """``compare``: wall time of rfac-bench compare with its defaults."""
    c = run.data.get("compare")
    if not c:
        raise ReportError(f"{str(run.path)!r} has no compare timing (it was run with --no-compare)")
    row = [
        f"`{c.get('command')}`",
        cell(c.get("wall_s"), "{:.1f}"),
        cell(c.get("wall_s_episodes"), "{:.1f}"),
        cell(c.get("wall_s_figures"), "{:.1f}"),
        "ok" if c.get("returncode") == 0 else f"exit {c.get('returncode')}",
    ]
    return markdown_table(["command", "wall time [s]", "episodes [s]", "figures [s]", "status"], [row])

"""``python -m eval.sweep.bench``: the sweep engine's speed, as ratios measured side by side in one run.

Parts (``--parts``, default all):

``lockstep``
    For each law, control steps per second of the one-episode-at-a-time harness (:func:`eval.lockstep.run_episode`
    in a loop) against lockstep batches of each ``--batch`` size (64 and 256) episodes of ``--duration`` (10 s)
    (:func:`eval.lockstep.run_batch`) with a different gain point and seed in every episode, as a sweep chunk has.
    Both record every metric, the online identification and nothing else; they alternate within each repeat and
    the best repeat counts. Beside them the per-arm floors: ``ArmSimulation.step`` (what every env calls per arm
    and step) and pymunk's ``Space.step`` alone (:func:`policies.bench.step_floors`).
``compare``
    The default ``rfac-bench compare`` (every default policy, one episode each, on ``--compare-scenario``, the paper's
    10 s circle by default): the episodes one at a time (:func:`eval.lockstep.run_episode` in a loop, what compare
    ran before it went through the engine) against :func:`eval.evaluation.evaluate` (one lockstep batch in this
    process, into a run folder with the light figure traces), side by side, best of ``--repeats``; and the largest
    relative difference of any metric between the two (timing metrics excepted).
``engines``
    One sweep of ``--episodes`` (256) episodes through :func:`eval.sweep.engine.run_sweep` with Ray on 1 CPU, Ray
    on ``--jobs`` CPUs and a plain process pool of ``--jobs`` processes running the same chunks.
``large``
    A sweep of ``--large`` (2,000) episodes of 5 s on ``--jobs`` CPUs (Ray), timed end to end.

Writes a JSON file (``--out``) with every number and prints Markdown tables.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import sys
import tempfile
import time
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from rfac_gym.io import atomic_write_text, to_jsonable

from ..tables import ReportError, Run, cell, markdown_table, number

__all__ = ["lockstep_speed", "compare_speed", "engine_speed", "large_sweep", "main"]

#: Where the lockstep part's 4 x 4 gain grid sits in each of the law's first two continuous search-space ranges, as
#: fractions of the range (log scale for log_uniform): 16 distinct points around the middle of the searched gains.
GRID_FRACTIONS: tuple[float, ...] = (0.35, 0.45, 0.55, 0.65)


def _gain_specs(law: str, n: int) -> list[str]:
    """``n`` policy specs of ``law`` cycling over a 4 x 4 grid in its declared ``search_space`` (one law's knowledge
    stays in its class)."""
    import math

    from policies.registry import get_class

    axes = []
    for k, dist in get_class(law).search_space.items():
        ((kind, value),) = dist.items()
        if kind not in ("log_uniform", "uniform"):
            continue
        lo, hi = float(value[0]), float(value[1])
        if kind == "log_uniform":
            vals = [math.exp(math.log(lo) + f * (math.log(hi) - math.log(lo))) for f in GRID_FRACTIONS]
        else:
            vals = [lo + f * (hi - lo) for f in GRID_FRACTIONS]
        axes.append((k, vals))
        if len(axes) == 2:
            break
    if len(axes) < 2:
        raise ValueError(f"{law}: the lockstep benchmark needs two continuous keywords in its search_space")
    (k1, v1), (k2, v2) = axes
    points = [f"{law}:{k1}={a:.4g}:{k2}={b:.4g}" for a in v1 for b in v2]
    return [points[i % len(points)] for i in range(n)]


def lockstep_speed(
    laws: Sequence[str] = ("rfac", "pd", "slotine-li", "fat"),
    batches: Sequence[int] = (64, 256),
    duration: float = 10.0,
    singles: int = 4,
    repeats: int = 2,
) -> list[dict[str, Any]]:
    """Control steps per second [steps/s, one process] of ``singles`` one-at-a-time episodes against lockstep
    batches of each size in ``batches`` of episodes of ``duration`` [s] on the paper scenario, per law (module
    docstring). Each row: ``single``, ``lockstep_<N>`` per batch size, the floors, ``ratio_<N>`` (lockstep / one at
    a time) and ``floor_x_<N>`` (the per arm-step cost over the ``Space.step`` floor)."""
    from policies.bench import step_floors

    from ..lockstep import BatchItem, run_batch, run_episode
    from ..scenarios import load_scenario

    scen = load_scenario({"base": "paper", "env": {"duration": float(duration)}})
    sim_step, space_step = step_floors(5000, **{k: v for k, v in scen.env_kwargs().items() if k != "duration"})
    rows = []
    for law in laws:
        specs = _gain_specs(law, max(batches))
        items = [BatchItem(s, scen, seed) for seed, s in enumerate(specs)]
        best = {
            "single": 0.0,
            "sim_step_floor": 0.0,
            "space_step_floor": 0.0,
            **{f"lockstep_{b}": 0.0 for b in batches},
        }
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for _ in range(repeats):
                t0 = time.perf_counter()
                steps = sum(run_episode(it.policy, scen, it.seed, keep_trace=False).steps for it in items[:singles])
                best["single"] = max(best["single"], steps / (time.perf_counter() - t0))
                for b in batches:
                    t0 = time.perf_counter()
                    steps = sum(r.steps for r in run_batch(items[:b]))
                    best[f"lockstep_{b}"] = max(best[f"lockstep_{b}"], steps / (time.perf_counter() - t0))
                best["sim_step_floor"] = max(best["sim_step_floor"], 5000 / sim_step())
                best["space_step_floor"] = max(best["space_step_floor"], 5000 / space_step())
        row: dict[str, Any] = {"law": law, "batches": list(batches), "duration_s": duration, **best}
        for b in batches:
            row[f"ratio_{b}"] = best[f"lockstep_{b}"] / best["single"]
            row[f"floor_x_{b}"] = best["space_step_floor"] / best[f"lockstep_{b}"]
        rows.append(row)
    return rows


def _lockstep_table(rows: Sequence[dict[str, Any]]) -> str:
    batches = list(rows[0]["batches"]) if rows else []
    lines = [
        "| law | one at a time [steps/s] | "
        + " | ".join(f"lockstep {b} [arm steps/s] | ratio {b}" for b in batches)
        + " | per arm "
        + str(batches[-1] if batches else "")
        + " [us] | Space.step floor [us] | x floor |",
        "|---|---|" + "---|---|" * len(batches) + "---|---|---|",
    ]
    for r in rows:
        cells = " | ".join(f"{r[f'lockstep_{b}']:,.0f} | {r[f'ratio_{b}']:.1f}" for b in batches)
        last = batches[-1]
        lines.append(
            f"| {r['law']} | {r['single']:,.0f} | {cells} | {1e6 / r[f'lockstep_{last}']:.2f} "
            f"| {1e6 / r['space_step_floor']:.2f} | {r[f'floor_x_{last}']:.1f} |"
        )
    return "\n".join(lines)


def compare_speed(scenario: str = "paper", repeats: int = 1) -> dict[str, Any]:
    """Wall time [s] of the default comparison's episodes one at a time against one :func:`eval.evaluation.evaluate`
    (module docstring), and the largest relative metric difference between the two."""
    import math

    import numpy as np

    from ..evaluation import evaluate
    from ..harness import default_policies
    from ..lockstep import run_episode
    from ..scenarios import load_scenario

    scen = load_scenario(scenario)
    specs = default_policies()
    best = {"one_at_a_time_s": math.inf, "evaluate_s": math.inf}
    singles: dict[str, Any] = {}
    batched: Any = None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for _ in range(repeats):
            t0 = time.perf_counter()
            singles = {s: run_episode(s, scen, 0, keep_trace=False).metrics for s in specs}
            best["one_at_a_time_s"] = min(best["one_at_a_time_s"], time.perf_counter() - t0)
            with tempfile.TemporaryDirectory() as tmp:
                t0 = time.perf_counter()
                batched = evaluate(specs, scen, 1, out=Path(tmp) / "run", keep_traces=False)
                best["evaluate_s"] = min(best["evaluate_s"], time.perf_counter() - t0)
    worst = 0.0
    for s in specs:
        for key, value in singles[s].items():
            if key == "compute_us" or value is None:
                continue
            a = np.asarray(value, dtype=float).ravel()
            b = np.asarray(batched[s].episodes[0].metrics.get(key), dtype=float).ravel()
            if a.shape != b.shape:
                continue
            ok = np.isfinite(a) & np.isfinite(b)
            if np.any(np.isfinite(a) != np.isfinite(b)):
                worst = math.inf
            scale = np.maximum(np.abs(a[ok]), 1e-300)
            if ok.any():
                worst = max(worst, float(np.max(np.abs(a[ok] - b[ok]) / scale)))
    return {
        "scenario": scen.name,
        "policies": specs,
        **best,
        "ratio": best["evaluate_s"] / best["one_at_a_time_s"],
        "max_rel_metric_difference": worst,
    }


def _sweep_spec(name: str, episodes: int, duration: float, chunk: int) -> dict[str, Any]:
    """An rfac gain sweep of exactly ``episodes`` episodes (a kp x kv grid times seeds)."""
    kp = [100.0, 200.0, 400.0, 800.0]
    kv = [10.0, 15.0, 20.0, 30.0]
    seeds = max(1, episodes // (len(kp) * len(kv)))
    return {
        "name": name,
        "description": f"{episodes} rfac episodes of {duration:g} s (speed benchmark)",
        "scenario": "paper",
        "seeds": seeds,
        "chunk": chunk,
        "policies": [{"name": "rfac", "grid": {"kp": kp, "kv": kv}}],
        "scenarios": {"grid": {"env.duration": [float(duration)]}},
    }


def engine_speed(episodes: int = 256, duration: float = 1.0, jobs: int = 2, chunk: int = 32) -> dict[str, Any]:
    """Wall time [s] of one ``episodes``-episode sweep with Ray on 1 CPU, Ray on ``jobs`` CPUs and a process pool
    of ``jobs`` (module docstring); each engine starts itself inside its timing, as a user's run does."""
    from .engine import run_sweep

    spec = _sweep_spec("bench-engines", episodes, duration, chunk)
    out: dict[str, Any] = {"episodes": episodes, "duration_s": duration, "jobs": jobs, "chunk": chunk}
    for key, engine, n in (("ray_1", "ray", 1), (f"ray_{jobs}", "ray", jobs), (f"process_{jobs}", "process", jobs)):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            res = run_sweep(spec, Path(tmp) / "run", jobs=n, engine=engine, progress=False)
            out[key] = time.perf_counter() - t0
            out[key + "_start"] = float(res.info.get("wall_s_engine_start", 0.0))
    out["speedup_ray"] = out["ray_1"] / out[f"ray_{jobs}"]
    out["ray_overhead"] = out[f"ray_{jobs}"] / out[f"process_{jobs}"] - 1.0
    # the same without Ray's start-up (ray.init, about 5 s here; a process pool starts its workers lazily)
    run = {k: out[k] - out[k + "_start"] for k in ("ray_1", f"ray_{jobs}", f"process_{jobs}")}
    out["speedup_ray_after_start"] = run["ray_1"] / run[f"ray_{jobs}"]
    out["ray_overhead_after_start"] = run[f"ray_{jobs}"] / run[f"process_{jobs}"] - 1.0
    return out


def large_sweep(episodes: int = 2000, duration: float = 5.0, jobs: int = 2, chunk: int = 64) -> dict[str, Any]:
    """Wall time [s] of a sweep of ``episodes`` episodes of ``duration`` [s] with Ray on ``jobs`` CPUs."""
    from .engine import run_sweep

    spec = _sweep_spec("bench-large", episodes, duration, chunk)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        res = run_sweep(spec, Path(tmp) / "run", jobs=jobs, engine="ray", progress=False)
        wall = time.perf_counter() - t0
        rows = len(res.table)
    return {"episodes": rows, "duration_s": duration, "jobs": jobs, "chunk": chunk, "wall_s": wall}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m eval.sweep.bench", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--parts",
        nargs="+",
        choices=("lockstep", "compare", "engines", "large"),
        default=["lockstep", "compare", "engines", "large"],
    )
    p.add_argument(
        "--laws",
        nargs="+",
        default=["rfac", "pd", "slotine-li", "fat"],
        metavar="LAW",
        help="laws with two continuous search-space keywords (default: rfac pd slotine-li fat)",
    )
    p.add_argument(
        "--batch", type=int, nargs="+", default=[64, 256], help="episodes per lockstep batch (default 64 256)"
    )
    p.add_argument("--duration", type=float, default=10.0, help="episode length of the lockstep and engine parts [s]")
    p.add_argument("--repeats", type=int, default=2, help="repeats of the lockstep part, best kept (default 2)")
    p.add_argument("--compare-scenario", default="paper", help="scenario of the compare part (default paper)")
    p.add_argument("--episodes", type=int, default=256, help="episodes of the engine part (default 256)")
    p.add_argument("--large", type=int, default=2000, help="episodes of the large part (default 2000, 5 s each)")
    p.add_argument("--jobs", type=int, default=2, help="CPUs of the engine and large parts (default 2)")
    p.add_argument("--out", type=Path, default=None, help="write every number to this JSON file")
    a = p.parse_args(argv)
    for name, v, lo in (
        ("--batch", min(a.batch), 1),
        ("--repeats", a.repeats, 1),
        ("--episodes", a.episodes, 16),
        ("--large", a.large, 16),
        ("--jobs", a.jobs, 1),
    ):
        if v < lo:
            p.error(f"{name} must be >= {lo}, got {v}")
    if not a.duration > 0:
        p.error(f"--duration must be > 0 s, got {a.duration}")
    res: dict[str, Any] = {
        "machine": {"python": sys.version.split()[0], "platform": platform.platform(), "cpus": os.cpu_count()},
        "command": "python -m eval.sweep.bench " + " ".join(sys.argv[1:] if argv is None else argv),
    }
    if "lockstep" in a.parts:
        res["lockstep"] = lockstep_speed(a.laws, sorted(set(a.batch)), a.duration, repeats=a.repeats)
        print(_lockstep_table(res["lockstep"]), flush=True)
    if "compare" in a.parts:
        c = res["compare"] = compare_speed(a.compare_scenario, a.repeats)
        print(
            f"\ndefault compare on {c['scenario']} ({len(c['policies'])} policies, one episode each): one at a time "
            f"{c['one_at_a_time_s']:.2f} s, one lockstep evaluate {c['evaluate_s']:.2f} s (x{c['ratio']:.2f}); largest "
            f"relative metric difference {c['max_rel_metric_difference']:.1e}",
            flush=True,
        )
    if "engines" in a.parts:
        e = res["engines"] = engine_speed(a.episodes, a.duration, a.jobs)
        print(
            f"\n{e['episodes']} episodes of {e['duration_s']:g} s: Ray 1 CPU {e['ray_1']:.1f} s, Ray {a.jobs} CPUs "
            f"{e[f'ray_{a.jobs}']:.1f} s (x{e['speedup_ray']:.2f}), process pool {a.jobs} {e[f'process_{a.jobs}']:.1f} s "
            f"(Ray overhead {100 * e['ray_overhead']:+.1f} %); without Ray's start-up ({e['ray_1_start']:.1f} / "
            f"{e[f'ray_{a.jobs}_start']:.1f} s): x{e['speedup_ray_after_start']:.2f}, overhead "
            f"{100 * e['ray_overhead_after_start']:+.1f} %",
            flush=True,
        )
    if "large" in a.parts:
        g = res["large"] = large_sweep(a.large, 5.0, a.jobs)
        print(f"\n{g['episodes']} episodes of 5 s on {a.jobs} CPUs (Ray): {g['wall_s']:.0f} s", flush=True)
    if a.out is not None:
        atomic_write_text(a.out, json.dumps(to_jsonable(res), indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


# -- the tables of rfac-bench report (eval.report.TABLES) ----------------------------------------
def render_lockstep(run: Run) -> str:
    """``lockstep``: lockstep batch against one episode at a time, per law."""
    rows = run.data.get("lockstep")
    if not isinstance(rows, list) or not rows:
        raise ReportError(f"{str(run.path)!r} has no lockstep part (python -m eval.sweep.bench --parts lockstep)")
    r0 = rows[0]
    batches = [int(b) for b in r0.get("batches") or [r0.get("batch")]]
    one = len(batches) == 1 and "lockstep" in r0  # a file of the one-batch bench

    def speed(r: Mapping[str, Any], b: int) -> float:
        return number(r.get("lockstep" if one else f"lockstep_{b}"))

    last = batches[-1]
    head = ["law", "one at a time [steps/s]"]
    for b in batches:
        head += [f"lockstep {b} [arm steps/s]", f"ratio {b}"]
    head += [f"per arm {last} [us]", "ArmSimulation.step floor [us]", "Space.step floor [us]", f"{last} / Space.step"]
    body = []
    for r in rows:
        cells = [f"`{r.get('law')}`", cell(r.get("single"), "{:,.0f}")]
        for b in batches:
            cells += [cell(speed(r, b), "{:,.0f}"), cell(speed(r, b) / number(r.get("single")), "{:.1f}")]
        cells += [
            cell(1e6 / speed(r, last), "{:.2f}"),
            cell(1e6 / number(r.get("sim_step_floor")), "{:.2f}"),
            cell(1e6 / number(r.get("space_step_floor")), "{:.2f}"),
            cell(number(r.get("space_step_floor")) / speed(r, last), "{:.1f}"),
        ]
        body.append(cells)
    command = re.sub(r"\s--out\s+\S+", "", str(run.data.get("command")))
    cap = (
        f"`{command}`: episodes of {cell(r0.get('duration_s'), '{:g}')} s on the paper scenario, one "
        f"process, best of the repeats; the last column is the per arm-step cost of the {last}-episode batch over "
        "pymunk's `Space.step` of one arm in its own space.\n\n"
    )
    return cap + markdown_table(head, body, ["---"] + ["---:"] * (len(head) - 1))


def render_engines(run: Run) -> str:
    """``engines``: sweep wall time on Ray (1 and 2 CPUs) and a process pool."""
    e, g = run.data.get("engines"), run.data.get("large")
    if not isinstance(e, Mapping) and not isinstance(g, Mapping):
        raise ReportError(f"{str(run.path)!r} has no engines or large part (python -m eval.sweep.bench)")
    head = ["sweep", "engine", "wall [s]", "of which engine start-up [s]"]
    body = []
    if isinstance(e, Mapping):
        j = e.get("jobs")
        what = f"{e.get('episodes')} x {cell(e.get('duration_s'), '{:g}')} s"
        for key, label in (
            ("ray_1", "Ray, 1 CPU"),
            (f"ray_{j}", f"Ray, {j} CPUs"),
            (f"process_{j}", f"process pool, {j}"),
        ):
            body.append([what, label, cell(e.get(key), "{:.1f}"), cell(e.get(key + "_start"), "{:.1f}")])
    if isinstance(g, Mapping):
        body.append(
            [
                f"{g.get('episodes')} x {cell(g.get('duration_s'), '{:g}')} s",
                f"Ray, {g.get('jobs')} CPUs",
                cell(g.get("wall_s"), "{:.0f}"),
                "",
            ]
        )
    text = markdown_table(head, body, ["---", "---", "---:", "---:"])
    if isinstance(e, Mapping):
        text += (
            f"\nRay {e.get('jobs')} CPUs against 1: x{cell(e.get('speedup_ray'), '{:.2f}')} end to end, "
            f"x{cell(e.get('speedup_ray_after_start'), '{:.2f}')} after start-up; Ray against the process pool: "
            f"{cell(100 * number(e.get('ray_overhead')), '{:+.0f}')} % end to end, "
            f"{cell(100 * number(e.get('ray_overhead_after_start')), '{:+.0f}')} % after start-up.\n"
        )
    return text

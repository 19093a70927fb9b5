"""The residual-RL benchmark: train, evaluate with the harness, print the numbers.

``python -m eval.residual_bench --out DIR [--seeds 0 1 2] [--timesteps 100000] [--jobs 2]`` trains, for every
seed, ``rfac-bench train --algo ALGO --base rfac`` (the residual on the regressor-free adaptive controller) and
``--base none`` (the same algorithm learning the whole action from scratch, same budget and settings), each in its
own process (``--jobs`` at a time, ``torch`` on one thread each), then evaluates every trained agent and ``rfac``
alone with the benchmark harness (:func:`eval.harness.evaluate`) on the scenario and prints:

* the after-transient RMS Cartesian error [mm] per training seed and its mean over the seeds (the scenario itself is
  deterministic, so one evaluation episode per agent), with a 95 % bootstrap interval over the seeds only from
  :data:`eval.stats.MIN_N` (8) seeds on (:func:`eval.stats.summarize`; with fewer, "-": too few to decide);
* the reduction against ``rfac`` alone [%] (per seed, and the mean over the seeds);
* the first periodic evaluation at which the residual is 30 % below ``rfac`` alone (steps, wall time);
* the training wall time and steps of every run.

Runs already finished in ``DIR`` are reused (an interrupted one is resumed), so the command can be repeated.
``--extra-scenario NAME`` (repeatable) also evaluates the same agents on other scenarios (generalisation).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rfac_gym.io import atomic_write_text

from .stats import summarize


def mean_interval(values: Sequence[float]) -> tuple[float, tuple[float, float] | None, float]:
    """Mean over the seeds, the 95 % bootstrap interval of the mean (None below :data:`eval.stats.MIN_N` finite
    values: too few for an interval), and the largest value (:func:`eval.stats.summarize`)."""
    s = summarize(values)
    return s.mean, ((s.low, s.high) if s.has_interval else None), s.max


__all__ = ["main", "run_benchmark"]


def _run_dir(out: Path, algo: str, base: str, seed: int) -> Path:
    return out / f"{algo}_{base}_s{seed}"


def _status(run: Path) -> str | None:
    cfg = run / "config.json"
    if not cfg.is_file():
        return None
    try:
        return json.loads(cfg.read_text(encoding="utf-8")).get("status")
    except (OSError, json.JSONDecodeError):
        return None


def _train_command(
    algo: str, base: str, scenario: str, timesteps: int, seed: int, run: Path, extra: Sequence[str]
) -> list[str]:
    cmd = [
        sys.executable,
        "-m",
        "eval",
        "train",
        "--algo",
        algo,
        "--base",
        base,
        "--scenario",
        scenario,
        "--timesteps",
        str(timesteps),
        "--seed",
        str(seed),
        "--out",
        str(run),
        "--no-progress",
        "-v",
    ]
    if _status(run) is not None:
        cmd = [
            sys.executable,
            "-m",
            "eval",
            "train",
            "--out",
            str(run),
            "--resume",
            "--timesteps",
            str(timesteps),
            "--no-progress",
            "-v",
        ]
    else:
        cmd += list(extra)
    return cmd


def _train_all(jobs: list[tuple[list[str], Path]], parallel: int) -> None:
    pending = list(jobs)
    running: list[tuple[subprocess.Popen, Path, Any]] = []
    try:
        while pending or running:
            while pending and len(running) < parallel:
                cmd, log = pending.pop(0)
                fh = open(log, "a", encoding="utf-8")
                fh.write(f"$ {' '.join(cmd)}\n")
                fh.flush()
                print(f"start: {' '.join(cmd[2:])}  (log {log})", flush=True)
                running.append((subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT), log, fh))
            time.sleep(2.0)
            for item in list(running):
                proc, log, fh = item
                if proc.poll() is not None:
                    fh.close()
                    running.remove(item)
                    print(f"done (exit {proc.returncode}): {log}", flush=True)
    except KeyboardInterrupt:
        for proc, _, fh in running:  # each child saves its checkpoint on SIGTERM
            proc.terminate()
        for proc, _, fh in running:
            proc.wait()
            fh.close()
        raise


def run_benchmark(
    out: str | os.PathLike[str],
    seeds: Sequence[int] = (0, 1, 2),
    timesteps: int = 100_000,
    algo: str = "sac",
    scenario: str = "unmodeled",
    parallel: int = 2,
    train_args: Sequence[str] = (),
    extra_scenarios: Sequence[str] = (),
    checkpoint: str = "last",
    bases: Sequence[str] = ("rfac", "none"),
) -> dict[str, Any]:
    """Train (or reuse) the agents, evaluate them with the harness and return the numbers (also in ``bench.json``)."""
    from .harness import evaluate

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = []
    for base in bases:
        for seed in seeds:
            run = _run_dir(out, algo, base, seed)
            if _status(run) == "finished" and _trained_steps(run) >= timesteps:
                continue
            jobs.append(
                (_train_command(algo, base, scenario, timesteps, seed, run, train_args), out / f"{run.name}.log")
            )
    if jobs:
        _train_all(jobs, parallel)
    from policies.hybrid import load_agent

    report: dict[str, Any] = {
        "algo": algo,
        "scenario": scenario,
        "timesteps": timesteps,
        "seeds": list(seeds),
        "checkpoint": checkpoint,
        "scenarios": {},
    }
    runs = {base: [_run_dir(out, algo, base, s) for s in seeds] for base in bases}
    report["training"] = {base: [{"run": str(r), **_train_info(r)} for r in rs] for base, rs in runs.items()}
    for scen in [scenario, *extra_scenarios]:
        policies: list[Any] = ["rfac"]
        labels = {}
        for base, rs in runs.items():
            for seed, r in zip(seeds, rs):
                path = r / f"{checkpoint}.zip"
                label = f"{algo}+{base} s{seed}"
                policies.append(_factory(load_agent, str(path), label))
                labels[label] = (base, seed)
        res = evaluate(policies, scen, seeds=1)
        per = {p.policy: p.episodes[0].metrics["ee_rms_mm"] for p in res.policies if p.episodes}
        di = {p.policy: _current_step_rms(p.episodes[0]) for p in res.policies if p.episodes}
        base_value = per["rfac"]
        entry: dict[str, Any] = {"rfac_alone": {"ee_rms_mm": base_value, "di_rms_ma": di["rfac"]}, "agents": {}}
        for base in bases:
            vals = [per.get(f"{algo}+{base} s{s}", math.nan) for s in seeds]
            red = [100.0 * (1.0 - v / base_value) for v in vals]
            m, ci, _ = mean_interval(vals)
            mr, cir, _ = mean_interval(red)
            dis = [di.get(f"{algo}+{base} s{s}", math.nan) for s in seeds]
            entry["agents"][base] = {
                "per_seed": vals,
                "mean": m,
                "interval95": ci,
                "reduction_pct": red,
                "reduction_mean": mr,
                "reduction_interval95": cir,
                "di_rms_ma": dis,
                "di_rms_ma_mean": mean_interval(dis)[0],
            }
        report["scenarios"][scen] = entry
        if scen == scenario:  # time to target from the periodic evaluations (same deterministic scenario)
            for base, rs in runs.items():
                for info, r in zip(report["training"][base], rs):
                    info["to_target"] = _time_to(r, 0.7 * base_value)
    atomic_write_text(out / "bench.json", json.dumps(_clean(report), indent=2) + "\n")
    return report


def _current_step_rms(ep: Any) -> float:
    """RMS change of the motor current between control steps after the transient [mA per step] (chattering)."""
    import numpy as np

    d = ep.trace.data if ep.trace is not None else None
    if d is None:
        return math.nan
    m = d["t"] > ep.trace.meta["transient"]
    cur = d["current"][m]
    return float(1e3 * np.sqrt(np.mean(np.diff(cur, axis=0) ** 2))) if cur.shape[0] > 1 else math.nan


def _clean(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    return v


class _factory:
    """A named factory ``env -> agent`` (the harness calls it with the env of each episode)."""

    def __init__(self, loader: Any, path: str, name: str) -> None:
        self.loader, self.path, self.__name__ = loader, path, name
        self.name = name

    def __call__(self, env: Any) -> Any:
        return self.loader(self.path, env, name=self.name)


def _trained_steps(run: Path) -> int:
    try:
        return int(json.loads((run / "config.json").read_text(encoding="utf-8")).get("num_timesteps", 0))
    except (OSError, json.JSONDecodeError, ValueError):
        return 0


def _time_to(run: Path, threshold: float) -> dict[str, Any] | None:
    """The first periodic evaluation of ``run`` with ``ee_rms_mm <= threshold``: its steps and wall time."""
    import csv

    try:
        with open(run / "evaluations.csv", newline="", encoding="utf-8") as fh:
            for row in csv.DictReader(fh):
                v = float(row["ee_rms_mm"]) if row["ee_rms_mm"] not in ("", "nan") else math.nan
                if math.isfinite(v) and v <= threshold:
                    return {"timesteps": int(row["timesteps"]), "wall_s": float(row["wall_s"]), "ee_rms_mm": v}
    except (OSError, KeyError, ValueError):
        return None
    return None


def _train_info(run: Path) -> dict[str, Any]:
    try:
        cfg = json.loads((run / "config.json").read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return {"status": "missing"}
    return {
        "status": cfg.get("status"),
        "num_timesteps": cfg.get("num_timesteps"),
        "wall_s": cfg.get("wall_s"),
        "control_steps": (cfg.get("num_timesteps") or 0)
        * round(1.0 / (cfg["residual"]["rate"] * cfg["scenario"]["env"]["dt"])),
    }


def _fmt_ci(ci: Any, f: str = "{:.4f}") -> str:
    return "-" if not ci else f"[{f.format(ci[0])}, {f.format(ci[1])}]"


def format_report(rep: dict[str, Any]) -> str:
    """The report as Markdown tables."""
    algo = rep["algo"]
    lines = []
    for scen, e in rep["scenarios"].items():
        lines += [
            f"### {scen}: RMS Cartesian error after the transient [mm] ({rep['checkpoint']} checkpoints, "
            f"{rep['timesteps']} training steps)",
            "",
            "| policy | per training seed | mean | 95 % interval | reduction vs rfac [%] (mean, 95 % interval) "
            "| current step RMS [mA] |",
            "|---|---|---|---|---|---|",
            f"| rfac alone | {e['rfac_alone']['ee_rms_mm']:.4f} | {e['rfac_alone']['ee_rms_mm']:.4f} | - | - | "
            f"{e['rfac_alone']['di_rms_ma']:.2f} |",
        ]
        for base, v in e["agents"].items():
            label = (
                f"{algo} residual on rfac"
                if base == "rfac"
                else (f"{algo} from scratch" if base == "none" else f"{algo} residual on {base}")
            )
            per = ", ".join("nan" if x is None or not math.isfinite(x) else f"{x:.4f}" for x in v["per_seed"])
            lines.append(
                f"| {label} | {per} | {v['mean']:.4f} | {_fmt_ci(v['interval95'])} | "
                f"{v['reduction_mean']:.1f} {_fmt_ci(v['reduction_interval95'], '{:.1f}')} | "
                f"{v['di_rms_ma_mean']:.2f} |"
            )
        lines.append("")
    lines += [
        "### training runs",
        "",
        "| run | status | env steps | control steps (1 kHz) | wall time [s] "
        "| first evaluation with >= 30 % reduction: steps, wall time [s] |",
        "|---|---|---|---|---|---|",
    ]
    for base, rs in rep["training"].items():
        for r in rs:
            tt = r.get("to_target")
            target = "not reached" if not tt else f"{tt['timesteps']}, {tt['wall_s']:.0f}"
            lines.append(
                f"| {Path(r['run']).name} | {r.get('status')} | {r.get('num_timesteps')} | "
                f"{r.get('control_steps')} | {r.get('wall_s')} | {target} |"
            )
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m eval.residual_bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="folder of the training runs and bench.json")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--timesteps", type=int, default=100_000)
    p.add_argument("--algo", default="sac", choices=["sac", "td3", "ppo"])
    p.add_argument("--scenario", default="unmodeled")
    p.add_argument("--bases", nargs="+", default=["rfac", "none"], help="base controllers (none = from scratch)")
    p.add_argument("--jobs", type=int, default=2, help="training runs in parallel (default 2)")
    p.add_argument(
        "--checkpoint",
        choices=["last", "best"],
        default="last",
        help="evaluate the last (default) or the best checkpoint of each run",
    )
    p.add_argument("--extra-scenario", action="append", default=[], help="also evaluate on this scenario")
    p.add_argument(
        "--train-arg",
        action="append",
        default=[],
        help="extra option passed to rfac-bench train, e.g. --train-arg=--rate=50 (repeatable)",
    )
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    rep = run_benchmark(
        args.out,
        args.seeds,
        args.timesteps,
        args.algo,
        args.scenario,
        args.jobs,
        args.train_arg,
        args.extra_scenario,
        args.checkpoint,
        args.bases,
    )
    print(format_report(rep))
    print(f"(bench.json in {args.out}; {time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

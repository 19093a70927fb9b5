"""Evaluating a run's current policy with the benchmark harness, and ``evaluations.csv``.

An evaluation runs the current model as a :class:`policies.hybrid.HybridAgent` through
:func:`eval.harness.run_episode` on fresh envs of the run's scenario seeded ``eval_seed, eval_seed + 1, ...``
(separate from the training env), averages the metrics in :data:`EVAL_KEYS` over the episodes, logs them as
``eval/*``, saves ``best.zip`` when the after-transient RMS Cartesian error (:data:`BEST_METRIC`) improves,
then ``last.zip``, and rewrites ``evaluations.csv`` (one row per evaluation).
"""

from __future__ import annotations

import csv
import io
import math
from typing import Any

import numpy as np

from rfac_gym.io import atomic_write_text

from ..harness import run_episode
from .checkpoints import save_checkpoint
from .envs import agent_factory
from .state import RunState

__all__ = ["EVAL_KEYS", "BEST_METRIC", "evaluate", "write_evaluations", "finite"]

#: Evaluation metrics logged (means over the evaluation episodes) and written to evaluations.csv.
EVAL_KEYS: tuple[str, ...] = (
    "ee_rms_mm",
    "ee_rms_mm_total",
    "ee_max_mm",
    "phi_tilde_rms",
    "saturation_fraction",
    "diverged",
)
#: The metric that picks ``best.zip`` (lowest wins).
BEST_METRIC = "ee_rms_mm"


def finite(x: Any) -> bool:
    """A finite int or float."""
    return isinstance(x, (int, float)) and math.isfinite(x)


def evaluate(run: RunState, logger: Any = None) -> dict[str, Any]:
    """Evaluate the run's current model; record, checkpoint and return the row (see the module docstring)."""
    ev = run.cfg["eval"]
    factory = agent_factory(run.model, run.settings, run.label, run.base_kwargs)
    rows = []
    for i in range(int(ev["episodes"])):
        ep = run_episode(factory, run.scen, seed=int(ev["seed"]) + i, label=run.label, keep_trace=False)
        rows.append(ep.metrics)
    row: dict[str, Any] = {"timesteps": int(run.model.num_timesteps), "wall_s": round(run.wall_s(), 2)}
    for k in EVAL_KEYS:
        vals = [
            np.nanmean(np.asarray(m.get(k, np.nan), dtype=float))
            if np.any(np.isfinite(np.asarray(m.get(k, np.nan), dtype=float)))
            else np.nan
            for m in rows
        ]
        row[k] = float(np.mean(vals)) if vals else math.nan
    value = row[BEST_METRIC]
    row["best"] = bool(finite(value) and value < run.best_value)
    run.evaluations.append(row)
    if logger is not None:
        for k in EVAL_KEYS:
            if finite(row[k]):
                logger.record(f"eval/{k}", row[k])
        logger.record("time/total_timesteps", int(run.model.num_timesteps), exclude="tensorboard")
        logger.dump(int(run.model.num_timesteps))
    if row["best"]:
        run.best_value = value
        save_checkpoint(run, "best")
    save_checkpoint(run, "last")
    write_evaluations(run)
    if run.verbose:
        print(
            f"[eval] {row['timesteps']:>8d} steps  ee_rms_mm={row['ee_rms_mm']:.4f}  "
            f"total={row['ee_rms_mm_total']:.3f}  sat={row['saturation_fraction']:.4f}"
            f"{'  (best)' if row['best'] else ''}",
            flush=True,
        )
    return row


def write_evaluations(run: RunState) -> None:
    """Write ``evaluations.csv``: ``timesteps, wall_s``, the :data:`EVAL_KEYS` and ``best`` of every evaluation."""
    buf = io.StringIO()
    keys = ["timesteps", "wall_s", *EVAL_KEYS, "best"]
    w = csv.DictWriter(buf, fieldnames=keys, extrasaction="ignore")
    w.writeheader()
    for row in run.evaluations:
        w.writerow({k: row.get(k) for k in keys})
    atomic_write_text(run.out / "evaluations.csv", buf.getvalue())

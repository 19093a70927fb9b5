"""Evaluating a run's current policy with the benchmark harness, and ``evaluations.csv``.

An evaluation runs the current model as a :class:`policies.hybrid.HybridAgent` through
:func:`eval.lockstep.run_episode` on fresh envs of the run's scenario seeded ``eval_seed, eval_seed + 1, ...``
(separate from the training env) or, on a suite, on the validation members (:meth:`.state.RunState.eval_items`),
averages the metrics in :data:`EVAL_KEYS` over the episodes, logs them as
``eval/*``, saves ``best.zip`` when the after-transient RMS Cartesian error (:data:`BEST_METRIC`) improves (on a
suite with a base, only if no evaluation item's max error exceeds the base alone's by more than
``eval.max_error_tolerance``: :func:`base_max_errors`),
then ``last.zip``, and rewrites ``evaluations.csv`` (one row per evaluation).

A run on a suite ends with :func:`score_test`: the selected checkpoint and the base controller alone on every member
of the held-out test suite (``test.json``, ``test.md``).
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
from typing import Any

import numpy as np

from rfac_gym.io import atomic_write_text, to_jsonable

from ..lockstep import run_episode
from .checkpoints import save_checkpoint
from .envs import agent_factory, base_kwargs_for
from .state import RunState

__all__ = ["EVAL_KEYS", "BEST_METRIC", "evaluate", "write_evaluations", "finite", "score_test", "base_max_errors"]

#: Evaluation metrics logged (means over the evaluation episodes) and written to evaluations.csv.
EVAL_KEYS: tuple[str, ...] = (
    "ee_rms_mm",
    "ee_rms_mm_total",
    "ee_max_mm",
    "phi_tilde_rms",
    "current_chatter_a",
    "saturation_fraction",
    "residual_bound_fraction",
    "diverged",
)
#: The metric that picks ``best.zip`` (lowest wins).
BEST_METRIC = "ee_rms_mm"


def finite(x: Any) -> bool:
    """A finite int or float."""
    return isinstance(x, (int, float)) and math.isfinite(x)


def evaluate(run: RunState, logger: Any = None) -> dict[str, Any]:
    """Evaluate the run's current model; record, checkpoint and return the row (see the module docstring)."""
    rows = []
    for scen, seed in run.eval_items():
        made: list[Any] = []
        factory = agent_factory(run.model, run.settings, run.label, base_kwargs_for(run.base, scen, run.base_kwargs))

        def keep(env: Any, factory: Any = factory, made: list[Any] = made) -> Any:
            made.append(factory(env))
            return made[-1]

        ep = run_episode(keep, scen, seed=seed, label=run.label, keep_trace=False)
        metrics = dict(ep.metrics)
        metrics["residual_bound_fraction"] = float(getattr(made[0], "residual_bound_fraction", math.nan))
        rows.append(metrics)
    row: dict[str, Any] = {"timesteps": int(run.model.num_timesteps), "wall_s": round(run.wall_s(), 2)}
    row["member_max_mm"] = [float(m.get("ee_max_mm", math.nan)) for m in rows]
    for k in EVAL_KEYS:
        vals = [
            np.nanmean(np.asarray(m.get(k, np.nan), dtype=float))
            if np.any(np.isfinite(np.asarray(m.get(k, np.nan), dtype=float)))
            else np.nan
            for m in rows
        ]
        row[k] = float(np.mean(vals)) if vals else math.nan
    value = row[BEST_METRIC]
    row["safe"] = _within_base_max(run, row["member_max_mm"])
    row["best"] = bool(finite(value) and value < run.best_value and row["safe"])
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
            f"{'' if row['safe'] else '  (max error above the base: not eligible)'}{'  (best)' if row['best'] else ''}",
            flush=True,
        )
    return row


def base_max_errors(run: RunState) -> list[float]:
    """The base controller alone on every evaluation item: its after-transient max error [mm] per item (computed
    once per session and kept on the run; the reference of the checkpoint rule ``eval.max_error_tolerance``)."""
    if run.base_max_mm is None:
        out = []
        for scen, seed in run.eval_items():
            kw = base_kwargs_for(run.base, scen, run.base_kwargs)

            def make(env: Any, kw: dict[str, Any] = kw) -> Any:
                import policies

                return policies.make(run.base, env, **kw)

            out.append(float(run_episode(make, scen, seed=seed, keep_trace=False).metrics.get("ee_max_mm", math.nan)))
        run.base_max_mm = out
    return run.base_max_mm


def _within_base_max(run: RunState, member_max: list[float]) -> bool:
    """The checkpoint rule: with ``eval.max_error_tolerance`` = ``tol`` set (suite runs with a base), a checkpoint
    may become ``best.zip`` only if its max error on every evaluation item is at most ``(1 + tol)`` times the base's
    alone there; otherwise (or without the setting) every checkpoint is eligible."""
    tol = run.cfg["eval"].get("max_error_tolerance")
    if tol is None or run.base == "none":
        return True
    ref = base_max_errors(run)
    return all(
        finite(h) and finite(b) and h <= (1.0 + float(tol)) * b * (1.0 + 1e-12)
        for h, b in zip(member_max, ref, strict=True)
    )


def write_evaluations(run: RunState) -> None:
    """Write ``evaluations.csv``: ``timesteps, wall_s``, the :data:`EVAL_KEYS` and ``best`` of every evaluation."""
    buf = io.StringIO()
    keys = ["timesteps", "wall_s", *EVAL_KEYS, "safe", "best"]
    w = csv.DictWriter(buf, fieldnames=keys, extrasaction="ignore")
    w.writeheader()
    for row in run.evaluations:
        w.writerow({k: row.get(k) for k in keys})
    atomic_write_text(run.out / "evaluations.csv", buf.getvalue())


def score_test(run: RunState) -> dict[str, Any]:
    """Score a suite run on its test suite and write ``test.json`` and ``test.md``; returns the ``test.json`` data.

    The agent is ``best.zip`` (chosen on the validation members; ``last.zip`` if no evaluation improved), loaded
    from its file as a user would (:func:`policies.hybrid.load_agent`). Beside it, the base controller alone with
    the run's keywords (written as the tuned-policy file ``base.toml``; model-based laws get each member's nominal
    model), unless the run learns from scratch. Every member runs one episode with its own seed
    (:func:`.scoring.score_policies`); the summary is the mean over the members with its 95 % interval.
    """
    from ..policy_files import write_tuned
    from .scoring import SCORE_METRICS, markdown_table, score_policies, summarise

    assert run.test_suite is not None
    best = run.out / "best.zip"
    agent = best if best.is_file() else run.out / "last.zip"
    saved = run.out / "test.json"
    if saved.is_file():  # a finished run resumed again: its test is done (same steps, suite and checkpoint)
        with contextlib.suppress(OSError, ValueError):
            old = json.loads(saved.read_text(encoding="utf-8"))
            if (old.get("timesteps"), old.get("digest"), old.get("checkpoint")) == (
                int(run.model.num_timesteps),
                run.test_suite.digest(),
                agent.name,
            ):
                return dict(old)
    policies: dict[str, Any] = {run.label: str(agent)}
    if run.base != "none":
        base_file = write_tuned(
            run.out / "base.toml",
            run.base,
            {k: v for k, v in run.base_kwargs.items() if k != "model"},
            {"source": run.cfg.get("base_file") or "base_kwargs of this training run"},
        )
        policies[f"{run.base} alone"] = str(base_file)
    rows = score_policies(policies, run.test_suite)
    summary = summarise(rows)
    data = {
        "suite": run.test_suite.name,
        "digest": run.test_suite.digest(),
        "checkpoint": agent.name,
        "timesteps": int(run.model.num_timesteps),
        "metrics": list(SCORE_METRICS),
        "rows": rows,
        "summary": summary,
    }
    data = to_jsonable(data)  # as test.json holds it (a resumed run returns the file)
    atomic_write_text(run.out / "test.json", json.dumps(data, indent=1) + "\n")
    text = (
        f"Test suite {run.test_suite.name!r} ({len(run.test_suite.members)} members, held out from training and "
        f"checkpoint selection): `{agent.name}` after {data['timesteps']} steps; mean over the members (95 % "
        "bootstrap interval stratified by family, none below 8 members; eval.stats).\n\n" + markdown_table(summary)
    )
    atomic_write_text(run.out / "test.md", text)
    if run.verbose:
        print(text, flush=True)
    return data

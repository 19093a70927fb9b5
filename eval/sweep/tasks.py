"""Sweep task functions: one chunk payload (plain, picklable data) in, one row per configuration out.

A *sweep kind* is one task function in :data:`TASKS`; the engine (:mod:`eval.sweep.engine`) cuts a sweep into
chunks, runs ``TASKS[kind](payload)`` for each chunk (in-process, in a process pool or as a Ray task) and writes
the rows it returns. A task function is a pure function of its payload (the same payload gives the same rows,
apart from the wall-time fields ``wall_s`` and ``compute_us``) and never raises for a failed episode: such an
episode gives a row with ``error`` set and NaN metrics.

The ``"episodes"`` payload (:func:`episode_chunk`)::

    {
      "scenario": {...},            # the base scenario as load_scenario input (name, description, env, nominal,
                                    #   metrics: exactly what reproduces it; NOT Scenario.resolved(), whose absolute
                                    #   nominal arm would hide a swept nominal.relative_error)
      "scenario_digest": "...",     # its digest, checked in the worker
      "configs": [                  # one per episode, from eval.sweep.spec.SweepConfig
        {"key": "...", "policy_spec": "rfac:kp=400", "overrides": {"env.omega": 6.0}, "seed": 0,
         "columns": {"policy": "rfac", "kp": 400, "env.omega": 6.0, "seed": 0}},
        ...
      ],
    }

Each row: ``key``, the configuration columns, every metric of :data:`eval.metrics.METRICS` flattened to scalars
(:func:`metric_columns`: a per-joint metric ``q_rms_rad`` gives ``q_rms_rad_1`` and ``q_rms_rad_2``, a
per-coefficient one ``ident_rel_err`` gives ``ident_rel_err_m11`` ... in the order of ``rfac_gym.COEFFICIENTS``),
then ``steps``, ``wall_s`` and ``error`` (None, or the traceback text of the failed episode).
"""

from __future__ import annotations

import math
import time
import traceback
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any

__all__ = [
    "TASKS",
    "episode_chunk",
    "metric_columns",
    "flatten_metrics",
    "unflatten_metrics",
    "scenario_payload",
    "RESERVED_COLUMNS",
]

#: Columns every row has besides the configuration columns and the metrics.
RESERVED_COLUMNS: tuple[str, ...] = ("steps", "wall_s", "error", "key")


def _suffixes(shape: tuple[int, ...]) -> list[str]:
    if not shape:
        return [""]
    if shape == (12,):
        from rfac_gym.lumped import COEFFICIENTS

        return [f"_{c}" for c in COEFFICIENTS]
    return [f"_{i + 1}" for i in range(int(math.prod(shape)))]


def metric_columns() -> list[str]:
    """The flattened metric columns of a row, in the order of :data:`eval.metrics.METRICS`."""
    from eval.metrics import METRICS

    return [key + s for key, (shape, _, _) in METRICS.items() for s in _suffixes(shape)]


def _float(v: Any) -> float:
    if v is None:
        return math.nan
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def flatten_metrics(metrics: Mapping[str, Any]) -> dict[str, float]:
    """An episode's metrics as scalar columns (:func:`metric_columns`; missing or None values are NaN).

    Metrics outside :data:`eval.metrics.METRICS` are kept too: scalars by name, sequences with ``_1``, ``_2``, ...
    """
    import numpy as np

    from eval.metrics import METRICS

    out: dict[str, float] = {}
    for key, (shape, _, _) in METRICS.items():
        value = metrics.get(key)
        names = _suffixes(shape)
        if not shape:
            out[key] = _float(value)
            continue
        flat = np.full(len(names), np.nan) if value is None else np.asarray(value, dtype=np.float64).reshape(-1)
        for i, s in enumerate(names):
            out[key + s] = float(flat[i]) if i < flat.size else math.nan
    for key, value in metrics.items():
        if key in METRICS:
            continue
        if isinstance(value, (list, tuple)) or getattr(value, "ndim", 0) > 0:
            for i, v in enumerate(np.asarray(value, dtype=np.float64).reshape(-1)):
                out[f"{key}_{i + 1}"] = float(v)
        else:
            out[key] = _float(value)
    return out


def unflatten_metrics(row: Mapping[str, Any]) -> dict[str, Any]:
    """The metrics of one table row in :data:`eval.metrics.METRICS`' shapes (the inverse of
    :func:`flatten_metrics` for those metrics): scalars as floats, per-joint / per-coefficient ones as lists."""
    from eval.metrics import METRICS

    out: dict[str, Any] = {}
    for key, (shape, _, _) in METRICS.items():
        if not shape:
            out[key] = _float(row.get(key))
        else:
            out[key] = [_float(row.get(key + s)) for s in _suffixes(shape)]
    return out


def scenario_payload(scenario: Any) -> dict[str, Any]:
    """The ``"scenario"`` entry of a payload: what :func:`eval.scenarios.load_scenario` turns back into the same
    scenario (overrides then apply to it exactly as to the original)."""
    import copy

    return {
        "name": scenario.name,
        "description": scenario.description,
        "env": copy.deepcopy(dict(scenario.env)),
        "nominal": copy.deepcopy(dict(scenario.nominal)),
        "metrics": copy.deepcopy(dict(scenario.metrics)),
    }


def _row(
    cfg: Mapping[str, Any], metrics: Mapping[str, Any] | None, steps: int, wall: float, error: str | None
) -> dict[str, Any]:
    row: dict[str, Any] = {"key": cfg["key"]}
    row.update(cfg["columns"])
    row.update(flatten_metrics(metrics) if metrics is not None else dict.fromkeys(metric_columns(), math.nan))
    row.update({"steps": int(steps), "wall_s": float(wall), "error": error})
    return row


def episode_chunk(payload: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Run the episodes of one chunk as one lockstep batch (:func:`eval.lockstep.run_batch`); one row per config.

    A batch that fails is run again item by item, so one bad episode does not cost the others; an episode that
    still fails gives a row with ``error`` (its traceback) and NaN metrics. ``KeyboardInterrupt`` propagates.

    Raises:
        ValueError: the payload's scenario does not load to its digest (the worker runs other code than the
            parent) -- a chunk failure, not an episode failure.
    """
    from eval.lockstep import BatchItem, run_batch
    from eval.scenarios import load_scenario

    base = load_scenario(payload["scenario"])
    digest = payload.get("scenario_digest")
    if digest is not None and base.digest() != digest:
        raise ValueError(
            f"the chunk's base scenario loads to digest {base.digest()} in this worker, not {digest}: the worker "
            "runs a different version of the code"
        )
    configs: Sequence[Mapping[str, Any]] = payload["configs"]
    rows: list[dict[str, Any] | None] = [None] * len(configs)
    items: list[tuple[int, Any]] = []
    for i, cfg in enumerate(configs):
        t0 = time.perf_counter()
        try:
            scen = base.with_overrides(dict(cfg["overrides"])) if cfg["overrides"] else base
            label = cfg.get("label") or cfg["policy_spec"]
            extra = {"unsafe_pickle": True} if cfg.get("unsafe_pickle") else {}
            items.append(
                (
                    i,
                    BatchItem(
                        policy=cfg["policy_spec"], scenario=scen, seed=int(cfg["seed"]), label=label, extra=extra
                    ),
                )
            )
        except KeyboardInterrupt:
            raise
        except Exception:
            rows[i] = _row(cfg, None, 0, time.perf_counter() - t0, traceback.format_exc())

    def run(batch: list[tuple[int, Any]]) -> None:
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # empty windows, diverging laws: the metrics say it
            traced = any(configs[i].get("trace") for i, _ in batch)
            results = run_batch([it for _, it in batch], keep_trace=traced)
        if len(results) != len(batch):
            raise RuntimeError(f"run_batch returned {len(results)} results for {len(batch)} items")
        share = (time.perf_counter() - t0) / max(1, len(batch))
        for (i, _), ep in zip(batch, results):
            wall = ep.wall_s if math.isfinite(getattr(ep, "wall_s", math.nan)) else share
            row = rows[i] = _row(configs[i], ep.metrics, ep.steps, wall, None)
            if configs[i].get("trace") and ep.trace is not None:
                row["_trace"] = ep.trace  # written by the engine as DIR/traces/<key>.npz

    def settle(batch: list[tuple[int, Any]]) -> None:
        # find the bad episode(s) by halving the batch: the good halves still run in lockstep (a law that refuses
        # a few members, e.g. fat without a period, costs a few failed constructions, not a batch run one by one)
        t0 = time.perf_counter()
        try:
            run(batch)
        except KeyboardInterrupt:
            raise
        except Exception:
            if len(batch) == 1:
                rows[batch[0][0]] = _row(
                    configs[batch[0][0]], None, 0, time.perf_counter() - t0, traceback.format_exc()
                )
            else:
                settle(batch[: len(batch) // 2])
                settle(batch[len(batch) // 2 :])

    if items:
        settle(items)
    return [r for r in rows if r is not None]


#: Sweep kind -> task function (chunk payload -> rows). Later kinds (identification runs, training seeds) add a line.
TASKS: dict[str, Callable[[Mapping[str, Any]], list[dict[str, Any]]]] = {"episodes": episode_chunk}

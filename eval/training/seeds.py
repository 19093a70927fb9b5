"""Several training seeds of one configuration as tasks of the sweep engine (``rfac-bench train --seeds``).

:func:`train_seeds` runs :func:`eval.training.runner.train` once per seed, each into its own run folder
``out/seed-<s>`` (locked, resumable, as a single run), as tasks of :class:`eval.sweep.engine.Runner`: embedded Ray
by default, an existing cluster with ``address``, a local process pool or in-process. A seed whose worker dies is
retried by Ray (its run folder resumes from its last checkpoint). When every seed is done the final and best
evaluations (and, for runs on a suite, the test-suite means) are aggregated over the seeds (:func:`eval.stats.summarize`:
mean, median, range and a 95 % bootstrap interval of the mean, given only from :data:`eval.stats.MIN_N` (8) seeds on;
with fewer, ``seeds.md`` prints the seeds' range and says they are too few for an interval) into ``out/seeds.json``
and ``out/seeds.md``. :func:`train_many` does
the same for several configurations at once (``rfac-bench residual-verdict``).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from rfac_gym.io import atomic_write_text, to_jsonable

__all__ = ["train_seeds", "train_many", "SEED_METRICS", "SEED_ROWS", "seed_task"]

#: Evaluation metrics aggregated over the seeds (after-transient RMS and max error, chatter, saturation).
SEED_METRICS: tuple[str, ...] = (
    "ee_rms_mm",
    "ee_max_mm",
    "current_chatter_a",
    "saturation_fraction",
    "residual_bound_fraction",
)
#: The rows of the aggregate: the final and the best periodic evaluation, and (suite runs) the test suite.
SEED_ROWS: tuple[str, ...] = ("last", "best", "test")


def seed_task(payload: Mapping[str, Any]) -> list[dict[str, Any]]:
    """One seed's training run (a task of the engine): ``payload`` = ``{"seed": s, "out": folder, "kwargs": {...}}``
    for :func:`~eval.training.runner.train`; returns one row (``key`` = the seed) with the final and best
    evaluations. Never raises for a failed run: the row has ``error`` set."""
    import traceback
    import warnings

    from .runner import train

    seed = int(payload["seed"])
    row: dict[str, Any] = {"key": str(seed), "seed": seed, "out": str(payload["out"]), "error": None}
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            kwargs = dict(payload["kwargs"])
            if Path(payload["out"], "config.json").exists():  # a resumed seed continues its saved configuration
                keep = {k: kwargs[k] for k in ("timesteps", "device", "progress_bar") if k in kwargs}
                res = train(out=payload["out"], resume=True, **keep)
            else:
                res = train(seed=seed, out=payload["out"], **kwargs)
        row.update(num_timesteps=res.num_timesteps, wall_s=res.wall_s, interrupted=res.interrupted)
        test = None
        if res.test is not None:
            test = {m: v["mean"] for m, v in res.test["summary"][res.config["algo"] + "+" + res.config["base"]].items()}
        for which, ev in (("last", res.last), ("best", res.best), ("test", test)):
            for m in SEED_METRICS:
                row[f"{which}.{m}"] = math.nan if ev is None else float(ev.get(m, math.nan))
    except KeyboardInterrupt:
        raise
    except Exception:
        row["error"] = traceback.format_exc()
    return [row]


def train_seeds(
    seeds: Sequence[int],
    out: str | os.PathLike[str],
    *,
    jobs: int | None = None,
    address: str | None = None,
    engine: str | None = None,
    **train_kwargs: Any,
) -> dict[str, Any]:
    """Train one configuration for every seed of ``seeds`` and aggregate (module docstring).

    Args:
        seeds: distinct integer seeds (>= 0); out: the folder of the seed runs.
        jobs, address, engine: as :func:`eval.sweep.engine.run_sweep` (``"serial"`` trains in this process).
        **train_kwargs: every other keyword of :func:`~eval.training.runner.train` (not ``seed``, ``out``, ``resume``:
            a seed's folder that holds a run is resumed).

    Returns:
        The content of ``seeds.json``: the per-seed rows and, per metric, ``mean``, ``low``, ``high`` over the seeds
        of the final (``last.*``), best (``best.*``) and test-suite (``test.*``, suite runs) evaluations.

    Raises:
        ValueError: no seeds, repeated or negative seeds, ``seed``/``out``/``resume`` in ``train_kwargs``, a bad
            engine or address.
    """
    return train_many({"": train_kwargs}, seeds, out, jobs=jobs, address=address, engine=engine)[""]


def train_many(
    configs: Mapping[str, Mapping[str, Any]],
    seeds: Sequence[int],
    out: str | os.PathLike[str],
    *,
    jobs: int | None = None,
    address: str | None = None,
    engine: str | None = None,
) -> dict[str, dict[str, Any]]:
    """Train several configurations for every seed, all as tasks of one engine start, and aggregate each.

    ``configs`` maps a name to the keywords of :func:`~eval.training.runner.train`; configuration ``NAME`` trains
    into ``out/NAME/seed-<s>`` and writes ``out/NAME/seeds.json`` and ``seeds.md`` (the name ``""``: into ``out``
    itself, as :func:`train_seeds`). Returns ``{name: seeds.json content}``.
    """
    from ..sweep.engine import Chunk, Runner, check_address, choose_engine

    s_list = [int(s) for s in seeds]
    if not s_list or len(set(s_list)) != len(s_list) or min(s_list) < 0:
        raise ValueError(f"seeds must be distinct integers >= 0, at least one; got {list(seeds)!r}")
    for kwargs in configs.values():
        bad = sorted(set(kwargs) & {"seed", "out", "resume"})
        if bad:
            raise ValueError(f"train_seeds sets {bad} itself (one folder per seed, resumed when it holds a run)")
    if address is not None:
        check_address(address)
    eng = choose_engine(engine, address, jobs)
    folders = {name: Path(out) / name if name else Path(out) for name in configs}
    chunks = []
    for name, kwargs in configs.items():
        folders[name].mkdir(parents=True, exist_ok=True)
        for s in s_list:
            payload = {"seed": s, "out": str(folders[name] / f"seed-{s}"), "kwargs": dict(kwargs)}
            chunks.append(Chunk(f"{name}/seed-{s}" if name else f"seed-{s}", (f"{name}/{s}",), payload))
    rows: dict[str, dict[int, dict[str, Any]]] = {name: {} for name in configs}
    failures: dict[str, list[str]] = {name: [] for name in configs}
    owner = {ch.id: name for ch, name in zip(chunks, [n for n in configs for _ in s_list], strict=True)}

    def on_rows(ch: Chunk, got: list[dict[str, Any]]) -> None:
        for r in got:
            rows[owner[ch.id]][int(r["seed"])] = r

    def on_fail(ch: Chunk, text: str) -> None:
        failures[owner[ch.id]].append(f"{ch.id}: {text}")

    runner = Runner(eng, jobs, address)
    try:
        runner.start()
        runner.run(seed_task, chunks, on_rows, on_fail)
    finally:
        runner.stop()
    result = {}
    for name, kwargs in configs.items():
        info = _aggregate(s_list, eng, [rows[name][s] for s in s_list if s in rows[name]], failures[name], kwargs)
        atomic_write_text(folders[name] / "seeds.json", json.dumps(to_jsonable(info), indent=1) + "\n")
        atomic_write_text(folders[name] / "seeds.md", _markdown(info))
        result[name] = info
    return result


def _aggregate(
    seeds: list[int], engine: str, ordered: list[dict[str, Any]], failures: list[str], kwargs: Mapping[str, Any]
) -> dict[str, Any]:
    """The ``seeds.json`` content: the per-seed rows and, per metric, :class:`eval.stats.Summary` fields over them
    (``mean``, ``median``, ``iqm``, ``min``, ``max``, ``n`` and the interval ``low`` .. ``high``, NaN below
    :data:`eval.stats.MIN_N` seeds)."""
    from ..stats import summarize

    agg: dict[str, Any] = {}
    for which in SEED_ROWS:
        for m in SEED_METRICS:
            vals = [float(r.get(f"{which}.{m}", math.nan)) for r in ordered if not r.get("error")]
            agg[f"{which}.{m}"] = summarize(vals).to_dict()
    return {
        "seeds": seeds,
        "engine": engine,
        "rows": ordered,
        "aggregate": agg,
        "failures": failures,
        "train": {k: v for k, v in kwargs.items() if isinstance(v, (str, int, float, bool, type(None)))},
    }


def _markdown(info: Mapping[str, Any]) -> str:
    from ..stats import MIN_N, Summary

    n = len(info["seeds"])
    how = (
        "with its 95 % bootstrap interval"
        if n >= MIN_N
        else f"and the seeds' range: {n} seeds are too few for an interval (eval.stats: none below {MIN_N}), so "
        "these seeds cannot decide a difference smaller than that range"
    )
    lines = [
        f"Training seeds {', '.join(map(str, info['seeds']))} ({info['engine']}): mean over the seeds {how}.",
        "",
        "| evaluation | " + " | ".join(SEED_METRICS) + " |",
        "|---|" + "---:|" * len(SEED_METRICS),
    ]
    for which in SEED_ROWS:
        if not info["aggregate"][f"{which}.ee_rms_mm"]["n"]:
            continue
        cells = []
        for m in SEED_METRICS:
            a = info["aggregate"][f"{which}.{m}"]
            s = Summary.from_dict(a)
            if not math.isfinite(s.min) and math.isfinite(s.mean):  # seeds.json of an older version: no range
                s = Summary(s.n, s.mean, s.mean, s.mean, s.low, s.high, s.mean, s.mean)
            cells.append(s.cell("{:.4g}", noun="seeds").replace(", too few for an interval", ""))
        lines.append(f"| {which} | " + " | ".join(cells) + " |")
    for r in info["rows"]:
        if r.get("error"):
            lines.append(f"\nseed {r['seed']} FAILED: {str(r['error']).strip().splitlines()[-1]}")
    return "\n".join(lines) + "\n"

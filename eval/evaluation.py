"""Evaluating policies on a scenario over seeds: :func:`evaluate`, through the one runner and store.

:func:`evaluate` (what ``rfac-bench compare --scenario`` and ``soak`` run) turns policies x seeds into one engine job
(:func:`evaluation_job`, one :class:`EpisodeConfig` per episode) and runs it with :func:`eval.sweep.engine.run_job`:
the episodes run in lockstep batches (:func:`eval.lockstep.run_batch`) into the engine's store (one Parquet table
keyed by configuration, per-episode traces), and the :class:`~eval.results.Results` are a view of that table.
The pieces of one episode (policy specs, resolution, metrics) are in :mod:`eval.harness`; the layout of the run
folder is in :mod:`eval.runs`.
"""

from __future__ import annotations

import contextlib
import os
import sys
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from . import runs
from .harness import DEFAULT_CHUNK, SAVE_TRACES, check_policy_specs, policy_label, seed_list
from .results import EpisodeResult, PolicyResult, Results
from .scenarios import Scenario, load_scenario

__all__ = ["evaluate", "evaluation_job", "EpisodeConfig"]


# -- evaluation: policies x seeds on one scenario, through the sweep engine ------------------------------
@dataclass(frozen=True)
class EpisodeConfig:
    """One episode of an evaluation as the engine runs it (see :class:`eval.sweep.engine.Job`).

    Attributes:
        spec: the policy: a spec string, or an object run in this process (anything :func:`resolve_policy`
            accepts).
        label: its name in the results; seed: the env seed; key: :func:`eval.runs.episode_key`.
        trace: keep the trace: ``"light"`` / ``"full"`` (also written as ``DIR/traces/<key>.npz``), ``"memory"``
            (returned only) or None; unsafe_pickle: see :func:`resolve_policy`.
    """

    spec: Any
    label: str
    seed: int
    key: str
    trace: str | None = None
    unsafe_pickle: bool = False

    @property
    def overrides(self) -> dict[str, Any]:
        return {}

    @property
    def columns(self) -> dict[str, Any]:
        return {"policy": self.label, "seed": self.seed}

    def policy_spec(self) -> Any:
        return self.spec


def evaluation_job(
    specs: Sequence[Any],
    labels: Sequence[str],
    scenario: Scenario,
    seeds: Sequence[int],
    traces: Callable[[int], str | None] = lambda s: None,
    *,
    unsafe_pickle: bool = False,
    chunk: int = DEFAULT_CHUNK,
) -> Any:
    """The engine job (:class:`eval.sweep.engine.Job`) of every policy x seed on ``scenario``; its digest is the
    scenario's, so a resumed evaluation may add policies or seeds (each episode is keyed by label, seed and
    scenario: :func:`eval.runs.episode_key`). ``traces(seed)`` is the trace kind of that seed's episodes."""
    from .sweep.engine import Job

    digest = scenario.digest()
    configs = [
        EpisodeConfig(spec, label, int(s), runs.episode_key(label, int(s), digest), traces(int(s)), unsafe_pickle)
        for spec, label in zip(specs, labels)
        for s in seeds
    ]
    return Job(
        name=f"compare-{scenario.name}",
        digest=digest,
        description={"scenario": scenario.name, "policies": list(labels), "seeds": list(seeds)},
        configs=configs,
        base=scenario,
        chunk=chunk,
        origin=f"scenario {scenario.name!r}",
        changed="a different scenario",
        local=any(not isinstance(c.spec, str) for c in configs),
    )


def _episode(cfg: EpisodeConfig, row: Mapping[str, Any], folder: Path | None) -> EpisodeResult:
    """An episode's result from its table row: the metrics are the table's; a trace saved in ``folder`` loads when
    used (:meth:`EpisodeResult.get_trace`), else the row's in-memory trace (``"_trace"``) is kept."""
    from .sweep.tasks import unflatten_metrics

    path = runs.trace_path(folder, cfg.key) if folder is not None else None
    saved = path is not None and path.is_file()
    return EpisodeResult(
        policy=cfg.label,
        seed=cfg.seed,
        metrics=unflatten_metrics(row),
        steps=int(row.get("steps") or 0),
        wall_s=float(row.get("wall_s", float("nan"))),
        trace=None if saved else row.get("_trace"),
        trace_path=str(path) if saved else None,
    )


def evaluate(
    policy: Any | Sequence[Any],
    scenario: Any = "paper",
    seeds: int | Iterable[int] = 1,
    *,
    jobs: int = 1,
    out: str | os.PathLike[str] | None = None,
    resume: bool = False,
    overrides: Sequence[str] | Mapping[str, Any] | None = None,
    progress: bool = False,
    on_policy_done: Callable[[PolicyResult], None] | None = None,
    keep_traces: bool = True,
    save_traces: str = "figures",
    unsafe_pickle: bool = False,
    check: bool = True,
    engine: str | None = None,
    chunk: int = DEFAULT_CHUNK,
) -> Results:
    """Evaluate one policy or a list of policies on a scenario over seeds.

    The episodes run through the sweep engine (:func:`eval.sweep.engine.run_job`): in lockstep batches (up to 256
    episodes side by side, :func:`eval.lockstep.run_batch`), in this process or on ``jobs`` processes, into one
    store: ``DIR/chunks/*.parquet`` (one row per episode, keyed by policy label, seed and scenario), the episode
    traces in ``DIR/traces/<key>.npz`` and the views ``results.parquet`` / ``results.csv`` / ``summary.csv``; the
    :class:`Results` (``results.json``, ``results.md``) are built from that table.

    Args:
        policy: a policy or a list of them (see :func:`resolve_policy`: names, ``name:key=value``, agent paths,
            objects with ``predict``, factories).
        scenario: a shipped name, a TOML/JSON path, a dict or a :class:`Scenario`.
        seeds: a number ``N`` (seeds ``0 .. N-1``) or an explicit list.
        jobs: CPUs: chunks of episodes on ``jobs`` processes (``1``: in this process); policies that are objects
            rather than spec strings always run in this process.
        out: folder to write the run into (see above); None: a temporary folder, removed afterwards.
        resume: run only the episodes without a row in ``out`` (which must hold an evaluation of the same
            scenario; policies and seeds may be added).
        overrides: dotted scenario overrides (``["env.duration=0.5"]``).
        progress: show a tqdm progress bar over episodes (standard error).
        on_policy_done: called with each :class:`PolicyResult` as soon as all its seeds are finished.
        keep_traces: keep every episode's per-step arrays (a trace saved in ``out`` loads lazily,
            :meth:`EpisodeResult.get_trace`; False: only the saved ones, which the figures read).
        save_traces: which per-step traces go to ``out``: ``"figures"`` (default) only those the figures draw
            (the first seed of every policy), light (:data:`eval.results.FIGURE_FIELDS`, float32); ``"all"``
            the full float64 trace of every episode; ``"none"`` none. Metrics never depend on it. On resume, a
            finished first-seed episode without its trace file runs again for the trace (its row is kept).
        unsafe_pickle: let ``ALGO:PATH`` specs unpickle their file with ``ALGO.load`` (runs code from the file).
        check: build every string spec once before the run (:func:`check_policy_specs` with the scenario);
            False when the caller already did.
        engine: force an engine of :data:`eval.sweep.engine.ENGINES` (default: in-process for ``jobs=1`` or
            object policies, else a process pool).
        chunk: episodes per lockstep batch, at most (a finished batch is written at once; Ctrl-C loses only the
            batches still running).

    Returns:
        :class:`Results`. Failed episodes are listed in ``PolicyResult.failed_seeds`` (their traceback in
        ``results.info["errors"]`` and in the table's ``error`` column).

    Raises:
        ValueError: bad scenario, seeds or ``save_traces``, a policy spec that does not build (every bad one
            listed, see :func:`check_policy_specs`), ``resume`` without ``out``, a folder holding another
            command's run or another scenario's evaluation.
        KeyboardInterrupt: after writing what was finished (partial ``results.json``); ``resume`` continues.
    """
    import tempfile

    from .sweep.engine import run_job

    scen = scenario if isinstance(scenario, Scenario) and not overrides else load_scenario(scenario, overrides)
    specs = list(policy) if isinstance(policy, (list, tuple)) else [policy]
    if not specs:
        raise ValueError("no policies to evaluate")
    labels = [policy_label(p) for p in specs]
    if len(set(labels)) != len(labels):
        raise ValueError(f"policy labels must be distinct, got {labels}")
    if save_traces not in SAVE_TRACES:
        raise ValueError(f"save_traces must be one of {', '.join(SAVE_TRACES)}, got {save_traces!r}")
    seeds_run = seed_list(seeds)
    check_policy_specs(specs, scen if check else None, unsafe_pickle=unsafe_pickle)
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ValueError(f"jobs must be an integer >= 1, got {jobs!r}")
    if resume and out is None:
        raise ValueError("resume needs an output folder (out=...)")
    fig_seed = min(seeds_run)  # the seed the figures draw (Results.plot: the first seed of every policy)

    def trace_kind(s: int) -> str | None:
        if out is not None and save_traces == "all":
            return "full"
        if out is not None and save_traces == "figures" and s == fig_seed:
            return "light"
        return "memory" if keep_traces else None

    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
        raise ValueError(f"chunk must be an integer >= 1 (episodes per lockstep batch), got {chunk!r}")
    job = evaluation_job(specs, labels, scen, seeds_run, trace_kind, unsafe_pickle=unsafe_pickle, chunk=chunk)
    by_key = {c.key: c for c in job.configs}
    seeds_of: dict[str, set[int]] = {lb: set() for lb in labels}
    done: dict[tuple[str, int], EpisodeResult] = {}
    failed: dict[tuple[str, int], str] = {}
    reported: set[str] = set()

    def policy_result(label: str) -> PolicyResult:
        eps = [done[(label, s)] for s in seeds_run if (label, s) in done]
        return PolicyResult(label, eps, [s for s in seeds_run if (label, s) in failed])

    def on_rows(rows: list[dict[str, Any]]) -> None:
        for row in rows:
            cfg = by_key.get(str(row.get("key")))
            if cfg is None:
                continue
            if row.get("error"):
                failed[(cfg.label, cfg.seed)] = str(row["error"])
            else:
                done[(cfg.label, cfg.seed)] = _episode(cfg, row, folder if out is not None else None)
            seeds_of[cfg.label].add(cfg.seed)
            if len(seeds_of[cfg.label]) == len(seeds_run) and cfg.label not in reported:
                reported.add(cfg.label)
                if on_policy_done is not None:
                    on_policy_done(policy_result(cfg.label))

    if engine is None:
        engine = "serial" if jobs == 1 or job.local else "process"
    tmp = tempfile.TemporaryDirectory(prefix="rfac-evaluate-") if out is None else None
    folder = Path(out) if out is not None else Path(tmp.name) / "run"  # type: ignore[union-attr]
    interrupted = False
    result = None
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="unsafe_pickle")  # said once, by the caller
            result = run_job(
                job,
                folder,
                jobs=jobs,
                resume=resume,
                engine=engine,
                progress=progress,
                command="compare",
                on_rows=on_rows,
            )
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        table = result.table if result is not None else _finished_rows(folder)
        missing_keys = set(by_key)
        for row in table.to_dict("records") if table is not None else []:
            cfg = by_key.get(str(row.get("key")))
            if cfg is None:
                continue
            missing_keys.discard(cfg.key)
            if row.get("error") and isinstance(row["error"], str):
                failed[(cfg.label, cfg.seed)] = row["error"]
                done.pop((cfg.label, cfg.seed), None)
            elif (cfg.label, cfg.seed) not in done:  # resumed from the folder (the episodes run now are in done)
                done[(cfg.label, cfg.seed)] = _episode(cfg, row, folder if out is not None else None)
        if result is not None:
            for key in missing_keys:  # a chunk that failed after its retries: its episodes have no row
                cfg = by_key[key]
                errors = [c["error"] for c in result.info.get("failed_chunks", [])]
                failed[(cfg.label, cfg.seed)] = errors[0] if errors else "no result (its chunk failed)"
        results = Results(
            scenario=scen.resolved(),
            policies=[policy_result(lb) for lb in labels],
            seeds=seeds_run,
            out_dir=str(folder) if out is not None else None,
            info={
                "scenario_digest": scen.digest(),
                "interrupted": interrupted,
                "errors": {f"{k[0]} seed {k[1]}": v for k, v in failed.items()},
            },
        )
        for label in labels:
            if label not in reported and on_policy_done is not None and result is not None:
                reported.add(label)
                on_policy_done(policy_result(label))
        ours = len(missing_keys) < len(by_key)  # rows of this evaluation (never write into another run's folder)
        if out is not None and ours and (interrupted or sys.exc_info()[0] is not None):
            with contextlib.suppress(Exception):  # save what was finished; never mask the original error
                files = runs.results_paths(folder)
                results.to_json(files["json"])
                results.to_markdown(files["markdown"])
        if tmp is not None:
            tmp.cleanup()
    return results


def _finished_rows(folder: Path) -> Any:
    """The rows of the chunk files finished in ``folder`` (after an interruption), or None."""
    from .sweep import table as _table

    try:
        frames, _ = _table.read_chunks(folder / _table.CHUNKS_DIR)
    except Exception:
        return None
    if not frames:
        return None
    import pandas as pd

    return pd.concat([df for _, df in frames], ignore_index=True)

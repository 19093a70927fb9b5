"""The sweep engine: run a :class:`~eval.sweep.spec.SweepSpec` in chunks on Ray, a process pool or in-process.

:func:`run_sweep` checks everything first (the spec and every configuration, ``jobs``, ``address``, ``engine``,
the output folder), then cuts the configurations not yet finished into chunks of at most ``spec.chunk``
episodes and runs each chunk as one task (:data:`eval.sweep.tasks.TASKS` of ``spec.kind``: one lockstep batch for
``"episodes"``). The parent process is the only writer: each finished chunk becomes ``DIR/chunks/<id>.parquet``
(atomically) as soon as it is back, so Ctrl-C, a crash or a failed chunk loses nothing already computed, and
``resume=True`` runs only the configurations whose key is in no chunk file (a finished key is never recomputed;
an episode that failed is kept with its ``error``: episodes are deterministic, it would fail again).

Chunking: the configurations are sorted stably by (control step ``env.dt``, ``env.duration``) so that a lockstep
batch holds episodes of the same length, then cut into chunks of at most ``spec.chunk``
episodes and at most ``ceil(n / workers)``, so that every worker gets work even in a small sweep. The episodes of a
length that fill at most one chunk per worker (a small sweep; ``compare --jobs N`` of the default policies) are dealt out in
turn, so that each chunk holds a like mix of laws; longer runs are cut in config order.

Engines:

* ``"ray"`` (the default when Ray is installed: ``pip install -e ".[sweep]"``): without ``address`` an embedded
  local Ray with ``jobs`` CPUs (default: all) is started (its workers warmed: started and the task's modules
  imported, once per worker) and shut down; with ``address`` (``HOST:PORT``,
  ``ray://HOST:PORT`` or ``auto``) the sweep runs on that existing cluster, and ``jobs`` (default: its CPUs) bounds
  the tasks in flight. Tasks are ``ray.remote(max_retries=3)``: a worker or node that dies is retried elsewhere;
  a chunk that still fails is reported and its configurations are left for ``resume``. Every node must have the
  same rfac-gym installed (each task checks the base scenario's digest).
* ``"process"``: a ``concurrent.futures.ProcessPoolExecutor`` of ``jobs`` processes running the same task on the
  same chunks (the fallback without Ray).
* ``"serial"``: in this process, one chunk after the other.

The folder (see also :mod:`eval.sweep.table`)::

    DIR/sweep.json                 the spec (to_dict), its digest, engine, jobs, address, versions, wall time,
                                   counts and status ("running", "complete", "incomplete", "interrupted")
    DIR/chunks/<id>.parquet        finished chunks
    DIR/results.parquet, results.csv, summary.csv, summary.md, figures/<n>-<kind>.png
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import datetime as _dt
import hashlib
import importlib.util
import json
import logging
import math
import os
import platform
import re
import signal
import sys
import time
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from eval.harness import DEFAULT_CHUNK
from eval.runs import trace_path
from rfac_gym.io import atomic_write_bytes, atomic_write_text, read_json_file, to_jsonable

from . import table as _table
from .tasks import RESERVED_COLUMNS, TASKS, metric_columns, scenario_payload

__all__ = [
    "ENGINES",
    "SWEEP_FILE",
    "EXTRA_HINT",
    "SweepResult",
    "Chunk",
    "run_sweep",
    "run_job",
    "Job",
    "load_sweep_result",
    "make_chunks",
    "check_address",
]

#: Values of ``engine``.
ENGINES: tuple[str, ...] = ("ray", "process", "serial")
#: The sweep folder's description; its presence marks a folder holding a sweep.
SWEEP_FILE = "sweep.json"
#: How to install what the engine needs.
EXTRA_HINT = 'pip install -e ".[sweep]"'
#: Attempts of a Ray task after its worker or node died.
MAX_RETRIES = 3

_ADDRESS = re.compile(r"^(auto|(ray://)?[A-Za-z0-9]([A-Za-z0-9._-]*[A-Za-z0-9])?:\d{1,5}|ray://[A-Za-z0-9._-]+)$")


def _say(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _ray_installed() -> bool:
    try:
        return importlib.util.find_spec("ray") is not None
    except (ImportError, ValueError):
        return False


def check_address(address: Any) -> str:
    """A Ray cluster address: ``HOST:PORT``, ``ray://HOST[:PORT]`` or ``auto``.

    Raises:
        ValueError: naming the value and the accepted forms.
    """
    if not isinstance(address, str) or not _ADDRESS.match(address.strip()):
        raise ValueError(
            f"--address {address!r} is not a Ray cluster address; give HOST:PORT (the head's GCS address, e.g. "
            "10.0.0.5:6379), ray://HOST:PORT (Ray Client) or auto (the cluster this machine is part of)"
        )
    port = address.rsplit(":", 1)[-1]
    if port.isdigit() and not 1 <= int(port) <= 65535:
        raise ValueError(f"--address {address!r}: port {port} is not in 1 .. 65535")
    return address.strip()


def _check_jobs(jobs: Any) -> int | None:
    if jobs is None:
        return None
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ValueError(f"--jobs must be an integer >= 1 (CPUs / parallel chunks), got {jobs!r}")
    return int(jobs)


#: Work below which a sweep without ``--engine`` or ``--address`` runs in this process rather than starting Ray
#: (whose start costs 10-20 s on a small machine): the estimated serial time of its episodes [s], at
#: :data:`LOCKSTEP_S_PER_ARM_STEP` per control step of one arm.
SMALL_WORK_S = 15.0
#: A conservative lockstep cost of one arm's control step [s] (``python -m eval.sweep.bench --parts lockstep``
#: measures 21-37 us; the estimate only chooses the engine).
LOCKSTEP_S_PER_ARM_STEP = 40e-6


def estimated_work_s(configs: Sequence[Any], base: Any) -> float:
    """The estimated serial time [s] of running ``configs`` in lockstep (their control steps x
    :data:`LOCKSTEP_S_PER_ARM_STEP`); inf if a length is unknown."""
    from eval.scenarios import env_keywords

    defaults, base_env = env_keywords(), dict(base.env)
    steps = 0.0
    for c in configs:
        dt, duration = _length(c, base_env, defaults)
        steps += duration / dt if dt > 0 else math.inf
    return steps * LOCKSTEP_S_PER_ARM_STEP


def choose_engine(engine: str | None, address: str | None, jobs: int | None, work_s: float | None = None) -> str:
    """The engine to use; an error for a combination that cannot work (before anything runs).

    Without ``engine`` and ``address``: Ray when installed, except for work estimated below :data:`SMALL_WORK_S`
    (``work_s``, :func:`estimated_work_s`), which runs in this process ("serial": Ray's start would cost more
    than the episodes); ``engine`` always forces one."""
    if engine is not None and engine not in ENGINES:
        raise ValueError(f"--engine {engine!r} is not an engine; valid engines: {', '.join(ENGINES)}")
    have_ray = _ray_installed()
    if address is not None:
        if engine not in (None, "ray"):
            raise ValueError(f"--address runs on a Ray cluster; it cannot be used with --engine {engine}")
        if not have_ray:
            raise ValueError(f"--address {address!r} needs Ray, which is not installed: {EXTRA_HINT} (the sweep extra)")
        return "ray"
    if engine == "ray" and not have_ray:
        raise ValueError(f"--engine ray needs Ray, which is not installed: {EXTRA_HINT} (the sweep extra)")
    if engine is not None:
        return engine
    if have_ray and "ray" in sys.modules and sys.modules["ray"].is_initialized():
        return "ray"  # already running (started by the caller): no start-up to save
    if work_s is not None and work_s < SMALL_WORK_S:
        return "serial"
    if have_ray:
        return "ray"
    if jobs == 1:
        return "serial"
    _say(f"rfac-bench sweep: Ray is not installed; running the chunks on local processes ({EXTRA_HINT} for Ray)")
    return "process"


def _check_table_packages() -> None:
    missing = [m for m in ("pandas", "pyarrow") if importlib.util.find_spec(m) is None]
    if missing:
        raise ValueError(
            f"sweeps write their table with pandas and pyarrow ({', '.join(missing)} missing): {EXTRA_HINT}"
        )


# -- chunks --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Chunk:
    """One task: ``id`` (its file name stem: 16 hex digits of the SHA-256 of its keys) and the payload."""

    id: str
    keys: tuple[str, ...]
    payload: Mapping[str, Any]


def _config_dict(cfg: Any) -> dict[str, Any]:
    """A SweepConfig as the plain data a task receives (see :mod:`eval.sweep.tasks`)."""
    out = {
        "key": str(cfg.key),
        "policy_spec": cfg.policy_spec(),
        "overrides": to_jsonable(dict(cfg.overrides)),
        "seed": int(cfg.seed),
        "columns": dict(cfg.columns),
    }
    for name in ("label", "trace", "unsafe_pickle"):  # optional: the policy's label in the results, the trace to
        value = getattr(cfg, name, None)  # keep, let an ALGO:PATH agent be unpickled
        if value:
            out[name] = value
    return out


def _length(cfg: Any, base_env: Mapping[str, Any], defaults: Mapping[str, Any]) -> tuple[float, float]:
    """(control step, duration) of a configuration, from its overrides (no scenario is built)."""
    out = []
    for name in ("dt", "duration"):
        value = cfg.overrides.get(f"env.{name}", base_env.get(name, defaults.get(name)))
        try:
            out.append(float(value))
        except (TypeError, ValueError):
            out.append(math.inf)
    return out[0], out[1]


def make_chunks(configs: Sequence[Any], base: Any, size: int, workers: int = 1) -> list[Chunk]:
    """Cut ``configs`` into chunks (see the module docstring): sorted stably by (dt, duration), at most ``size``
    and ``ceil(len(configs) / workers)`` episodes each, never mixing lengths."""
    if not configs:
        return []
    from eval.scenarios import env_keywords

    defaults = env_keywords()
    base_env = dict(base.env)
    lengths = [_length(c, base_env, defaults) for c in configs]
    order = sorted(range(len(configs)), key=lambda i: lengths[i])
    size = max(1, min(int(size), math.ceil(len(configs) / max(1, workers))))
    scen = scenario_payload(base)
    digest = base.digest()
    chunks: list[Chunk] = []

    same: list[list[int]] = []  # runs of one (dt, duration), in config order
    for i in order:
        if same and lengths[same[-1][-1]] == lengths[i]:
            same[-1].append(i)
        else:
            same.append([i])
    for members in same:
        k = math.ceil(len(members) / size)
        # a run cut into at most `workers` chunks runs at once: its episodes are dealt out in turn (i, i + k, ...),
        # so that the chunks get a like mix of laws (a chunk lasts as long as its slowest laws' predicts); a longer
        # run is cut in config order (chunks of one law batch best, and the workers balance over many chunks)
        dealt = 1 < k <= max(1, workers)
        for part in (
            [members[j::k] for j in range(k)]
            if dealt
            else [members[j : j + size] for j in range(0, len(members), size)]
        ):
            cfgs = [_config_dict(configs[i]) for i in part]
            keys = tuple(c["key"] for c in cfgs)
            cid = hashlib.sha256("\n".join(keys).encode()).hexdigest()[:16]
            chunks.append(Chunk(cid, keys, {"scenario": scen, "scenario_digest": digest, "configs": cfgs}))
    return chunks


# -- the result ----------------------------------------------------------------------------------------
@dataclass
class SweepResult:
    """A sweep's table and what ``sweep.json`` says about it.

    Attributes:
        path: the sweep folder.
        table: one row per finished episode (pandas DataFrame; see :mod:`eval.sweep.table`).
        info: the content of ``sweep.json``.
        config_columns: the configuration columns of the table, in order.
        missing: keys of configurations without a row (their chunk failed, or the sweep was interrupted).
    """

    path: Path
    table: Any
    info: dict[str, Any] = field(default_factory=dict)
    config_columns: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)

    @property
    def failed(self) -> Any:
        """The rows of failed episodes (``error`` set)."""
        return self.table[self.table["error"].notna()]

    @property
    def complete(self) -> bool:
        """Every configuration has a row (failed episodes included)."""
        return not self.missing

    @property
    def exit_code(self) -> int:
        """0, or 1 if an episode failed or a configuration has no row (``rfac-bench sweep``'s exit code)."""
        return 1 if self.missing or len(self.failed) else 0

    def summary(self) -> Any:
        """Per configuration without the seed: n, failed, mean and 95 % interval of the main metrics."""
        return _table.summary_table(self.table, self.config_columns)

    def plot(self, folder: str | os.PathLike[str] | None = None) -> list[Path]:
        """Draw the spec's figures (default ``DIR/figures``); returns the files written."""
        figures = list((self.info.get("spec") or {}).get("figures") or [])
        paths, problems = _table.draw_figures(self.table, figures, folder or self.path / _table.FIGURES_DIR)
        for p in problems:
            _say(f"rfac-bench sweep: {p}")
        return paths


def load_sweep_result(folder: str | os.PathLike[str]) -> SweepResult:
    """A sweep folder's result: ``results.parquet`` if the sweep finished, else the rows of its chunk files.

    Raises:
        ValueError: the folder holds no sweep (no ``sweep.json``).
    """
    folder = Path(folder)
    info = read_json_file(folder / SWEEP_FILE, "sweep file")
    if not isinstance(info, dict):
        raise ValueError(f"sweep file {str(folder / SWEEP_FILE)!r} does not hold an object")
    columns = list(info.get("columns") or {})
    types = dict(info.get("columns") or {})
    keys = list(info.get("keys") or [])
    results = folder / _table.RESULT_FILES["parquet"]
    import pandas as pd

    if info.get("status") in ("complete", "incomplete") and results.is_file():
        table = pd.read_parquet(results)
    else:
        frames, _ = _table.read_chunks(folder / _table.CHUNKS_DIR)
        if not keys:
            keys = list(dict.fromkeys(k for _, df in frames for k in df["key"]))
        table = _table.assemble(frames, keys, columns, types)
    have = set(table["key"])
    return SweepResult(folder, table, info, columns, [k for k in keys if k not in have])


# -- running -------------------------------------------------------------------------------------------
def _versions(engine: str) -> dict[str, str]:
    from importlib import metadata

    out = {"python": platform.python_version(), "platform": platform.platform()}
    names = ["rfac-gym", "numpy", "pandas", "pyarrow"] + (["ray"] if engine == "ray" else [])
    for name in names:
        with contextlib.suppress(metadata.PackageNotFoundError):
            out[name] = metadata.version(name)
    return out


class _TokenNotice(logging.Filter):
    """Drops Ray's notice that it enabled token authentication for a new local cluster (its default since 2.59,
    which the embedded engine keeps: the protection stays, the line printed at every start goes)."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.getMessage()).startswith("Token authentication is enabled for this Ray cluster")


def local_ray_auth() -> None:
    """Before an embedded (local) ``ray.init()``: keep Ray's default token authentication without its notice. With
    ``--address`` nothing changes (the cluster's own mode and messages apply)."""
    lg = logging.getLogger("ray._private.authentication.authentication_token_setup")
    if not any(isinstance(f, _TokenNotice) for f in lg.filters):
        lg.addFilter(_TokenNotice())


def start_embedded_ray(jobs: int | None) -> None:
    """Start Ray embedded in this process with ``jobs`` CPUs (default: every core): always a new local instance,
    never another Ray that happens to run on this machine, without the dashboard and the workers' logs."""
    import ray

    local_ray_auth()
    ray.init(
        address="local",
        num_cpus=jobs or os.cpu_count() or 1,
        include_dashboard=False,
        logging_level=logging.WARNING,
        log_to_driver=False,
    )


@contextlib.contextmanager
def ray_session(engine: str | None, jobs: int | None, address: str | None = None) -> Iterator[None]:
    """One embedded Ray for several sweeps in a row (``tune``, ``robustness``: one start-up for all of them), when
    Ray is the engine (``engine`` None or ``"ray"``), no ``address`` is given, Ray is installed and none is running;
    it is shut down at the end. Otherwise nothing (each sweep starts what it needs)."""
    started = False
    if engine in (None, "ray") and address is None and _ray_installed():
        import ray

        if not ray.is_initialized():
            start_embedded_ray(jobs)
            started = True
    try:
        yield
    finally:
        if started:
            import ray

            with contextlib.suppress(Exception):
                ray.shutdown()


def _warm_worker() -> int:
    """Import what a chunk's task needs (a Ray worker starts empty); returns the worker's process id."""
    import eval.lockstep
    import eval.sweep.tasks  # noqa: F401

    return os.getpid()


def _with_registry(
    task: Callable[[Mapping[str, Any]], list[dict[str, Any]]],
    registrations: Mapping[str, str],
    payload: Mapping[str, Any],
) -> list[dict[str, Any]]:
    """Run ``task(payload)`` in a worker after registering the driver's run-time laws there
    (:func:`policies.registry.restore`: each imported from its module, so a ``policies.register``-ed class reaches a
    Ray worker; built-ins, plugins and ``module:Class`` names resolve there on their own)."""
    if registrations:
        from policies.registry import restore

        restore(registrations)
    return task(payload)


def _worker_init() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C
    os.environ.setdefault("MPLBACKEND", "Agg")


class Runner:
    """Runs chunks on one engine; ``on_rows(chunk, rows)`` and ``on_fail(chunk, text)`` are called in this process
    as chunks finish."""

    def __init__(self, engine: str, jobs: int | None, address: str | None) -> None:
        self.engine, self.jobs, self.address = engine, jobs, address
        self.workers = 1
        self._ray: Any = None
        self._started_ray = False

    def start(self) -> None:
        if self.engine == "process":
            self.workers = self.jobs or os.cpu_count() or 1
        elif self.engine == "ray":
            import ray

            self._ray = ray
            if not ray.is_initialized():
                if self.address is not None:
                    try:
                        ray.init(address=self.address, logging_level=logging.WARNING, log_to_driver=False)
                    except Exception as exc:
                        raise ValueError(
                            f"--address {self.address!r}: cannot connect to a Ray cluster there: "
                            f"{type(exc).__name__}: {exc}"
                        ) from None
                else:
                    start_embedded_ray(self.jobs)  # (several sweeps in a row share one start: ray_session)
                self._started_ray = True
            cpus = int(ray.cluster_resources().get("CPU", 1)) or 1
            self.workers = self.jobs if self.jobs is not None and self.address is not None else cpus
            # warm the workers: start them and import the task's modules now (part of the engine's start-up), as a
            # forked process pool inherits them from this process
            warm = ray.remote(_warm_worker)
            ray.get([warm.remote() for _ in range(self.workers)])

    def stop(self) -> None:
        if self._started_ray and self._ray is not None:
            with contextlib.suppress(Exception):
                self._ray.shutdown()
        self._started_ray = False

    def run(
        self,
        task: Callable[[Mapping[str, Any]], list[dict[str, Any]]],
        chunks: Sequence[Chunk],
        on_rows: Callable[[Chunk, list[dict[str, Any]]], None],
        on_fail: Callable[[Chunk, str], None],
    ) -> None:
        from policies.registry import snapshot

        registrations = snapshot()
        if registrations and self.engine != "serial":
            main = [f"{n} ({t})" for n, t in registrations.items() if t.startswith("__main__:")]
            if main and self.engine == "ray":
                raise ValueError(
                    f"registered controller(s) {', '.join(main)} are defined in __main__, which Ray workers cannot "
                    "import: define the class in a module (or an installed plugin), or use engine='serial' / 'process'"
                )
            if main:  # a forked process pool inherits them
                registrations = {}
        if self.engine == "serial":
            for ch in chunks:
                try:
                    rows = task(ch.payload)
                except KeyboardInterrupt:
                    raise
                except Exception as exc:
                    on_fail(ch, f"{type(exc).__name__}: {exc}")
                    continue
                on_rows(ch, rows)
        elif self.engine == "process":
            self._run_process(task, registrations, chunks, on_rows, on_fail)
        else:
            self._run_ray(task, registrations, chunks, on_rows, on_fail)

    def _run_process(
        self, task: Any, registrations: Mapping[str, str], chunks: Sequence[Chunk], on_rows: Any, on_fail: Any
    ) -> None:
        pool = cf.ProcessPoolExecutor(max_workers=max(1, min(self.workers, len(chunks))), initializer=_worker_init)
        try:
            futures = {pool.submit(_with_registry, task, registrations, ch.payload): ch for ch in chunks}
            for fut in cf.as_completed(futures):
                ch = futures[fut]
                try:
                    rows = fut.result()
                except Exception as exc:  # a crashed worker (BrokenProcessPool) fails every chunk still running
                    on_fail(ch, f"{type(exc).__name__}: {exc}")
                    continue
                on_rows(ch, rows)
            pool.shutdown(wait=True)
        except BaseException:
            procs = list((getattr(pool, "_processes", None) or {}).values())
            for p in procs:  # stop the running chunks now (finished ones are already written)
                with contextlib.suppress(Exception):
                    p.terminate()
            pool.shutdown(wait=False, cancel_futures=True)
            for p in procs:
                with contextlib.suppress(Exception):
                    p.join(timeout=5)
            raise

    def _run_ray(
        self, task: Any, registrations: Mapping[str, str], chunks: Sequence[Chunk], on_rows: Any, on_fail: Any
    ) -> None:
        ray = self._ray
        remote = ray.remote(max_retries=MAX_RETRIES)(_with_registry)
        limit = self.jobs if self.address is not None and self.jobs is not None else 2 * self.workers
        queue = deque(chunks)
        pending: dict[Any, Chunk] = {}
        try:
            while queue or pending:
                while queue and len(pending) < limit:
                    ch = queue.popleft()
                    pending[remote.remote(task, registrations, ch.payload)] = ch
                ready, _ = ray.wait(list(pending), num_returns=1)
                for ref in ready:
                    ch = pending.pop(ref)
                    try:
                        rows = ray.get(ref)
                    except Exception as exc:  # the task raised, or its worker died MAX_RETRIES + 1 times
                        on_fail(ch, f"{type(exc).__name__}: {str(exc).strip().splitlines()[-1] if str(exc) else ''}")
                        continue
                    on_rows(ch, rows)
        except BaseException:
            for ref in pending:  # stop submitting; cancel what is in flight
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=True)
            raise


def _load_spec(spec: Any) -> Any:
    from .spec import SweepSpec, load_sweep

    return spec if isinstance(spec, SweepSpec) else load_sweep(spec)


class _EngineStartError(ValueError):
    """The engine could not start (e.g. an unreachable Ray cluster) before any episode ran."""


def _check_folder(
    out: Any, resume: bool, digest: str | None = None, command: str = "sweep", write: bool = True
) -> Path:
    """Claim ``out`` for a ``command`` run (:func:`eval.runs.claim_output_dir`: another command's folder is refused)."""
    from eval.runs import claim_output_dir

    return claim_output_dir(out, command, resume=resume, digest=digest, argv=sys.argv, write=write)


def _check_same_job(folder: Path, job: Job) -> None:
    path = folder / SWEEP_FILE
    if not path.is_file():
        return
    try:
        old = read_json_file(path, "sweep file")
    except ValueError as exc:
        raise ValueError(f"cannot resume the run in {str(folder)!r}: {exc}") from None
    old = old if isinstance(old, dict) else {}
    if old.get("digest") != job.digest:
        raise ValueError(
            f"output folder {str(folder)!r} holds {old.get('name')!r} (digest {old.get('digest')}), not "
            f"{job.origin} ({job.name!r}, digest {job.digest}): {job.changed} cannot resume it; use "
            f"another --out, or the configuration of that run (its {SWEEP_FILE} holds it)"
        )


@dataclass(frozen=True)
class Job:
    """What the engine runs into one folder: a list of episode configurations on a base scenario.

    ``rfac-bench sweep`` builds one from a sweep spec (:func:`run_sweep`), ``compare`` and
    :func:`eval.evaluation.evaluate` from policies x seeds on one scenario (:func:`eval.evaluation.evaluation_job`),
    ``compare --suite`` from policies x suite members. Every one of them runs through :func:`run_job`: one runner
    (lockstep chunks on Ray, a process pool or in-process), one store (``DIR/chunks/*.parquet`` keyed by
    configuration, ``DIR/traces/<key>.npz``), one resume model.

    Attributes:
        name: the run's name (``sweep.json`` and messages).
        digest: what a resumed run must match (a sweep: its spec; an evaluation: its scenario, so that a resumed
            evaluation may add policies or seeds).
        description: plain data recorded as ``sweep.json``'s ``"spec"``.
        configs: objects with ``key``, ``policy_spec()``, ``overrides``, ``seed``, ``columns`` and optionally
            ``trace`` (None, ``"light"`` or ``"full"``: keep that episode's trace as ``DIR/traces/<key>.npz``).
        base: the base scenario (:class:`~eval.scenarios.Scenario`).
        chunk: episodes per lockstep batch (at most).
        figures: the sweep spec's figures (plain data, :func:`eval.sweep.table.draw_figures`).
        kind: the task of :data:`eval.sweep.tasks.TASKS` that runs a chunk.
        origin: where the configuration comes from (messages).
        local: the configurations carry in-process objects (a policy object): only the serial engine runs them.
        changed: what differs when the digest does not match (messages).
    """

    name: str
    digest: str
    description: Mapping[str, Any]
    configs: Sequence[Any]
    base: Any
    chunk: int = DEFAULT_CHUNK
    figures: Sequence[Any] = ()
    kind: str = "episodes"
    origin: str = "the command line"
    local: bool = False
    changed: str = "a changed spec"


def run_sweep(
    spec: Any,
    out: str | os.PathLike[str],
    *,
    jobs: int | None = None,
    address: str | None = None,
    resume: bool = False,
    engine: str | None = None,
    progress: bool = True,
    command: str = "sweep",
) -> SweepResult:
    """Run a sweep into the folder ``out`` (see the module docstring) and return its result.

    Args:
        spec: a :class:`~eval.sweep.spec.SweepSpec`, a TOML/JSON path or a dict (:func:`~eval.sweep.spec.load_sweep`).
        out: the sweep folder; one that already holds a sweep is refused unless ``resume``.
        jobs: CPUs of the embedded Ray / processes of the pool (default: all); with ``address``, the most tasks
            in flight (default: the cluster's CPUs).
        address: an existing Ray cluster (``HOST:PORT``, ``ray://HOST:PORT``, ``auto``).
        resume: continue the sweep in ``out`` (the same spec: its digest must match); finished keys are kept.
        engine: ``"ray"``, ``"process"`` or ``"serial"`` (default: Ray if installed, else processes; in-process
            for ``jobs=1`` without Ray).
        progress: a tqdm progress bar over episodes on standard error.
        command: the command whose folder this is (``run.json``'s kind: ``"sweep"``, ``"compare"`` for
            ``compare --suite``).

    Returns:
        :class:`SweepResult` (``.exit_code`` is 1 if an episode failed or a chunk failed after its retries).

    Raises:
        ValueError: a bad spec, ``jobs``, ``address``, ``engine`` or output folder (before anything runs), or a
            Ray cluster that cannot be reached.
        KeyboardInterrupt: after keeping every finished chunk (``sweep.json`` says "interrupted"; resume it).
    """
    jobs, address = _check_resources(jobs, address, engine)
    spec = _load_spec(spec)
    job = Job(
        name=spec.name,
        digest=spec.digest(),
        description=spec.to_dict(),
        configs=list(spec.configs()),
        base=spec.base_scenario(),
        chunk=spec.chunk,
        figures=list(spec.figures),
        kind=spec.kind,
        origin=str(spec.origin),
    )
    return run_job(
        job, out, jobs=jobs, address=address, resume=resume, engine=engine, progress=progress, command=command
    )


def _check_resources(jobs: Any, address: Any, engine: str | None) -> tuple[int | None, str | None]:
    jobs = _check_jobs(jobs)
    if address is not None:
        address = check_address(address)
    elif jobs is not None and jobs > (os.cpu_count() or 1):
        raise ValueError(
            f"--jobs {jobs} is more than this machine's {os.cpu_count() or 1} CPUs; without --address (a Ray "
            f"cluster) give at most --jobs {os.cpu_count() or 1}"
        )
    if engine is not None or address is not None:
        choose_engine(engine, address, jobs)  # a bad combination fails before anything is expanded
    _check_table_packages()
    return jobs, address


def run_job(
    job: Job,
    out: str | os.PathLike[str],
    *,
    jobs: int | None = None,
    address: str | None = None,
    resume: bool = False,
    engine: str | None = None,
    progress: bool = True,
    command: str = "sweep",
    on_rows: Callable[[list[dict[str, Any]]], None] | None = None,
    claim: bool = True,
) -> SweepResult:
    """Run ``job`` into the folder ``out``: the one runner and store of every command that runs episodes.

    Args:
        job: the configurations (:class:`Job`).
        out, jobs, address, resume, engine, progress, command: as for :func:`run_sweep`.
        on_rows: called in this process with each finished chunk's rows (after they are written; each row's
            ``"_trace"`` is the episode's :class:`~eval.results.Trace` when its config asked for one).
        claim: claim ``out`` for ``command`` (False: the caller already claimed and locked it).

    Raises:
        ValueError, KeyboardInterrupt: as :func:`run_sweep`.
    """
    t_start = time.perf_counter()
    jobs, address = _check_resources(jobs, address, engine)
    if job.local:
        if engine not in (None, "serial") or address is not None:
            raise ValueError(
                f"{job.name}: policies given as objects run in this process only (engine 'serial'), not on "
                f"{engine or 'Ray'}; give them as spec strings to run elsewhere"
            )
        engine = "serial"
    if engine is not None or address is not None:
        engine = choose_engine(engine, address, jobs)
    if job.kind not in TASKS:
        raise ValueError(f"sweep kind {job.kind!r} has no task; valid kinds: {', '.join(TASKS)}")
    task = TASKS[job.kind]
    configs = list(job.configs)
    keys = [c.key for c in configs]
    if len(set(keys)) != len(keys):
        twice = sorted({k for k in keys if keys.count(k) > 1})
        raise ValueError(f"{job.name!r}: {len(twice)} configuration(s) appear twice (keys {twice[:5]})")
    types = _table.column_types(c.columns for c in configs)
    clash = [c for c in types if c in RESERVED_COLUMNS or c in set(metric_columns())]
    if clash:
        raise ValueError(f"{job.name!r}: configuration column(s) {clash} clash with the table's own columns")
    if engine is None:
        engine = choose_engine(None, None, jobs, estimated_work_s(configs, job.base))

    from eval.runs import LOCK_FILE, RUN_FILE, folder_kind, lock_output_dir

    if not claim:
        return _run_in(Path(out), job, configs, types, task, engine, jobs, address, progress, t_start, on_rows)
    existed = Path(out).is_dir()
    fresh = not existed or folder_kind(out) == (None, None)
    try:
        kind = folder_kind(out)[0] if existed else None
    except (OSError, ValueError):  # an unreadable run.json: the claim below names it
        kind = None
    if resume and kind in (None, command):  # (another command's folder: the claim below names both commands)
        _check_same_job(Path(out), job)  # before the folder is claimed: a refused resume changes nothing
    folder = _check_folder(out, resume, job.digest, command, write=False)
    try:
        with lock_output_dir(folder):  # a second writer is refused before this one records anything
            folder = _check_folder(folder, resume, job.digest, command)  # again under the lock, and recorded
            return _run_in(folder, job, configs, types, task, engine, jobs, address, progress, t_start, on_rows)
    except _EngineStartError as exc:
        if fresh:  # nothing ran: leave the folder as it was, so the corrected command needs no --resume
            for name in (SWEEP_FILE, RUN_FILE, LOCK_FILE):
                with contextlib.suppress(OSError):
                    (folder / name).unlink()
            with contextlib.suppress(OSError):
                (folder / _table.CHUNKS_DIR).rmdir()
            if not existed:
                with contextlib.suppress(OSError):
                    folder.rmdir()
        raise ValueError(str(exc)) from None


def _run_in(
    folder: Path,
    job: Job,
    configs: list[Any],
    types: dict[str, str],
    task: Callable[[Mapping[str, Any]], list[dict[str, Any]]],
    engine: str,
    jobs: int | None,
    address: str | None,
    progress: bool,
    t_start: float,
    on_rows_cb: Callable[[list[dict[str, Any]]], None] | None = None,
) -> SweepResult:
    chunk_dir = folder / _table.CHUNKS_DIR
    keys = [c.key for c in configs]
    wanted = set(keys)
    required = [*types, *metric_columns(), "key", "error"]
    frames, unreadable = _table.read_chunks(chunk_dir, required)
    for path, problem in unreadable:
        _say(f"rfac-bench: ignoring unreadable chunk file {path} ({problem}); its episodes run again")
    done = {k for _, df in frames for k in df["key"] if k in wanted}
    # a finished episode whose wanted trace file is missing runs again for its trace only (its row stays)
    retrace = {
        c.key
        for c in configs
        if c.key in done and getattr(c, "trace", None) in ("light", "full") and not trace_path(folder, c.key).is_file()
    }
    todo = [c for c in configs if c.key not in done or c.key in retrace]
    info: dict[str, Any] = {
        "name": job.name,
        "digest": job.digest,
        "spec": to_jsonable(dict(job.description)),
        "engine": engine,
        "jobs": jobs,
        "address": address,
        "versions": _versions(engine),
        "argv": list(sys.argv),
        "started": _dt.datetime.now().isoformat(timespec="seconds"),
        "columns": types,
        "keys": keys,
        "counts": {"configs": len(configs), "resumed": len(done), "to_run": len(todo)},
        "status": "running",
    }

    def write_info() -> None:
        atomic_write_text(folder / SWEEP_FILE, json.dumps(to_jsonable(info), indent=1) + "\n")

    write_info()
    runner = Runner(engine, jobs, address)
    computed = failed_eps = 0
    failed_chunks: list[dict[str, Any]] = []
    trace_kind = {c.key: getattr(c, "trace", None) for c in todo}
    bar = None
    t_run = time.perf_counter()
    try:
        if todo:
            try:
                runner.start()
            except ValueError as exc:
                raise _EngineStartError(str(exc)) from None
            info["wall_s_engine_start"] = time.perf_counter() - t_run  # Ray start-up or nothing (pools start lazily)
            info["workers"] = runner.workers
            chunks = make_chunks(todo, job.base, job.chunk, runner.workers)
            info["counts"]["chunks"] = len(chunks)
            from tqdm.auto import tqdm

            bar = pbar = tqdm(
                total=len(configs),
                initial=len(done) - len(retrace),
                unit="episode",
                desc=job.name,
                file=sys.stderr,
                dynamic_ncols=True,
                disable=not progress,
            )

            def on_rows(ch: Chunk, rows: list[dict[str, Any]]) -> None:
                nonlocal computed, failed_eps
                got = [str(r.get("key")) for r in rows]
                if sorted(got) != sorted(ch.keys):  # every key of the chunk exactly once
                    on_fail(ch, f"the task returned rows for keys {sorted(got)[:3]}..., not the chunk's")
                    return
                for r in rows:  # the artifacts first: a row in a chunk file means its trace is there too
                    trace = r.get("_trace")
                    kind = trace_kind.get(str(r["key"]))
                    if trace is not None and kind in ("light", "full"):
                        atomic_write_bytes(trace_path(folder, str(r["key"])), trace.to_npz_bytes(light=kind == "light"))
                new = [r for r in rows if r["key"] not in retrace]
                if new:
                    _table.write_chunk(chunk_dir / f"{ch.id}.parquet", [_plain_row(r) for r in new], types)
                computed += len(new)
                for r in new:
                    if r.get("error"):
                        failed_eps += 1
                        last = str(r["error"]).strip().splitlines()[-1:] or [""]
                        pbar.write(f"episode {r['key']} ({_describe(r, types)}) FAILED: {last[0]}", file=sys.stderr)
                pbar.update(len(new))
                if on_rows_cb is not None:
                    on_rows_cb(rows)

            def on_fail(ch: Chunk, text: str) -> None:
                failed_chunks.append({"chunk": ch.id, "episodes": len(ch.keys), "error": text})
                pbar.write(
                    f"chunk {ch.id} ({len(ch.keys)} episodes) FAILED: {text}; its episodes are left for --resume",
                    file=sys.stderr,
                )

            runner.run(task, chunks, on_rows, on_fail)
    except KeyboardInterrupt:
        info.update(status="interrupted", wall_s=time.perf_counter() - t_start)
        info["counts"].update(computed=computed, failed_episodes=failed_eps, failed_chunks=len(failed_chunks))
        with contextlib.suppress(Exception):
            write_info()
        raise
    finally:
        if bar is not None:
            bar.close()
        runner.stop()
    wall_run = time.perf_counter() - t_run

    frames, _ = _table.read_chunks(chunk_dir)
    columns = list(types)
    result_table = _table.assemble(frames, keys, columns, types)
    have = set(result_table["key"])
    missing = [k for k in keys if k not in have]
    paths = _table.write_results(folder, result_table, columns, types, title=job.name)
    figure_paths, problems = _table.draw_figures(result_table, list(job.figures), folder / _table.FIGURES_DIR)
    for p in problems:
        _say(f"rfac-bench: {p}")
    info.update(
        status="complete" if not missing else "incomplete",
        finished=_dt.datetime.now().isoformat(timespec="seconds"),
        wall_s=time.perf_counter() - t_start,
        wall_s_run=wall_run,
        files=[str(p.relative_to(folder)) for p in [*paths.values(), *figure_paths]],
        figure_problems=problems,
        failed_chunks=failed_chunks,
    )
    info["counts"].update(
        computed=computed,
        rows=len(result_table),
        failed_episodes=int(result_table["error"].notna().sum()),
        failed_chunks=len(failed_chunks),
        missing=len(missing),
    )
    write_info()
    return SweepResult(folder, result_table, info, columns, missing)


def _plain_row(row: Mapping[str, Any]) -> dict[str, Any]:
    """A row without its in-memory artifacts (keys starting with ``_``), as the table stores it."""
    return {k: v for k, v in row.items() if not k.startswith("_")}


def _describe(row: Mapping[str, Any], types: Mapping[str, str]) -> str:
    return ", ".join(f"{c}={row.get(c)}" for c in types)

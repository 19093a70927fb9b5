"""The run folder: one layout for every command that runs episodes, and the one rule for claiming a folder.

``evaluate(..., out=DIR)``, ``rfac-bench compare --out DIR`` (with ``--scenario`` or ``--suite``) and ``rfac-bench
sweep --out DIR`` all run through the sweep engine (:func:`eval.sweep.engine.run_job`) and write::

    DIR/
      run.json                     which command's folder this is, and the digest a resume must match
      sweep.json                   the job: its configuration, engine, counts, status, wall times
      chunks/<id>.parquet          finished lockstep chunks, one row per episode keyed by its configuration
                                   (resume runs only the keys without a row)
      traces/<key>.npz             per-episode traces that were asked for (written before the chunk's row)
      results.parquet  results.csv one row per episode (the configuration columns, every metric, steps, error)
      summary.csv  summary.md      per configuration without the seed: n, failed, means and 95 % intervals
      figures/                     figures
    compare adds the views of that table: results.json, episodes.csv (tidy), policies.csv, results.md,
    scenario.json (:meth:`eval.results.Results.save`); compare --suite adds suite-table.md.

Every file is written atomically (:func:`rfac_gym.io.atomic_write_bytes`): an interrupted or crashed run leaves
each file either complete or absent. An evaluation episode's key is :func:`episode_key` (policy label, seed,
scenario digest).

This module deals in paths, bytes and plain data (dicts), and imports no other module of :mod:`eval`, so the
harness, the engine and the result objects all build on it.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from rfac_gym.io import atomic_write_text as _atomic_write_text
from rfac_gym.io import to_jsonable as _to_jsonable

__all__ = [
    "DEFAULT_RUNS_DIR",
    "RUN_FILE",
    "SCENARIO_FILE",
    "FIGURES_DIR",
    "RESULTS_FILES",
    "episode_key",
    "trace_path",
    "TRACES_DIR",
    "results_paths",
    "results_file",
    "run_file",
    "figures_dir",
    "LOCK_FILE",
    "RunFolderError",
    "check_output_dir",
    "claim_output_dir",
    "folder_kind",
    "config_digest",
    "LEGACY_MARKERS",
    "lock_output_dir",
]

#: Parent folder of the run folders that ``compare``, ``identify`` and ``soak`` name when ``--out`` is not given.
DEFAULT_RUNS_DIR = "rfac-bench-runs"

#: Which command's folder this is and the digest a resume must match (:func:`claim_output_dir`).
RUN_FILE = "run.json"
#: The resolved scenario.
SCENARIO_FILE = "scenario.json"
#: Sub-folder of the figures.
FIGURES_DIR = "figures"
#: Sub-folder of the per-episode traces (``<key>.npz``, :func:`trace_path`).
TRACES_DIR = "traces"
#: The result files written by :meth:`eval.results.Results.save`: key -> file name.
RESULTS_FILES: dict[str, str] = {
    "json": "results.json",
    "csv": "episodes.csv",
    "summary_csv": "policies.csv",
    "markdown": "results.md",
    "scenario": SCENARIO_FILE,
}


# -- layout ------------------------------------------------------------------------------------------------
def episode_key(label: str, seed: int, digest: str) -> str:
    """The configuration key of one evaluation episode (16 hex digits): the policy label, the seed and the scenario
    digest; the table row and the trace file of the episode carry it, and resume looks it up."""
    text = json.dumps([str(label), int(seed), str(digest)])
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def trace_path(folder: str | os.PathLike[str], key: str) -> Path:
    """Where the trace of the episode with configuration ``key`` is kept: ``DIR/traces/<key>.npz``."""
    return Path(folder) / TRACES_DIR / f"{key}.npz"


def results_paths(folder: str | os.PathLike[str]) -> dict[str, Path]:
    """The result files of a run folder: key (see :data:`RESULTS_FILES`) -> path."""
    folder = Path(folder)
    return {key: folder / name for key, name in RESULTS_FILES.items()}


def results_file(path: str | os.PathLike[str]) -> tuple[Path, Path]:
    """``(run folder, results.json)`` for a run folder or a results file given directly."""
    p = Path(path)
    if p.is_dir():
        return p, p / RESULTS_FILES["json"]
    return p.parent, p


def run_file(folder: str | os.PathLike[str]) -> Path:
    """The run's ``run.json``."""
    return Path(folder) / RUN_FILE


def figures_dir(folder: str | os.PathLike[str]) -> Path:
    """The figures folder of a run folder."""
    return Path(folder) / FIGURES_DIR


# -- claiming a folder -------------------------------------------------------------------------------------
#: Name of the lock file inside a run folder (held while a command writes to the folder).
LOCK_FILE = ".rfac-bench.lock"


class RunFolderError(ValueError):
    """An output folder cannot be used: it is not a folder, is not writable, holds another run, or is locked."""


def check_output_dir(folder: str | os.PathLike[str], *, resume: bool, marker: str = RUN_FILE) -> Path:
    """Check (before any long work) that ``folder`` can receive a run, and create it.

    A folder that already holds a run (``marker`` exists) is refused unless ``resume`` is true, so a second run
    never silently mixes its files (stale figures, episodes) with an earlier one's; ``resume`` on a folder without
    a run starts one. An existing folder without a run (no ``marker``) is used as it is.

    Raises:
        RunFolderError: naming the folder and what is wrong (an empty or invalid path, a file, not writable,
            holds a run without ``resume``).
    """
    text = os.fspath(folder)
    if not str(text).strip():
        raise RunFolderError("the output folder must not be empty (--out '')")
    path = Path(folder)
    try:
        if path.exists() and not path.is_dir():
            raise RunFolderError(f"output folder {str(path)!r} exists and is not a folder")
        if path.is_dir() and (path / marker).exists() and not resume:
            raise RunFolderError(
                f"output folder {str(path)!r} already holds a run ({marker}); pass --resume to continue it, "
                f"or choose another --out"
            )
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except RunFolderError:
        raise
    except OSError as exc:
        raise RunFolderError(
            f"output folder {str(path)!r} cannot be created or written to: {exc.strerror or exc}"
        ) from None
    except ValueError as exc:  # e.g. an embedded NUL character
        raise RunFolderError(f"output folder {str(path)!r} is not a valid path: {exc}") from None
    return path


#: Files that mark a folder written before folders recorded their kind in ``run.json`` (file -> kind).
LEGACY_MARKERS: dict[str, str] = {
    "sweep.json": "sweep",
    "tune.json": "tune",
    "config.json": "train",
    "seeds.json": "train-seeds",
    "identification.json": "identify",
    "soak.json": "soak",
    "verdict.json": "verdict",
    "results.json": "compare",
}


def folder_kind(folder: str | os.PathLike[str]) -> tuple[str | None, str | None]:
    """``(kind, digest)`` of the run a folder holds: the command that made it (``run.json``'s ``kind``; a
    ``run.json`` without one is a compare run) and its configuration digest, or ``(None, None)`` for a folder that
    holds no run. Folders from before kinds were recorded are recognised by their marker file
    (:data:`LEGACY_MARKERS`)."""
    path = Path(folder)
    run = path / RUN_FILE
    if run.is_file():
        try:
            data = json.loads(run.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, ValueError):
            return "unknown", None
        if not isinstance(data, dict):
            return "unknown", None
        kind = data.get("kind", "compare")
        digest = data.get("digest", data.get("scenario_digest"))
        return str(kind), None if digest is None else str(digest)
    for marker, kind in LEGACY_MARKERS.items():
        if (path / marker).is_file():
            if kind == "verdict":
                try:
                    kind = "residual-verdict" if "learners" in json.loads((path / marker).read_text()) else kind
                except (OSError, UnicodeDecodeError, ValueError):
                    pass
            return kind, None
    return None, None


def claim_output_dir(
    folder: str | os.PathLike[str],
    kind: str,
    *,
    resume: bool,
    digest: str | None = None,
    config: Mapping[str, Any] | None = None,
    write: bool = True,
    create: bool = True,
    argv: Sequence[str] | None = None,
) -> Path:
    """The one rule for run folders: a folder belongs to the command that made it.

    Checks (before any work, changing nothing when it refuses) that ``folder`` can receive a ``kind`` run: a folder
    holding another command's run is refused; one holding a ``kind`` run is refused unless ``resume``; with
    ``resume`` and a ``digest``, only the same configuration continues. Then creates the folder and (``write``)
    records ``run.json`` = ``{"kind", "digest", "config", "started", "argv"}`` so that the claim is visible from the
    first second of the run, also when it is interrupted.

    Args:
        folder: the output folder (``--out``).
        kind: the command (``"compare"``, ``"sweep"``, ``"tune"``, ``"verdict"``, ``"train"``, ...).
        resume: continue a run of the same kind and configuration.
        digest: the configuration's digest (None: not compared).
        config: a short description of the configuration, kept in ``run.json`` and named in the messages.
        write: record the claim now (False for a command that writes its own ``run.json`` right after).
        create: create the folder and check that it is writable (False: only check; the command creates it once
            its own checks pass).

    Raises:
        RunFolderError: naming the folder, the run it holds and what is allowed.
    """
    if not str(os.fspath(folder)).strip():
        raise RunFolderError("the output folder must not be empty (--out '')")
    path = Path(folder)
    old_kind, old_digest = (None, None)
    try:
        if path.is_dir():
            old_kind, old_digest = folder_kind(path)
    except (OSError, ValueError):
        pass
    if old_kind is not None and old_kind != kind:
        raise RunFolderError(
            f"output folder {str(path)!r} holds a run of 'rfac-bench {old_kind}'; 'rfac-bench {kind}' does not write "
            f"into another command's folder: choose another --out"
        )
    if old_kind == kind and not resume:
        raise RunFolderError(
            f"output folder {str(path)!r} already holds a run (of 'rfac-bench {kind}'); pass --resume to continue "
            f"it (the same configuration), or choose another --out"
        )
    if old_kind == kind and digest is not None and old_digest is not None and old_digest != digest:
        old_config = _recorded_config(path)
        new_config = dict(config or {})
        differ = [k for k in dict.fromkeys([*new_config, *old_config]) if old_config.get(k) != new_config.get(k)]
        what = (
            "; ".join(f"{k}: {old_config.get(k)!r} there, {new_config.get(k)!r} now" for k in differ)
            if differ and old_config
            else f"digest {old_digest} there, {digest} now"
        )
        raise RunFolderError(
            f"output folder {str(path)!r} holds a {kind} run of another configuration ({what}); --resume continues "
            f"only the same configuration: choose another --out"
        )
    if not create:
        return path
    path = check_output_dir(folder, resume=True, marker=RUN_FILE)
    if write and old_kind is None:
        _atomic_write_text(
            path / RUN_FILE,
            json.dumps(
                _to_jsonable(
                    {
                        "kind": kind,
                        "digest": digest,
                        "config": dict(config or {}),
                        "started": _dt.datetime.now().isoformat(timespec="seconds"),
                        "argv": list(argv) if argv is not None else None,
                    }
                ),
                indent=2,
            )
            + "\n",
        )
    return path


def _recorded_config(folder: Path) -> dict[str, Any]:
    try:
        data = json.loads((folder / RUN_FILE).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return {}
    config = data.get("config") if isinstance(data, dict) else None
    return dict(config) if isinstance(config, dict) else {}


def config_digest(config: Mapping[str, Any]) -> str:
    """A short stable digest of a configuration (JSON with sorted keys, SHA-1, 12 hex digits)."""
    text = json.dumps(_to_jsonable(dict(config)), sort_keys=True, default=repr)
    return hashlib.sha1(text.encode("utf-8")).hexdigest()[:12]


def lock_output_dir(folder: str | os.PathLike[str]) -> Any:
    """Hold an exclusive lock on a run folder while writing to it (``with lock_output_dir(out): ...``).

    A second writer (another ``rfac-bench`` process on the same folder) is refused at once rather than
    overwriting the first one's results. The lock is released when the block exits, also on Ctrl-C or an error;
    a lock left by a killed process is released by the operating system.

    Raises:
        RunFolderError: the folder is locked by another process, or is not an existing folder.
    """
    from filelock import FileLock, Timeout

    path = Path(folder)
    try:
        if not path.is_dir():
            raise RunFolderError(
                f"output folder {str(path)!r} cannot be locked: it is not an existing folder (check_output_dir first)"
            )
    except (OSError, ValueError) as exc:
        if isinstance(exc, RunFolderError):
            raise
        raise RunFolderError(f"output folder {str(path)!r} cannot be locked: {exc}") from None
    lock = FileLock(str(path / LOCK_FILE), timeout=0)
    try:
        lock.acquire()
    except Timeout:
        raise RunFolderError(
            f"output folder {str(path)!r} is in use by another rfac-bench process (lock {LOCK_FILE}); wait for it "
            f"to finish or choose another --out"
        ) from None
    except (OSError, ValueError) as exc:
        raise RunFolderError(
            f"output folder {str(path)!r} cannot be locked: {getattr(exc, 'strerror', None) or exc}"
        ) from None
    return _Held(lock)


class _Held:
    """Context manager releasing an acquired :class:`filelock.FileLock`."""

    def __init__(self, lock: Any) -> None:
        self.lock = lock

    def __enter__(self) -> _Held:
        return self

    def __exit__(self, *exc: object) -> None:
        self.lock.release()

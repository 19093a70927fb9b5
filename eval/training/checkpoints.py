"""The files of a run folder and ``--resume``: checkpoints, replay buffer, trainer state and configuration.

* ``last.zip`` / ``best.zip``: agent files (:func:`policies.hybrid.save_agent`, loadable with
  :func:`policies.hybrid.load_agent`). Saving ``last`` also writes ``last.replay.npz`` (the replay buffer of
  SAC and TD3 as plain arrays, no pickle) and ``trainer_state.json`` (step and episode counters, evaluations,
  best value, wall time).
* ``config.json``: the resolved configuration with the run's status.

:func:`resume` restores a freshly built model from these: weights and optimiser states (``set_parameters``, no
unpickling), SAC's entropy coefficient, the counters and the replay buffer. Every file is written atomically.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from rfac_gym.io import atomic_write_text

from .envs import base_kwargs_for
from .state import RunState

__all__ = [
    "clean",
    "agent_config",
    "save_checkpoint",
    "save_replay",
    "load_replay",
    "save_state",
    "write_config",
    "restore_weights",
    "resume",
]

#: Replay buffer arrays saved in ``last.replay.npz`` (those the buffer has).
_REPLAY_ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


def clean(value: Any) -> Any:
    """Plain JSON data, strict as for agent files (:func:`rfac_gym.io.to_jsonable` via ``policies.hybrid``)."""
    from policies.hybrid import _jsonable

    return _jsonable(value)


def agent_config(run: RunState) -> dict[str, Any]:
    """The agent-file configuration of the run's current model."""
    from policies.hybrid import agent_config as _agent_config

    return _agent_config(
        run.model,
        # a model-based base of a suite run keeps the nominal model of the first training member (each member gave
        # its own in training); a single-scenario run has it in base_kwargs already
        {**run.settings, "base_kwargs": base_kwargs_for(run.base, run.scen, run.base_kwargs)},
        run.model.observation_space.shape[0],
        env_kwargs=run.cfg["env_kwargs"],
        extra={
            "scenario": run.scen.name,
            "scenario_digest": run.scen.digest(),
            "seed": run.cfg["seed"],
            "trained_in": str(run.out),
        },
    )


def save_checkpoint(run: RunState, which: str = "last") -> Path:
    """Save ``<which>.zip``; for ``"last"`` also the replay buffer and ``trainer_state.json``."""
    from policies.hybrid import save_agent

    path = save_agent(run.model, run.out / f"{which}.zip", agent_config(run))
    if which == "last":
        save_replay(run.model, run.out)
        save_state(run)
    return path


def save_replay(model: Any, out: Path) -> None:
    """Write the model's replay buffer (if it has one) to ``out/last.replay.npz``."""
    buf = getattr(model, "replay_buffer", None)
    if buf is None:
        return
    n = buf.buffer_size if buf.full else buf.pos
    arrays = {"pos": np.array(buf.pos), "full": np.array(buf.full), "buffer_size": np.array(buf.buffer_size)}
    for name in _REPLAY_ARRAYS:
        arr = getattr(buf, name, None)
        if arr is not None:
            arrays[name] = arr[:n]
    path = out / "last.replay.npz"
    tmp = path.with_name(f".last.replay.tmp{os.getpid()}.npz")
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)  # type: ignore[arg-type]  # numpy stubs: **arrays could also fill allow_pickle: bool
    os.replace(tmp, path)


def load_replay(model: Any, out: Path) -> int:
    """Fill the model's replay buffer from ``out/last.replay.npz``; returns the transitions loaded (0: none)."""
    buf = getattr(model, "replay_buffer", None)
    path = out / "last.replay.npz"
    if buf is None or not path.is_file():
        return 0
    with np.load(path, allow_pickle=False) as data:
        if int(data["buffer_size"]) != buf.buffer_size:
            raise ValueError(f"{path}: replay buffer of size {int(data['buffer_size'])} != {buf.buffer_size}")
        n = data["actions"].shape[0]
        for name in _REPLAY_ARRAYS:
            if name in data.files and getattr(buf, name, None) is not None:
                getattr(buf, name)[:n] = data[name]
        buf.pos = int(data["pos"])
        buf.full = bool(data["full"])
    return n


def save_state(run: RunState) -> None:
    """Write ``trainer_state.json`` (counters, evaluations, best value, wall time)."""
    model = run.model
    state = {
        "num_timesteps": int(model.num_timesteps),
        "episode_num": int(getattr(model, "_episode_num", 0)),
        "n_updates": int(getattr(model, "_n_updates", 0)),
        "wall_s": run.wall_s(),
        "best_value": run.best_value if math.isfinite(run.best_value) else None,
        "evaluations": run.evaluations,
        "saved": _dt.datetime.now().isoformat(timespec="seconds"),
    }
    atomic_write_text(run.out / "trainer_state.json", json.dumps(clean(state), indent=1) + "\n")


def write_config(run: RunState, **updates: Any) -> None:
    """Update the run's configuration with ``updates`` and write ``config.json``."""
    run.cfg.update(updates)
    atomic_write_text(run.out / "config.json", json.dumps(clean(run.cfg), indent=2) + "\n")


def restore_weights(model: Any, path: Path, device: str) -> None:
    """Weights and optimiser states (``set_parameters``: no unpickling) plus SAC's entropy coefficient."""
    from stable_baselines3.common.save_util import load_from_zip_file

    from policies.hybrid import read_agent_config

    read_agent_config(path)
    try:
        model.set_parameters(str(path), exact_match=True, device=device)
        _, _, variables = load_from_zip_file(str(path), load_data=False, device=device)
    except Exception as exc:
        raise ValueError(f"cannot resume from {str(path)!r}: {type(exc).__name__}: {exc}") from exc
    for name, value in (variables or {}).items():
        target = getattr(model, name, None)
        if target is not None and hasattr(target, "data"):
            target.data.copy_(value.data)


def resume(run: RunState) -> None:
    """Continue ``run`` (its model freshly built) from ``last.zip``, the replay buffer and ``trainer_state.json``.

    The random streams are reseeded with ``seed + num_timesteps``, so a resumed run is not bit-identical to an
    uninterrupted one.
    """
    model, out = run.model, run.out
    state = json.loads((out / "trainer_state.json").read_text(encoding="utf-8"))
    restore_weights(model, out / "last.zip", run.device)
    model.num_timesteps = int(state["num_timesteps"])
    model._episode_num = int(state.get("episode_num", 0))
    if hasattr(model, "_n_updates"):
        model._n_updates = int(state.get("n_updates", 0))
    load_replay(model, out)
    run.evaluations = list(state.get("evaluations", []))
    bv = state.get("best_value")
    run.best_value = float(bv) if bv is not None else math.inf
    run.wall_before = float(state.get("wall_s", 0.0))
    model.set_random_seed(int(run.cfg["seed"]) + model.num_timesteps)

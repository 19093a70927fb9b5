"""Training residual RL agents on top of a controller: :func:`train` and ``rfac-bench train``.

``rfac-bench train --algo sac|td3|ppo --base rfac|ctc|pd|none --scenario NAME --timesteps N --seed S --out DIR``
trains a Stable-Baselines3 agent on :class:`policies.residual.ResidualEnv` (the base controller runs inside the env,
the agent learns the residual; ``--base none`` learns the whole action from scratch, the baseline) and writes into
``DIR``:

==========================  ===============================================================================
``config.json``             the resolved configuration (algorithm, every hyperparameter, residual settings,
                            base keywords, the fully expanded scenario, seed, versions, status)
``last.zip`` / ``best.zip``  agent files (:func:`policies.hybrid.save_agent`; load with
                            :func:`policies.hybrid.load_agent` or ``rfac-bench compare --policies DIR/best.zip``);
                            ``best`` = lowest after-transient RMS Cartesian error in the periodic evaluations
``evaluations.csv``         one row per evaluation (timesteps, wall time, the harness's metrics)
``logs/runK/``              SB3's logger: ``progress.csv`` and TensorBoard events (``tensorboard --logdir DIR/logs``),
                            with per-episode ``episode/ee_rms_mm``, ``episode/phi_tilde_rms_1/2``,
                            ``episode/saturation_fraction`` (a callback) and ``eval/*``; K counts resumes
``last.replay.npz``         the replay buffer (SAC, TD3) as plain arrays, for ``--resume``
``trainer_state.json``      step and episode counters, evaluations, wall time, for ``--resume``
==========================  ===============================================================================

Periodic evaluation runs the *current* policy as a :class:`policies.hybrid.HybridAgent` through the benchmark harness
(:func:`eval.harness.run_episode`) on a fresh env of the same scenario seeded ``eval_seed, eval_seed + 1, ...``
(separate from the training env), before training (the base controller alone, since the residual starts at zero)
and every ``eval_freq`` steps. Ctrl-C (or SIGTERM) stops training and saves ``last.zip`` with the replay buffer;
``--resume`` continues from it: weights, optimiser states, entropy coefficient, replay buffer and step count are
restored (the episode in progress restarts and the random streams are reseeded, so a resumed run is not
bit-identical to an uninterrupted one).

Hyperparameters come from ``eval/hyperparams/<algo>.toml`` (``[default]``, then ``[scenario.<name>]``), overridable
with ``--hp KEY=VALUE`` (dotted keys; values read as TOML) and the shortcuts ``--scale``, ``--rate``, ...

"Timesteps" are steps of the training env, i.e. residual decisions: at ``rate = 100 Hz`` one step is 10 control
steps of the 1 kHz simulation.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import csv
import datetime as _dt
import inspect
import io
import json
import math
import os
import platform
import signal
import sys
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from .results import atomic_write_text
from .scenarios import Scenario, load_scenario, parse_override

__all__ = [
    "train",
    "TrainResult",
    "load_hyperparams",
    "hyperparams_path",
    "add_arguments",
    "run",
    "ALGOS",
    "BASES",
    "HYPERPARAM_SECTIONS",
]

ALGOS: tuple[str, ...] = ("sac", "td3", "ppo")
#: Base controllers offered by the command line (any name of ``policies.NAMES`` works through :func:`train`).
BASES: tuple[str, ...] = ("rfac", "ctc", "pd", "none")
#: Sub-tables of a hyperparameter set besides the algorithm's own keywords.
HYPERPARAM_SECTIONS: tuple[str, ...] = ("residual", "scratch", "init")
_INIT_KEYS = ("zero_init", "log_std_bias")
#: Evaluation metrics logged (means over the evaluation episodes) and written to evaluations.csv.
_EVAL_KEYS = ("ee_rms_mm", "ee_rms_mm_total", "ee_max_mm", "phi_tilde_rms", "saturation_fraction", "diverged")
_BEST_METRIC = "ee_rms_mm"


# -- hyperparameters --------------------------------------------------------------------------------
def hyperparams_path(algo: str) -> Path:
    """The shipped hyperparameter file of ``algo``."""
    if algo not in ALGOS:
        raise ValueError(f"unknown algorithm {algo!r}; valid: {', '.join(ALGOS)}")
    return Path(__file__).with_name("hyperparams") / f"{algo}.toml"


def _merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(dict(base))
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _residual_keywords() -> list[str]:
    from policies.residual import ResidualEnv

    return [p for p in inspect.signature(ResidualEnv.__init__).parameters if p not in ("self", "env", "base",
                                                                                          "base_kwargs")]


def _algo_keywords(algo: str) -> list[str]:
    from policies.hybrid import algo_class

    return [p for p in inspect.signature(algo_class(algo).__init__).parameters
            if p not in ("self", "env", "seed", "device", "verbose", "tensorboard_log", "_init_setup_model")]


def load_hyperparams(algo: str, scenario: str | None = None,
                     overrides: Mapping[str, Any] | Sequence[str] | None = None,
                     file: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """The hyperparameters of ``algo`` for ``scenario``: ``[default]``, then ``[scenario.<name>]``, then ``overrides``.

    Args:
        algo: ``"sac"``, ``"td3"`` or ``"ppo"``.
        scenario: scenario name (its ``[scenario.<name>]`` table applies if the file has one).
        overrides: dotted keys -> values (``{"learning_rate": 1e-3, "residual.scale": 1.0}``) or ``"KEY=VALUE"``
            strings (values read as TOML).
        file: another TOML file with the same layout (default: :func:`hyperparams_path`).

    Returns:
        ``{"model": {SB3 keywords}, "residual": {...}, "scratch": {...}, "init": {...}}``.

    Raises:
        ValueError: a malformed file, or an unknown key (the message lists the valid ones).
    """
    path = Path(file) if file is not None else hyperparams_path(algo)
    if algo not in ALGOS:
        raise ValueError(f"unknown algorithm {algo!r}; valid: {', '.join(ALGOS)}")
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ValueError(f"hyperparameter file {str(path)!r} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"hyperparameter file {str(path)!r} is not valid TOML: {exc}") from exc
    unknown_top = sorted(set(raw) - {"default", "scenario"})
    if unknown_top:
        raise ValueError(f"{path}: unknown table(s) {unknown_top}; valid: default, scenario.<name>")
    hp = dict(raw.get("default", {}))
    scen_tables = raw.get("scenario", {})
    if scenario is not None and scenario in scen_tables:
        hp = _merge(hp, scen_tables[scenario])
    items: list[tuple[list[str], Any]]
    if overrides is None:
        items = []
    elif isinstance(overrides, Mapping):
        items = [(str(k).split("."), v) for k, v in overrides.items()]
    else:
        items = [parse_override(o) for o in overrides]
    for keys, value in items:
        node = hp
        for k in keys[:-1]:
            node = node.setdefault(k, {})
            if not isinstance(node, dict):
                raise ValueError(f"hyperparameter {'.'.join(keys)}: {k!r} is not a table")
        node[keys[-1]] = value
    out = {"model": {k: v for k, v in hp.items() if k not in HYPERPARAM_SECTIONS},
           **{s: dict(hp.get(s, {})) for s in HYPERPARAM_SECTIONS}}
    valid_model = _algo_keywords(algo)
    bad = sorted(set(out["model"]) - set(valid_model))
    if bad:
        raise ValueError(f"unknown {algo} hyperparameter(s) {bad}; valid: {', '.join(valid_model)} "
                         f"(and the tables {', '.join(HYPERPARAM_SECTIONS)})")
    valid_res = _residual_keywords()
    for section in ("residual", "scratch"):
        bad = sorted(set(out[section]) - set(valid_res))
        if bad:
            raise ValueError(f"unknown {section} setting(s) {bad}; valid (ResidualEnv keywords): {', '.join(valid_res)}")
    bad = sorted(set(out["init"]) - set(_INIT_KEYS))
    if bad:
        raise ValueError(f"unknown init setting(s) {bad}; valid: {', '.join(_INIT_KEYS)}")
    return out


def _action_noise(spec: Any) -> Any:
    if spec is None or not isinstance(spec, Mapping):
        if spec is None:
            return None
        raise ValueError(f"action_noise must be a table like {{ type = 'normal', sigma = 0.1 }}, got {spec!r}")
    from stable_baselines3.common.noise import NormalActionNoise, OrnsteinUhlenbeckActionNoise

    kind = spec.get("type", "normal")
    sigma = float(spec.get("sigma", 0.1))
    if not (math.isfinite(sigma) and sigma > 0):
        raise ValueError(f"action_noise sigma must be > 0, got {spec.get('sigma')!r}")
    if kind == "normal":
        return NormalActionNoise(np.zeros(2), sigma * np.ones(2))
    if kind == "ou":
        return OrnsteinUhlenbeckActionNoise(np.zeros(2), sigma * np.ones(2))
    raise ValueError(f"action_noise type must be 'normal' or 'ou', got {kind!r}")


# -- result -------------------------------------------------------------------------------------------
@dataclass
class TrainResult:
    """What :func:`train` produced.

    Attributes:
        out_dir: the run folder.
        last_path: the last checkpoint (agent file).
        best_path: the best checkpoint by the after-transient RMS Cartesian error (None without evaluations).
        config: the resolved configuration (as in ``config.json``).
        num_timesteps: training env steps done in total (over resumes).
        wall_s: wall time of training in total [s] (over resumes).
        interrupted: True if stopped by Ctrl-C / SIGTERM (the checkpoint is saved; resume to continue).
        evaluations: one dict per evaluation (``timesteps``, ``wall_s`` and the metrics).
    """

    out_dir: Path
    last_path: Path
    best_path: Path | None
    config: dict[str, Any]
    num_timesteps: int
    wall_s: float
    interrupted: bool
    evaluations: list[dict[str, Any]] = field(default_factory=list)

    @property
    def best(self) -> dict[str, Any] | None:
        """The evaluation row of the best checkpoint."""
        rows = [r for r in self.evaluations if _finite(r.get(_BEST_METRIC))]
        return min(rows, key=lambda r: r[_BEST_METRIC]) if rows else None

    @property
    def last(self) -> dict[str, Any] | None:
        """The last evaluation row."""
        return self.evaluations[-1] if self.evaluations else None


def _finite(x: Any) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)


# -- the trainer --------------------------------------------------------------------------------------
class _Trainer:
    """Holds the model, the envs and the paths of one run; checkpoints and evaluates."""

    def __init__(self, cfg: dict[str, Any], scen: Scenario, out: Path, device: str, verbose: int) -> None:
        self.cfg, self.scen, self.out, self.device, self.verbose = cfg, scen, out, device, verbose
        self.algo: str = cfg["algo"]
        self.base: str = cfg["base"]
        self.residual_kwargs: dict[str, Any] = dict(cfg["residual"])
        self.base_kwargs: dict[str, Any] = dict(cfg["base_kwargs"])
        self.evaluations: list[dict[str, Any]] = []
        self.best_value = math.inf
        self.wall_before = 0.0
        self.t_start = time.perf_counter()
        self.model: Any = None
        self.settings: dict[str, Any] = {}

    # envs
    def make_residual_env(self) -> Any:
        from policies.residual import ResidualEnv

        raw = self.scen.make_env()
        base = None if self.base == "none" else self.base
        kwargs = {"transient": self.scen.transient, **self.residual_kwargs}  # episode summaries use the metric window
        return ResidualEnv(raw, base, base_kwargs=self.base_kwargs or None, **kwargs)

    def agent_factory(self) -> Callable[[Any], Any]:
        from policies.hybrid import HybridAgent

        model, settings, base_kwargs = self.model, dict(self.settings), dict(self.base_kwargs)
        base = settings.pop("base")
        name = f"{self.algo}+{self.base}"

        def factory(env: Any) -> Any:
            return HybridAgent(model, env, None if base == "none" else base, base_kwargs=base_kwargs or None,
                               name=name, **settings)

        return factory

    # files
    def agent_config(self) -> dict[str, Any]:
        from policies.hybrid import agent_config

        return agent_config(self.model, {**self.settings, "base_kwargs": self.base_kwargs},
                            self.model.observation_space.shape[0], env_kwargs=self.cfg["env_kwargs"],
                            extra={"scenario": self.scen.name, "scenario_digest": self.scen.digest(),
                                   "seed": self.cfg["seed"], "trained_in": str(self.out)})

    def wall_s(self) -> float:
        return self.wall_before + (time.perf_counter() - self.t_start)

    def save_checkpoint(self, which: str = "last") -> Path:
        from policies.hybrid import save_agent

        path = save_agent(self.model, self.out / f"{which}.zip", self.agent_config())
        if which == "last":
            self._save_replay()
            self._save_state()
        return path

    def _save_replay(self) -> None:
        buf = getattr(self.model, "replay_buffer", None)
        if buf is None:
            return
        n = buf.buffer_size if buf.full else buf.pos
        arrays = {"pos": np.array(buf.pos), "full": np.array(buf.full), "buffer_size": np.array(buf.buffer_size)}
        for name in ("observations", "next_observations", "actions", "rewards", "dones", "timeouts"):
            arr = getattr(buf, name, None)
            if arr is not None:
                arrays[name] = arr[:n]
        path = self.out / "last.replay.npz"
        tmp = path.with_name(f".last.replay.tmp{os.getpid()}.npz")
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
        os.replace(tmp, path)

    def load_replay(self) -> int:
        buf = getattr(self.model, "replay_buffer", None)
        path = self.out / "last.replay.npz"
        if buf is None or not path.is_file():
            return 0
        with np.load(path, allow_pickle=False) as data:
            if int(data["buffer_size"]) != buf.buffer_size:
                raise ValueError(f"{path}: replay buffer of size {int(data['buffer_size'])} != {buf.buffer_size}")
            n = data["actions"].shape[0]
            for name in ("observations", "next_observations", "actions", "rewards", "dones", "timeouts"):
                if name in data.files and getattr(buf, name, None) is not None:
                    getattr(buf, name)[:n] = data[name]
            buf.pos = int(data["pos"])
            buf.full = bool(data["full"])
        return n

    def _save_state(self) -> None:
        state = {"num_timesteps": int(self.model.num_timesteps), "episode_num": int(getattr(self.model, "_episode_num", 0)),
                 "n_updates": int(getattr(self.model, "_n_updates", 0)), "wall_s": self.wall_s(),
                 "best_value": self.best_value if math.isfinite(self.best_value) else None,
                 "evaluations": self.evaluations, "saved": _dt.datetime.now().isoformat(timespec="seconds")}
        atomic_write_text(self.out / "trainer_state.json", json.dumps(_clean(state), indent=1) + "\n")

    def write_config(self, **updates: Any) -> None:
        self.cfg.update(updates)
        atomic_write_text(self.out / "config.json", json.dumps(_clean(self.cfg), indent=2) + "\n")

    def _write_evaluations(self) -> None:
        buf = io.StringIO()
        keys = ["timesteps", "wall_s"] + [k for k in _EVAL_KEYS] + ["best"]
        w = csv.DictWriter(buf, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        for row in self.evaluations:
            w.writerow({k: row.get(k) for k in keys})
        atomic_write_text(self.out / "evaluations.csv", buf.getvalue())

    # evaluation
    def evaluate(self, logger: Any = None) -> dict[str, Any]:
        from .harness import run_episode

        ev = self.cfg["eval"]
        factory = self.agent_factory()
        rows = []
        for i in range(int(ev["episodes"])):
            ep = run_episode(factory, self.scen, seed=int(ev["seed"]) + i, label=f"{self.algo}+{self.base}",
                             keep_trace=False)
            rows.append(ep.metrics)
        row: dict[str, Any] = {"timesteps": int(self.model.num_timesteps), "wall_s": round(self.wall_s(), 2)}
        for k in _EVAL_KEYS:
            vals = [np.nanmean(np.asarray(m.get(k, np.nan), dtype=float)) if np.any(np.isfinite(
                np.asarray(m.get(k, np.nan), dtype=float))) else np.nan for m in rows]
            row[k] = float(np.mean(vals)) if vals else math.nan
        value = row[_BEST_METRIC]
        row["best"] = bool(_finite(value) and value < self.best_value)
        self.evaluations.append(row)
        if logger is not None:
            for k in _EVAL_KEYS:
                if _finite(row[k]):
                    logger.record(f"eval/{k}", row[k])
            logger.record("time/total_timesteps", int(self.model.num_timesteps), exclude="tensorboard")
            logger.dump(int(self.model.num_timesteps))
        if row["best"]:
            self.best_value = value
            self.save_checkpoint("best")
        self.save_checkpoint("last")
        self._write_evaluations()
        if self.verbose:
            print(f"[eval] {row['timesteps']:>8d} steps  ee_rms_mm={row['ee_rms_mm']:.4f}  "
                  f"total={row['ee_rms_mm_total']:.3f}  sat={row['saturation_fraction']:.4f}"
                  f"{'  (best)' if row['best'] else ''}", flush=True)
        return row


def _clean(value: Any) -> Any:
    from policies.hybrid import _jsonable

    return _jsonable(value)


def _callbacks(trainer: _Trainer, eval_freq: int) -> list[Any]:
    total = int(trainer.cfg["timesteps"])
    from stable_baselines3.common.callbacks import BaseCallback

    class EpisodeMetricsCallback(BaseCallback):
        """Per-episode tracking error, phi-tilde and saturation from the residual env's last info."""

        def _on_step(self) -> bool:
            for info in self.locals.get("infos", []):
                ep = info.get("residual_episode")
                if not ep:
                    continue
                for k, v in ep.items():
                    if k == "steps":
                        continue
                    arr = np.asarray(v, dtype=float).reshape(-1)
                    if arr.size == 1:
                        if math.isfinite(arr[0]):
                            self.logger.record_mean(f"episode/{k}", float(arr[0]))
                    else:
                        for j, x in enumerate(arr, 1):
                            if math.isfinite(x):
                                self.logger.record_mean(f"episode/{k}_{j}", float(x))
            return True

    class HarnessEvalCallback(BaseCallback):
        """Evaluate with the benchmark harness every ``eval_freq`` steps; checkpoint last and best."""

        def __init__(self) -> None:
            super().__init__()
            self.last_eval = -1

        def _on_training_start(self) -> None:
            done = [r["timesteps"] for r in trainer.evaluations]
            self.last_eval = max(done) if done else -1
            if self.model.num_timesteps == 0 and 0 not in done:
                trainer.evaluate(self.logger)
                self.last_eval = 0

        def _on_step(self) -> bool:
            # the evaluation at the end happens after learn() (after its last gradient step), on what is saved
            if eval_freq > 0 and self.model.num_timesteps - max(self.last_eval, 0) >= eval_freq \
                    and self.model.num_timesteps < total:
                trainer.evaluate(self.logger)
                self.last_eval = self.model.num_timesteps
            return True

    return [EpisodeMetricsCallback(), HarnessEvalCallback()]


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Any:
    """Turn SIGTERM into KeyboardInterrupt while training (so ``kill PID`` also saves a checkpoint)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def _versions() -> dict[str, str]:
    import gymnasium
    import stable_baselines3
    import torch

    return {"python": platform.python_version(), "stable_baselines3": stable_baselines3.__version__,
            "torch": torch.__version__, "gymnasium": gymnasium.__version__, "numpy": np.__version__}


def _takes_model(base: str) -> bool:
    import policies

    cls = policies.CONTROLLERS.get(base)
    return cls is not None and "model" in inspect.signature(cls.__init__).parameters


def train(
    algo: str | None = None,
    base: str | None = None,
    scenario: Any = None,
    timesteps: int = 100_000,
    seed: int | None = None,
    out: str | os.PathLike[str] = "runs/train",
    *,
    scenario_overrides: Sequence[str] | Mapping[str, Any] | None = None,
    hyperparams: Mapping[str, Any] | Sequence[str] | None = None,
    hyperparams_file: str | os.PathLike[str] | None = None,
    base_kwargs: Mapping[str, Any] | None = None,
    eval_freq: int = 10_000,
    eval_episodes: int = 1,
    eval_seed: int = 1000,
    resume: bool = False,
    progress_bar: bool = False,
    tensorboard: bool = True,
    verbose: int = 0,
    device: str = "cpu",
    callbacks: Sequence[Any] = (),
) -> TrainResult:
    """Train a residual (or from-scratch) agent and save it; see the module docstring for the files.

    Args:
        algo: ``"sac"`` (default), ``"td3"`` or ``"ppo"``.
        base: base controller name (``"rfac"`` default, ``"ctc"``, ``"pd"``, any of ``policies.NAMES``) or ``"none"``
            (learn the whole action: the from-scratch baseline). Model-based bases get the scenario's nominal model
            unless ``base_kwargs`` has ``model``.
        scenario: a scenario name, file, dict or :class:`~eval.scenarios.Scenario` (default ``"unmodeled"``).
        timesteps: total training env steps (residual decisions); with ``resume`` the new total.
        seed: seed of the model and the training env (default 0).
        out: run folder. It must not hold a run unless ``resume``.
        scenario_overrides: dotted scenario overrides (``["env.duration=2"]``).
        hyperparams: overrides of the hyperparameter file (dotted keys, see :func:`load_hyperparams`).
        hyperparams_file: another TOML file instead of ``eval/hyperparams/<algo>.toml``.
        base_kwargs: keywords for ``policies.make(base, env, ...)`` (e.g. ``{"order": 2}`` for rfac).
        eval_freq: evaluate (and checkpoint) every this many steps (0: only before and after training).
        eval_episodes: episodes per evaluation (env seeds ``eval_seed ...``).
        eval_seed: first seed of the evaluation episodes.
        resume: continue the run in ``out`` (its saved configuration is used; only ``timesteps`` may change).
        progress_bar: show SB3's progress bar.
        tensorboard: also write TensorBoard events (CSV is always written).
        verbose: 1 prints SB3's log tables and the evaluations.
        device: torch device (default ``"cpu"``).
        callbacks: extra SB3 callbacks.

    Returns:
        :class:`TrainResult` (also when interrupted: ``interrupted=True``, the checkpoint saved).

    Raises:
        ValueError: bad settings (unknown algorithm, base, hyperparameter; a run folder that already holds a run
            without ``resume``; ``resume`` with conflicting settings or nothing to resume).
    """
    import torch

    torch.set_num_threads(1)
    out = Path(out)
    cfg_path = out / "config.json"
    if isinstance(timesteps, bool) or not isinstance(timesteps, (int, np.integer)) or timesteps < 1:
        raise ValueError(f"timesteps must be an integer >= 1, got {timesteps!r}")
    for name, val, lo in (("eval_freq", eval_freq, 0), ("eval_episodes", eval_episodes, 1)):
        if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < lo:
            raise ValueError(f"{name} must be an integer >= {lo}, got {val!r}")
    if resume:
        if not cfg_path.is_file() or not (out / "last.zip").is_file():
            raise ValueError(f"--resume: {str(out)!r} holds no checkpoint (config.json and last.zip); "
                             f"start a new run without --resume")
        cfg = json.loads(cfg_path.read_text(encoding="utf-8"))
        given = {"algo": algo, "base": base, "seed": seed}
        conflicts = {k: (v, cfg.get(k)) for k, v in given.items() if v is not None and v != cfg.get(k)}
        if scenario is not None and (scenario if isinstance(scenario, str) else getattr(scenario, "name", None)) \
                not in (cfg["scenario"]["name"], cfg.get("scenario_spec")):
            conflicts["scenario"] = (scenario, cfg["scenario"]["name"])
        if conflicts or hyperparams or scenario_overrides or base_kwargs:
            detail = ", ".join(f"{k}: given {a!r}, saved {b!r}" for k, (a, b) in conflicts.items())
            raise ValueError(f"--resume continues the saved configuration of {str(out)!r}; only --timesteps may "
                             f"change ({detail or 'drop --hp/--set/--base-arg'})")
        scen = load_scenario(cfg["scenario"])
        cfg["timesteps"] = int(timesteps)
    else:
        if cfg_path.exists():
            raise ValueError(f"{str(out)!r} already holds a training run (config.json); continue it with --resume or "
                             f"choose another --out")
        algo = algo or "sac"
        base = base or "rfac"
        seed = 0 if seed is None else seed
        if algo not in ALGOS:
            raise ValueError(f"unknown algorithm {algo!r}; valid: {', '.join(ALGOS)}")
        import policies

        if base != "none" and base not in policies.NAMES:
            raise ValueError(f"unknown base controller {base!r}; valid: none, {', '.join(policies.NAMES)}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
        spec = "unmodeled" if scenario is None else scenario
        scen = load_scenario(spec, scenario_overrides) if scenario_overrides or not isinstance(spec, Scenario) else spec
        hp = load_hyperparams(algo, scen.name, hyperparams, hyperparams_file)
        residual = hp["scratch"] if base == "none" else hp["residual"]
        bkw = dict(base_kwargs or {})
        if base != "none" and _takes_model(base) and "model" not in bkw:
            bkw["model"] = scen.nominal_model()
        env_kwargs = scen.env_kwargs()
        cfg = {
            "algo": algo, "base": base, "seed": int(seed), "timesteps": int(timesteps),
            "scenario_spec": spec if isinstance(spec, str) else None,
            "scenario": scen.resolved(), "scenario_overrides": list(scenario_overrides or []) if not isinstance(
                scenario_overrides, Mapping) else dict(scenario_overrides),
            "hyperparams": hp, "hyperparams_file": str(hyperparams_file or hyperparams_path(algo)),
            "residual": residual, "base_kwargs": bkw, "env_kwargs": env_kwargs,
            "eval": {"freq": int(eval_freq), "episodes": int(eval_episodes), "seed": int(eval_seed)},
            "device": device, "versions": _versions(), "command": list(sys.argv),
            "created": _dt.datetime.now().isoformat(timespec="seconds"), "status": "created",
        }
        cfg = _clean(cfg)
        out.mkdir(parents=True, exist_ok=True)
    trainer = _Trainer(cfg, scen, out, device, verbose)
    trainer.base_kwargs = dict(cfg["base_kwargs"])
    return _run_training(trainer, resume, progress_bar, tensorboard, list(callbacks))


def _run_training(trainer: _Trainer, resume: bool, progress_bar: bool, tensorboard: bool,
                  extra_callbacks: list[Any]) -> TrainResult:
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    from policies.hybrid import build_model, zero_init_residual

    cfg, out = trainer.cfg, trainer.out
    algo, seed = cfg["algo"], int(cfg["seed"])
    hp = cfg["hyperparams"]
    renv = trainer.make_residual_env()
    trainer.settings = renv.settings()
    venv = DummyVecEnv([lambda: Monitor(renv)])
    model_kw = dict(hp["model"])
    policy = model_kw.pop("policy", "MlpPolicy")
    if "action_noise" in model_kw:
        model_kw["action_noise"] = _action_noise(model_kw["action_noise"])
    model = build_model(algo, venv, policy=policy, seed=seed, device=trainer.device, **model_kw)
    trainer.model = model
    if resume:
        state = json.loads((out / "trainer_state.json").read_text(encoding="utf-8"))
        _restore(model, out / "last.zip", trainer.device)
        model.num_timesteps = int(state["num_timesteps"])
        model._episode_num = int(state.get("episode_num", 0))
        if hasattr(model, "_n_updates"):
            model._n_updates = int(state.get("n_updates", 0))
        trainer.load_replay()
        trainer.evaluations = list(state.get("evaluations", []))
        bv = state.get("best_value")
        trainer.best_value = float(bv) if bv is not None else math.inf
        trainer.wall_before = float(state.get("wall_s", 0.0))
        model.set_random_seed(seed + model.num_timesteps)
    else:
        init = hp.get("init", {})
        if cfg["base"] != "none" and init.get("zero_init", True):
            zero_init_residual(model)
        lsb = init.get("log_std_bias")
        if lsb is not None:
            if algo != "sac":
                raise ValueError("init.log_std_bias applies to SAC only (PPO: policy_kwargs.log_std_init)")
            import torch

            with torch.no_grad():
                model.policy.actor.log_std.bias.fill_(float(lsb))
    runs = sorted((out / "logs").glob("run*")) if (out / "logs").is_dir() else []
    log_dir = out / "logs" / f"run{len(runs) + 1}"
    formats = ["csv"] + (["tensorboard"] if tensorboard else []) + (["stdout"] if trainer.verbose else [])
    model.set_logger(configure(str(log_dir), formats))
    trainer.write_config(status="running", log_dirs=[str(p.relative_to(out)) for p in runs + [log_dir]])
    remaining = int(cfg["timesteps"]) - int(model.num_timesteps)
    trainer.t_start = time.perf_counter()
    interrupted = False
    callbacks = _callbacks(trainer, int(cfg["eval"]["freq"])) + extra_callbacks
    try:
        with _sigterm_as_interrupt():
            if remaining > 0:
                model.learn(total_timesteps=remaining, callback=callbacks, progress_bar=progress_bar,
                            reset_num_timesteps=not resume, log_interval=4 if algo != "ppo" else 1)
            done_evals = [r["timesteps"] for r in trainer.evaluations]
            if not done_evals or max(done_evals) < model.num_timesteps:
                trainer.evaluate(model.logger)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        # save whatever happened (also on an unexpected error, so nothing trained is lost)
        trainer.save_checkpoint("last")
        trainer.write_config(status="interrupted" if interrupted else (
            "finished" if model.num_timesteps >= int(cfg["timesteps"]) else "failed"),
            num_timesteps=int(model.num_timesteps), wall_s=round(trainer.wall_s(), 2))
        with contextlib.suppress(Exception):
            model.logger.close()
        venv.close()
    best = out / "best.zip"
    return TrainResult(out_dir=out, last_path=out / "last.zip", best_path=best if best.is_file() else None,
                       config=trainer.cfg, num_timesteps=int(model.num_timesteps), wall_s=trainer.wall_s(),
                       interrupted=interrupted, evaluations=list(trainer.evaluations))


def _restore(model: Any, path: Path, device: str) -> None:
    """Weights and optimiser states (``set_parameters``: no unpickling) plus SAC's entropy coefficient."""
    from stable_baselines3.common.save_util import load_from_zip_file

    from policies.hybrid import read_agent_config

    read_agent_config(path)
    try:
        model.set_parameters(str(path), exact_match=True, device=device)
        _, _, variables = load_from_zip_file(str(path), load_data=False, device=device)
    except Exception as exc:  # noqa: BLE001
        raise ValueError(f"cannot resume from {str(path)!r}: {type(exc).__name__}: {exc}") from exc
    for name, value in (variables or {}).items():
        target = getattr(model, name, None)
        if target is not None and hasattr(target, "data"):
            target.data.copy_(value.data)


# -- command line -----------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``rfac-bench train``."""
    parser.description = (
        "Train a residual RL agent (Stable-Baselines3) on top of a controller: the base controller runs inside the "
        "env at 1 kHz, the agent learns a residual at --rate Hz (--base none: the whole action, from scratch). "
        "Writes config.json, last.zip, best.zip, evaluations.csv and logs/ (CSV + TensorBoard) into --out.")
    parser.add_argument("--algo", choices=ALGOS, default=None, help="RL algorithm (default: sac)")
    parser.add_argument("--base", default=None, metavar="|".join(BASES),
                        help="base controller (any controller name, or none = learn from scratch; default: rfac)")
    parser.add_argument("--base-arg", dest="base_args", action="append", default=[], metavar="KEY=VALUE",
                        help="keyword of the base controller, e.g. --base-arg order=2 (repeatable; TOML values)")
    parser.add_argument("--scenario", default=None, metavar="NAME|FILE", help="scenario (default: unmodeled)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a scenario value, e.g. --set env.duration=5 (repeatable)")
    parser.add_argument("--timesteps", type=int, default=100_000, metavar="N",
                        help="training env steps = residual decisions (default: 100000)")
    parser.add_argument("--seed", type=int, default=None, metavar="S", help="seed (default: 0)")
    parser.add_argument("--out", required=True, metavar="DIR", help="run folder (created; must be new unless --resume)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    h = parser.add_argument_group("hyperparameters (eval/hyperparams/<algo>.toml)")
    h.add_argument("--hp", dest="hp", action="append", default=[], metavar="KEY=VALUE",
                   help="override a hyperparameter, e.g. --hp learning_rate=1e-3 --hp policy_kwargs.net_arch=[256,256] "
                        "--hp residual.scale=1.0 (repeatable; TOML values)")
    h.add_argument("--hyperparams", default=None, metavar="FILE", help="another hyperparameter TOML file")
    h.add_argument("--scale", type=float, default=None, help="residual scale (N m per unit action, or fraction of "
                                                              "i_max with --units current)")
    h.add_argument("--units", choices=["torque", "current"], default=None, help="residual units")
    h.add_argument("--injection", choices=["reference", "output"], default=None, help="where the residual enters")
    h.add_argument("--rate", type=float, default=None, metavar="HZ", help="residual decisions per second")
    h.add_argument("--features", default=None, metavar="A,B,...", help="residual observation features "
                                                                       "(policies.residual.FEATURES)")
    h.add_argument("--reward", choices=["log", "linear", "env"], default=None, help="residual env reward")
    e = parser.add_argument_group("evaluation and logging")
    e.add_argument("--eval-freq", type=int, default=10_000, metavar="N", help="evaluate every N steps (default 10000)")
    e.add_argument("--eval-episodes", type=int, default=1, metavar="N", help="episodes per evaluation (default 1)")
    e.add_argument("--eval-seed", type=int, default=1000, metavar="S", help="first evaluation env seed (default 1000)")
    e.add_argument("--no-progress", action="store_true", help="no progress bar")
    e.add_argument("--no-tensorboard", action="store_true", help="CSV logs only")
    e.add_argument("--device", default="cpu", help="torch device (default cpu)")
    e.add_argument("-v", "--verbose", action="count", default=0, help="print SB3's logs and every evaluation")


def _kv(items: Sequence[str], what: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        keys, value = parse_override(item)
        if len(keys) != 1:
            raise ValueError(f"{what} {item!r} must be KEY=VALUE with a plain key")
        out[keys[0]] = value
    return out


def run(args: argparse.Namespace) -> int:
    """Run ``rfac-bench train``; returns the exit code (0 done, 130 interrupted with the checkpoint saved)."""
    hp: dict[str, Any] = {}
    for item in args.hp:
        keys, value = parse_override(item)
        hp[".".join(keys)] = value
    section = "scratch" if args.base == "none" else "residual"
    for flag, key in (("scale", "scale"), ("units", "units"), ("injection", "injection"), ("rate", "rate"),
                      ("reward", "reward")):
        v = getattr(args, flag)
        if v is not None:
            hp[f"{section}.{key}"] = v
    if args.features is not None:
        hp[f"{section}.features"] = [f.strip() for f in args.features.split(",") if f.strip()]
    result = train(args.algo, args.base, args.scenario, args.timesteps, args.seed, args.out,
                   scenario_overrides=args.overrides or None, hyperparams=hp or None,
                   hyperparams_file=args.hyperparams, base_kwargs=_kv(args.base_args, "--base-arg") or None,
                   eval_freq=args.eval_freq, eval_episodes=args.eval_episodes, eval_seed=args.eval_seed,
                   resume=args.resume, progress_bar=not args.no_progress, tensorboard=not args.no_tensorboard,
                   verbose=args.verbose, device=args.device)
    cfg = result.config
    print(f"{cfg['algo']} on base {cfg['base']}, scenario {cfg['scenario']['name']}: {result.num_timesteps} steps "
          f"in {result.wall_s:.0f} s -> {result.out_dir}")
    first = result.evaluations[0] if result.evaluations else None
    if first is not None and first["timesteps"] == 0:
        print(f"  before training ({'base alone' if cfg['base'] != 'none' else 'untrained'}): "
              f"ee_rms_mm = {first['ee_rms_mm']:.4f}")
    if result.last is not None:
        print(f"  last ({result.last['timesteps']} steps): ee_rms_mm = {result.last['ee_rms_mm']:.4f}   "
              f"{result.last_path}")
    if result.best is not None and result.best_path is not None:
        print(f"  best ({result.best['timesteps']} steps): ee_rms_mm = {result.best['ee_rms_mm']:.4f}   "
              f"{result.best_path}")
    if result.interrupted:
        print(f"interrupted: checkpoint saved to {result.last_path}; continue with "
              f"rfac-bench train --out {result.out_dir} --resume", file=sys.stderr)
        return 130
    return 0

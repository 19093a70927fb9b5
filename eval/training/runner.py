"""The training run: :func:`train` resolves the configuration (new or resumed), builds the model and learns.

A new run resolves everything into ``config.json`` first (algorithm, hyperparameters from
:mod:`.hyperparams`, residual settings, base keywords, the fully expanded scenario, seed, versions); a resumed
run reads it back and only the step budget may change. Everything is checked before the first step, and for a
new run before anything is written: the hyperparameters' keys, types and ranges, the step budget
(:func:`.hyperparams.check_budget`: PPO's rollouts and SAC/TD3's ``train_freq`` must divide it, so exactly
``timesteps`` steps are trained and SB3's progress bar total is the steps trained), and that the training env
(:mod:`.envs`) and the model can be built. The run folder is locked (:func:`eval.runs.lock_output_dir`) from
then until the run ends, so two ``train`` processes never write into one folder. :func:`_run_training`
restores the model (:mod:`.checkpoints`) or initialises the residual to zero, sets up SB3's logger
(``logs/runK/``, K counting the sessions), learns with the callbacks of :mod:`.callbacks`, runs the final
evaluation and, whatever happens (Ctrl-C, SIGTERM, an error), saves ``last.zip`` and the status.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import platform
import signal
import sys
import threading
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..runs import check_output_dir, lock_output_dir
from ..scenarios import Scenario, load_scenario
from .callbacks import make_callbacks as _callbacks
from .checkpoints import clean, save_checkpoint, write_config
from .checkpoints import resume as resume_run
from .envs import SuiteResidualEnv, SuiteSplit, base_kwargs_for, make_residual_env, split_suite
from .evaluation import BEST_METRIC, evaluate, finite, score_test
from .hyperparams import ALGOS, check_budget, hyperparams_path, load_hyperparams
from .hyperparams import action_noise as _action_noise
from .state import RunState

# _run_training looks ``_callbacks`` up here when it runs: patching ``eval.training.runner._callbacks`` changes the
# callbacks of every run (tests do). ``_action_noise`` keeps the name tests use.

__all__ = ["train", "TrainResult"]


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
        test: on a suite, the scores on the test suite (the content of ``test.json``, :func:`.evaluation.score_test`);
            None for a single-scenario run or an interrupted one.
    """

    out_dir: Path
    last_path: Path
    best_path: Path | None
    config: dict[str, Any]
    num_timesteps: int
    wall_s: float
    interrupted: bool
    evaluations: list[dict[str, Any]] = field(default_factory=list)
    test: dict[str, Any] | None = None

    @property
    def best(self) -> dict[str, Any] | None:
        """The evaluation row of the best checkpoint."""
        rows = [r for r in self.evaluations if finite(r.get(BEST_METRIC))]
        return min(rows, key=lambda r: r[BEST_METRIC]) if rows else None

    @property
    def last(self) -> dict[str, Any] | None:
        """The last evaluation row."""
        return self.evaluations[-1] if self.evaluations else None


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
    suite: Any = None,
    validation: int = 2,
    split_seed: int = 0,
    test_suite: Any = None,
    max_error_tolerance: float | None = 0.10,
) -> TrainResult:
    """Train a residual (or from-scratch) agent and save it; :mod:`eval.training` lists the files written.

    Args:
        algo: ``"sac"`` (default), ``"td3"`` or ``"ppo"``.
        base: base controller name (``"rfac"`` default, ``"ctc"``, ``"pd"``, any registered law or ``module:Class``), a tuned
            policy file (``*.toml`` written by ``rfac-bench tune``: its law and keywords, under ``base_kwargs``) or
            ``"none"`` (learn the whole action: the from-scratch baseline). Model-based bases get the scenario's
            nominal model unless ``base_kwargs`` has ``model``.
        scenario: a scenario name, file, dict or :class:`~eval.scenarios.Scenario` (default ``"unmodeled"``).
        timesteps: total training env steps (residual decisions); with ``resume`` the new total. Exactly this
            many are trained: PPO's rollout ``n_steps`` (SAC/TD3's ``train_freq`` steps) must divide the steps
            still to train (:func:`~.hyperparams.check_budget`).
        seed: seed of the model and the training env (default 0).
        out: run folder. It must not hold a run unless ``resume``; it is locked while the run lasts.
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
        suite: train on a suite instead of one scenario (a name, file, dict or :class:`eval.suites.Suite`;
            ``scenario`` and ``scenario_overrides`` must then be None): every training episode runs on a member
            drawn at random from the training part of the split (:func:`~.envs.split_suite`), the periodic
            evaluations (and so ``best.zip``) use the ``validation`` held-out members, and at the end ``best.zip``
            (``last.zip`` without one) and the base alone are scored on every member of ``test_suite``
            (``test.json``, ``test.md``; :mod:`.scoring`).
        validation: members held out of ``suite`` for checkpoint selection (1 .. members - 1).
        split_seed: seed of the split (the same for every training seed, so seeds share one split).
        test_suite: the suite the reported numbers come from (default ``"test"``); it must be disjoint from
            ``suite`` (:func:`eval.suites.check_disjoint`).
        max_error_tolerance: on a suite with a base, a checkpoint becomes ``best.zip`` only if its max error after
            the transient on every validation member is at most ``1 + max_error_tolerance`` times the base alone's
            (default 0.10; None: the RMS error alone decides). Without a base or a suite it does not apply.

    Returns:
        :class:`TrainResult` (also when interrupted: ``interrupted=True``, the checkpoint saved).

    Raises:
        ValueError: bad settings, all found before the first training step (for a new run, before anything is
            written): unknown algorithm or base; a hyperparameter unknown, of the wrong type or out of range (the
            message names the key); a step budget that is not a whole number of PPO rollouts or SAC/TD3
            collection rounds; a run folder that already holds a run without ``resume``; ``resume`` with
            conflicting settings or nothing to resume; a suite with ``scenario`` or overrides, a bad ``validation``,
            a test suite that overlaps the training suite. :class:`eval.runs.RunFolderError` (a ValueError): the
            run folder is not a folder, not writable, or in use by another process.

    Warns:
        UserWarning: SAC/TD3 with ``learning_starts >= timesteps`` (the agent would never learn), or a
            ``train_freq`` counted in episodes (the budget ends with a whole episode).
        RuntimeWarning: the scenario's after-transient window is empty (every evaluation's ``ee_rms_mm`` is NaN,
            so no ``best.zip`` is written).
    """
    import torch

    torch.set_num_threads(1)
    out = Path(out)
    if isinstance(timesteps, bool) or not isinstance(timesteps, (int, np.integer)) or timesteps < 1:
        raise ValueError(f"timesteps must be an integer >= 1, got {timesteps!r}")
    for name, val, lo in (("eval_freq", eval_freq, 0), ("eval_episodes", eval_episodes, 1)):
        if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < lo:
            raise ValueError(f"{name} must be an integer >= {lo}, got {val!r}")
    extra = list(callbacks)
    if resume:
        _require_checkpoint(out)
        with lock_output_dir(out):  # read the saved run only once no other process writes it
            cfg, scen, done = _resumed_config(
                out,
                algo,
                base,
                scenario,
                timesteps,
                seed,
                bool(hyperparams or scenario_overrides or base_kwargs or suite is not None or test_suite is not None),
            )
            split, tests = _saved_split(cfg)
            run = RunState(cfg, scen, out, device, verbose, split, tests)
            _warn_settings(run, done)
            built = _build(run)
            with contextlib.closing(built[1]):
                return _run_training(run, built, True, progress_bar, tensorboard, extra)
    split, tests = _new_split(suite, validation, split_seed, test_suite, scenario, scenario_overrides)
    cfg, scen = _new_config(
        out,
        algo,
        base,
        scenario,
        timesteps,
        seed,
        scenario_overrides,
        hyperparams,
        hyperparams_file,
        base_kwargs,
        eval_freq,
        eval_episodes,
        eval_seed,
        device,
        split,
        tests,
        max_error_tolerance,
    )
    run = RunState(cfg, scen, out, device, verbose, split, tests)
    _warn_settings(run, 0)
    built = _build(run)  # before the folder is created: a setting that cannot be built leaves nothing behind
    with contextlib.ExitStack() as stack:
        stack.callback(built[1].close)
        check_output_dir(out, resume=False, marker="config.json")  # creates it (or: not a folder, not writable)
        stack.enter_context(lock_output_dir(out))
        _refuse_existing_run(out)  # another process may have started a run here since _new_config looked
        return _run_training(run, built, False, progress_bar, tensorboard, extra)


def _refuse_existing_run(out: Path) -> None:
    """A new run never goes into a folder that already holds one (``config.json``)."""
    if (out / "config.json").exists():
        raise ValueError(
            f"{str(out)!r} already holds a training run (config.json); continue it with "
            f"`rfac-bench train --out {out} --resume --timesteps N` (Python: train(out=..., resume=True, "
            f"timesteps=N); N the new total), or choose another --out"
        )


def _require_checkpoint(out: Path) -> None:
    if not (out / "config.json").is_file() or not (out / "last.zip").is_file():
        raise ValueError(
            f"--resume: {str(out)!r} holds no checkpoint (config.json and last.zip); start a new run without --resume"
        )


def _warn_settings(run: RunState, done: int) -> None:
    """Warn about settings that train but not usefully (:func:`check_budget`'s warnings; an empty metric window)."""
    cfg, scen = run.cfg, run.scen
    for msg in check_budget(cfg["algo"], cfg["hyperparams"]["model"], int(cfg["timesteps"]), done):
        warnings.warn(msg, UserWarning, stacklevel=3)
    if scen.transient >= scen.duration:
        warnings.warn(
            f"scenario {scen.name!r}: the after-transient window is empty (transient {scen.transient:.4g} s >= "
            f"duration {scen.duration:.4g} s): every evaluation's {BEST_METRIC} is NaN, so no best.zip will be "
            f"written; set --set metrics.transient=SECONDS",
            RuntimeWarning,
            stacklevel=3,
        )


def _new_split(
    suite: Any,
    validation: int,
    split_seed: int,
    test_suite: Any,
    scenario: Any,
    scenario_overrides: Any,
) -> tuple[SuiteSplit | None, Any]:
    """The split of a new suite run and its test suite (None, None for a single-scenario run), all checked."""
    if suite is None:
        if test_suite is not None:
            raise ValueError("test_suite (--test-suite) applies to training on a suite; give suite (--suite) too")
        return None, None
    if scenario is not None or scenario_overrides:
        raise ValueError(
            "give a scenario (--scenario, --set) or a suite (--suite), not both: on a suite every episode runs on "
            "one of its members"
        )
    from ..suites import check_disjoint, load_suite

    train_suite = load_suite(suite)
    tests = load_suite("test" if test_suite is None else test_suite)
    check_disjoint(train_suite, tests)
    return split_suite(train_suite, validation, split_seed), tests


def _saved_split(cfg: Mapping[str, Any]) -> tuple[SuiteSplit | None, Any]:
    """The split and test suite of a saved suite run, rebuilt from ``config.json`` (same members, checked)."""
    saved = cfg.get("suite")
    if not saved:
        return None, None
    from ..suites import load_suite

    train_suite, tests = load_suite(saved["spec"]), load_suite(saved["test"]["spec"])
    for s, digest in ((train_suite, saved["digest"]), (tests, saved["test"]["digest"])):
        if s.digest() != digest:
            raise ValueError(
                f"--resume: suite {s.name!r} rebuilt from config.json has digest {s.digest()}, not the saved {digest}"
            )
    split = SuiteSplit(train_suite, tuple(saved["train"]), tuple(saved["validation"]), int(saved["split_seed"]))
    return split, tests


def _resumed_config(
    out: Path, algo: str | None, base: str | None, scenario: Any, timesteps: int, seed: int | None, changes: bool
) -> tuple[dict[str, Any], Scenario, int]:
    """The saved configuration of the run in ``out`` with the new ``timesteps`` and the steps already trained;
    anything else given must match, and the budget must fit (:func:`check_budget`)."""
    _require_checkpoint(out)
    cfg = json.loads((out / "config.json").read_text(encoding="utf-8"))
    given = {"algo": algo, "base": base, "seed": seed}
    conflicts = {k: (v, cfg.get(k)) for k, v in given.items() if v is not None and v != cfg.get(k)}
    if scenario is not None and (scenario if isinstance(scenario, str) else getattr(scenario, "name", None)) not in (
        cfg["scenario"]["name"],
        cfg.get("scenario_spec"),
    ):
        conflicts["scenario"] = (scenario, cfg["scenario"]["name"])
    if conflicts or changes:
        detail = ", ".join(f"{k}: given {a!r}, saved {b!r}" for k, (a, b) in conflicts.items())
        raise ValueError(
            f"--resume continues the saved configuration of {str(out)!r}; only --timesteps may "
            f"change ({detail or 'drop --hp/--set/--base-arg'})"
        )
    scen = load_scenario(cfg["scenario"])
    state_path = out / "trainer_state.json"
    state = json.loads(state_path.read_text(encoding="utf-8")) if state_path.is_file() else {}
    done = int(state.get("num_timesteps", cfg.get("num_timesteps", 0)) or 0)
    check_budget(cfg["algo"], cfg["hyperparams"]["model"], int(timesteps), done)
    cfg["timesteps"] = int(timesteps)
    return cfg, scen, done


def _new_config(
    out: Path,
    algo: str | None,
    base: str | None,
    scenario: Any,
    timesteps: int,
    seed: int | None,
    scenario_overrides: Sequence[str] | Mapping[str, Any] | None,
    hyperparams: Mapping[str, Any] | Sequence[str] | None,
    hyperparams_file: str | os.PathLike[str] | None,
    base_kwargs: Mapping[str, Any] | None,
    eval_freq: int,
    eval_episodes: int,
    eval_seed: int,
    device: str,
    split: SuiteSplit | None = None,
    tests: Any = None,
    max_error_tolerance: float | None = None,
) -> tuple[dict[str, Any], Scenario]:
    """The resolved and checked configuration of a new run in ``out`` (``config.json``, status ``"created"``)."""
    _refuse_existing_run(out)
    algo = algo or "sac"
    base = base or "rfac"
    seed = 0 if seed is None else seed
    base_file = None
    from ..policy_files import is_tuned_file, load_tuned

    if str(base).endswith(".toml") and not is_tuned_file(base):
        raise ValueError(f"base: tuned policy file {str(base)!r} does not exist")
    if is_tuned_file(base):
        base_file = str(base)
        law, tuned = load_tuned(base)
        base, base_kwargs = law, {**tuned, **dict(base_kwargs or {})}
    if algo not in ALGOS:
        raise ValueError(f"unknown algorithm {algo!r}; valid: {', '.join(ALGOS)}")
    import policies

    if base != "none":
        from policies.registry import is_class_path

        if base not in policies.names() and not is_class_path(base):
            raise ValueError(
                f"unknown base controller {base!r}; valid: none, {', '.join(policies.names())} or module:Class"
            )
        policies.get_class(base)  # a plugin that does not load, a bad module:Class: ValueError naming it
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    if max_error_tolerance is not None and (
        isinstance(max_error_tolerance, bool)
        or not isinstance(max_error_tolerance, (int, float))
        or not 0 <= max_error_tolerance < 100
    ):
        raise ValueError(f"max_error_tolerance must be None or a fraction in [0, 100), got {max_error_tolerance!r}")
    if split is not None:
        spec: Any = None
        scen = split.members("train")[0].scenario
        hp = load_hyperparams(algo, split.suite.name, hyperparams, hyperparams_file)
    else:
        spec = "unmodeled" if scenario is None else scenario
        scen = load_scenario(spec, scenario_overrides) if scenario_overrides or not isinstance(spec, Scenario) else spec
        hp = load_hyperparams(algo, scen.name, hyperparams, hyperparams_file)
    check_budget(algo, hp["model"], int(timesteps))
    residual = hp["scratch"] if base == "none" else hp["residual"]
    cfg = {
        "algo": algo,
        "base": base,
        "seed": int(seed),
        "timesteps": int(timesteps),
        "scenario_spec": spec if isinstance(spec, str) else None,
        "scenario": scen.resolved(),
        "scenario_overrides": list(scenario_overrides or [])
        if not isinstance(scenario_overrides, Mapping)
        else dict(scenario_overrides),
        "hyperparams": hp,
        "hyperparams_file": str(hyperparams_file or hyperparams_path(algo)),
        "residual": residual,
        "base_file": base_file,
        # on a suite every member gets its own nominal model (model-based bases), so none is stored
        "base_kwargs": dict(base_kwargs or {}) if split is not None else base_kwargs_for(base, scen, base_kwargs),
        "suite": None
        if split is None
        else {
            "name": split.suite.name,
            "spec": split.suite.to_dict(),
            "digest": split.suite.digest(),
            "train": list(split.train),
            "validation": list(split.validation),
            "split_seed": split.seed,
            "test": {"name": tests.name, "spec": tests.to_dict(), "digest": tests.digest()},
        },
        "env_kwargs": scen.env_kwargs(),
        "eval": {
            "freq": int(eval_freq),
            "episodes": int(eval_episodes),
            "seed": int(eval_seed),
            # the checkpoint rule applies on a suite with a base (None: the RMS error alone picks best.zip)
            "max_error_tolerance": None
            if split is None or base == "none" or max_error_tolerance is None
            else float(max_error_tolerance),
        },
        "device": device,
        "versions": _versions(),
        "command": list(sys.argv),
        "created": _dt.datetime.now().isoformat(timespec="seconds"),
        "status": "created",
    }
    return clean(cfg), scen


def _build(run: RunState) -> tuple[Any, Any, Any]:
    """``(residual env, vec env, model)`` of ``run``; a setting that cannot be built raises ``ValueError``."""
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    from policies.hybrid import build_model

    cfg = run.cfg
    section = "scratch" if cfg["base"] == "none" else "residual"
    try:
        if run.split is None:
            renv = make_residual_env(run.scen, run.base, run.residual_kwargs, run.base_kwargs)
        else:
            renv = SuiteResidualEnv(run.train_scenarios(), run.base, run.residual_kwargs, run.base_kwargs)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"hyperparameters [{section}] (ResidualEnv keywords) or --base-arg: {exc}") from exc
    run.settings = renv.settings()
    venv = DummyVecEnv([lambda: Monitor(renv)])
    model_kw = dict(cfg["hyperparams"]["model"])
    policy = model_kw.pop("policy", "MlpPolicy")
    try:
        if "action_noise" in model_kw:
            model_kw["action_noise"] = _action_noise(model_kw["action_noise"])
        if isinstance(model_kw.get("train_freq"), list):  # TOML [1, "episode"]: SB3 takes only a tuple
            model_kw["train_freq"] = tuple(model_kw["train_freq"])
        model = build_model(cfg["algo"], venv, policy=policy, seed=int(cfg["seed"]), device=run.device, **model_kw)
    except (TypeError, ValueError, AssertionError, KeyError) as exc:
        venv.close()
        raise ValueError(
            f"cannot build the {cfg['algo']} model from its hyperparameters ({type(exc).__name__}: {exc})"
        ) from exc
    return renv, venv, model


def _run_training(
    run: RunState,
    built: tuple[Any, Any, Any],
    resume: bool,
    progress_bar: bool,
    tensorboard: bool,
    extra_callbacks: list[Any],
) -> TrainResult:
    """Restore or initialise the built model, learn, evaluate, save (the caller holds the folder's lock and
    closes the env)."""
    from stable_baselines3.common.logger import configure

    cfg, out = run.cfg, run.out
    algo = cfg["algo"]
    hp = cfg["hyperparams"]
    model = built[2]
    run.model = model
    if resume:
        resume_run(run)
    else:
        _initialise(model, algo, cfg["base"], hp.get("init", {}))
    runs = sorted((out / "logs").glob("run*")) if (out / "logs").is_dir() else []
    log_dir = out / "logs" / f"run{len(runs) + 1}"
    formats = ["csv"] + (["tensorboard"] if tensorboard else []) + (["stdout"] if run.verbose else [])
    model.set_logger(configure(str(log_dir), formats))
    write_config(run, status="running", log_dirs=[str(p.relative_to(out)) for p in runs + [log_dir]])
    remaining = int(cfg["timesteps"]) - int(model.num_timesteps)
    run.t_start = time.perf_counter()
    interrupted = False
    test: dict[str, Any] | None = None
    callbacks = _callbacks(run, int(cfg["eval"]["freq"])) + extra_callbacks
    try:
        with _sigterm_as_interrupt():
            if remaining > 0:
                model.learn(
                    total_timesteps=remaining,
                    callback=callbacks,
                    progress_bar=progress_bar,
                    reset_num_timesteps=not resume,
                    log_interval=4 if algo != "ppo" else 1,
                )
            done_evals = [r["timesteps"] for r in run.evaluations]
            if not done_evals or max(done_evals) < model.num_timesteps:
                evaluate(run, model.logger)
            if run.split is not None and model.num_timesteps >= int(cfg["timesteps"]):
                save_checkpoint(run, "last")  # the test scores the saved files
                test = score_test(run)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        # save whatever happened (also on an unexpected error, so nothing trained is lost)
        save_checkpoint(run, "last")
        write_config(
            run,
            status="interrupted"
            if interrupted
            else ("finished" if model.num_timesteps >= int(cfg["timesteps"]) else "failed"),
            num_timesteps=int(model.num_timesteps),
            wall_s=round(run.wall_s(), 2),
        )
        with contextlib.suppress(Exception):
            model.logger.close()
    best = out / "best.zip"
    return TrainResult(
        out_dir=out,
        last_path=out / "last.zip",
        best_path=best if best.is_file() else None,
        config=run.cfg,
        num_timesteps=int(model.num_timesteps),
        wall_s=run.wall_s(),
        interrupted=interrupted,
        evaluations=list(run.evaluations),
        test=test,
    )


def _initialise(model: Any, algo: str, base: str, init: Mapping[str, Any]) -> None:
    """A new run's model: the residual output zeroed (with a base, unless ``init.zero_init`` is false) and
    SAC's ``init.log_std_bias``."""
    from policies.hybrid import zero_init_residual

    if base != "none" and init.get("zero_init", True):
        zero_init_residual(model)
    lsb = init.get("log_std_bias")
    if lsb is not None:
        if algo != "sac":
            raise ValueError("init.log_std_bias applies to SAC only (PPO: policy_kwargs.log_std_init)")
        import torch

        with torch.no_grad():
            model.policy.actor.log_std.bias.fill_(float(lsb))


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

    return {
        "python": platform.python_version(),
        "stable_baselines3": stable_baselines3.__version__,
        "torch": torch.__version__,
        "gymnasium": gymnasium.__version__,
        "numpy": np.__version__,
    }

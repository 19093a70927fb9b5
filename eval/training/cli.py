"""``rfac-bench train``: the options (:func:`add_arguments`) and :func:`run`, a thin layer over :func:`.runner.train`.

The shortcuts ``--scale``, ``--units``, ``--injection``, ``--rate``, ``--features`` and ``--reward`` are
``--hp residual.<key>=...`` (``scratch.<key>`` with ``--base none``).
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from ..scenarios import parse_override
from .hyperparams import ALGOS
from .runner import train

__all__ = ["BASES", "add_arguments", "run", "hp_items"]

#: Base controllers shown by the command line's help
#: (a metavar: any registered law or ``module:Class`` works).
BASES: tuple[str, ...] = ("rfac", "ctc", "pd", "none")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``rfac-bench train``."""
    parser.description = (
        "Train a residual RL agent (Stable-Baselines3) on top of a controller: the base controller runs inside the "
        "env at 1 kHz, the agent learns a residual at --rate Hz (--base none: the whole action, from scratch). "
        "Writes config.json, last.zip, best.zip, evaluations.csv and logs/ (CSV + TensorBoard) into --out."
    )
    parser.add_argument("--algo", choices=ALGOS, default=None, help="RL algorithm (default: sac)")
    parser.add_argument(
        "--base",
        default=None,
        metavar="|".join(BASES) + "|FILE.toml",
        help="base controller (any controller name, a tuned policy file from rfac-bench tune, or none = learn from "
        "scratch; default: rfac)",
    )
    parser.add_argument(
        "--base-arg",
        dest="base_args",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="keyword of the base controller, e.g. --base-arg order=2 (repeatable; TOML values)",
    )
    parser.add_argument("--scenario", default=None, metavar="NAME|FILE", help="scenario (default: unmodeled)")
    parser.add_argument(
        "--suite",
        default=None,
        metavar="NAME|FILE",
        help="train on a suite instead of one scenario (e.g. tune): a member drawn per episode, best.zip chosen on "
        "--validation held-out members, the result scored on --test-suite (test.md)",
    )
    parser.add_argument(
        "--validation",
        type=int,
        default=2,
        metavar="K",
        help="with --suite: members held out for checkpoint selection (default 2)",
    )
    parser.add_argument(
        "--split-seed", type=int, default=0, metavar="S", help="with --suite: seed of the split (default 0)"
    )
    parser.add_argument(
        "--max-error-tolerance",
        type=float,
        default=0.10,
        metavar="F",
        help="with --suite and a base: best.zip only from checkpoints whose max error on every validation member is "
        "at most (1 + F) x the base alone's (default 0.10; a negative value switches the rule off)",
    )
    parser.add_argument(
        "--test-suite",
        default=None,
        metavar="NAME|FILE",
        help="with --suite: the held-out suite the result is scored on (default: test; must be disjoint)",
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a scenario value, e.g. --set env.duration=5 (repeatable)",
    )
    parser.add_argument(
        "--timesteps",
        type=int,
        default=100_000,
        metavar="N",
        help="training env steps = residual decisions (default: 100000); exactly this many are trained, so it must "
        "be a multiple of PPO's n_steps (SAC/TD3: of train_freq)",
    )
    parser.add_argument("--seed", type=int, default=None, metavar="S", help="seed (default: 0)")
    parser.add_argument(
        "--out",
        required=True,
        metavar="DIR",
        help="run folder (created; must be new unless --resume; locked while training)",
    )
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    m = parser.add_argument_group("several seeds (eval.training.seeds, on the sweep engine)")
    m.add_argument(
        "--seeds",
        type=int,
        nargs="+",
        default=None,
        metavar="S",
        help="train once per seed into --out/seed-<S> as tasks of Ray (or --engine), then aggregate the final and "
        "best evaluations into --out/seeds.md (mean and range; a 95 %% interval from 8 seeds on) (instead of --seed; a seed folder that holds a run "
        "is resumed)",
    )
    m.add_argument("--jobs", type=int, default=None, metavar="N", help="with --seeds: CPUs / parallel seeds")
    m.add_argument("--address", default=None, metavar="ADDR", help="with --seeds: an existing Ray cluster")
    m.add_argument("--engine", choices=("ray", "process", "serial"), default=None, help="with --seeds: the engine")
    h = parser.add_argument_group("hyperparameters (eval/hyperparams/<algo>.toml)")
    h.add_argument(
        "--hp",
        dest="hp",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a hyperparameter, e.g. --hp learning_rate=1e-3 --hp policy_kwargs.net_arch=[256,256] "
        "--hp residual.scale=1.0 (repeatable; TOML values)",
    )
    h.add_argument("--hyperparams", default=None, metavar="FILE", help="another hyperparameter TOML file")
    h.add_argument(
        "--scale",
        type=float,
        default=None,
        help="residual scale (N m per unit action, or fraction of i_max with --units current)",
    )
    h.add_argument("--units", choices=["torque", "current"], default=None, help="residual units")
    h.add_argument("--injection", choices=["reference", "output"], default=None, help="where the residual enters")
    h.add_argument("--rate", type=float, default=None, metavar="HZ", help="residual decisions per second")
    h.add_argument(
        "--features", default=None, metavar="A,B,...", help="residual observation features (policies.residual.FEATURES)"
    )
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


def hp_items(items: Sequence[str]) -> dict[str, Any]:
    """``--hp KEY=VALUE`` items as dotted keys -> values (TOML values)."""
    hp: dict[str, Any] = {}
    for item in items:
        keys, value = parse_override(item)
        hp[".".join(keys)] = value
    return hp


def _hyperparam_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """``--hp`` items and the residual shortcuts as dotted keys -> values."""
    hp = hp_items(args.hp)
    section = "scratch" if args.base == "none" else "residual"
    for flag, key in (
        ("scale", "scale"),
        ("units", "units"),
        ("injection", "injection"),
        ("rate", "rate"),
        ("reward", "reward"),
    ):
        v = getattr(args, flag)
        if v is not None:
            hp[f"{section}.{key}"] = v
    if args.features is not None:
        hp[f"{section}.features"] = [f.strip() for f in args.features.split(",") if f.strip()]
    return hp


@contextlib.contextmanager
def _plain_warnings() -> Iterator[None]:
    """Show the warnings :func:`train` raises about the settings (attributed to this module's call, stacklevel)
    as ``rfac-bench train: warning: ...`` instead of Python's file:line format; others as usual."""
    with warnings.catch_warnings():
        show = warnings.showwarning

        def showwarning(message: Any, category: Any, filename: str, lineno: int, *rest: Any, **kw: Any) -> None:
            if filename == __file__:
                print(f"rfac-bench train: warning: {message}", file=sys.stderr)
            else:
                show(message, category, filename, lineno, *rest, **kw)

        warnings.showwarning = showwarning
        yield


def run(args: argparse.Namespace) -> int:
    """Run ``rfac-bench train``; returns the exit code (0 done, 130 interrupted with the checkpoint saved)."""
    if args.suite is None and (args.validation != 2 or args.split_seed != 0):
        raise ValueError("--validation and --split-seed apply to training on a suite; give --suite")
    hp = _hyperparam_overrides(args)
    if args.seeds is not None:
        return _train_seeds(args, hp)
    if args.jobs is not None or args.address is not None or args.engine is not None:
        raise ValueError("--jobs, --address and --engine apply to --seeds (several training seeds); give --seeds")
    if args.out is not None:  # another command's folder is refused before anything is built
        from ..runs import claim_output_dir

        claim_output_dir(args.out, "train", resume=args.resume, write=False, create=False)
    with _plain_warnings():
        result = _train(args, hp)
    return _report(result)


def _train_seeds(args: argparse.Namespace, hp: dict[str, Any]) -> int:
    from .seeds import train_seeds

    if args.seed is not None:
        raise ValueError("give --seed (one run) or --seeds (several), not both")
    if args.resume:
        raise ValueError("--seeds resumes every seed folder that holds a run by itself; drop --resume")
    if args.jobs is not None and args.jobs < 1:
        raise ValueError(f"--jobs must be an integer >= 1, got {args.jobs}")
    import os

    if args.address is None and args.jobs is not None and args.jobs > (os.cpu_count() or 1):
        raise ValueError(
            f"--jobs {args.jobs} is more than this machine's {os.cpu_count() or 1} CPUs; without --address give at "
            f"most --jobs {os.cpu_count() or 1}"
        )
    from ..runs import claim_output_dir, config_digest

    config = {k: (str(v) if isinstance(v, Path) else v) for k, v in _run_kwargs(args, hp).items()}
    # rerun with the same options: the finished seeds are reused; with other options it is refused, naming them
    claim_output_dir(args.out, "train-seeds", resume=True, digest=config_digest(config), config=config, argv=sys.argv)
    with _plain_warnings():
        info = train_seeds(
            args.seeds,
            args.out,
            jobs=args.jobs,
            address=args.address,
            engine=args.engine,
            **_run_kwargs(args, hp),
            progress_bar=False,
        )
    text = (Path(args.out) / "seeds.md").read_text(encoding="utf-8")
    print(text, end="")
    return 1 if any(r.get("error") for r in info["rows"]) or len(info["rows"]) < len(args.seeds) else 0


def _run_kwargs(args: argparse.Namespace, hp: dict[str, Any]) -> dict[str, Any]:
    """The keywords of :func:`train` a run takes from the options (all but the seed, the folder and the display)."""
    return dict(
        algo=args.algo,
        base=args.base,
        scenario=args.scenario,
        timesteps=args.timesteps,
        scenario_overrides=args.overrides or None,
        hyperparams=hp or None,
        hyperparams_file=args.hyperparams,
        base_kwargs=_kv(args.base_args, "--base-arg") or None,
        suite=args.suite,
        validation=args.validation,
        split_seed=args.split_seed,
        test_suite=args.test_suite,
        max_error_tolerance=None if args.max_error_tolerance < 0 else args.max_error_tolerance,
        eval_freq=args.eval_freq,
        eval_episodes=args.eval_episodes,
        eval_seed=args.eval_seed,
        tensorboard=not args.no_tensorboard,
        device=args.device,
    )


def _train(args: argparse.Namespace, hp: dict[str, Any]) -> Any:
    return train(
        seed=args.seed,
        out=args.out,
        resume=args.resume,
        progress_bar=not args.no_progress,
        verbose=args.verbose,
        **_run_kwargs(args, hp),
    )


def _report(result: Any) -> int:
    cfg = result.config
    where = (
        f"suite {cfg['suite']['name']} ({len(cfg['suite']['train'])} members; validation: "
        f"{', '.join(cfg['suite']['validation'])})"
        if cfg.get("suite")
        else f"scenario {cfg['scenario']['name']}"
    )
    print(
        f"{cfg['algo']} on base {cfg['base']}, {where}: {result.num_timesteps} steps in {result.wall_s:.0f} s "
        f"-> {result.out_dir}"
    )
    first = result.evaluations[0] if result.evaluations else None
    if first is not None and first["timesteps"] == 0:
        print(
            f"  before training ({'base alone' if cfg['base'] != 'none' else 'untrained'}): "
            f"ee_rms_mm = {first['ee_rms_mm']:.4f}"
        )
    if result.last is not None:
        print(
            f"  last ({result.last['timesteps']} steps): ee_rms_mm = {result.last['ee_rms_mm']:.4f}   "
            f"{result.last_path}"
        )
    if result.best is not None and result.best_path is not None:
        print(
            f"  best ({result.best['timesteps']} steps): ee_rms_mm = {result.best['ee_rms_mm']:.4f}   "
            f"{result.best_path}"
        )
    if result.test is not None:
        print((result.out_dir / "test.md").read_text(encoding="utf-8"), end="")
    if result.interrupted:
        print(
            f"interrupted: checkpoint saved to {result.last_path}; continue with "
            f"rfac-bench train --out {result.out_dir} --resume",
            file=sys.stderr,
        )
        return 130
    return 0

"""``rfac-bench identify``: the argparse options (:func:`add_arguments`) and the run (:func:`run`).

Argument handling only: the procedure is :func:`~eval.identification.experiment.run_identification`, the
reports are :mod:`eval.identification.report`. Writes ``table1.md``, ``identification.json``,
``identified.json`` and ``params/<method>.json`` to the output folder.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rfac_gym.io import atomic_write_text as _atomic_write_text
from rfac_gym.model import ArmParams

from .excitation import ExcitationLimits
from .experiment import load_arm_file, run_identification
from .report import DEFAULT_METHODS, METHODS, _report_markdown, _report_text, parse_method
from .signals import LowPass

__all__ = ["PAPER_NOISY_SENSORS", "add_arguments", "run"]

#: Sensor noise of the shipped ``paper-noisy`` scenario (``eval/scenarios/paper-noisy.toml``).
PAPER_NOISY_SENSORS: dict[str, float] = {"encoder_resolution": 2 * math.pi / 65536, "qd_noise_std": 0.02}

_SENSOR_KEYS = ("q_noise_std", "qd_noise_std", "encoder_resolution")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``rfac-bench identify`` (the paper's procedure on the default arm with no options)."""
    parser.description = (
        "Identify the arm's 12 lumped coefficients (paper Sec. IV, eq. 24-25, Table I) from the regressor-free "
        "adaptive controller's phi_hat, next to the standard torque-based IDIM; prints Table I and writes "
        "Markdown, JSON and parameter files that `policies.make('ctc', env, model=FILE)` loads."
    )
    g = parser.add_argument_group("scenario")
    g.add_argument(
        "--scenario",
        default=None,
        metavar="NAME|FILE",
        help="take the true arm and the sensor settings (noise, dt) from a scenario (e.g. paper, "
        "paper-noisy); the trajectory is replaced by the excitation",
    )
    g.add_argument(
        "--arm",
        default=None,
        metavar="FILE",
        help="TOML (or JSON) file of ArmParams fields for the simulated arm (top level, [arm] or "
        "[env.arm]); overrides the scenario's arm",
    )
    g.add_argument(
        "--noisy",
        action="store_true",
        help="add the paper-noisy sensors (encoder 2 pi/2^16 rad, velocity noise 0.02 rad/s)",
    )
    g.add_argument("--q-noise-std", type=float, default=None, metavar="RAD", help="joint-angle noise std [rad]")
    g.add_argument("--qd-noise-std", type=float, default=None, metavar="RAD_S", help="joint-velocity noise std [rad/s]")
    g.add_argument(
        "--encoder-resolution", type=float, default=None, metavar="RAD", help="angle quantisation step [rad]"
    )
    g.add_argument("--seed", type=int, default=0, help="seed of the sensor noise and the excitation start")
    e = parser.add_argument_group("excitation (eq. 24)")
    e.add_argument(
        "--excitation",
        choices=["circle+fourier", "fourier", "circle"],
        default="circle+fourier",
        help="Fourier series on the paper's circle (default, as the paper), alone, or the circle only",
    )
    e.add_argument(
        "--no-optimize",
        action="store_true",
        help="do not optimise the Fourier coefficients for the regressor's condition number",
    )
    e.add_argument("--harmonics", type=int, default=5, help="harmonics N of eq. 24 (default 5)")
    e.add_argument(
        "--omega-f",
        type=float,
        default=2 * math.pi * 0.2,
        metavar="RAD_S",
        help="base frequency of eq. 24 [rad/s] (default 2 pi 0.2)",
    )
    e.add_argument(
        "--current-fraction",
        type=float,
        default=0.7,
        metavar="F",
        help="feed-forward current limit of the design as a fraction of i_max (default 0.7)",
    )
    e.add_argument("--duration", type=float, default=12.0, metavar="S", help="experiment length [s] (default 12)")
    e.add_argument(
        "--transient", type=float, default=2.0, metavar="S", help="discarded start of the experiment [s] (default 2)"
    )
    c = parser.add_argument_group("controller")
    c.add_argument("--order", type=int, default=1, help="order m of the rfac update law (default 1, the paper)")
    c.add_argument(
        "--pole",
        type=float,
        default=None,
        metavar="RAD_S",
        help="rfac pole a [rad/s] (default: 80 for m = 1, the paper; 50 for m > 1)",
    )
    s = parser.add_argument_group("estimation")
    s.add_argument(
        "--methods",
        nargs="+",
        default=None,
        metavar="METHOD",
        help=f"methods SOURCE_ESTIMATOR (comma or space separated; default: {' '.join(DEFAULT_METHODS)}; "
        f"all: {' '.join(METHODS)})",
    )
    s.add_argument(
        "--x-threshold",
        type=float,
        default=0.5,
        metavar="NM",
        help="keep samples with |X| <= this [N m] (the paper's regime; default 0.5; 0 = keep all)",
    )
    s.add_argument(
        "--cutoff",
        type=float,
        default=10.0,
        metavar="HZ",
        help="low-pass cut-off of the parallel filter [Hz] (default 10; 0 = no filter)",
    )
    s.add_argument("--causal", action="store_true", help="causal (online) filter instead of zero-phase")
    s.add_argument("--exclude-saturated", action="store_true", help="drop samples near current saturation")
    o = parser.add_argument_group("output")
    o.add_argument(
        "--out", default=None, metavar="DIR", help="output folder (default: rfac-bench-runs/identify-<date>-<time>)"
    )
    o.add_argument("--json", default=None, metavar="FILE", help="also write the result JSON to FILE ('-' = stdout)")
    o.add_argument(
        "--save-method",
        default=None,
        metavar="METHOD",
        help="method whose coefficients go to identified.json (default: phi_lag_base if run, else the first method)",
    )


def _methods_from(values: Sequence[str] | None) -> list[str]:
    if not values:
        return list(DEFAULT_METHODS)
    out: list[str] = []
    for v in values:
        out.extend(p.strip() for p in v.split(",") if p.strip())
    for m in out:
        parse_method(m)
    return out


def run(args: argparse.Namespace) -> int:
    """Run ``rfac-bench identify``: returns the exit code (0 on success; bad usage raises ValueError)."""
    import datetime

    methods = _methods_from(args.methods)
    env_kwargs: dict[str, Any] = {}
    arm: ArmParams | None = None
    nominal: ArmParams | None = None
    scenario_name = "default"
    if args.scenario is not None:
        from ..scenarios import load_scenario

        sc = load_scenario(args.scenario)
        scenario_name = sc.name
        arm = sc.true_arm()
        for k in (*_SENSOR_KEYS, "dt", "substeps", "disturbance"):
            if k in sc.env:
                env_kwargs[k] = sc.env[k]
    if args.arm is not None:
        arm = load_arm_file(args.arm)
        scenario_name = Path(args.arm).stem
    if args.noisy:
        env_kwargs.update(PAPER_NOISY_SENSORS)
    for k in _SENSOR_KEYS:
        v = getattr(args, k)
        if v is not None:
            env_kwargs[k] = v
    for name in ("duration", "transient", "omega_f", "current_fraction"):
        v = getattr(args, name)
        if not math.isfinite(v) or v < 0 or (v == 0 and name != "transient"):
            raise ValueError(f"--{name.replace('_', '-')} must be a positive number, got {v!r}")
    if args.transient >= args.duration:
        raise ValueError(f"--transient ({args.transient} s) must be shorter than --duration ({args.duration} s)")
    if args.current_fraction > 1:
        raise ValueError(f"--current-fraction must be in (0, 1], got {args.current_fraction}")
    ctrl_kwargs: dict[str, Any] = {"order": args.order}
    if args.pole is not None:
        ctrl_kwargs["a"] = args.pole
    lowpass = LowPass(None if args.cutoff == 0 else args.cutoff, causal=args.causal)
    x_thr = None if args.x_threshold == 0 else args.x_threshold
    arm_used = arm if arm is not None else ArmParams()
    # the excitation is designed on the simulated arm itself (limits and scaling need only rough values)
    result = run_identification(
        arm=arm_used,
        excitation=args.excitation,
        optimize_excitation=not args.no_optimize,
        harmonics=args.harmonics,
        omega_f=args.omega_f,
        duration=args.duration,
        transient=args.transient,
        controller="rfac",
        controller_kwargs=ctrl_kwargs,
        methods=methods,
        lowpass=lowpass,
        x_threshold=x_thr,
        exclude_saturated=args.exclude_saturated,
        env_kwargs=env_kwargs,
        nominal=nominal,
        limits=ExcitationLimits(current_fraction=args.current_fraction),
        seed=args.seed,
    )
    result.settings["scenario"] = scenario_name
    result.settings["cli_args"] = {k: v for k, v in vars(args).items() if not k.startswith("_") and k != "command"}

    if args.out is not None:
        out = Path(args.out)
    else:
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        out = Path("rfac-bench-runs") / f"identify-{scenario_name}-{stamp}"
    out.mkdir(parents=True, exist_ok=True)
    save_method = args.save_method or ("phi_lag_base" if "phi_lag_base" in methods else methods[0])
    if save_method not in result.estimates:
        raise ValueError(f"--save-method {save_method!r} was not run; methods: {methods}")
    md = _report_markdown(result)
    _atomic_write_text(out / "table1.md", md)
    result.to_json(out / "identification.json")
    for m in methods:
        result.save_parameters(out / "params" / f"{m}.json", m)
    result.save_parameters(out / "identified.json", save_method)
    print(_report_text(result))
    print(
        f"\nwrote {out / 'table1.md'}, {out / 'identification.json'}, {out / 'identified.json'} ({save_method}) "
        f"and one parameter file per method in {out / 'params'}"
    )
    print(f"use it: policies.make('ctc', env, model='{out / 'identified.json'}')")
    if args.json is not None:
        if args.json == "-":
            sys.stdout.write(result.to_json())
        else:
            result.to_json(args.json)
    return 0

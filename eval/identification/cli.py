"""``rfac-bench identify``: the argparse options (:func:`add_arguments`) and the run (:func:`run`).

Argument handling only: the procedure is :func:`~eval.identification.experiment.run_identification` (a simulated
experiment) or :func:`~eval.identification.experiment.identify_log` (``--data LOG``, a recorded one), the reports
are :mod:`eval.identification.report`, the log format and the exports :mod:`eval.identification.logs`. Three modes:

* the simulated experiment (no ``--data``), optionally written as a log (``--export-log FILE``) and its excitation
  as a table (``--export FILE``);
* ``--data LOG``: the same estimators on a recorded log;
* ``--design-only --export FILE``: only the excitation design, written for a user's own arm.

The first two write ``params/<method>.json``, ``identified.json``, ``table1.md`` and, last, ``identification.json``
(:data:`RESULT_FILE`, the file that marks a finished run) to the output folder, by default :data:`DEFAULT_OUT`
(:func:`default_output_dir`). A folder that already holds a run is refused (identify has no ``--resume``: a run is
one simulation), and the folder is locked while the command runs. Every option (and a ``--data``/``--validate``
log) is checked before the excitation design, the simulation or the first estimate; a bad one exits with code 2
and a message naming it. An export never overwrites a file.
"""

from __future__ import annotations

import argparse
import datetime
import math
import re
import sys
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TextIO

from rfac_gym.io import atomic_write_text as _atomic_write_text
from rfac_gym.model import ArmParams

from ..tables import Run, cell, markdown_table, number
from .excitation import ExcitationLimits, design_excitation
from .experiment import _require_samples, load_arm_file, log_methods, prepare_log, run_identification
from .logs import EXPORT_GROUPS, LogWarning, read_log, write_excitation
from .report import (
    DEFAULT_METHODS,
    METHODS,
    IdentificationResult,
    IdentificationWarning,
    _methods,
    _report_markdown,
    _report_text,
    _sig,
    _slash,
    cross_validate,
    parse_method,
)
from .signals import LowPass

__all__ = ["PAPER_NOISY_SENSORS", "RESULT_FILE", "DEFAULT_OUT", "default_output_dir", "add_arguments", "run"]

#: The result JSON of a run, written last: its presence marks a folder that holds a finished identify run.
RESULT_FILE = "identification.json"
#: The default output folder (``<arm>``: the arm file's stem, the scenario's name, or ``default``).
DEFAULT_OUT = "rfac-bench-runs/identify-<arm>-<date>-<time>"

#: Sensor noise of the shipped ``paper-noisy`` scenario (``eval/scenarios/paper-noisy.toml``).
PAPER_NOISY_SENSORS: dict[str, float] = {"encoder_resolution": 2 * math.pi / 65536, "qd_noise_std": 0.02}

_SENSOR_KEYS = ("q_noise_std", "qd_noise_std", "encoder_resolution")


def default_output_dir(arm: str, now: datetime.datetime | None = None) -> Path:
    """:data:`DEFAULT_OUT` for an arm label: ``rfac-bench-runs/identify-<arm>-<YYYYmmdd>-<HHMMSS>`` (with ``-2``,
    ``-3``, ... appended if that folder exists, like ``compare``)."""
    from ..runs import DEFAULT_RUNS_DIR

    label = re.sub(r"[^A-Za-z0-9._=-]+", "_", arm).strip("._") or "default"
    stamp = (now or datetime.datetime.now()).strftime("%Y%m%d-%H%M%S")
    out = Path(DEFAULT_RUNS_DIR) / f"identify-{label}-{stamp}"
    n = 1
    while out.exists():
        n += 1
        out = Path(DEFAULT_RUNS_DIR) / f"identify-{label}-{stamp}-{n}"
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``rfac-bench identify`` (the paper's procedure on the default arm with no options)."""
    parser.description = (
        "Identify the arm's 12 lumped coefficients (paper Sec. IV, eq. 24-25, Table I) from the regressor-free "
        "adaptive controller's phi_hat, next to the standard torque-based IDIM; prints Table I and writes "
        "Markdown, JSON and parameter files that `policies.make('ctc', env, model=FILE)` loads. The experiment is "
        "simulated, or recorded on any arm (--data LOG); --design-only --export FILE writes the excitation to run "
        "on your own arm."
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
        default=None,
        metavar="RAD_S",
        help="base frequency of eq. 24 [rad/s] (default: the circle's 4 rad/s / 3 = 1.333, so circle and series "
        "repeat together every 3 pi/2 s; a frequency not commensurate with the circle is designed over the "
        "whole --duration)",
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
    s.add_argument(
        "--decimate",
        type=int,
        default=1,
        metavar="N",
        help="keep every N-th sample after the parallel filter (Gautier's decimation; the decimated rate must stay "
        ">= 4 x --cutoff; default 1)",
    )
    d = parser.add_argument_group("recorded log (instead of the simulation; the format: docs/identify-your-arm.md)")
    d.add_argument(
        "--data",
        default=None,
        metavar="LOG",
        help="identify from a recorded log (CSV, .csv.gz or Parquet: t, q1, q2, [qd1, qd2], tau1, tau2 or i1, i2, "
        "[phi_hat1, phi_hat2], [reference]) instead of simulating; --arm then gives the arm's drive constants "
        "(currents) and the reference column of the report",
    )
    d.add_argument(
        "--hold",
        type=float,
        default=None,
        metavar="S",
        help="time [s] each logged torque/current was applied after its row (default: the log's hold_s, else its "
        "sample period; 0 = measured at the row's instant)",
    )
    d.add_argument(
        "--validate",
        default=None,
        metavar="LOG2",
        help="cross-validation: the torque prediction error of every method on a second log (same format)",
    )
    x = parser.add_argument_group("export (files for your own arm; never overwritten)")
    x.add_argument(
        "--design-only",
        action="store_true",
        help="only design the excitation (eq. 24) and write it with --export; no simulation",
    )
    x.add_argument(
        "--export",
        default=None,
        metavar="FILE",
        help="write the excitation (t, q_d, qd_d, qdd_d, feed-forward tau_ff [N m] and i_ff [A]) and the limits it "
        "was checked against (CSV or Parquet)",
    )
    x.add_argument(
        "--export-log",
        default=None,
        metavar="FILE",
        help="also write the simulated experiment as a log (CSV, .csv.gz or Parquet), which --data reads back",
    )
    x.add_argument(
        "--export-rate",
        type=float,
        default=None,
        metavar="HZ",
        help="sample rate of the exports: --export-log an integer divisor of the simulation's rate (default: the "
        "simulation's), --export any (default 1000)",
    )
    x.add_argument(
        "--export-columns",
        nargs="+",
        default=None,
        metavar="GROUP",
        help=f"column groups of --export-log ({' '.join(EXPORT_GROUPS)}; default: all the experiment has but i)",
    )
    x.add_argument(
        "--export-digits",
        type=int,
        default=17,
        metavar="N",
        help="significant digits of the exported CSV numbers (default 17: exact; fewer: a smaller file)",
    )
    o = parser.add_argument_group("output")
    o.add_argument(
        "--out",
        default=None,
        metavar="DIR",
        help=f"output folder, new or without an earlier identify run; default: {DEFAULT_OUT} "
        "(<arm> = the arm file's stem, the scenario's name or 'default')",
    )
    o.add_argument(
        "--json",
        default=None,
        metavar="FILE",
        help="also write the result JSON to FILE ('-' = standard output: then only the JSON goes there, the "
        "report goes to standard error)",
    )
    o.add_argument(
        "--save-method",
        default=None,
        metavar="METHOD",
        help="method whose coefficients go to identified.json (default: phi_lag_base if run, else torque_base if "
        "run, else the first method)",
    )


def _methods_from(values: Sequence[str] | None, default: Sequence[str] = DEFAULT_METHODS) -> list[str]:
    if not values:
        return list(default)
    out: list[str] = []
    for v in values:
        out.extend(p.strip() for p in v.split(",") if p.strip())
    for m in out:
        try:
            parse_method(m)
        except ValueError:
            raise ValueError(f"--methods: unknown method {m!r}; valid: {' '.join(METHODS)}") from None
    return list(dict.fromkeys(out))


def _check_number(option: str, value: float | None, *, zero_ok: bool = False, upper: float | None = None) -> None:
    """``value`` must be finite and > 0 (>= 0 with ``zero_ok``) and at most ``upper``; ValueError naming the option."""
    if value is None:
        return
    ok = math.isfinite(value) and (value >= 0 if zero_ok else value > 0) and (upper is None or value <= upper)
    if not ok:
        rng = (">= 0" if zero_ok else "> 0") + ("" if upper is None else f" and <= {upper:g}")
        raise ValueError(f"{option} must be a finite number {rng}, got {value!r}")


def _check_cutoff(lowpass: LowPass, dt: float, of: str) -> None:
    """The filter of ``--cutoff`` designed for the samples it filters (``dt`` [s], ``of`` names them): a cut-off at
    or above their Nyquist frequency is refused naming the option."""
    try:
        lowpass.sos(dt)
    except ValueError:
        raise ValueError(
            f"--cutoff {lowpass.cutoff_hz:g} Hz must be below the Nyquist frequency {0.5 / dt:g} Hz of {of} "
            f"(dt = {dt:g} s), or 0 for no filter"
        ) from None


def _check_args(args: argparse.Namespace) -> None:
    """Every numeric option, before anything runs (run_identification checks its own arguments again)."""
    for option, value, zero_ok, upper in (
        ("--duration", args.duration, False, None),
        ("--transient", args.transient, True, None),
        ("--omega-f", args.omega_f, False, None),
        ("--current-fraction", args.current_fraction, False, 1.0),
        ("--pole", args.pole, False, None),
        ("--x-threshold", args.x_threshold, True, None),
        ("--cutoff", args.cutoff, True, None),
        ("--q-noise-std", args.q_noise_std, True, None),
        ("--qd-noise-std", args.qd_noise_std, True, None),
        ("--encoder-resolution", args.encoder_resolution, True, None),
        ("--hold", args.hold, True, None),
        ("--export-rate", args.export_rate, False, None),
    ):
        _check_number(option, value, zero_ok=zero_ok, upper=upper)
    if args.transient >= args.duration:
        raise ValueError(f"--transient ({args.transient:g} s) must be shorter than --duration ({args.duration:g} s)")
    for option, value, low in (
        ("--harmonics", args.harmonics, 1),
        ("--order", args.order, 1),
        ("--seed", args.seed, 0),
        ("--decimate", args.decimate, 1),
    ):
        if value < low:
            raise ValueError(f"{option} must be an integer >= {low}, got {value}")
    if not 6 <= args.export_digits <= 17:
        raise ValueError(f"--export-digits must be an integer in [6, 17], got {args.export_digits}")
    for g in args.export_columns or []:
        if g not in EXPORT_GROUPS:
            raise ValueError(f"--export-columns: unknown group {g!r}; valid: {' '.join(EXPORT_GROUPS)}")
    _check_mode(args)


#: Options that describe the simulated experiment (they do not apply to --data).
_SIMULATION_OPTIONS = (
    "scenario",
    "noisy",
    "q_noise_std",
    "qd_noise_std",
    "encoder_resolution",
    "seed",
    "excitation",
    "no_optimize",
    "harmonics",
    "omega_f",
    "current_fraction",
    "duration",
    "order",
    "pole",
    "design_only",
    "export",
    "export_log",
    "export_rate",
    "export_columns",
)


def _given(args: argparse.Namespace, names: Sequence[str]) -> list[str]:
    """The options among ``names`` set to something other than their default."""
    defaults = vars(_defaults())
    return ["--" + n.replace("_", "-") for n in names if getattr(args, n, None) != defaults.get(n)]


def _defaults() -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args([])


def _check_mode(args: argparse.Namespace) -> None:
    """The options of one mode (simulation, --data, --design-only) do not mix with another's."""
    if args.data is not None:
        wrong = _given(args, _SIMULATION_OPTIONS)
        if wrong:
            raise ValueError(
                f"{', '.join(wrong)} describe the simulated experiment and do not apply to --data (the log is the "
                "experiment); --transient, --arm and the estimation and output options do"
            )
    elif args.hold is not None:
        raise ValueError("--hold applies to a recorded log (--data LOG)")
    if args.design_only:
        wrong = _given(args, ("validate", "export_log", "export_columns", "hold", "json", "out", "save_method"))
        if wrong:
            raise ValueError(f"{', '.join(wrong)} do not apply to --design-only (it only designs the excitation)")
        if args.export is None:
            raise ValueError("--design-only needs --export FILE (the file the excitation is written to)")
    if args.export_columns is not None and args.export_log is None:
        raise ValueError("--export-columns applies to --export-log FILE")
    for option in ("export", "export_log"):
        value = getattr(args, option)
        if value is None:
            continue
        path = Path(value)
        name = "--" + option.replace("_", "-")
        if path.exists():
            raise ValueError(f"{name}: {value!r} exists; choose a new file (an existing file is never overwritten)")
        if not path.resolve().parent.is_dir():
            raise ValueError(f"{name}: folder {str(path.resolve().parent)!r} of {value!r} does not exist")
        if not path.name.lower().endswith((".csv", ".csv.gz", ".parquet", ".pq")):
            raise ValueError(f"{name}: {value!r} must end in .csv, .csv.gz or .parquet")


def _save_method(args: argparse.Namespace, methods: Sequence[str]) -> str:
    default = next((m for m in ("phi_lag_base", "torque_base") if m in methods), methods[0])
    save_method = args.save_method or default
    if save_method not in methods:
        raise ValueError(f"--save-method {save_method!r} is not among the methods run: {' '.join(methods)}")
    return save_method


def _simulation_settings(args: argparse.Namespace) -> tuple[ArmParams | None, dict[str, Any], str]:
    """The true arm, the env keywords and the arm label of the simulated experiment."""
    env_kwargs: dict[str, Any] = {}
    arm: ArmParams | None = None
    scenario_name = "default"
    if args.scenario is not None:
        from ..scenarios import load_scenario

        try:
            sc = load_scenario(args.scenario)
        except (ValueError, TypeError) as exc:
            raise ValueError(f"--scenario: {exc}") from None
        scenario_name = sc.name
        arm = sc.true_arm()
        for k in (*_SENSOR_KEYS, "dt", "substeps", "disturbance"):
            if k in sc.env:
                env_kwargs[k] = sc.env[k]
    if args.arm is not None:
        arm = _arm_file(args.arm)
        scenario_name = Path(args.arm).stem
    if args.noisy:
        env_kwargs.update(PAPER_NOISY_SENSORS)
    for k in _SENSOR_KEYS:
        v = getattr(args, k)
        if v is not None:
            env_kwargs[k] = v
    return arm, env_kwargs, scenario_name


def _arm_file(path: str) -> ArmParams:
    try:
        return load_arm_file(path)
    except ValueError as exc:
        raise ValueError(f"--arm: {exc}") from None


def _design(args: argparse.Namespace, arm: ArmParams) -> Any:
    return design_excitation(
        kind=args.excitation,
        harmonics=args.harmonics,
        omega_f=args.omega_f,
        nominal=arm,
        limits=ExcitationLimits(current_fraction=args.current_fraction),
        optimize_coefficients=not args.no_optimize,
        seed=args.seed,
        duration=args.duration,
    )


def _run_design_only(args: argparse.Namespace) -> int:
    """``--design-only --export FILE``: design the excitation for the arm of ``--arm``/``--scenario`` and write it."""
    arm, _, _ = _simulation_settings(args)
    design = _design(args, arm if arm is not None else ArmParams())
    rate = args.export_rate if args.export_rate is not None else 1000.0
    path = write_excitation(args.export, design, args.duration, rate, args.export_digits)
    print(design.summary())
    print(
        f"wrote {path}: {args.duration:g} s at {rate:g} Hz (reference q_d, qd_d, qdd_d, feed-forward tau_ff [N m] and "
        "i_ff [A]; the limits in its metadata). Run it on your arm, log t, q1, q2, tau1, tau2 (or i1, i2) and "
        f"identify with: rfac-bench identify --data LOG --arm ARM.toml"
    )
    return 0


def run(args: argparse.Namespace) -> int:
    """Run ``rfac-bench identify``: returns the exit code (0 on success; bad usage raises ValueError)."""
    from ..runs import RunFolderError, claim_output_dir, lock_output_dir

    # with --json - the JSON owns standard output; the human-readable report goes to standard error
    human: TextIO = sys.stderr if args.json == "-" else sys.stdout
    _check_args(args)
    if args.design_only:
        return _run_design_only(args)
    lowpass = LowPass(None if args.cutoff == 0 else args.cutoff, causal=args.causal)
    x_thr = None if args.x_threshold == 0 else args.x_threshold
    # a recorded log (and a validation log) is read, converted and checked before anything else
    log = read_log(args.data) if args.data is not None else None
    validation = read_log(args.validate) if args.validate is not None else None
    prepared = None
    validation_data = None
    if log is not None:
        _check_cutoff(lowpass, log.dt, f"the log {args.data!r}")
        if validation is not None:
            _check_cutoff(lowpass, validation.dt, f"the validation log {args.validate!r}")
        methods = _methods_from(args.methods, log_methods(log))
        arm = _arm_file(args.arm) if args.arm is not None else None
        scenario_name = Path(args.data).stem
        env_kwargs: dict[str, Any] = {}
        prepared = prepare_log(
            log,
            arm=arm,
            methods=methods,
            lowpass=lowpass,
            transient=args.transient,
            x_threshold=x_thr,
            exclude_saturated=args.exclude_saturated,
            hold_s=args.hold,
            decimate=args.decimate,
            validate=validation,
        )
        if args.arm is not None:
            prepared.reference = f"--arm {args.arm}"
    else:
        methods = _methods_from(args.methods)
        arm, env_kwargs, scenario_name = _simulation_settings(args)
        dt = float(env_kwargs.get("dt", 0.001))
        _check_cutoff(lowpass, dt, "the control step")
        if validation is not None:
            _check_cutoff(lowpass, validation.dt, f"the validation log {args.validate!r}")
        if args.export_log is not None:
            if args.export_rate is not None:
                ratio = 1.0 / (args.export_rate * dt)
                if abs(ratio - round(ratio)) > 1e-9 * ratio or round(ratio) < 1:
                    raise ValueError(
                        f"--export-rate {args.export_rate:g} Hz must divide the simulation's {1 / dt:g} Hz by an integer"
                    )
        if validation is not None:
            validation_data = validation.to_experiment(arm if arm is not None else validation.arm)
            _require_samples(validation, args.transient, lowpass)
    save_method = _save_method(args, methods)
    if args.json not in (None, "-"):
        parent = Path(args.json).resolve().parent
        if not parent.is_dir():
            raise ValueError(f"--json: folder {str(parent)!r} of {args.json!r} does not exist")
    out = Path(args.out) if args.out is not None else default_output_dir(scenario_name)
    try:
        claim_output_dir(out, "identify", resume=False, write=False)  # another command's folder: refused
    except RunFolderError as exc:
        if (out / RESULT_FILE).exists():
            raise RunFolderError(
                f"output folder {str(out)!r} already holds an identify run ({RESULT_FILE}); identify does not "
                "resume (a run is one simulation): choose a new --out folder"
            ) from None
        raise exc
    exported: list[str] = []
    with lock_output_dir(out), warnings.catch_warnings():
        # the report lists every warning (WARNING: lines); Python's own display would repeat them
        warnings.simplefilter("ignore", IdentificationWarning)
        warnings.simplefilter("ignore", LogWarning)
        if prepared is not None:
            result = prepared.identify()
        else:
            result = _simulate(args, arm, env_kwargs, methods, lowpass, x_thr)
            result.settings["scenario"] = scenario_name
            if validation is not None and validation_data is not None:
                cross_validate(result, validation_data, lowpass, args.transient, label=validation.path)
                result.warnings.extend(validation.warnings)
            exported = _exports(args, result)
        result.settings["cli_args"] = {k: v for k, v in vars(args).items() if not k.startswith("_") and k != "command"}
        # the parameter files and the table first, the result JSON last: its presence marks a finished run
        for m in methods:
            result.save_parameters(out / "params" / f"{m}.json", m)
        result.save_parameters(out / "identified.json", save_method)
        _atomic_write_text(out / "table1.md", _report_markdown(result))
        result.to_json(out / RESULT_FILE)
    print(_report_text(result), file=human)
    print(
        f"\nwrote {out / 'table1.md'}, {out / RESULT_FILE}, {out / 'identified.json'} ({save_method}) "
        f"and one parameter file per method in {out / 'params'}",
        file=human,
    )
    for line in exported:
        print(line, file=human)
    print(f"use it: policies.make('ctc', env, model='{out / 'identified.json'}')", file=human)
    if args.json is not None:
        if args.json == "-":
            sys.stdout.write(result.to_json())
            sys.stdout.flush()
        else:
            result.to_json(args.json)
    return 0


def _simulate(
    args: argparse.Namespace,
    arm: ArmParams | None,
    env_kwargs: dict[str, Any],
    methods: list[str],
    lowpass: LowPass,
    x_thr: float | None,
) -> IdentificationResult:
    """The simulated experiment of :func:`run_identification` with the command line's settings."""
    ctrl_kwargs: dict[str, Any] = {"order": args.order}
    if args.pole is not None:
        ctrl_kwargs["a"] = args.pole
    # the excitation is designed on the simulated arm itself (limits and scaling need only rough values)
    return run_identification(
        arm=arm if arm is not None else ArmParams(),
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
        nominal=None,
        limits=ExcitationLimits(current_fraction=args.current_fraction),
        seed=args.seed,
        decimate=args.decimate,
    )


def _exports(args: argparse.Namespace, result: IdentificationResult) -> list[str]:
    """``--export-log`` and ``--export`` of a simulated run; returns one line per file written."""
    lines = []
    if args.export_log is not None:
        path = result.write_log(args.export_log, args.export_rate, args.export_columns, args.export_digits)
        lines.append(f"wrote the experiment as a log: {path} (read it back with --data {path})")
    if args.export is not None:
        rate = args.export_rate if args.export_rate is not None else 1000.0
        path = write_excitation(args.export, result.design, args.duration, rate, args.export_digits)
        lines.append(f"wrote the excitation: {path}")
    return lines


# -- the tables of rfac-bench report (eval.report.TABLES) ----------------------------------------
#: identify options that do not change the experiment (left out of the row labels of ``accuracy``).
_NOT_SETTINGS = frozenset(
    {"methods", "out", "json", "save_method", "command"}
    | {"export", "export_log", "export_rate", "export_columns", "export_digits"}  # files written beside the run
)


def _identify_defaults() -> dict[str, Any] | None:
    """The defaults of ``rfac-bench identify``'s options, from its own parser (None if it cannot be built)."""
    try:
        parser = argparse.ArgumentParser()
        add_arguments(parser)
        return dict(vars(parser.parse_args([])))
    except (Exception, SystemExit):  # labels fall back to the first run's options
        return None


def _options_label(args: Mapping[str, Any], defaults: Mapping[str, Any]) -> str:
    parts = []
    for key, value in args.items():
        if key in _NOT_SETTINGS or key.startswith("_") or key not in defaults or value == defaults[key]:
            continue
        opt = "--" + key.replace("_", "-")
        if value is True:
            parts.append(opt)
        elif value is False or value is None:
            continue
        elif key == "arm":
            parts.append(f"{opt} {Path(str(value)).name}")
        elif isinstance(value, float):
            parts.append(f"{opt} {value:g}")
        else:
            parts.append(f"{opt} {value}")
    return f"`{' '.join(parts)}`" if parts else "(no options)"


def render_accuracy(runs: Sequence[Run]) -> str:
    """``accuracy``: worst inertial / viscous error of each method across runs."""
    methods = _methods(runs[0])
    for run in runs[1:]:
        methods = [m for m in methods if m in _methods(run)]
    defaults = _identify_defaults() or dict(runs[0].data.get("settings", {}).get("cli_args", {}))
    head = ["options", "cond", "torque RMS [N m]", "\\|X\\| RMS [N m]"] + [f"`{m}`" for m in methods]
    rows = []
    for run in runs:
        args = run.data.get("settings", {}).get("cli_args", {})
        worst = run.data.get("max_relative_error", {})
        cond = (run.data.get("excitation") or {}).get("condition_number")
        sel = run.data.get("selection") or {}
        torque = (sel.get("torque") or {}).get("b_rms_nm")
        x = next((v.get("x_rms_nm") for v in sel.values() if v.get("x_rms_nm") is not None), None)
        row = [_options_label(args, defaults), cell(cond, "{:.0f}"), _slash(torque, "{:.2g}"), _slash(x, "{:.2g}")]
        for m in methods:
            w = worst.get(m, {})
            row.append(f"{_sig(100 * number(w.get('inertial')))} / {_sig(100 * number(w.get('viscous')))}")
        rows.append(row)
    return (
        "Largest \\|relative error\\| of the inertial / viscous coefficients [%] of each method; `cond` is the "
        "excitation's condition number, torque and \\|X\\| the RMS applied torque and measured mismatch "
        "`X = phi_hat - phi` after the transient (joint 1 / 2).\n\n" + markdown_table(head, rows)
    )

"""The identification experiment: data collection in ``RFAC-Arm2-v0`` and the whole procedure (paper Sec. IV).

* :func:`collect_data`: run a controller for one episode and record what a real experiment has (measured
  ``q``, ``qd``, the reference, the applied torque and the controller's ``phi_hat``) as
  :class:`~eval.identification.data.ExperimentData`.
* :func:`lag_filter_for`: the estimator lag ``phi -> phi_hat`` of a regressor-free adaptive controller.
* :func:`load_arm_file`: ``ArmParams`` from a TOML or JSON file.
* :func:`identify_scenario`: the motion of an identification experiment as an evaluation
  :class:`~eval.scenarios.Scenario`, so the harness (``rfac-bench compare``) runs it and logs its online
  identification (:mod:`eval.identification.online`) on exactly identify's samples.
* :func:`run_identification`: excitation design (eq. 24), experiment, and :func:`identify
  <eval.identification.report.identify>` with every method (eq. 25, Table I).
* :func:`identify_log`: the same estimators, report and checks on a recorded log
  (:mod:`eval.identification.logs`: a real arm, another simulator, or ``--export-log``), with
  :func:`log_methods` its default methods; optionally cross-validated on a second log.

Angles rad, velocities rad/s, torques N m, time s, ``omega_f`` rad/s.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rfac_gym.io import to_jsonable as _jsonable
from rfac_gym.model import ArmParams

from .data import ExperimentData
from .excitation import KINDS, ExcitationDesign, ExcitationLimits, design_excitation
from .logs import Log, read_log
from .report import (
    DEFAULT_METHODS,
    METHODS,
    MIN_SAMPLES_PER_UNKNOWN,
    Q2_RANGE,
    IdentificationResult,
    cross_validate,
    identify,
    parse_method,
)
from .signals import DiscreteFilter, LowPass, estimator_lag_filter

__all__ = [
    "collect_data",
    "lag_filter_for",
    "load_arm_file",
    "run_identification",
    "identify_scenario",
    "identify_log",
    "prepare_log",
    "PreparedLog",
    "log_methods",
    "estimator_lag_coefficients",
]

#: A design may exceed its limits by this much on the run's own samples (it is fitted to 0.999 on a grid at most
#: 1 ms apart; another grid sees a slightly different peak).
_RUN_USAGE_TOL = 2e-3


def collect_data(env: Any, controller: Any, seed: int | None = 0, steps: int | None = None) -> ExperimentData:
    """Run ``controller`` (SB3-style ``predict``, exposing ``phi_hat`` after each call) in ``env`` for one
    episode and record what a real experiment would have: measured ``q``, ``qd`` (the observation, with the
    env's sensor noise), the reference, the applied torque ``info["tau"]`` and the controller's
    ``phi_hat``. The true phi and state are stored for diagnostics only.

    Args:
        env: an ``RFAC-Arm2-v0`` environment (wrapped or not), e.g. built with ``trajectory=`` an excitation.
        controller: e.g. ``policies.make("rfac", env)``; its ``phi_hat`` is NaN for laws without a model.
        seed: passed to ``env.reset(seed=...)`` (sensor noise); ``steps``: stop early (default: full episode).
    """
    u = env.unwrapped
    layout = u.observation_layout
    obs, info = env.reset(seed=seed)
    if hasattr(controller, "reset"):
        controller.reset()
    n = int(steps) if steps is not None else int(getattr(u, "n_steps", round(u.duration / u.dt)))
    if n < 1:
        raise ValueError(f"steps must be >= 1, got {n}")
    obs_rows = [np.asarray(obs, dtype=np.float64)]
    q_true = [np.asarray(info["q"], dtype=np.float64)]
    qd_true = [np.asarray(info["qd"], dtype=np.float64)]
    tau, phi_hat, sat, phi_true = [], [], [], []
    for _ in range(n):
        action, _ = controller.predict(obs, deterministic=True)
        ph = getattr(controller, "phi_hat", None)
        phi_hat.append(np.full(2, np.nan) if ph is None else np.asarray(ph, dtype=np.float64).reshape(2))
        obs, _, terminated, truncated, info = env.step(action)
        if info.get("diverged", False):
            raise RuntimeError(
                f"the closed loop diverged at t = {info['t']:.3f} s; identification data would be "
                "meaningless (check the controller gains for this arm: the sampled loop needs "
                "roughly (a_{m-1} + Kv) dt < 2 lambda_min(M), see policies.rfac)"
            )
        obs_rows.append(np.asarray(obs, dtype=np.float64))
        tau.append(np.asarray(info["tau"], dtype=np.float64))
        sat.append(np.asarray(info["saturated"], dtype=bool))
        phi_true.append(np.asarray(info["phi"], dtype=np.float64))
        q_true.append(np.asarray(info["q"], dtype=np.float64))
        qd_true.append(np.asarray(info["qd"], dtype=np.float64))
        if terminated or truncated:
            break
    O = np.array(obs_rows)
    return ExperimentData(
        dt=float(u.dt),
        q=O[:, layout["q"]],
        qd=O[:, layout["qd"]],
        q_d=O[:, layout["q_d"]],
        qd_d=O[:, layout["qd_d"]],
        qdd_d=O[:, layout["qdd_d"]],
        tau=np.array(tau),
        phi_hat=np.array(phi_hat),
        saturated=np.array(sat),
        phi_true=np.array(phi_true),
        q_true=np.array(q_true),
        qd_true=np.array(qd_true),
        meta={"controller": getattr(controller, "name", type(controller).__name__), "seed": seed},
    )


def lag_filter_for(controller: Any, dt: float, env: int = 0) -> DiscreteFilter | None:
    """The estimator's transfer function ``phi -> phi_hat`` of a regressor-free adaptive controller.

    Reads the update-law coefficients ``a_0..a_{m-1}`` of eq. 21-22 from the controller, or a hybrid agent's
    ``base``, that declares ``"estimator_lag"`` in its ``identification`` (``Controller.estimator_lag()``; with
    per-env poles, shape (n, m), row ``env``) and discretises ``H(s) = 1 - s^m / A(s)`` (:func:`estimator_lag_filter`) with forward Euler, the
    discretisation of a sampled integrator chain. Returns None for a controller without such a law.
    """
    coeffs = estimator_lag_coefficients(controller, env)
    return None if coeffs is None else estimator_lag_filter(coeffs, dt, "euler")


def estimator_lag_coefficients(controller: Any, env: int = 0) -> list[float] | None:
    """The update law's ``a_0..a_{m-1}`` (eq. 21-22) of a controller (or a hybrid agent's ``base``) that declares
    ``"estimator_lag"``, or None: what a log's ``estimator_lag`` metadata holds."""
    for obj in (controller, getattr(controller, "base", None)):
        if obj is None or "estimator_lag" not in getattr(obj, "identification", ()):
            continue
        coeffs = obj.estimator_lag()
        if coeffs is not None:
            c = np.asarray(coeffs, dtype=np.float64)
            c = c[env] if c.ndim == 2 else c.reshape(-1)
            return [float(v) for v in c]
    return None


def _parse_arm(arm: ArmParams | Mapping[str, Any] | str | os.PathLike[str] | None) -> ArmParams:
    """An ``ArmParams`` from an instance, a dict of fields or a TOML/JSON file of fields."""
    if arm is None:
        return ArmParams()
    if isinstance(arm, ArmParams):
        return arm
    if isinstance(arm, Mapping):
        return ArmParams.from_dict(arm)
    return load_arm_file(arm)


def load_arm_file(path: str | os.PathLike[str]) -> ArmParams:
    """Read ``ArmParams`` fields from a TOML file (``tomllib``) or a JSON file.

    The fields may be at the top level (``m2 = 0.6``) or in an ``[arm]`` table (or ``[env.arm]`` as in a
    scenario file); unset fields keep their defaults. Unknown fields raise ``ValueError`` naming them.
    """
    import tomllib

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"arm file {str(path)!r} does not exist")
    text = path.read_bytes()
    try:
        if path.suffix.lower() == ".json":
            data = json.loads(text.decode("utf-8"))
        else:
            data = tomllib.loads(text.decode("utf-8"))
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"arm file {str(path)!r} cannot be parsed: {exc}") from exc
    if not isinstance(data, dict):
        raise ValueError(f"arm file {str(path)!r} must hold a table of ArmParams fields")
    if isinstance(data.get("env"), dict) and isinstance(data["env"].get("arm"), dict):
        data = data["env"]["arm"]
    elif isinstance(data.get("arm"), dict):
        data = data["arm"]
    try:
        return ArmParams.from_dict(data)
    except ValueError as exc:
        raise ValueError(f"arm file {str(path)!r}: {exc}") from exc


def _number(name: str, value: Any, *, low: float = 0.0, strict: bool = True, unit: str = "") -> float:
    """``value`` as a finite float ``> low`` (``>= low`` with ``strict=False``); ValueError naming it otherwise."""
    rel = ">" if strict else ">="
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))
    if ok:
        v = float(value)
        ok = math.isfinite(v) and (v > low if strict else v >= low)
    if not ok:
        raise ValueError(f"{name} must be a finite number {rel} {low:g}{unit}, got {value!r}")
    return float(value)


def _integer(name: str, value: Any, low: int) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    return int(value)


def _methods_list(methods: Sequence[str] | str) -> list[str]:
    """The method names (a sequence, or one comma-separated string), each checked against :data:`METHODS`."""
    if isinstance(methods, str):
        methods = [m.strip() for m in methods.split(",") if m.strip()]
    try:
        out = list(dict.fromkeys(methods))
    except TypeError:
        raise ValueError(f"methods must be a list of names from {list(METHODS)}, got {methods!r}") from None
    if not out:
        raise ValueError(f"methods must name at least one of {list(METHODS)}")
    for m in out:
        if not isinstance(m, str):
            raise ValueError(f"methods must be names from {list(METHODS)}, got {m!r}")
        parse_method(m)
    return out


def _limits_from(limits: Any) -> ExcitationLimits | None:
    if limits is None or isinstance(limits, ExcitationLimits):
        return limits
    if isinstance(limits, Mapping):
        valid = [f.name for f in dataclasses.fields(ExcitationLimits)]
        unknown = sorted(set(limits) - set(valid))
        if unknown:
            raise ValueError(f"limits: unknown field(s) {unknown}; valid: {valid}")
        return ExcitationLimits(**limits)
    valid = [f.name for f in dataclasses.fields(ExcitationLimits)]
    raise ValueError(f"limits must be an ExcitationLimits, a dict of its fields {valid} or None, got {limits!r}")


def _probe_env(true_arm: ArmParams, duration: float, kw: Mapping[str, Any]) -> Any:
    """An environment with the run's settings and a joint-space trajectory (reachable by any arm), built before the
    excitation design and the simulation so that a bad setting fails at once (ValueError naming it)."""
    import inspect

    from rfac_gym.env import RFACArm2Env

    valid = [
        p
        for p in inspect.signature(RFACArm2Env.__init__).parameters
        if p not in ("self", "arm", "trajectory", "duration")
    ]
    unknown = sorted(set(kw) - set(valid))
    if unknown:
        raise ValueError(f"env_kwargs: unknown key(s) {unknown}; valid: {valid}")
    try:
        return RFACArm2Env(arm=true_arm, trajectory="fourier", duration=duration, **kw)
    except TypeError as exc:
        raise ValueError(f"env_kwargs: {exc}") from None
    except ValueError as exc:
        raise ValueError(f"env_kwargs: {exc}") from None


def _make_controller(controller: str, env: Any, kwargs: Mapping[str, Any]) -> Any:
    import policies

    if not isinstance(controller, str):
        raise ValueError(
            f"controller must be a name, one of {list(policies.names())} or module:Class; got {controller!r}"
        )
    policies.get_class(controller)  # an unknown name: ValueError listing the valid ones
    try:
        return policies.make(controller, env, **kwargs)
    except TypeError as exc:
        raise ValueError(f"controller_kwargs: {exc}") from None
    except ValueError as exc:
        raise ValueError(f"controller {controller!r}: {exc}") from None


def run_identification(
    arm: ArmParams | Mapping[str, Any] | str | os.PathLike[str] | None = None,
    excitation: str = "circle+fourier",
    optimize_excitation: bool = True,
    harmonics: int = 5,
    omega_f: float | None = None,
    duration: float = 12.0,
    transient: float = 2.0,
    controller: str = "rfac",
    controller_kwargs: Mapping[str, Any] | None = None,
    methods: Sequence[str] | str = DEFAULT_METHODS,
    lowpass: LowPass | None = None,
    x_threshold: float | None = 0.5,
    exclude_saturated: bool = False,
    env_kwargs: Mapping[str, Any] | None = None,
    nominal: ArmParams | Mapping[str, Any] | str | os.PathLike[str] | None = None,
    limits: ExcitationLimits | Mapping[str, Any] | None = None,
    seed: int = 0,
    design: ExcitationDesign | None = None,
    decimate: int = 1,
) -> IdentificationResult:
    """The paper's identification procedure end to end (Section IV).

    1. Excitation (eq. 24): :func:`~eval.identification.excitation.design_excitation` of
       ``kind=excitation`` (default: the Fourier series on the circle, as the paper does), optimised for the
       condition number of the stacked regressor under angle, speed and current limits (the current and the
       column scaling from the *nominal* arm ``nominal``; default: the simulated arm itself, i.e. a designer
       who knows the geometry, the drives and roughly the inertias) unless ``optimize_excitation=False``. The
       limits hold over the whole run: the default ``omega_f`` makes the excitation periodic, any other is
       designed over ``[0, duration]``; the design is checked on the run's own samples before the simulation.
    2. Experiment: ``RFAC-Arm2-v0`` with ``trajectory=`` the excitation, starting on the reference
       (``initial_q="reference"``), ``duration`` [s], sensor noise etc. from ``env_kwargs``; the
       ``controller`` (default ``"rfac"``, built by ``policies.make``) closes the loop.
    3. Estimation: :func:`identify` with every method in ``methods`` on the same samples (after
       ``transient`` [s], unsaturated, ``|X| <= x_threshold`` [N m]).

    Every argument is checked before the design and the simulation start.

    Args:
        arm: the true (simulated) arm: ``ArmParams``, a dict of fields, or a TOML/JSON file of fields.
        omega_f: base frequency of eq. 24 [rad/s]; default ``omega / 3`` of the circle (4/3 rad/s).
        limits: :class:`~eval.identification.excitation.ExcitationLimits` (or a dict of its fields).
        design: an existing :class:`~eval.identification.excitation.ExcitationDesign` to use instead of designing
            one (its limits must hold over ``duration``).
        decimate: keep every ``decimate``-th step after the parallel filter (:func:`build_regression`).

    Returns:
        :class:`IdentificationResult` with ``.data`` (the :class:`ExperimentData`) and ``.design`` attached.

    Raises:
        ValueError: a bad argument (the message names it and what is allowed), an excitation that exceeds its
            limits during the run, a diverged closed loop, or too few samples for the estimators.
    """
    from rfac_gym.env import RFACArm2Env

    # -- every check first: nothing slow (design, simulation) runs on bad input
    try:
        true_arm = _parse_arm(arm)
        nominal_arm = _parse_arm(nominal) if nominal is not None else true_arm
    except TypeError as exc:
        raise ValueError(f"arm/nominal: {exc}") from None
    if excitation not in KINDS:
        raise ValueError(f"excitation must be one of {list(KINDS)}, got {excitation!r}")
    if not isinstance(optimize_excitation, (bool, np.bool_)):
        raise ValueError(f"optimize_excitation must be True or False, got {optimize_excitation!r}")
    if not isinstance(exclude_saturated, (bool, np.bool_)):
        raise ValueError(f"exclude_saturated must be True or False, got {exclude_saturated!r}")
    harmonics = _integer("harmonics", harmonics, 1)
    seed = _integer("seed", seed, 0)
    if omega_f is not None:
        omega_f = _number("omega_f", omega_f, unit=" rad/s")
    duration = _number("duration", duration, unit=" s")
    transient = _number("transient", transient, strict=False, unit=" s")
    if transient >= duration:
        raise ValueError(f"transient ({transient:g} s) must be shorter than duration ({duration:g} s)")
    if x_threshold is not None:
        x_threshold = _number("x_threshold", x_threshold, unit=" N m (or None: no regime selection)")
    if lowpass is not None and not isinstance(lowpass, LowPass):
        raise ValueError(f"lowpass must be a LowPass or None, got {lowpass!r}")
    method_list = _methods_list(methods)
    limits = _limits_from(limits)
    if design is not None and not isinstance(design, ExcitationDesign):
        raise ValueError(f"design must be an ExcitationDesign (from design_excitation) or None, got {design!r}")
    if env_kwargs is not None and not isinstance(env_kwargs, Mapping):
        raise ValueError(f"env_kwargs must be a dict of RFACArm2Env keywords, got {env_kwargs!r}")
    if controller_kwargs is not None and not isinstance(controller_kwargs, Mapping):
        raise ValueError(f"controller_kwargs must be a dict of the controller's keywords, got {controller_kwargs!r}")
    kw = dict(env_kwargs or {})
    for k in ("arm", "trajectory", "duration"):
        if k in kw:
            raise ValueError(f"env_kwargs must not set {k!r} (run_identification sets it)")
    kw.setdefault("initial_q", "reference")
    probe = _probe_env(true_arm, duration, kw)
    ctrl_kwargs = dict(controller_kwargs or {})
    lag = lag_filter_for(_make_controller(controller, probe, ctrl_kwargs), probe.dt)
    if lag is None and any(parse_method(m)[0] == "phi_lag" for m in method_list):
        raise ValueError(
            f"controller {controller!r} has no regressor-free update law to take the lag from; "
            "drop the phi_lag_* methods"
        )
    lp = lowpass if lowpass is not None else LowPass()
    lp.sos(probe.dt)  # the cut-off must be below the Nyquist frequency of the env's step
    _check_decimate(decimate, lp, probe.dt)
    dt, n_steps = float(probe.dt), int(probe.n_steps)
    probe.close()

    # -- excitation (eq. 24), valid over the whole run
    if design is None:
        design = design_excitation(
            kind=excitation,
            harmonics=harmonics,
            omega_f=omega_f,
            nominal=nominal_arm,
            limits=limits,
            optimize_coefficients=bool(optimize_excitation),
            seed=seed,
            duration=duration,
        )
    run_usage = design.usage_over(n_steps * dt, dt)
    over = {k: [round(v, 4) for v in vals] for k, vals in run_usage.items() if max(vals) > 1.0 + _RUN_USAGE_TOL}
    if over:
        raise ValueError(
            f"the excitation exceeds its limits during the {duration:g} s run (use of each limit per joint, "
            f"1 = at the limit): {over}; it was checked over {design.checked_s:.3g} s only: design it with "
            "duration= the run length, or with an omega_f commensurate with the circle (default omega / 3)"
        )

    # -- experiment
    env = RFACArm2Env(arm=true_arm, trajectory=design.trajectory, duration=duration, **kw)
    ctrl = _make_controller(controller, env, ctrl_kwargs)
    data = collect_data(env, ctrl, seed=seed)
    data.meta.update({"controller": controller, "controller_kwargs": ctrl_kwargs, "duration_s": duration})
    lag = lag_filter_for(ctrl, env.dt)
    lag_coeffs = estimator_lag_coefficients(ctrl)
    result = identify(
        data, true_arm, method_list, lp, lag, transient, x_threshold, bool(exclude_saturated), int(decimate)
    )
    result.excitation = {**design.to_dict(), "usage_run": run_usage}
    result.settings.update(
        {
            "controller": controller,
            "controller_kwargs": ctrl_kwargs,
            "duration_s": duration,
            "seed": seed,
            "env": _jsonable({k: v for k, v in kw.items() if not callable(v)}),
            "dt_s": env.dt,
            "estimator_lag": lag_coeffs,
            "nominal_arm_for_excitation": nominal_arm.to_dict(),
        }
    )
    result.design = design
    env.close()
    return result


def _check_decimate(decimate: Any, lp: LowPass, dt: float) -> None:
    """The decimation rule of :func:`build_regression` (an integer >= 1, rate >= 4 x cut-off), checked up front."""
    if isinstance(decimate, (bool, np.bool_)) or not isinstance(decimate, (int, np.integer)) or decimate < 1:
        raise ValueError(f"decimate must be an integer >= 1 (keep every decimate-th step), got {decimate!r}")
    if decimate > 1 and (lp.cutoff_hz is None or 1.0 / (decimate * dt) < 4.0 * lp.cutoff_hz):
        most = (
            "no decimation without a low-pass"
            if lp.cutoff_hz is None
            else f"at most {int(1 / (4 * lp.cutoff_hz * dt))}"
        )
        raise ValueError(
            f"decimate={decimate} leaves {1 / (decimate * dt):g} Hz of the {1 / dt:g} Hz data; it must stay at least "
            f"4 times the parallel filter's cut-off ({lp.describe()}): {most}"
        )


def log_methods(log: Log) -> list[str]:
    """The default methods for a log: IDIM always (``torque_ls``, ``torque_wls``, ``torque_base``, ``torque_phys``
    and ``torque_iv`` when the reference is logged: its regressor is the instrument), and the paper's route when
    ``phi_hat`` is logged (``phi_ls``, ``phi_wls``, ``phi_tls``, ``phi_base``; ``phi_lag_ls``, ``phi_lag_base`` when
    the metadata give the update law's ``estimator_lag``)."""
    out = []
    if log.has("phi_hat"):
        out += ["phi_ls", "phi_wls", "phi_tls", "phi_base"]
        if log.estimator_lag is not None:
            out += ["phi_lag_ls", "phi_lag_base"]
    out += ["torque_ls", "torque_wls", "torque_base"]
    if log.has("reference"):
        out.append("torque_iv")
    out.append("torque_phys")
    return out


def _log_arg(log: Log | str | os.PathLike[str]) -> Log:
    return log if isinstance(log, Log) else read_log(log)


@dataclass
class PreparedLog:
    """An identification from a log with every check done (:func:`prepare_log`): :meth:`identify` runs it.

    Attributes:
        log, data: the log and its experiment (:meth:`~eval.identification.logs.Log.to_experiment`).
        arm: the reference arm (None: unknown); reference: where it comes from (for the report), or None.
        methods, lowpass, transient, x_threshold, exclude_saturated, decimate, q2_range, hold_s: the settings.
        notes: warnings about the log (the log's own and those of the preparation).
        validation: ``(log, data)`` of the ``validate`` log, or None.
    """

    log: Log
    data: ExperimentData
    arm: ArmParams | None
    reference: str | None
    methods: list[str]
    lowpass: LowPass
    transient: float
    x_threshold: float | None
    exclude_saturated: bool
    decimate: int
    q2_range: tuple[float, float]
    hold_s: float | None
    notes: list[str]
    validation: tuple[Log, ExperimentData] | None = None

    def identify(self) -> IdentificationResult:
        """Run the estimators (:func:`~eval.identification.report.identify`) and the cross-validation."""
        log = self.log
        lag_coeffs = log.estimator_lag
        lag = estimator_lag_filter(lag_coeffs, log.dt, "euler") if lag_coeffs is not None else None
        result = identify(
            self.data,
            self.arm or ArmParams(),
            self.methods,
            self.lowpass,
            lag,
            self.transient,
            self.x_threshold,
            self.exclude_saturated,
            self.decimate,
            self.q2_range,
        )
        if self.arm is None:
            result.true = np.full(12, np.nan)
            result.arm = None
        result.warnings[:0] = list(self.notes)
        info = log.info(self.hold_s)
        result.settings.update(
            {
                "log": info,
                "reference": self.reference,
                "scenario": Path(log.path).stem,
                "controller": log.metadata.get("controller"),
                "controller_kwargs": {},
                "dt_s": log.dt,
                "duration_s": info["duration_s"],
                "estimator_lag": lag_coeffs,
            }
        )
        if self.validation is not None:
            second, data2 = self.validation
            cross_validate(result, data2, self.lowpass, self.transient, label=second.path)
        return result


def prepare_log(
    log: Log | str | os.PathLike[str],
    arm: ArmParams | Mapping[str, Any] | str | os.PathLike[str] | None = None,
    methods: Sequence[str] | str | None = None,
    lowpass: LowPass | None = None,
    transient: float = 2.0,
    x_threshold: float | None = 0.5,
    exclude_saturated: bool = False,
    hold_s: float | None = None,
    decimate: int = 1,
    validate: Log | str | os.PathLike[str] | None = None,
    q2_range: tuple[float, float] = Q2_RANGE,
) -> PreparedLog:
    """Check everything :func:`identify_log` needs (the log, the methods, the filter, the samples) and convert the
    log, without estimating: ``prepare_log(...).identify()`` is ``identify_log(...)``. Arguments and errors as
    :func:`identify_log`."""
    log = _log_arg(log)
    true_arm: ArmParams | None
    try:
        true_arm = _parse_arm(arm) if arm is not None else log.arm
    except TypeError as exc:
        raise ValueError(f"arm: {exc}") from None
    reference = (
        (f"--arm {arm}" if isinstance(arm, (str, os.PathLike)) else "the given arm")
        if arm is not None
        else ("the log's arm metadata" if log.arm is not None else None)
    )
    method_list = _methods_list(methods) if methods is not None else log_methods(log)
    needs = {
        "phi": ("phi_hat", "the phi_hat1, phi_hat2 columns"),
        "phi_lag": ("phi_hat", "the phi_hat1, phi_hat2 columns and the metadata estimator_lag"),
    }
    for m in method_list:
        src, est = parse_method(m)
        if src in needs and not log.has("phi_hat"):
            raise ValueError(f"method {m!r} needs {needs[src][1]}; log {log.path!r} has no phi_hat (drop the method)")
        if src == "phi_lag" and log.estimator_lag is None:
            raise ValueError(
                f"method {m!r} needs the controller's update law: metadata 'estimator_lag: [a_0, ...]' (e.g. [80.0] "
                f"for the paper's rfac); log {log.path!r} has none"
            )
        if est == "iv" and not log.has("reference"):
            raise ValueError(
                f"method {m!r} uses the reference as instruments: columns q_d1, q_d2, qd_d1, qd_d2, qdd_d1, qdd_d2; "
                f"log {log.path!r} has none"
            )
    transient = _number("transient", transient, strict=False, unit=" s")
    if x_threshold is not None:
        x_threshold = _number("x_threshold", x_threshold, unit=" N m (or None: no regime selection)")
    if lowpass is not None and not isinstance(lowpass, LowPass):
        raise ValueError(f"lowpass must be a LowPass or None, got {lowpass!r}")
    lp = lowpass if lowpass is not None else LowPass()
    dt = log.dt
    lp.sos(dt)  # below the log's Nyquist frequency
    _check_decimate(decimate, lp, dt)
    notes = list(log.warnings)
    if not log.has("tau") and true_arm is None:
        notes.append(
            f"log {log.path!r}: currents converted with the default arm's drive constants n_r k_t = "
            f"{ArmParams().torque_per_amp.tolist()} N m/A (no --arm and no arm metadata)"
        )
    data = log.to_experiment(true_arm, hold_s)
    _require_samples(log, transient, lp)
    validation = None
    if validate is not None:
        second = _log_arg(validate)
        lp.sos(second.dt)
        validation = (second, second.to_experiment(true_arm if true_arm is not None else second.arm, hold_s))
        _require_samples(second, transient, lp)
        notes.extend(w for w in second.warnings if w not in notes)
    return PreparedLog(
        log,
        data,
        true_arm,
        reference,
        method_list,
        lp,
        transient,
        x_threshold,
        bool(exclude_saturated),
        int(decimate),
        (float(q2_range[0]), float(q2_range[1])),
        hold_s,
        notes,
        validation,
    )


def identify_log(
    log: Log | str | os.PathLike[str],
    arm: ArmParams | Mapping[str, Any] | str | os.PathLike[str] | None = None,
    methods: Sequence[str] | str | None = None,
    lowpass: LowPass | None = None,
    transient: float = 2.0,
    x_threshold: float | None = 0.5,
    exclude_saturated: bool = False,
    hold_s: float | None = None,
    decimate: int = 1,
    validate: Log | str | os.PathLike[str] | None = None,
    q2_range: tuple[float, float] = Q2_RANGE,
) -> IdentificationResult:
    """Identify the 12 lumped coefficients from a recorded log (:mod:`eval.identification.logs`).

    The same estimators, report, identifiability and condition numbers as :func:`run_identification` on the log's
    experiment (:meth:`~eval.identification.logs.Log.to_experiment`): ``identify_log`` of a log written by
    ``write_log(path, result.data, ...)`` at the experiment's rate reproduces ``result`` (every method, to
    rounding). Every check (the log's, the methods', the filter's) runs before the first estimate.

    Args:
        log: a path (CSV, ``.csv.gz``, Parquet) or a :class:`~eval.identification.logs.Log`.
        arm: the arm the log comes from, as far as it is known (``ArmParams``, dict or TOML/JSON file): its drive
            constants convert currents (eq. 5) and its coefficients fill the report's ``true`` column. Default:
            the log's metadata ``arm``; without either, the currents use ``ArmParams()``'s drive constants (with a
            warning) and the ``true`` column is empty.
        methods: default :func:`log_methods`. ``phi*`` methods need ``phi_hat`` columns, ``phi_lag*`` the metadata
            ``estimator_lag``, ``*_iv`` the reference columns.
        lowpass: the parallel filter (default ``LowPass()``, 20 Hz; the command line's is 10 Hz); transient [s]
            from the first row; ``x_threshold`` [N m] the paper's regime for the ``phi*`` methods.
        hold_s: how long [s] each row's torque was applied (default: the metadata's, else the sample period).
        decimate: keep every ``decimate``-th sample after the parallel filter (Gautier's decimation).
        validate: a second log (same arm): ``result.validation`` gets every method's torque prediction error on
            it (:func:`~eval.identification.report.cross_validate`).
        q2_range: the elbow range [rad] of the physical-consistency check.

    Raises:
        LogError: a malformed log (the message names the column and the rows), too few samples after the
            transient.
        ValueError: a bad argument or a method the log cannot serve.
    """
    return prepare_log(
        log, arm, methods, lowpass, transient, x_threshold, exclude_saturated, hold_s, decimate, validate, q2_range
    ).identify()


def _require_samples(log: Log, transient: float, lp: LowPass) -> None:
    """Enough rows after the transient and inside the filter's edges: at least ``MIN_SAMPLES_PER_UNKNOWN`` per
    unknown of joint 1's 7 coefficients (LogError naming the rows otherwise)."""
    t = log.columns["t"] - log.columns["t"][0]
    edge = 0 if lp.cutoff_hz is None else int(math.ceil(3.0 / (lp.cutoff_hz * log.dt)))
    usable = np.flatnonzero(t + 0.5 * log.dt >= transient)
    usable = usable[(usable < log.rows - 1 - edge) & (usable >= (0 if lp.causal else edge))]
    need = MIN_SAMPLES_PER_UNKNOWN * 7
    if usable.size < need:
        span = log.where(usable) if usable.size else "none"
        raise log.error(
            f"only {usable.size} usable samples ({span}) of its {log.where(np.arange(log.rows))} (t = 0 to "
            f"{t[-1]:.6g} s) after the {transient:g} s transient and the low-pass's {edge} edge samples at each end; "
            f"identification needs at least {need} ({MIN_SAMPLES_PER_UNKNOWN} per unknown of joint 1's 7 "
            "coefficients): log longer, or shorten the transient (--transient)"
        )


def identify_scenario(
    design: ExcitationDesign | None = None,
    duration: float = 12.0,
    transient: float = 2.0,
    arm: ArmParams | Mapping[str, Any] | str | os.PathLike[str] | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
    **design_kwargs: Any,
) -> Any:
    """The experiment of :func:`run_identification` as an evaluation scenario (``eval.scenarios.Scenario``).

    The same environment (the true ``arm``, ``trajectory=`` the excitation's dict spec, ``initial_q="reference"``,
    ``duration`` [s], ``env_kwargs``) with ``[metrics] transient = transient`` [s], so that the harness's online
    identification (:class:`~eval.identification.online.EpisodeIdentification`, causal 20 Hz filter, ``|X| <=
    0.5`` N m) selects the samples ``run_identification(..., lowpass=LowPass(20.0, causal=True))`` does.

    Args:
        design: the excitation (default: :func:`design_excitation` with identify's defaults and
            ``design_kwargs``, e.g. ``optimize_coefficients=False`` for a quick one; ``duration`` is passed on).
    """
    from eval.scenarios import load_scenario

    true_arm = _parse_arm(arm)
    if design is None:
        kw = {"kind": "circle+fourier", "harmonics": 5, "nominal": true_arm, "seed": 0, **design_kwargs}
        design = design_excitation(duration=duration, **kw)
    env = {"initial_q": "reference", **dict(env_kwargs or {})}
    env.update({"trajectory": design.trajectory_spec(), "duration": float(duration), "arm": true_arm.to_dict()})
    raw = {
        "name": "identify",
        "description": f"the excitation of rfac-bench identify ({design.kind}), {duration:g} s from the reference",
        "env": env,
        "metrics": {"transient": float(transient)},
    }
    return load_scenario(raw)

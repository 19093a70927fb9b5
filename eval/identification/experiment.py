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

Angles rad, velocities rad/s, torques N m, time s, ``omega_f`` rad/s.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rfac_gym.io import to_jsonable as _jsonable
from rfac_gym.model import ArmParams

from .data import ExperimentData
from .excitation import KINDS, ExcitationDesign, ExcitationLimits, design_excitation
from .report import DEFAULT_METHODS, METHODS, IdentificationResult, identify, parse_method
from .signals import DiscreteFilter, LowPass, estimator_lag_filter

__all__ = ["collect_data", "lag_filter_for", "load_arm_file", "run_identification", "identify_scenario"]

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
    for obj in (controller, getattr(controller, "base", None)):
        if obj is None or "estimator_lag" not in getattr(obj, "identification", ()):
            continue
        coeffs = obj.estimator_lag()
        if coeffs is not None:
            c = np.asarray(coeffs, dtype=np.float64)
            c = c[env] if c.ndim == 2 else c.reshape(-1)
            return estimator_lag_filter(c.tolist(), dt, "euler")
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
    result = identify(data, true_arm, method_list, lp, lag, transient, x_threshold, bool(exclude_saturated))
    result.excitation = {**design.to_dict(), "usage_run": run_usage}
    result.settings.update(
        {
            "controller": controller,
            "controller_kwargs": ctrl_kwargs,
            "duration_s": duration,
            "seed": seed,
            "env": _jsonable({k: v for k, v in kw.items() if not callable(v)}),
            "dt_s": env.dt,
            "nominal_arm_for_excitation": nominal_arm.to_dict(),
        }
    )
    result.design = design
    env.close()
    return result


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

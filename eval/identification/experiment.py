"""The identification experiment: data collection in ``RFAC-Arm2-v0`` and the whole procedure (paper Sec. IV).

* :func:`collect_data`: run a controller for one episode and record what a real experiment has (measured
  ``q``, ``qd``, the reference, the applied torque and the controller's ``phi_hat``) as
  :class:`~eval.identification.data.ExperimentData`.
* :func:`lag_filter_for`: the estimator lag ``phi -> phi_hat`` of a regressor-free adaptive controller.
* :func:`load_arm_file`: ``ArmParams`` from a TOML or JSON file.
* :func:`run_identification`: excitation design (eq. 24), experiment, and :func:`identify
  <eval.identification.report.identify>` with every method (eq. 25, Table I).

Angles rad, velocities rad/s, torques N m, time s, ``omega_f`` rad/s.
"""

from __future__ import annotations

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
from .excitation import design_excitation
from .report import DEFAULT_METHODS, IdentificationResult, identify, parse_method
from .signals import DiscreteFilter, LowPass, estimator_lag_filter

__all__ = ["collect_data", "lag_filter_for", "load_arm_file", "run_identification"]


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


def lag_filter_for(controller: Any, dt: float) -> DiscreteFilter | None:
    """The estimator's transfer function ``phi -> phi_hat`` of a regressor-free adaptive controller.

    Reads the update-law coefficients ``a_0..a_{m-1}`` of eq. 21-22 from the controller (attribute
    ``acoef`` of ``policies.rfac.RFAC``) and discretises
    ``H(s) = 1 - s^m / A(s)`` (:func:`estimator_lag_filter`) with forward Euler, the discretisation of a
    sampled integrator chain. Returns None for a controller without such a law.
    """
    coeffs = getattr(controller, "acoef", None)
    if coeffs is None:
        return None
    c = np.asarray(coeffs, dtype=np.float64).reshape(-1)
    return estimator_lag_filter(c.tolist(), dt, "euler")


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


def run_identification(
    arm: ArmParams | Mapping[str, Any] | str | os.PathLike[str] | None = None,
    excitation: str = "circle+fourier",
    optimize_excitation: bool = True,
    harmonics: int = 5,
    omega_f: float = 2 * math.pi * 0.2,
    duration: float = 12.0,
    transient: float = 2.0,
    controller: str = "rfac",
    controller_kwargs: Mapping[str, Any] | None = None,
    methods: Sequence[str] = DEFAULT_METHODS,
    lowpass: LowPass | None = None,
    x_threshold: float | None = 0.5,
    exclude_saturated: bool = False,
    env_kwargs: Mapping[str, Any] | None = None,
    nominal: ArmParams | Mapping[str, Any] | None = None,
    limits: Any = None,
    seed: int = 0,
    design: Any = None,
) -> IdentificationResult:
    """The paper's identification procedure end to end (Section IV).

    1. Excitation (eq. 24): :func:`~eval.identification.excitation.design_excitation` of
       ``kind=excitation`` (default: the Fourier series on the circle, as the paper does), optimised for the
       condition number of the stacked regressor under angle, speed and current limits (the current and the
       column scaling from the *nominal* arm ``nominal``; default: the simulated arm itself, i.e. a designer
       who knows the geometry, the drives and roughly the inertias) unless ``optimize_excitation=False``.
    2. Experiment: ``RFAC-Arm2-v0`` with ``trajectory=`` the excitation, starting on the reference
       (``initial_q="reference"``), ``duration`` [s], sensor noise etc. from ``env_kwargs``; the
       ``controller`` (default ``"rfac"``, built by ``policies.make``) closes the loop.
    3. Estimation: :func:`identify` with every method in ``methods`` on the same samples (after
       ``transient`` [s], unsaturated, ``|X| <= x_threshold`` [N m]).

    Args:
        arm: the true (simulated) arm: ``ArmParams``, a dict of fields, or a TOML/JSON file of fields.
        design: an existing :class:`~eval.identification.excitation.ExcitationDesign` to use instead of designing one.

    Returns:
        :class:`IdentificationResult` with ``.data`` (the :class:`ExperimentData`) and ``.design`` attached.
    """
    from rfac_gym.env import RFACArm2Env

    true_arm = _parse_arm(arm)
    nominal_arm = _parse_arm(nominal) if nominal is not None else true_arm
    if design is None:
        design = design_excitation(
            kind=excitation,
            harmonics=harmonics,
            omega_f=omega_f,
            nominal=nominal_arm,
            limits=limits,
            optimize_coefficients=optimize_excitation,
            seed=seed,
            horizon=None,
        )
    kw = dict(env_kwargs or {})
    for k in ("arm", "trajectory", "duration"):
        if k in kw:
            raise ValueError(f"env_kwargs must not set {k!r} (run_identification sets it)")
    kw.setdefault("initial_q", "reference")
    env = RFACArm2Env(arm=true_arm, trajectory=design.trajectory, duration=duration, **kw)
    import policies

    ctrl_kwargs = dict(controller_kwargs or {})
    ctrl = policies.make(controller, env, **ctrl_kwargs)
    data = collect_data(env, ctrl, seed=seed)
    data.meta.update({"controller": controller, "controller_kwargs": ctrl_kwargs, "duration_s": duration})
    lag = lag_filter_for(ctrl, env.dt)
    if lag is None and any(parse_method(m)[0] == "phi_lag" for m in methods):
        raise ValueError(
            f"controller {controller!r} has no regressor-free update law to take the lag from; "
            "drop the phi_lag_* methods"
        )
    result = identify(data, true_arm, methods, lowpass, lag, transient, x_threshold, exclude_saturated)
    result.excitation = design.to_dict()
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

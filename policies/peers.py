"""Peers of the regressor-free law a reviewer would ask for: time-delay control and linear ADRC.

Both need one piece of arm knowledge, a constant diagonal inertia estimate ``M_bar`` [kg m^2] (TDC's ``M_bar``,
ADRC's ``b0 = 1 / M_bar``). Both are stable only if ``M_bar`` is not too large: TDC needs every eigenvalue of
``M(q)^-1 M_bar`` in (0, 2). The default ``M_bar = (0.12, 0.06)`` kg m^2 was tuned for the default arm (eigenvalues
of ``M^-1 M_bar`` in [0.15, 0.97] over the paper's circle); with ``model=`` it is designed from the nominal model
(:func:`design_m_bar`).

Construction-time stability check (``check_stability``, :mod:`policies.base`): ``tdc`` checks ``eig(M^-1 M_bar) < 2``
with its nominal model (over every elbow angle) or, without one, ``max(M_bar) / inertia_min < 2`` (default
``inertia_min`` 0.08 kg m^2, the default arm's; the default ``M_bar`` gives 1.5). ``adrc`` has no comparably simple
bound (its stability depends on ``b0 / b``, ``omega_c``, ``omega_o`` and ``dt`` together) and is not checked.

Per-env keyword values (:class:`policies.base.PerEnv`): every numeric keyword of both laws; ``M_bar`` is then
designed and checked per env, and each env's actions equal those of the law built with its values alone.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .base import (
    DEFAULT_INERTIA_MIN,
    Controller,
    NominalModel,
    check_bandwidth,
    env_value,
    feedback,
    feedback_gains,
    gain_array,
    inertia_matrices,
    per_env_problems,
    report_stability,
    resolve_models,
    scalar_array,
    stability_mode,
)

__all__ = ["TDC", "ADRC", "design_m_bar", "DEFAULT_M_BAR", "eso_gain"]

#: Default constant inertia estimate [kg m^2] (tuned for the default arm, see the module docstring).
DEFAULT_M_BAR = (0.12, 0.06)


def design_m_bar(model: NominalModel, scale: float = 1.0) -> NDArray[np.float64]:
    """``M_bar = c diag(M_hat(q2 = pi/2))`` with ``c`` such that ``max_q2 lambda_max(M_hat(q2)^-1 M_bar) = scale``.

    With ``scale = 1`` the fastest TDC error mode is dead-beat on the nominal model and the stability condition
    (eigenvalues of ``M^-1 M_bar`` below 2) tolerates inertia errors up to a factor 2.

    Raises:
        ValueError: if the nominal inertia matrix is not positive definite for some ``q2``, or ``model`` holds one
            coefficient set per env (design each env's alone).
    """
    if model.per_env:
        raise ValueError("design_m_bar needs one nominal model, not a per-env one (design each env's model alone)")
    c2 = np.cos(np.linspace(-math.pi, math.pi, 73))
    m11, m12, m21, m22 = model.mass_elements(c2)
    M = np.stack([np.stack([m11, m12], -1), np.stack([m21, m22], -1)], -2)
    if np.min(np.linalg.eigvalsh(inertia_matrices(model))) <= 0:
        raise ValueError(f"the nominal inertia matrix of {model!r} is not positive definite; cannot design M_bar")
    m11c, _, _, m22c = model.mass_elements(np.array([0.0]))
    shape = np.array([m11c[0], m22c[0]])
    lam = np.max(np.real(np.linalg.eigvals(np.linalg.solve(M, np.diag(shape)[None]))))
    return scale * shape / lam


def _m_bar(m_bar: Any, model: NominalModel | None) -> NDArray[np.float64]:
    """``m_bar`` validated, else designed from the nominal model (per env for a per-env model), else the default:
    (2,) or (n, 2) [kg m^2]."""
    if m_bar is not None:
        return gain_array("m_bar", m_bar)
    if model is None:
        return np.array(DEFAULT_M_BAR, dtype=np.float64)
    if not model.per_env:
        return design_m_bar(model)
    rows = []
    for i in range(model.coefficients.shape[0]):
        try:
            rows.append(design_m_bar(env_value(model, i)))
        except ValueError as exc:
            raise ValueError(f"env {i}: {exc}") from None
    return np.array(rows)


def _tdc_problems(model: NominalModel | None, m_bar: NDArray, inertia_min: float) -> list[str]:
    """``eig(M^-1 M_bar) < 2`` with the nominal model over every elbow angle, else ``max(M_bar) / inertia_min < 2``."""
    if model is not None:
        M = inertia_matrices(model)
        if np.min(np.linalg.eigvalsh(M)) <= 0:
            return ["its nominal inertia matrix is not positive definite at every elbow angle"]
        ratio = float(np.max(np.linalg.eigvals(np.linalg.solve(M, np.diag(m_bar)[None])).real))
        where = "with the nominal model's inertia over every elbow angle"
    else:
        ratio = float(np.max(m_bar)) / inertia_min
        where = f"with M = inertia_min I = {inertia_min:g} kg m^2 (no nominal model)"
    if ratio < 2.0:
        return []
    return [
        f"M_bar = {m_bar.tolist()} kg m^2 {where}: largest eigenvalue of M^-1 M_bar = {ratio:.3f}, the "
        f"time-delay estimate needs 0 < eig(M^-1 M_bar) < 2"
    ]


class TDC(Controller):
    """Time-delay control (Youcef-Toumi & Ito 1990; robot form of Hsia & Gao 1990).

    The arm is written ``M_bar qdd + h = tau`` with everything else lumped into ``h``; TDC estimates ``h`` from the
    previous step, ``h_hat_k = tau_{k-1} - M_bar qdd_{k-1}``, with ``qdd_{k-1} = (qd_k - qd_{k-1}) / dt`` (the
    acceleration produced by the previous, *applied* torque), and commands
    ``tau_k = M_bar (qdd_d - Kv e' - Kp e) + h_hat_k``.

    Anti-windup: none needed; the only memory is the previous *applied* (saturated) torque.

    Args:
        env: the environment.
        model: optional nominal model used to design ``M_bar`` (:func:`design_m_bar`) and by the stability check.
        m_bar: constant diagonal inertia [kg m^2] (default :data:`DEFAULT_M_BAR`, or from ``model``).
        kp, kv: [1/s^2], [1/s] (default 100, 10 as the paper's PD).
        check_stability: ``"warn"`` (default), ``"raise"`` or ``"off"``: checks ``0 < eig(M^-1 M_bar) < 2`` when the
            controller is made (module docstring).
        inertia_min: ``lambda_min(M)`` that check assumes without a nominal model [kg m^2] (default 0.08).

    Per-env keywords: ``model`` (one nominal model per env, ``"true"`` that env's own arm; ``M_bar`` is then designed
    and checked per env), ``m_bar`` [kg m^2], ``kp`` [1/s^2], ``kv`` [1/s], ``inertia_min`` [kg m^2].

    Outputs: ``model_term = h_hat``; ``phi_hat = tau_applied - (tau_applied - h_hat) / M_bar``.
    """

    name = "tdc"
    per_env_keywords = ("model", "m_bar", "kp", "kv", "inertia_min")
    search_space = {"kp": {"log_uniform": [10.0, 20000.0]}, "kv": {"log_uniform": [1.0, 300.0]}}  # 1/s^2, 1/s
    identification = frozenset({"phi_hat"})

    @classmethod
    def matched_gains(cls, omega: float, zeta: float, nominal: Any = None) -> dict[str, Any]:
        """Kp = omega^2, Kv = 2 zeta omega (its time-delay estimate cancels the dynamics as computed torque does).

        Args:
            omega: natural frequency [rad/s]; zeta: damping [-]; nominal: unused.
        """
        check_bandwidth(cls.name, omega, zeta)
        return {"kp": omega**2, "kv": 2.0 * zeta * omega}

    def __init__(
        self,
        env: Any,
        *,
        model: Any = None,
        m_bar: Any = None,
        kp: Any = 100.0,
        kv: Any = 10.0,
        check_stability: Any = "warn",
        inertia_min: Any = DEFAULT_INERTIA_MIN,
    ) -> None:
        super().__init__(env)
        n = self._bind_per_env(
            model=model, m_bar=m_bar, kp=kp, kv=kv, check_stability=check_stability, inertia_min=inertia_min
        )
        self.model = resolve_models(model, env, self.name)
        self.m_bar = _m_bar(m_bar, self.model)
        self.check_stability = stability_mode(check_stability)
        self.inertia_min = scalar_array("inertia_min", inertia_min)
        if self.check_stability != "off":
            self.stability_problems = per_env_problems(
                n, _tdc_problems, model=self.model, m_bar=self.m_bar, inertia_min=self.inertia_min
            )
            report_stability(self.name, self.stability_problems, self.check_stability)
        self.kp = gain_array("kp", kp)
        self.kv = gain_array("kv", kv)
        self._K = feedback_gains(self.kp, self.kv, n)
        self._inv_dt = 1.0 / self.dt
        self._inv_m = 1.0 / self.m_bar

    def _allocate(self, n: int) -> None:
        self._qd_prev = np.zeros((n, 2))
        self._tau_prev = np.zeros((n, 2))

    def _start(self, obs: NDArray, mask: NDArray[np.bool_]) -> None:
        self._qd_prev[mask] = obs[mask][:, self._cqd]  # zero acceleration and torque: h_hat = 0
        self._tau_prev[mask] = 0.0

    def _act(self, obs: NDArray) -> NDArray[np.float32]:
        qd = obs[:, self._cqd]
        a_ref = feedback(self._error(obs), self._K)
        a_ref += obs[:, self._cqdd_des]
        h_hat = self._tau_prev - self.m_bar * (qd - self._qd_prev) * self._inv_dt
        tau = self.m_bar * a_ref + h_hat
        action, applied, _ = self._saturate(tau)
        self._tau_prev = applied
        self._qd_prev = qd
        self._phi_hat = applied - (applied - h_hat) * self._inv_m
        self._model_term = h_hat
        self._tau_cmd = tau
        return action


def eso_gain(dt: float, omega_o: float) -> tuple[NDArray, NDArray]:
    """``(Phi, L)`` of the discrete current-form extended state observer with a triple pole at ``exp(-omega_o dt)``.

    ``Phi`` is the zero-order-hold transition of ``z = [q, qd, f]``
    (``z' = [[0, 1, 0], [0, 0, 1], [0, 0, 0]] z + [0, b0, 0] u``);
    ``L`` places the eigenvalues of the estimation error ``(I - L C) Phi`` (Ackermann's formula on ``(Phi, C Phi)``).
    """
    T = dt
    Phi = np.array([[1.0, T, 0.5 * T * T], [0.0, 1.0, T], [0.0, 0.0, 1.0]])
    Cp = np.array([[1.0, 0.0, 0.0]]) @ Phi
    O = np.vstack([Cp, Cp @ Phi, Cp @ Phi @ Phi])
    zo = math.exp(-omega_o * T)
    alpha = (Phi - zo * np.eye(3)) @ (Phi - zo * np.eye(3)) @ (Phi - zo * np.eye(3))
    L = alpha @ np.linalg.solve(O, np.array([0.0, 0.0, 1.0]))
    return Phi, L


class ADRC(Controller):
    """Linear active disturbance rejection control, bandwidth-parameterised (Gao 2003), per joint.

    Each joint is treated as ``qdd = b0 u + f`` with ``b0 = 1 / M_bar`` and ``f`` the *total disturbance* (coupling,
    Coriolis, friction, inertia error, external torque). A third-order linear extended state observer on the measured
    angle estimates ``z = [q, qd, f]``; it is implemented in the discrete current-estimator form (Miklosovic, Radke &
    Gao 2006), ZOH prediction with the applied torque then correction with the new angle, with a triple pole at
    ``-omega_o``. Control law: ``u = (qdd_d + Kp (q_d - z1) + Kd (qd_d - z2) - z3) / b0`` with ``Kp = omega_c^2``,
    ``Kd = 2 omega_c``. The measured velocity is used only to initialise the observer.

    Anti-windup: the observer is driven by the *applied* (saturated) torque, so ``f`` is not corrupted by the
    saturation deficit and nothing integrates it.

    Args:
        env: the environment.
        model: optional nominal model used only to design ``M_bar``.
        m_bar: constant diagonal inertia [kg m^2] (``b0 = 1 / M_bar``; default :data:`DEFAULT_M_BAR`).
        omega_c: controller bandwidth [rad/s] (default 10, the paper's PD natural frequency).
        omega_o: observer bandwidth [rad/s] (default 1000, i.e. ``omega_o dt = 1`` at 1 kHz; tracking improves with
            it: 37.8 / 6.3 / 1.6 mm RMS at 100 / 300 / 1000 rad/s on the paper's circle).

    Per-env keywords: ``model`` (``M_bar`` designed per env), ``m_bar`` [kg m^2], ``omega_c`` [rad/s], ``omega_o``
    [rad/s] (one observer gain per env).

    Outputs: ``model_term = -z3 / b0`` [N m] (the torque spent cancelling the estimated total disturbance);
    ``phi_hat = tau_applied - (b0 tau_applied + z3)``.
    """

    name = "adrc"
    per_env_keywords = ("model", "m_bar", "omega_c", "omega_o")
    search_space = {"omega_c": {"log_uniform": [1.0, 150.0]}, "omega_o": {"log_uniform": [10.0, 2000.0]}}  # rad/s
    identification = frozenset({"phi_hat"})

    @classmethod
    def matched_gains(cls, omega: float, zeta: float, nominal: Any = None) -> dict[str, Any]:
        """omega_c = omega (its PD on the estimated double integrator has a double pole at -omega_c; zeta = 1 only);
        the observer bandwidth stays at its default.

        Args:
            omega: natural frequency [rad/s]; zeta: damping, 1 only [-]; nominal: unused.
        """
        check_bandwidth(cls.name, omega, zeta, real_poles=True)
        return {"omega_c": omega}

    def __init__(
        self, env: Any, *, model: Any = None, m_bar: Any = None, omega_c: Any = 10.0, omega_o: Any = 1000.0
    ) -> None:
        super().__init__(env)
        n = self._bind_per_env(model=model, m_bar=m_bar, omega_c=omega_c, omega_o=omega_o)
        self.model = resolve_models(model, env, self.name)
        self.m_bar = _m_bar(m_bar, self.model)
        self.b0 = 1.0 / self.m_bar
        self.omega_c = gain_array("omega_c", omega_c)
        self.omega_o = scalar_array("omega_o", omega_o)
        omegas = np.ravel(self.omega_o)
        bad = np.flatnonzero(omegas * self.dt > 2.0)
        if bad.size:
            i = int(bad[0])
            where = "" if n is None else f" (env {i})"
            raise ValueError(
                f"omega_o * dt must be <= 2 for a usable discrete observer{where}, got {omegas[i] * self.dt}"
            )
        self.kp = self.omega_c**2
        self.kd = 2.0 * self.omega_c
        gains = [eso_gain(self.dt, float(w)) for w in omegas]
        self._Phi = gains[0][0]  # the same for every env (depends on dt only)
        # one observer gain (3,); per env (n, 1, 3), broadcast over the joints
        self._L = gains[0][1] if n is None else np.stack([L for _, L in gains])[:, None, :]
        self._PhiT = self._Phi.T.copy()
        T = self.dt
        self._Gam = self.b0[..., None] * np.array([0.5 * T * T, T, 0.0])  # (2, 3) or per env (n, 2, 3)

    def _allocate(self, n: int) -> None:
        self._z = np.zeros((n, 2, 3))
        self._u_prev = np.zeros((n, 2))

    def _start(self, obs: NDArray, mask: NDArray[np.bool_]) -> None:
        o = obs[mask]
        z = np.zeros((o.shape[0], 2, 3))
        z[:, :, 0] = o[:, self._cq]
        z[:, :, 1] = o[:, self._cqd]
        # stored as the *previous* corrected estimate with zero torque: the prediction below keeps it unchanged up
        # to dt * qd, and the correction pulls it onto the measured angle
        z[:, :, 0] -= self.dt * z[:, :, 1]
        self._z[mask] = z
        self._u_prev[mask] = 0.0

    def _act(self, obs: NDArray) -> NDArray[np.float32]:
        q = obs[:, self._cq]
        z = self._z @ self._PhiT + self._u_prev[:, :, None] * self._Gam
        z += (q - z[:, :, 0])[:, :, None] * self._L
        z1, z2, z3 = z[:, :, 0], z[:, :, 1], z[:, :, 2]
        u0 = obs[:, self._cqdd_des] + self.kp * (obs[:, self._cqdes] - z1) + self.kd * (obs[:, self._cqd_des] - z2)
        tau = (u0 - z3) * self.m_bar
        action, applied, _ = self._saturate(tau)
        self._z = z
        self._u_prev = applied
        self._phi_hat = applied - (self.b0 * applied + z3)
        self._model_term = -z3 * self.m_bar
        self._tau_cmd = tau
        return action

"""Non-adaptive controllers: PD on the joint error, and computed torque (feedback linearisation).

Both are stateless: nothing can wind up when the current saturates.

Construction-time stability check (``check_stability``, :mod:`policies.base`): ``pd`` checks the velocity-loop bound
``Kv dt < 2 lambda_min(M)`` with ``lambda_min(M) = inertia_min`` (it has no model; default 0.08 kg m^2, the default
arm's); ``ctc``'s velocity gain is ``M_hat Kv``, and with ``M = M_hat`` (all it knows) the bound
``eig(M^-1 M_hat Kv dt) < 2`` reduces to ``Kv dt < 2``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from rfac_gym.lumped import COEFFICIENTS
from rfac_gym.model import ArmModel

from .base import (
    DEFAULT_INERTIA_MIN,
    Controller,
    NominalModel,
    gain_vector,
    guarded_inverse,
    positive_scalar,
    report_stability,
    resolve_model,
    stability_mode,
    velocity_loop_ratio,
)

__all__ = ["PD", "CTC"]


class PD(Controller):
    """PD control on the joint error, no model: ``tau = -Kp e - Kv e'`` [N m].

    Args:
        env: the environment (reads dt, tau_max, observation_layout).
        kp: proportional gain per joint [N m/rad] (default 100, the paper's PD gain used as a torque gain).
        kv: derivative gain per joint [N m s/rad] (default 10).
        check_stability: ``"warn"`` (default), ``"raise"`` or ``"off"``: checks ``Kv dt < 2 inertia_min`` when the
            controller is made (module docstring).
        inertia_min: ``lambda_min(M)`` that check assumes [kg m^2] (default 0.08, the default arm's).

    Needs to know: nothing about the arm. ``phi_hat`` and ``model_term`` are NaN (no model).
    """

    name = "pd"

    def __init__(
        self,
        env: Any,
        *,
        kp: Any = 100.0,
        kv: Any = 10.0,
        check_stability: Any = "warn",
        inertia_min: float = DEFAULT_INERTIA_MIN,
    ) -> None:
        super().__init__(env)
        self.kp = gain_vector("kp", kp)
        self.kv = gain_vector("kv", kv, allow_zero=True)
        self.check_stability = stability_mode(check_stability)
        self.inertia_min = positive_scalar("inertia_min", inertia_min)
        if self.check_stability != "off":
            ratio = velocity_loop_ratio(self.kv, self.dt, None, self.inertia_min)
            if ratio >= 2.0:
                self.stability_problems = [
                    f"Kv = {self.kv.tolist()} N m s/rad at dt = {self.dt:g} s with lambda_min(M) = inertia_min = "
                    f"{self.inertia_min:g} kg m^2: Kv dt / lambda_min(M) = {ratio:.3f}, the sampled velocity loop "
                    f"needs < 2"
                ]
            report_stability(self.name, self.stability_problems, self.check_stability)
        # [e1, e2, e1', e2'] @ K = -Kp e - Kv e'; with one tau_max, [e, e'] @ [K, K / tau_max] = [tau, tau / tau_max]
        self._K = np.zeros((4, 2))
        self._K[[0, 1], [0, 1]] = -self.kp
        self._K[[2, 3], [0, 1]] = -self.kv
        self._KU = np.hstack([self._K, self._K * self._inv_tau_max]) if self._uniform_tau else None

    def _allocate(self, n: int) -> None:
        self._nan = np.full((n, 2), np.nan)
        self._phi_hat = self._model_term = self._nan
        self._E = np.zeros((n, 4))
        self._Y = np.zeros((n, 4))

    def _act(self, obs: NDArray) -> NDArray[np.float32]:
        if self._KU is None:
            tau = self._error(obs) @ self._K
            self._tau_cmd = tau
            return self._action(tau)
        self._error(obs, out=self._E)
        np.matmul(self._E, self._KU, out=self._Y)
        self._tau_cmd = self._Y[:, 0:2]
        return self._clip_inplace(self._Y[:, 2:4])


class CTC(Controller):
    """Computed torque / feedback linearisation with a nominal model (paper eqs. 3-6).

    ``tau = M_hat(q) (qdd_d - Kv e' - Kp e) + N_hat(q, qd) + F_hat qd`` (eq. 6; eq. 5 with the true model). With
    ``model="true"`` this is the oracle the other controllers are measured against.

    Args:
        env: the environment.
        model: the nominal model (required): ``ArmModel``, ``ArmParams``, path to a JSON coefficient file, or
            ``"true"`` for the oracle.
        kp: [1/s^2] per joint (default 100, the paper's value).
        kv: [1/s] per joint (default 10, the paper's value).
        m_min: floor on the eigenvalues of the estimated inertia matrix when inverting it for ``phi_hat`` [kg m^2].
        check_stability: ``"warn"`` (default), ``"raise"`` or ``"off"``: checks ``Kv dt < 2`` when the controller is
            made (module docstring).

    Outputs: ``model_term = M_hat a_ref + N_hat + F_hat qd`` (the nominal inverse-dynamics torque);
    ``phi_hat = tau_applied - qdd_pred`` with ``qdd_pred = a_ref + M_hat^-1 (tau_applied - tau_cmd)`` the
    acceleration the nominal model predicts.
    """

    name = "ctc"

    def __init__(
        self,
        env: Any,
        *,
        model: Any = None,
        kp: Any = 100.0,
        kv: Any = 10.0,
        m_min: float = 1e-3,
        check_stability: Any = "warn",
    ) -> None:
        super().__init__(env)
        self.model: NominalModel = resolve_model(model, env, "ctc", required=True)  # type: ignore[assignment]
        self.kp = gain_vector("kp", kp)
        self.kv = gain_vector("kv", kv, allow_zero=True)
        self.m_min = positive_scalar("m_min", m_min)
        self.check_stability = stability_mode(check_stability)
        if self.check_stability != "off" and np.max(self.kv) * self.dt >= 2.0:
            self.stability_problems = [
                f"Kv = {self.kv.tolist()} 1/s at dt = {self.dt:g} s: Kv dt = {np.max(self.kv) * self.dt:.3g}, the "
                f"sampled velocity loop needs eig(M^-1 M_hat Kv dt) < 2, i.e. Kv dt < 2 with M = M_hat"
            ]
        report_stability(self.name, self.stability_problems, self.check_stability)
        self._K = np.zeros((4, 2))
        self._K[[0, 1], [0, 1]] = -self.kp
        self._K[[2, 3], [0, 1]] = -self.kv

    def param_estimate(self) -> dict[str, NDArray] | None:
        if self._n == 0:
            return None
        shape = () if self._single else (self._n,)
        return {k: np.full(shape, v) for k, v in zip(COEFFICIENTS, self.model.coefficients)}

    def _act(self, obs: NDArray) -> NDArray[np.float32]:
        q, qd = obs[:, self._cq], obs[:, self._cqd]
        a_ref = self._error(obs) @ self._K
        a_ref += obs[:, self._cqdd_des]
        c, s = np.cos(q[:, 1]), np.sin(q[:, 1])
        tau = self.model.torque(q, qd, a_ref, (c, s))
        action, applied, delta = self._saturate(tau)
        if delta.any():
            i11, i12, i22 = guarded_inverse(*self.model.mass_elements(c), self.m_min)
            qdd_pred = a_ref.copy()
            qdd_pred[:, 0] += i11 * delta[:, 0] + i12 * delta[:, 1]
            qdd_pred[:, 1] += i12 * delta[:, 0] + i22 * delta[:, 1]
        else:
            qdd_pred = a_ref
        self._phi_hat = applied - qdd_pred
        self._model_term = self._tau_cmd = tau
        self._last = (q, qd, a_ref)
        return action

    def reference_model_term(self, model: ArmModel) -> NDArray | None:
        if self._n == 0:
            return None
        q, qd, a_ref = self._last
        return self._view(model.lumped.torque(q, qd, a_ref))

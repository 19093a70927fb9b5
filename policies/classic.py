"""Non-adaptive controllers: PD on the joint error, and computed torque (feedback linearisation).

Both are stateless: nothing can wind up when the current saturates.

Construction-time stability check (``check_stability``, :mod:`policies.base`): ``pd`` checks the velocity-loop bound
``Kv dt < 2 lambda_min(M)`` with ``lambda_min(M) = inertia_min`` (it has no model; default 0.08 kg m^2, the default
arm's); ``ctc``'s velocity gain is ``M_hat Kv``, and with ``M = M_hat`` (all it knows) the bound
``eig(M^-1 M_hat Kv dt) < 2`` reduces to ``Kv dt < 2``.

Per-env keyword values (:class:`policies.base.PerEnv`) are handled by the helpers here, shared with
:mod:`policies.peers`: :func:`feedback_gains` / :func:`feedback` evaluate the PD term ``-Kp e - Kv e'`` with one gain
set or one per env, :func:`env_value` / :func:`per_env_problems` run a law's single-configuration stability check
for every env.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from rfac_gym.lumped import COEFFICIENTS, LumpedModel
from rfac_gym.model import ArmModel

from .base import (
    DEFAULT_INERTIA_MIN,
    Controller,
    NominalModel,
    check_bandwidth,
    feedback,
    feedback_gains,
    gain_array,
    guarded_inverse,
    mean_inertia_diagonal,
    per_env_problems,
    report_stability,
    resolve_models,
    scalar_array,
    stability_mode,
    velocity_loop_ratio,
)

__all__ = ["PD", "CTC"]


# ---------------------------------------------------------------------------------------------------------
# the laws
# ---------------------------------------------------------------------------------------------------------
def _pd_problems(kv: NDArray, dt: float, inertia_min: float) -> list[str]:
    """``Kv dt / inertia_min < 2`` (the sampled velocity loop with ``M = inertia_min I``)."""
    ratio = velocity_loop_ratio(kv, dt, None, inertia_min)
    if ratio < 2.0:
        return []
    return [
        f"Kv = {kv.tolist()} N m s/rad at dt = {dt:g} s with lambda_min(M) = inertia_min = {inertia_min:g} kg m^2: "
        f"Kv dt / lambda_min(M) = {ratio:.3f}, the sampled velocity loop needs < 2"
    ]


class PD(Controller):
    """PD control on the joint error, no model: ``tau = -Kp e - Kv e'`` [N m].

    Args:
        env: the environment (reads dt, tau_max, observation_layout).
        kp: proportional gain per joint [N m/rad] (default 100, the paper's PD gain used as a torque gain).
        kv: derivative gain per joint [N m s/rad] (default 10).
        check_stability: ``"warn"`` (default), ``"raise"`` or ``"off"``: checks ``Kv dt < 2 inertia_min`` when the
            controller is made (module docstring).
        inertia_min: ``lambda_min(M)`` that check assumes [kg m^2] (default 0.08, the default arm's).

    Per-env keywords: ``kp`` [N m/rad], ``kv`` [N m s/rad], ``inertia_min`` [kg m^2].

    Needs to know: nothing about the arm. ``phi_hat`` and ``model_term`` are NaN (no model).
    """

    name = "pd"
    per_env_keywords = ("kp", "kv", "inertia_min")
    search_space = {"kp": {"log_uniform": [10.0, 20000.0]}, "kv": {"log_uniform": [1.0, 500.0]}}  # N m/rad, N m s/rad

    @classmethod
    def matched_gains(cls, omega: float, zeta: float, nominal: Any = None) -> dict[str, Any]:
        """Kp = M_jj omega^2, Kv = 2 zeta omega M_jj with M_jj the nominal inertia's diagonal averaged over the elbow
        angle (PD acts on torque, so the closed loop per joint is M_jj e'' + Kv e' + Kp e = 0).

        Args:
            omega: natural frequency [rad/s]; zeta: damping [-]; nominal: the nominal arm (default arm if None).
        """
        check_bandwidth(cls.name, omega, zeta)
        m = mean_inertia_diagonal(nominal)
        return {"kp": [float(v) for v in m * omega**2], "kv": [float(v) for v in 2.0 * zeta * omega * m]}

    def __init__(
        self,
        env: Any,
        *,
        kp: Any = 100.0,
        kv: Any = 10.0,
        check_stability: Any = "warn",
        inertia_min: Any = DEFAULT_INERTIA_MIN,
    ) -> None:
        super().__init__(env)
        n = self._bind_per_env(kp=kp, kv=kv, check_stability=check_stability, inertia_min=inertia_min)
        self.kp = gain_array("kp", kp)
        self.kv = gain_array("kv", kv, allow_zero=True)
        self.check_stability = stability_mode(check_stability)
        self.inertia_min = scalar_array("inertia_min", inertia_min)
        if self.check_stability != "off":
            self.stability_problems = per_env_problems(
                n, _pd_problems, kv=self.kv, dt=self.dt, inertia_min=self.inertia_min
            )
            report_stability(self.name, self.stability_problems, self.check_stability)
        # [e, e'] @ [K, K / tau_max] = [tau, tau / tau_max] in one product; with per-env gains or tau_max one (4, 4)
        # matrix per env, applied as feedback() applies them (each env bit for bit its single-env product)
        n_rows = n if n is not None or self._uniform_tau else self.tau_max.shape[0]
        K = feedback_gains(self.kp, self.kv, n_rows)
        inv = self._inv_tau_max if n_rows is None else np.broadcast_to(self._inv_tau_max, (n_rows, 2))[:, None, :]
        self._KU = np.concatenate([K, K * inv], axis=-1)

    def _allocate(self, n: int) -> None:
        self._nan = np.full((n, 2), np.nan)
        self._phi_hat = self._model_term = self._nan
        self._E = np.zeros((n, 4))
        self._Y = np.zeros((n, 4))
        self._E_rows, self._Y_rows = self._E[:, None, :], self._Y[:, None, :]  # (n, 1, 4) views for a per-env product

    def _act(self, obs: NDArray) -> NDArray[np.float32]:
        self._error(obs, out=self._E)
        if self._KU.ndim == 2:
            np.matmul(self._E, self._KU, out=self._Y)
        else:  # feedback()'s per-env product, into the buffer
            np.matmul(self._E_rows, self._KU, out=self._Y_rows)
        self._tau_cmd = self._Y[:, 0:2]
        return self._clip_inplace(self._Y[:, 2:4])


def _ctc_problems(kv: NDArray, dt: float) -> list[str]:
    """``Kv dt < 2`` (the sampled velocity loop with ``M = M_hat``)."""
    if np.max(kv) * dt < 2.0:
        return []
    return [
        f"Kv = {kv.tolist()} 1/s at dt = {dt:g} s: Kv dt = {np.max(kv) * dt:.3g}, the sampled velocity loop needs "
        f"eig(M^-1 M_hat Kv dt) < 2, i.e. Kv dt < 2 with M = M_hat"
    ]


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

    Per-env keywords: ``model`` (one nominal model per env; ``"true"`` is that env's own arm), ``kp`` [1/s^2],
    ``kv`` [1/s], ``m_min`` [kg m^2].

    Outputs: ``model_term = M_hat a_ref + N_hat + F_hat qd`` (the nominal inverse-dynamics torque);
    ``phi_hat = tau_applied - qdd_pred`` with ``qdd_pred = a_ref + M_hat^-1 (tau_applied - tau_cmd)`` the
    acceleration the nominal model predicts.
    """

    name = "ctc"
    per_env_keywords = ("model", "kp", "kv", "m_min")
    search_space = {"kp": {"log_uniform": [10.0, 20000.0]}, "kv": {"log_uniform": [1.0, 300.0]}}  # 1/s^2, 1/s
    bench_kwargs = {"model": "true"}  # model= is required; the cost does not depend on which
    default_variants = ({"model": "true"},)  # the oracle: the reference the others are measured against
    identification = frozenset({"phi_hat"})

    @classmethod
    def matched_gains(cls, omega: float, zeta: float, nominal: Any = None) -> dict[str, Any]:
        """Kp = omega^2, Kv = 2 zeta omega: the exact error dynamics with the true model.

        Args:
            omega: natural frequency of the error dynamics [rad/s]; zeta: its damping [-]; nominal: unused.
        """
        check_bandwidth(cls.name, omega, zeta)
        return {"kp": omega**2, "kv": 2.0 * zeta * omega}

    def __init__(
        self,
        env: Any,
        *,
        model: Any = None,
        kp: Any = 100.0,
        kv: Any = 10.0,
        m_min: Any = 1e-3,
        check_stability: Any = "warn",
    ) -> None:
        super().__init__(env)
        n = self._bind_per_env(model=model, kp=kp, kv=kv, m_min=m_min, check_stability=check_stability)
        self.model: NominalModel = resolve_models(model, env, "ctc", required=True)  # type: ignore[assignment]
        self.kp = gain_array("kp", kp)
        self.kv = gain_array("kv", kv, allow_zero=True)
        self.m_min = scalar_array("m_min", m_min)
        self._m_min = self.m_min if isinstance(self.m_min, float) else self.m_min[:, 0]  # against (n,) inertias
        self.check_stability = stability_mode(check_stability)
        if self.check_stability != "off":
            self.stability_problems = per_env_problems(n, _ctc_problems, kv=self.kv, dt=self.dt)
        report_stability(self.name, self.stability_problems, self.check_stability)
        self._K = feedback_gains(self.kp, self.kv, n)

    def param_estimate(self) -> dict[str, NDArray] | None:
        if self._n == 0:
            return None
        p = np.broadcast_to(self.model.coefficients, (self._n, len(COEFFICIENTS)))
        return {k: np.array(p[0, j]) if self._single else p[:, j].copy() for j, k in enumerate(COEFFICIENTS)}

    def _act(self, obs: NDArray) -> NDArray[np.float32]:
        q, qd = obs[:, self._cq], obs[:, self._cqd]
        a_ref = feedback(self._error(obs), self._K)
        a_ref += obs[:, self._cqdd_des]
        c, s = np.cos(q[:, 1]), np.sin(q[:, 1])
        tau = self.model.torque(q, qd, a_ref, (c, s))
        action, applied, delta = self._saturate(tau)
        if delta.any():
            # (guarded_inverse broadcasts a per-env floor (n,) as it does the inertias; its annotation says float)
            i11, i12, i22 = guarded_inverse(*self.model.mass_elements(c), self._m_min)  # type: ignore[arg-type]
            qdd_pred = a_ref.copy()
            qdd_pred[:, 0] += i11 * delta[:, 0] + i12 * delta[:, 1]
            qdd_pred[:, 1] += i12 * delta[:, 0] + i22 * delta[:, 1]
        else:
            qdd_pred = a_ref
        self._phi_hat = applied - qdd_pred
        self._model_term = self._tau_cmd = tau
        self._last = (q, qd, a_ref)
        return action

    def reference_model_term(self, model: ArmModel | LumpedModel) -> NDArray | None:
        """``model_term`` re-evaluated with ``model``: an ``ArmModel``, or a ``LumpedModel`` with coefficients (12,) or
        (n_envs, 12) (one true arm per env)."""
        if self._n == 0:
            return None
        lumped = model.lumped if isinstance(model, ArmModel) else model
        if lumped.coefficients.ndim == 2 and lumped.coefficients.shape[0] != self._n:
            raise ValueError(
                f"reference_model_term: {lumped.coefficients.shape[0]} coefficient sets for a batch of {self._n} envs"
            )
        q, qd, a_ref = self._last
        return self._view(lumped.torque(q, qd, a_ref))

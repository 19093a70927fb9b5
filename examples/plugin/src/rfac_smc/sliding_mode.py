"""A boundary-layer sliding-mode controller for the rfac-gym arm (the law of the example plugin).

Slotine & Li, *Applied Nonlinear Control* (1991), ch. 7 (sliding control; its continuous approximation in a boundary
layer), written for the two-link arm with the reference signals ``v``, ``vd`` of the Slotine-Li robot controller so
that the nominal model enters in its Christoffel form (:func:`rfac_gym.lumped.packed_regressor`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from policies.base import (
    Controller,
    NominalModel,
    check_bandwidth,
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
from rfac_gym.lumped import COEFFICIENTS, LumpedModel, apply_packed, packed_regressor
from rfac_gym.model import ArmModel

__all__ = ["SlidingMode"]


def _smc_problems(
    kd: NDArray, k: NDArray, boundary: NDArray, lam: NDArray, dt: float, model: NominalModel
) -> list[str]:
    """One env's sampled-loop check: inside the boundary layer the velocity loop has the gain ``K_D + K / Phi`` (plus
    ``M_hat Lambda``); a zero-order hold at ``dt`` holds ``s`` inside the layer only if every eigenvalue of ``M^-1 (K_D
    + K / Phi) dt`` plus ``Lambda dt`` stays below 2 (with ``M = M_hat`` over every elbow angle)."""
    gain = kd + k / boundary
    ratio = velocity_loop_ratio(gain, dt, model) + float(np.max(lam)) * dt
    if ratio < 2.0:
        return []
    return [
        f"K_D + K / Phi = {gain.tolist()} N m s/rad (K_D = {kd.tolist()}, K = {k.tolist()} N m, Phi = "
        f"{boundary.tolist()} rad/s), Lambda = {lam.tolist()} 1/s at dt = {dt:g} s with the nominal inertia over every "
        f"elbow angle: largest eigenvalue of M^-1 (K_D + K / Phi) dt + Lambda dt = {ratio:.3f}, the sampled loop needs "
        f"< 2 (a thinner boundary layer than the control step can hold: s chatters across it with amplitude K)"
    ]


class SlidingMode(Controller):
    """Sliding-mode control with a boundary layer around a nominal model (Slotine & Li, Applied Nonlinear Control, ch. 7).

    With ``e = q - q_d`` [rad], ``e' = qd - qd_d`` [rad/s], the sliding variable and the reference signals are
    ``s = e' + Lambda e`` [rad/s], ``v = qd_d - Lambda e`` [rad/s] (so ``qd - v = s``), ``vd = qdd_d - Lambda e'``
    [rad/s^2], and the torque [N m] is::

        tau = M_hat(q) vd + C_hat(q, qd) v + F_hat v + tau_c_hat(qd) - K_D s - K sat(s / Phi)

    with ``sat(x) = clip(x, -1, 1)`` per joint, ``C_hat`` the Christoffel form of the nominal ``N_hat = C_hat qd``,
    ``F_hat`` its viscous friction and ``tau_c_hat`` its Coulomb friction (zero unless the nominal model carries
    Coulomb levels). With the plant ``M qdd + C qd + F qd + tau_a = tau`` the closed loop is
    ``M s' + (C + F + K_D) s + K sat(s / Phi) = d`` with ``d = Y(q, qd, v, vd) (p_hat - p) - tau_a`` (model error and
    disturbance), and ``V = s^T M s / 2`` has (skew symmetry of ``M' - 2 C``) ``V' = -s^T (F + K_D) s - s^T K sat(s /
    Phi) + s^T d``: outside the boundary layer ``|s_j| > Phi_j`` a switching gain ``K_j > |d_j|`` drives ``s``
    towards the layer (the sliding condition); inside it the law is linear, ``M s' + (C + F + K_D + K / Phi) s = d``,
    and the tracking error settles to ``|e_j| <= Phi_j / Lambda_j`` [rad] when ``s`` stays in the layer. The layer
    replaces the discontinuous ``K sign(s)`` (which chatters with amplitude ``K`` every step) by a continuous
    high-gain loop; ``Phi -> 0`` gives the switching law back.

    Args:
        env: the environment (reads dt, tau_max, observation_layout; the true arm only for ``model="true"``).
        model: the nominal model (required): an ``ArmModel``, an ``ArmParams`` (or a dict of its fields), a path to a
            JSON coefficient file, a ``NominalModel``, or ``"true"`` for the oracle (the env's true arm).
        lam: ``Lambda`` per joint [1/s] (default 20): the bandwidth of the sliding surface ``s = 0``, on which
            ``e' = -Lambda e``.
        kd: ``K_D`` per joint [N m s/rad] (default (5, 2.5)), the linear damping of ``s`` (may be 0).
        k: ``K`` per joint [N m] (default (1, 0.5)), the switching gain: the size of the model error and disturbance
            it rejects outside the layer (may be 0: then the law is a fixed-model Slotine-Li controller).
        boundary: ``Phi`` per joint [rad/s] (default 0.25), the thickness of the boundary layer around ``s = 0``;
            ``K / Phi`` [N m s/rad] is the extra velocity gain inside it (with the defaults ``K_D + K / Phi = (9,
            4.5)``, about ``M_jj Lambda`` of the default arm).
        m_min: floor on the eigenvalues of the nominal inertia matrix when inverting it for ``phi_hat`` only [kg m^2]
            (default 1e-3).
        check_stability: ``"warn"`` (default), ``"raise"`` or ``"off"``: checks, when the controller is made, that the
            largest eigenvalue of ``M_hat^-1 (K_D + K / Phi) dt`` plus ``Lambda dt`` is below 2 (over every elbow
            angle), the sampled-loop bound of the linear loop inside the boundary layer.

    Per-env keywords: ``model`` (one nominal model per env; ``"true"`` is that env's own arm), ``lam`` [1/s], ``kd``
    [N m s/rad], ``k`` [N m], ``boundary`` [rad/s], ``m_min`` [kg m^2]. Not per env: ``check_stability``.

    Anti-windup: none needed, the law has no internal state (no integrator can wind up while the current saturates);
    the switching term is bounded by ``K`` whatever ``s``.

    Outputs: ``model_term = M_hat vd + C_hat v + F_hat v + tau_c_hat`` (the nominal model's reference torque);
    ``phi_hat = tau_applied - qdd_pred`` with ``qdd_pred = M_hat^-1 (tau_applied - N_hat - F_hat qd - tau_c_hat)``, the
    acceleration the nominal model predicts for the applied torque; ``tau_cmd`` the torque above before saturation.
    """

    name = "smc"
    per_env_keywords = ("model", "lam", "kd", "k", "boundary", "m_min")
    search_space = {
        "lam": {"log_uniform": [2.0, 200.0]},  # 1/s
        "kd": {"log_uniform": [0.5, 50.0]},  # N m s/rad
        "k": {"log_uniform": [0.1, 10.0]},  # N m
        "boundary": {"log_uniform": [0.025, 2.5]},  # rad/s
    }
    bench_kwargs = {"model": "true"}
    identification = frozenset({"phi_hat"})

    def __init__(
        self,
        env: Any,
        *,
        model: Any = None,
        lam: Any = 20.0,
        kd: Any = (5.0, 2.5),
        k: Any = (1.0, 0.5),
        boundary: Any = 0.25,
        m_min: Any = 1e-3,
        check_stability: Any = "warn",
    ) -> None:
        super().__init__(env)
        n = self._bind_per_env(
            model=model, lam=lam, kd=kd, k=k, boundary=boundary, m_min=m_min, check_stability=check_stability
        )
        self.model: NominalModel = resolve_models(model, env, self.name, required=True)  # type: ignore[assignment]
        self.lam = gain_array("lam", lam)
        self.kd = gain_array("kd", kd, allow_zero=True)
        self.k = gain_array("k", k, allow_zero=True)
        self.boundary = gain_array("boundary", boundary)
        self.m_min = scalar_array("m_min", m_min)
        self._m_min = self.m_min if isinstance(self.m_min, float) else self.m_min[:, 0]  # against (n,) inertias
        self._inv_boundary = 1.0 / self.boundary
        self._coulomb = bool(np.any(self.model.coulomb))
        self.check_stability = stability_mode(check_stability)
        if self.check_stability != "off":
            self.stability_problems = per_env_problems(
                n,
                _smc_problems,
                kd=self.kd,
                k=self.k,
                boundary=self.boundary,
                lam=self.lam,
                dt=self.dt,
                model=self.model,
            )
        report_stability(self.name, self.stability_problems, self.check_stability)
        self._last: tuple[NDArray, NDArray] | None = None

    @classmethod
    def matched_gains(cls, omega: float, zeta: float, nominal: Any = None) -> dict[str, Any]:
        """Lambda = omega, K_D = M_jj omega / 2 and Phi = 2 K / (M_jj omega), so that K_D + K / Phi = M_jj omega, with
        M_jj the nominal inertia's diagonal averaged over the elbow angle: inside the boundary layer the error
        dynamics per joint are (s + Lambda)(M_jj s + K_D + K / Phi) = 0 (Laplace variable s), both poles at -omega (zeta = 1 only: the
        structure has two real poles); the switching gain K stays at its default (1, 0.5) N m.

        Args:
            omega: natural frequency of the target error dynamics ``s^2 + 2 zeta omega s + omega^2`` [rad/s].
            zeta: damping [-]; must be 1.
            nominal: the nominal arm for ``M_jj`` (anything ``model=`` accepts except ``"true"``; None: the default arm
                ``ArmParams()``; the verdict passes the paper scenario's nominal arm).

        Raises:
            ValueError: a non-positive or non-finite omega or zeta, or ``zeta != 1``.
        """
        check_bandwidth(cls.name, float(omega), float(zeta), real_poles=True)
        m = mean_inertia_diagonal(nominal)
        k = np.array([1.0, 0.5])  # the default K [N m]
        return {
            "lam": float(omega),
            "kd": [float(x) for x in 0.5 * m * omega],
            "boundary": [float(x) for x in 2.0 * k / (m * omega)],
        }

    def param_estimate(self) -> dict[str, NDArray] | None:
        """The nominal model's coefficients (fixed: the law does not adapt), per env."""
        if self._n == 0:
            return None
        p = np.broadcast_to(self.model.coefficients, (self._n, len(COEFFICIENTS)))
        return {c: np.array(p[0, j]) if self._single else p[:, j].copy() for j, c in enumerate(COEFFICIENTS)}

    def _allocate(self, n: int) -> None:
        self._last = None

    def _start(self, obs: NDArray, mask: NDArray[np.bool_]) -> None:
        pass  # stateless: nothing to initialise per episode

    def _act(self, obs: NDArray) -> NDArray[np.float32]:
        q, qd = obs[:, self._cq], obs[:, self._cqd]
        E = self._error(obs)  # [e1, e2, e1', e2'], (n, 4)
        e, ed = E[:, 0:2], E[:, 2:4]
        s_var = ed + self.lam * e  # s = e' + Lambda e [rad/s]
        v = obs[:, self._cqd_des] - self.lam * e
        vd = obs[:, self._cqdd_des] - self.lam * ed
        c, s = np.cos(q[:, 1]), np.sin(q[:, 1])
        F = packed_regressor(c, s, qd, v, vd)
        model_term = apply_packed(F, self.model.coefficients)  # M_hat vd + C_hat v + F_hat v
        if self._coulomb:
            model_term += self.model.coulomb_torque(qd)
        switching = np.clip(s_var * self._inv_boundary, -1.0, 1.0)
        tau = model_term - self.kd * s_var - self.k * switching
        action, applied, _ = self._saturate(tau)
        # phi_hat: qdd_pred = M_hat^-1 (tau_applied - N_hat - F_hat qd - tau_c_hat)
        r = applied - self.model.bias(q, qd, (c, s))
        # (guarded_inverse broadcasts a per-env floor (n,) as it does the inertias; its annotation says float)
        i11, i12, i22 = guarded_inverse(*self.model.mass_elements(c), self._m_min)  # type: ignore[arg-type]
        qdd_pred = np.empty_like(r)
        qdd_pred[:, 0] = i11 * r[:, 0] + i12 * r[:, 1]
        qdd_pred[:, 1] = i12 * r[:, 0] + i22 * r[:, 1]
        self._phi_hat = applied - qdd_pred
        self._model_term = model_term
        self._tau_cmd = tau
        self._last = (F, qd)
        return action

    def sliding_variable(self, obs: Any) -> NDArray[np.float64]:
        """``s = e' + Lambda e`` [rad/s] of an observation ``(obs_dim,)`` or a batch ``(n, obs_dim)`` (a diagnostic:
        does not change the controller's state)."""
        o = np.asarray(obs, dtype=np.float64)
        single = o.ndim == 1
        o = o.reshape(1, -1) if single else o
        E = self._error(o)
        out = E[:, 2:4] + self.lam * E[:, 0:2]
        return out[0] if single else out

    def reference_model_term(self, model: ArmModel | LumpedModel) -> NDArray | None:
        """``model_term`` re-evaluated with ``model``: an ``ArmModel``, or a ``LumpedModel`` with coefficients (12,) or
        (n_envs, 12)."""
        if self._n == 0 or self._last is None:
            return None
        lumped = model.lumped if isinstance(model, ArmModel) else model
        if lumped.coefficients.ndim == 2 and lumped.coefficients.shape[0] != self._n:
            raise ValueError(
                f"reference_model_term: {lumped.coefficients.shape[0]} coefficient sets for a batch of {self._n} envs"
            )
        F, qd = self._last
        out = apply_packed(F, lumped.coefficients)
        if np.any(lumped.coulomb):
            out = out + lumped.coulomb_torque(qd)
        return self._view(out)

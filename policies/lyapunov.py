"""Lyapunov-based adaptive controllers of the paper's Section II-B: regressor-based (eqs. 8-13), Slotine-Li
(eqs. 14-16) and function-approximation (FAT, eq. 17 of Huang et al., eq. 18 of Kai et al.).

All use ``e = q - q_d`` (the paper's update laws are consistent only with this sign).

Anti-windup and robustness (all three), in this order in every step:

1. *Conditional integration* of the gradient (as before): in an env where the current of either joint saturates the
   gradient step of eqs. 13, 16, 17/18 is skipped (the parameters couple the joints, so both are frozen). While the
   arm receives ``tau_cmd + delta`` instead of ``tau_cmd`` the error equations (9, 15) carry the deficit ``delta`` as if
   it were a parameter error, the Lyapunov argument does not hold and the gradient would integrate the deficit.
2. *Leakage while saturated* (sigma-modification, Ioannou & Kokotovic 1983, switched on by saturation):
   ``theta' = -leakage (theta - theta_0)`` [1/s] in the saturated envs, towards the prior ``theta_0`` (the nominal
   model, or zero without one), integrated exactly (:func:`policies.base.leak_factor`). Freezing alone keeps whatever
   the estimates had reached when saturation began: wound-up estimates make the command saturate, which freezes them,
   for good (measured: FAT on the ``fast`` scenario, model term 2.0e4 N m, 100 % saturated from t = 10 s on). The
   leakage forgets them at the rate ``leakage`` while the loop cannot learn, so the law falls back on its prior and
   recovers once the torque is achievable again. It is zero while the current does not saturate, so the laws (and
   their Lyapunov proofs) are unchanged there.
3. *Parameter projection* onto a convex set that contains the true parameters (Ioannou & Sun, Robust Adaptive Control,
   1996, Sec. 8.5.2): the estimate is replaced by its Euclidean projection onto the set after every step. Projection
   onto a convex set containing the truth never increases the distance to it, so ``V`` of eqs. 11/16/17 is not
   increased by it, and the estimates are bounded by construction whatever the regressors do. The regressor laws
   use the box ``|p_hat_i - p_0_i| <= p_radius`` (projection onto a box is coordinate-wise clipping); FAT bounds the
   Euclidean norm of each function's weights so that ``|W^T z(t)|`` stays below a physical bound. The default sets
   contain every estimate measured on the paper's circle with a wide margin (they never act there: the paper
   scenario's numbers are unchanged) and bound what saturation can do elsewhere.

Regressors. The 12 lumped coefficients of the paper's Section V (``rfac_gym.COEFFICIENTS``) and the
Christoffel-form regressor ``Y(q, qd, v, vd) p = M vd + C(q, qd) v + F v`` of :mod:`rfac_gym.lumped`
(:func:`~rfac_gym.lumped.packed_regressor`; with ``v = qd, vd = qdd`` it is the regressor of eq. 8). The per-env
estimates ``p_hat`` (n, 12) are evaluated through a :class:`~rfac_gym.lumped.LumpedModel` that holds them by
reference.

Per-env keyword values (:class:`policies.PerEnv`, :mod:`policies.base`). Each class lists its per-env keywords. A
validated keyword is stored uniform (a float or a 1-D array: ``(2,)`` gains, ``(12,)`` coefficients) or per env with
one row per env (``(n, 2)``, ``(n, 1)`` columns for scalars, ``(n, 12)``), so the step code is the same for both and
broadcasting does the rest; gain matrices are ``(4, m)`` or ``(n, 4, m)`` (:func:`policies.base.feedback`). The nominal ``model`` is
one model or a stacked one (:func:`policies.base.resolve_models`: ``"true"`` is each env's own arm), and ``p_hat(0)``
is its row per env. Stability checks run per env (problems prefixed ``env i: ``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from rfac_gym.lumped import COEFFICIENT_ROW as _ROW
from rfac_gym.lumped import COEFFICIENTS, LumpedModel, apply_packed, packed_regressor
from rfac_gym.model import ArmModel

from .base import (
    DEFAULT_INERTIA_MIN,
    Controller,
    FiniteDifference,
    NominalModel,
    PerEnv,
    check_bandwidth,
    check_cutoff,
    env_value,
    feedback,
    feedback_gains,
    gain_array,
    gain_vector,
    guarded_inverse,
    leak_factor,
    mean_inertia_diagonal,
    per_env_split,
    report_stability,
    resolve_models,
    scalar_array,
    stability_mode,
    velocity_loop_ratio,
)

__all__ = ["RegressorAdaptive", "SlotineLi", "FAT", "PAPER_P1"]

#: The paper's P1 for the regressor-based law (Section V-A), state order ``[e1, e2, e1', e2']``. It is *not* a
#: solution of ``A^T P1 + P1 A = -Q`` with ``Q > 0`` for Kp = 100, Kv = 10 (``A^T P1 + P1 A`` is indefinite);
#: only ``B^T P1`` enters the update law, where it weights ``0.008 e1 + 0.01 e1'`` and ``0.0025 e2 + 0.01 e2'``.
PAPER_P1 = np.array(
    [[6.05, 0.0, 0.008, 0.0], [0.0, 2.13, 0.0, 0.0025], [0.008, 0.0, 0.01, 0.0], [0.0, 0.0025, 0.0, 0.01]]
)


def _solve_guarded(inv: tuple[NDArray, NDArray, NDArray], r: NDArray) -> NDArray:
    i11, i12, i22 = inv
    out = np.empty_like(r)
    out[:, 0] = i11 * r[:, 0] + i12 * r[:, 1]
    out[:, 1] = i12 * r[:, 0] + i22 * r[:, 1]
    return out


# ---------------------------------------------------------------------------------------------------------
# per-env values: a validated keyword is uniform (a float or a 1-D array) or per env (2-D, one row per env:
# (n, 2) gains, (n, 1) scalars, (n, 12) coefficients); gain matrices are (4, m) or (n, 4, m)
# ---------------------------------------------------------------------------------------------------------
def _at(x: Any, mask: NDArray[np.bool_]) -> Any:
    """The rows of the envs in ``mask`` of a per-env value (a uniform value unchanged)."""
    return x[mask] if np.ndim(x) == 2 else x


def _sliding_matrix(lam: NDArray) -> NDArray:
    """``S`` with ``[e, e'] @ S = s = e' + Lambda e``: (4, 2), or (n, 4, 2) for a per-env ``Lambda`` (n, 2)."""
    S = np.zeros(lam.shape[:-1] + (4, 2))
    S[..., [0, 1], [0, 1]] = lam
    S[..., [2, 3], [0, 1]] = 1.0
    return S


def _lyapunov_p(kp: NDArray, kv: NDArray) -> NDArray:
    """``P`` solving ``A^T P + P A = -I`` for the PD error dynamics ``A = [[0, I], [-Kp, -Kv]]`` (state ``[e, e']``):
    (4, 4), or (n, 4, 4) if a gain is per env."""
    if kp.ndim == 1 and kv.ndim == 1:
        A = np.block([[np.zeros((2, 2)), np.eye(2)], [-np.diag(kp), -np.diag(kv)]])
        return np.asarray(scipy.linalg.solve_continuous_lyapunov(A.T, -np.eye(4)))
    n = np.broadcast_shapes(kp.shape, kv.shape)[0]
    return np.array([_lyapunov_p(env_value(kp, i), env_value(kv, i)) for i in range(n)])


def _row_values(*parts: tuple[Any, int]) -> NDArray:
    """One value per row of a weight or gain table: each ``(value, count)`` gives ``count`` entries (a float or an
    (n, 1) column repeated, or ``count`` values (count,) / (n, count)); (rows,), or (n, rows) if any part is per env."""
    lead = next((np.shape(v)[:1] for v, _ in parts if np.ndim(v) == 2), ())
    return np.concatenate([np.broadcast_to(np.asarray(v, dtype=np.float64), lead + (k,)) for v, k in parts], axis=-1)


def _bound_array(name: str, value: Any, default: NDArray) -> NDArray:
    """A per-joint bound (:func:`policies.base.gain_vector`), ``default`` (2,) or per env (n, 2) where None (for a
    :class:`~policies.base.PerEnv` value: in the entries that are None, env ``i`` getting row ``i``)."""
    if isinstance(value, PerEnv):
        return np.array([env_value(default, i) if v is None else gain_vector(name, v) for i, v in enumerate(value)])
    return default.copy() if value is None else gain_vector(name, value)


def _leak_factors(rate: Any, dt: float) -> Any:
    """:func:`policies.base.leak_factor` of a rate (float) or of per-env rates ((n, 1) column)."""
    if np.ndim(rate) == 0:
        return leak_factor(float(rate), dt)
    return np.array([[leak_factor(float(r), dt)] for r in np.ravel(rate)])


def _env_model(model: NominalModel | None, i: int) -> NominalModel | None:
    """Env ``i``'s nominal model (one model, or row ``i`` of a per-env stacked one)."""
    if model is None or not model.per_env:
        return model
    coulomb = model.coulomb[i] if model.coulomb.ndim == 2 else model.coulomb
    return NominalModel(model.coefficients[i], coulomb, model.source)


def _env_problems(n: int | None, problems: Callable[[int], list[str]]) -> list[str]:
    """The stability problems ``problems(i)`` of every env ``i`` prefixed ``env i: `` (per-env values), or those of
    the one set of values (``problems(0)``, every value uniform) when ``n`` is None."""
    if n is None:
        return problems(0)
    return [f"env {i}: {p}" for i in range(n) for p in problems(i)]


def _as_lumped(model: ArmModel | LumpedModel) -> LumpedModel:
    """The lumped model of an ``ArmModel``, or a ``LumpedModel`` ((12,) or (n, 12) coefficients: one arm per env)."""
    return model.lumped if isinstance(model, ArmModel) else model


def _radius(name: str, value: Any, size: int, what: str = "") -> NDArray:
    """A projection radius (or any per-coefficient positive value): a positive number or ``size`` positive numbers;
    for a :class:`~policies.base.PerEnv` value one row per env, (n, size)."""
    if isinstance(value, PerEnv):
        return np.array([_radius(name, v, size, what) for v in value])
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        arr = np.array([np.nan])
    if arr.size == 1:
        arr = np.repeat(arr, size)
    if arr.shape != (size,) or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        suffix = f" {what}" if what else ""
        raise ValueError(f"{name} must be a positive number or {size} positive numbers{suffix}, got {value!r}")
    return arr


def _gamma(name: str, p2: Any, size: int) -> NDArray:
    """Adaptation gain ``P2^-1`` from ``P2``: a positive scalar or ``size`` positive diagonal entries (per env: rows)."""
    return 1.0 / _radius(name, p2, size, what="(diagonal)")


def _initial_parameters(model: NominalModel | None) -> NDArray:
    return np.zeros(12) if model is None else model.coefficients.copy()


def _kd_problems(kd: NDArray, lam: NDArray, dt: float, model: NominalModel | None, inertia_min: float) -> list[str]:
    """Slotine-Li / FAT: the velocity loop has gain ``K_D + M Lambda``; stable at ``dt`` only if every eigenvalue of
    ``M^-1 K_D dt`` plus ``Lambda dt`` stays below 2 (module :mod:`policies.base`, ``docs/environment.md``).
    One env's values."""
    ratio = velocity_loop_ratio(kd, dt, model, inertia_min) + float(np.max(lam)) * dt
    if ratio < 2.0:
        return []
    where = (
        f"the nominal model's inertia over every elbow angle ({model.source or 'model'})"
        if model is not None
        else f"M = inertia_min I = {inertia_min:g} kg m^2 (no nominal model)"
    )
    return [
        f"K_D = {kd.tolist()} N m s/rad, Lambda = {lam.tolist()} 1/s at dt = {dt:g} s with {where}: largest eigenvalue of "
        f"M^-1 K_D dt + Lambda dt = {ratio:.3f}, the sampled velocity loop needs < 2"
    ]


def _p1_matrix(p1: Any, kp: NDArray, kv: NDArray) -> NDArray:
    """The regressor law's ``P1`` (4, 4) for one env: ``"paper"``, ``"lyapunov"`` (for that env's gains) or an array."""
    if isinstance(p1, str):
        if p1 == "paper":
            return PAPER_P1.copy()
        if p1 == "lyapunov":
            return _lyapunov_p(kp, kv)
        raise ValueError(f"p1 must be 'paper', 'lyapunov' or a 4x4 array, got {p1!r}")
    P1 = np.asarray(p1, dtype=np.float64)
    if (
        P1.shape != (4, 4)
        or not np.all(np.isfinite(P1))
        or not np.allclose(P1, P1.T)
        or np.min(np.linalg.eigvalsh(P1)) <= 0
    ):
        raise ValueError(f"p1 must be a symmetric positive definite 4x4 array, got {p1!r}")
    return P1


class _ParametricAdaptive(Controller):
    """Shared state of the two regressor laws: ``p_hat`` per env (n, 12), its leakage and projection box."""

    #: initial estimate ``p_hat(0)``, (12,) or per env (n, 12); set by the subclass's ``__init__``
    _p0: NDArray[np.float64]
    #: ``dt P2^-1``, (12,) or per env (n, 12); set by the subclass's ``__init__``
    _dt_gamma: NDArray[np.float64]
    #: fraction of ``p_hat - p_0`` removed per saturated step (leakage), a float or per env (n, 1); set by
    #: :meth:`_robust`
    _leak: Any = 0.0
    #: some env leaks (``_leak > 0``)
    _leaking: bool = False

    def _robust(self, p_radius: Any, leakage: Any) -> None:
        """Store the projection box ``p_0 +- p_radius`` and the leakage rate [1/s] (module docstring)."""
        self.p_radius = _radius("p_radius", p_radius, 12)
        self.leakage = scalar_array("leakage", leakage, allow_zero=True)
        self._leak = _leak_factors(self.leakage, self.dt)
        self._leaking = bool(np.any(self._leak > 0.0))
        self._lo = self._p0 - self.p_radius
        self._hi = self._p0 + self.p_radius

    def _model_and_guard(self, env: Any, model: Any, m_min: Any, required: bool) -> None:
        """The nominal model (one, or stacked per env), ``p_hat(0)`` from it, and the ``M_hat`` eigenvalue floor."""
        self.model = resolve_models(model, env, self.name, required=required)
        self._p0 = _initial_parameters(self.model)
        self.m_min = scalar_array("m_min", m_min)
        self._m_min: Any = self.m_min if np.ndim(self.m_min) == 0 else np.ravel(self.m_min)  # (n,) for the inverse

    def _allocate(self, n: int) -> None:
        self._p = np.zeros((n, 12))
        self._lm = LumpedModel(self._p, copy=False)  # evaluates the estimates in place

    def _start(self, obs: NDArray, mask: NDArray[np.bool_]) -> None:
        self._p[mask] = _at(self._p0, mask)

    def param_estimate(self) -> dict[str, NDArray] | None:
        if self._n == 0:
            return None
        p = self._p[0] if self._single else self._p
        return {k: p[..., i].copy() for i, k in enumerate(COEFFICIENTS)}

    #: skip the update in the first step of an episode (the regressor law has no acceleration estimate yet)
    _freeze_fresh = False

    def _update(self, grad: NDArray, delta: NDArray) -> None:
        """``p_hat -= dt P2^-1 grad`` except in envs that saturate (conditional integration), where ``p_hat`` leaks
        towards ``p_0`` instead; then the projection onto the box ``p_0 +- p_radius``."""
        step = grad * self._dt_gamma
        sat = np.any(delta != 0.0, axis=1)
        frozen = sat | self._fresh if (self._any_fresh and self._freeze_fresh) else sat
        if frozen.any():
            step[frozen] = 0.0
        p = self._p
        p -= step
        if self._leaking and sat.any():
            p[sat] -= _at(self._leak, sat) * (p[sat] - _at(self._p0, sat))
        np.clip(p, self._lo, self._hi, out=p)


class RegressorAdaptive(_ParametricAdaptive):
    """Regressor-based adaptive computed torque, paper eqs. 8-13.

    ``tau = Y(q, qd, a_ref) p_hat = M_hat a_ref + N_hat + F_hat qd`` with ``a_ref = qdd_d - Kv e' - Kp e`` (eq. 6),
    ``x = [e; e']`` and the update (eq. 13) ``p_hat' = -P2^-1 (M_hat^-1 Y(q, qd, qdd))^T B^T P1 x``, which follows
    from the error equation ``e'' + Kv e' + Kp e = M_hat^-1 Y(q, qd, qdd) p_tilde`` (eq. 9 with ``p_tilde = p_hat - p``;
    the paper's minus sign there is a typo, eq. 13 is consistent with ``e = q - q_d``).

    Needs: the joint acceleration ``qdd`` (backward difference of the measured ``qd``, optionally low-pass
    filtered; it is the acceleration of the previous step) and ``M_hat^-1``. The inverse is *guarded*: ``M_hat`` is
    symmetrised and shifted by ``max(0, m_min - lambda_min) I`` so that its smallest eigenvalue is at least
    ``m_min`` (:func:`policies.base.guarded_inverse`); the torque itself uses ``Y p_hat`` unchanged.

    Args:
        env: the environment.
        model: initial estimate ``p_hat(0)`` (required: ``ArmModel``, ``ArmParams``, JSON coefficient file, ``"true"``).
            The law cannot start from ``p_hat = 0``: then ``tau = Y p_hat = 0``, the arm stays at rest,
            ``Y(q, qd, qdd) = 0`` and the update (13) never moves.
        kp, kv: PD gains [1/s^2], [1/s] (default 100, 10: the paper's PD values).
        p1: ``"paper"`` (default, :data:`PAPER_P1`), ``"lyapunov"`` (solution of ``A^T P1 + P1 A = -I``) or a 4x4
            array (state order ``[e1, e2, e1', e2']``).
        p2: ``P2`` (scalar or 12 diagonal entries). Default 100, *not* the paper's ``P2 = I``: the adaptation gain
            scales with ``M_hat^-1``, and on this arm (``lambda_min(M) = 0.08`` kg m^2) ``P2 = I`` makes the law diverge
            on the paper's circle (measured: at t = 5.9 s with the current limits, 0.4 s without); 100 tracks
            (4.2 mm RMS from a 30 %-off nominal model).
        m_min: eigenvalue floor of ``M_hat`` for the inverse [kg m^2] (default 0.02).
        accel_cutoff: low-pass cutoff of the acceleration estimate [Hz] (None: raw backward difference; must be below
            the Nyquist frequency ``1 / (2 dt)``).
        p_radius: half-width of the projection box ``|p_hat_i - p_0_i| <= p_radius`` [kg m^2 for the inertial
            coefficients, N m s/rad for ``f11, f22``] (scalar or 12 values; default 1: every coefficient of the
            default arm is below 0.6, and on the paper's circle the estimates stay within ``p_0 +- 0.002``).
        leakage: rate of the leakage towards ``p_0`` while the current saturates [1/s] (default 1: a time constant of
            1 s; 0 = conditional integration only). Without it the law's error grows in every 10 s window of the
            ``fast`` scenario (148, 158, 166, 174, 179, 185 mm): during the few unsaturated steps the gradient sees the
            error the saturation caused and the estimates drift; with it they stay near ``p_0`` there.
        check_stability: ``"warn"`` (default), ``"raise"`` or ``"off"``: checks ``Kv dt < 2`` when the law is made
            (the velocity gain is ``M_hat Kv`` and the law knows no other inertia than ``M_hat``, so the bound
            ``eig(M^-1 M_hat Kv dt) < 2`` reduces to that).

    Anti-windup: conditional integration, leakage while saturated, projection (module docstring).

    Per-env keywords: ``model`` (``p_hat(0)``; ``"true"`` is each env's own arm), ``kp`` [1/s^2], ``kv`` [1/s], ``p1``
    [-] (``"lyapunov"`` solved for that env's gains), ``p2`` [-], ``m_min`` [kg m^2], ``p_radius`` [kg m^2, N m s/rad],
    ``leakage`` [1/s]. Not per env: ``accel_cutoff`` (None or a cutoff changes the filter's structure),
    ``check_stability``.

    Outputs: ``model_term = Y(q, qd, qdd) p_hat`` with the measured ``qdd`` (Figs. 4 a/c);
    ``phi_hat = tau_applied - qdd_pred``, ``qdd_pred = M_hat^-1 (tau_applied - N_hat - F_hat qd)``.
    """

    name = "regressor"
    per_env_keywords = ("model", "kp", "kv", "p1", "p2", "m_min", "p_radius", "leakage")
    search_space = {
        "kp": {"log_uniform": [10.0, 20000.0]},  # 1/s^2
        "kv": {"log_uniform": [1.0, 300.0]},  # 1/s
        "p2": {"log_uniform": [1.0, 1e4]},
    }
    bench_kwargs = {"model": "true"}
    identification = frozenset({"phi_hat", "coefficients"})

    @classmethod
    def matched_gains(cls, omega: float, zeta: float, nominal: Any = None) -> dict[str, Any]:
        """Kp = omega^2, Kv = 2 zeta omega: its computed-torque structure.

        Args:
            omega: natural frequency of the error dynamics [rad/s]; zeta: its damping [-]; nominal: unused.
        """
        check_bandwidth(cls.name, omega, zeta)
        return {"kp": omega**2, "kv": 2.0 * zeta * omega}

    _freeze_fresh = True

    def __init__(
        self,
        env: Any,
        *,
        model: Any = None,
        kp: Any = 100.0,
        kv: Any = 10.0,
        p1: Any = "paper",
        p2: Any = 100.0,
        m_min: Any = 0.02,
        accel_cutoff: float | None = None,
        p_radius: Any = 1.0,
        leakage: Any = 1.0,
        check_stability: Any = "warn",
    ) -> None:
        super().__init__(env)
        n = self._bind_per_env(
            model=model,
            kp=kp,
            kv=kv,
            p1=p1,
            p2=p2,
            m_min=m_min,
            accel_cutoff=accel_cutoff,
            p_radius=p_radius,
            leakage=leakage,
            check_stability=check_stability,
        )
        self._model_and_guard(env, model, m_min, required=True)
        self._robust(p_radius, leakage)
        self.check_stability = stability_mode(check_stability)
        self.kp = gain_array("kp", kp)
        self.kv = gain_array("kv", kv)
        if n is None:
            self.P1 = _p1_matrix(p1, self.kp, self.kv)
        else:
            self.P1 = np.array(
                [
                    _p1_matrix(v["p1"], env_value(self.kp, i), env_value(self.kv, i))
                    for i, v in enumerate(per_env_split({"p1": p1}, n))
                ]
            )
        self._BtP1T = np.swapaxes(self.P1[..., 2:4, :], -1, -2).copy()  # x @ this = (B^T P1 x)^T, (4, 2) or (n, 4, 2)
        self.gamma = _gamma("p2", p2, 12)
        self._dt_gamma = self.dt * self.gamma
        self._fd = FiniteDifference(self.dt, accel_cutoff)
        self._K = feedback_gains(self.kp, self.kv)
        if self.check_stability != "off":

            def problems(i: int) -> list[str]:
                kv_i = env_value(self.kv, i)
                if np.max(kv_i) * self.dt < 2.0:
                    return []
                return [
                    f"Kv = {kv_i.tolist()} 1/s at dt = {self.dt:g} s: Kv dt = {np.max(kv_i) * self.dt:.3g}, the "
                    f"sampled velocity loop needs eig(M^-1 M_hat Kv dt) < 2, i.e. Kv dt < 2 with M = M_hat"
                ]

            self.stability_problems = _env_problems(n, problems)
            report_stability(self.name, self.stability_problems, self.check_stability)

    def _allocate(self, n: int) -> None:
        super()._allocate(n)
        self._fd.allocate(n)

    def _start(self, obs: NDArray, mask: NDArray[np.bool_]) -> None:
        super()._start(obs, mask)
        self._fd.start(obs[:, self._cqd], mask)

    def _act(self, obs: NDArray) -> NDArray[np.float32]:
        q, qd = obs[:, self._cq], obs[:, self._cqd]
        E = self._error(obs)
        a_ref = feedback(E, self._K)
        a_ref += obs[:, self._cqdd_des]
        c, s = np.cos(q[:, 1]), np.sin(q[:, 1])
        p = self._p
        F_ref = packed_regressor(c, s, qd, qd, a_ref)
        tau = apply_packed(F_ref, p)
        action, applied, delta = self._saturate(tau)
        qdd = self._fd.update(qd)
        F = packed_regressor(c, s, qd, qd, qdd)
        m11, m12, m21, m22 = self._lm.mass_elements(c)
        inv = guarded_inverse(m11, m12, m21, m22, self._m_min)
        # phi_hat from the model's acceleration prediction for the applied torque
        bias = tau.copy()
        bias[:, 0] -= m11 * a_ref[:, 0] + m12 * a_ref[:, 1]
        bias[:, 1] -= m21 * a_ref[:, 0] + m22 * a_ref[:, 1]
        self._phi_hat = applied - _solve_guarded(inv, applied - bias)
        self._model_term = apply_packed(F, p)
        self._tau_cmd = tau
        # eq. 13: p_hat' = -P2^-1 Y^T M_hat^-T B^T P1 x
        w = _solve_guarded(inv, feedback(E, self._BtP1T))
        self._update(F * w[:, _ROW], delta)
        self._last = (c, s, qd, qdd if self._fd.beta == 1.0 else qdd.copy())  # obs is a private copy
        return action

    def reference_model_term(self, model: ArmModel | LumpedModel) -> NDArray | None:
        if self._n == 0:
            return None
        c, s, qd, qdd = self._last
        return self._view(apply_packed(packed_regressor(c, s, qd, qd, qdd), _as_lumped(model).coefficients))


class SlotineLi(_ParametricAdaptive):
    """Slotine-Li adaptive control, paper eqs. 14-16, with the Christoffel-form regressor.

    ``s = e' + Lambda e``, ``v = qd_d - Lambda e``, ``vd = qdd_d - Lambda e'``;
    ``tau = Y(q, qd, v, vd) p_hat - K_D s``, so that (eq. 15) ``M s' + (C + F + K_D) s = Y(q, qd, v, vd) p_tilde`` with
    ``p_tilde = p_hat - p``; with ``V = s^T M s / 2 + p_tilde^T P2 p_tilde / 2`` and the skew symmetry of
    ``M' - 2 C`` (Christoffel form) the update (eq. 16) ``p_hat' = -P2^-1 Y^T(q, qd, v, vd) s`` gives
    ``V' = -s^T (F + K_D) s``. Needs neither the acceleration nor ``M_hat^-1``.

    Sampling limit: the velocity loop has gain ``K_D + M_hat Lambda``; a zero-order hold at ``dt`` is stable only if the
    eigenvalues of ``M^-1 K_D dt`` stay below about 2. With the paper's ``K_D = diag(200, 150)`` on the default arm at
    1 kHz the largest is 2.06 (``lambda_min(M) = 0.08 kg m^2``; the paper's arm has a much larger ``m22`` relative to
    ``m12``): the loop limit-cycles against the current limit (bounded, but the current keeps saturating); ``kd=(100,
    75)`` (ratio 1.03) does not. The paper's values remain the default.

    Args:
        env: the environment.
        model: initial estimate ``p_hat(0)`` (None: zero).
        lam: ``Lambda`` per joint [1/s] (default 10, the paper's ``Lambda = 10 I``).
        kd: ``K_D`` per joint [N m s/rad] (default (200, 150), the paper's).
        p2: ``P2`` (scalar or 12 diagonal entries; default 1, the paper's ``P2 = I``).
        m_min: eigenvalue floor of ``M_hat`` when inverting it for ``phi_hat`` only [kg m^2].
        p_radius: half-width of the projection box ``|p_hat_i - p_0_i| <= p_radius`` [kg m^2, N m s/rad for ``f11,
            f22``] (scalar or 12 values; default 1; on the paper's circle the estimates stay within ``p_0 +- 0.07``
            from the nominal model and within 0.36 of zero from zero).
        leakage: rate of the leakage towards ``p_0`` while the current saturates [1/s] (default 0: conditional
            integration only). The law does not wind up with the default gains (on the ``fast`` scenario its model
            term stays below 60 N m, its error flat at 171 mm: its large command there is ``K_D s`` with ``|s|`` up to
            25 rad/s, not the estimates), and with the paper's ``K_D`` it saturates in a limit cycle 7 % of the time on
            the paper's circle, where a leakage towards the +20 % nominal model would cost tracking.
        check_stability: ``"warn"`` (default), ``"raise"`` or ``"off"``: the construction-time check of
            ``eig(M^-1 K_D dt) + Lambda dt < 2`` with the nominal model (over every elbow angle), or with
            ``M = inertia_min I`` without one.
        inertia_min: ``lambda_min(M)`` assumed by that check without a nominal model [kg m^2] (default 0.08, the
            default arm's; the paper's ``K_D`` gives 2.51 there and 2.06 with the true inertia, so the check warns).

    Anti-windup: conditional integration and projection (module docstring; leakage only if ``leakage > 0``).

    Per-env keywords: ``model`` (``p_hat(0)``; ``"true"`` is each env's own arm; every entry needs a model), ``lam``
    [1/s], ``kd`` [N m s/rad], ``p2`` [-], ``m_min`` [kg m^2], ``p_radius`` [kg m^2, N m s/rad], ``leakage`` [1/s],
    ``inertia_min`` [kg m^2]. Not per env: ``check_stability``.

    Outputs: ``model_term = Y(q, qd, v, vd) p_hat`` (Fig. 5 a/c); ``phi_hat = tau_applied - qdd_pred`` with
    ``qdd_pred = M_hat^-1 (tau_applied - C_hat qd - F_hat qd)``.
    """

    name = "slotine-li"
    per_env_keywords = ("model", "lam", "kd", "p2", "m_min", "p_radius", "leakage", "inertia_min")
    search_space = {
        "lam": {"log_uniform": [1.0, 200.0]},  # 1/s
        "kd": {"log_uniform": [5.0, 2000.0]},  # N m s/rad
        "p2": {"log_uniform": [0.01, 100.0]},
    }
    bench_kwargs = {"check_stability": "off"}  # the paper's gains warn on this arm; the cost is the same
    identification = frozenset({"phi_hat", "coefficients"})

    @classmethod
    def matched_gains(cls, omega: float, zeta: float, nominal: Any = None) -> dict[str, Any]:
        """Lambda = omega, K_D = M_jj omega with M_jj the nominal inertia's diagonal averaged over the elbow angle:
        (s + Lambda)(M_jj s + K_D) puts both poles at -omega (zeta = 1 only: the structure has two real poles).

        Args:
            omega: natural frequency [rad/s]; zeta: damping, 1 only [-]; nominal: the nominal arm (default arm if None).
        """
        check_bandwidth(cls.name, omega, zeta, real_poles=True)
        m = mean_inertia_diagonal(nominal)
        return {"lam": omega, "kd": [float(v) for v in m * omega]}

    def __init__(
        self,
        env: Any,
        *,
        model: Any = None,
        lam: Any = 10.0,
        kd: Any = (200.0, 150.0),
        p2: Any = 1.0,
        m_min: Any = 0.02,
        p_radius: Any = 1.0,
        leakage: Any = 0.0,
        check_stability: Any = "warn",
        inertia_min: Any = DEFAULT_INERTIA_MIN,
    ) -> None:
        super().__init__(env)
        n = self._bind_per_env(
            model=model,
            lam=lam,
            kd=kd,
            p2=p2,
            m_min=m_min,
            p_radius=p_radius,
            leakage=leakage,
            check_stability=check_stability,
            inertia_min=inertia_min,
        )
        self._model_and_guard(env, model, m_min, required=False)
        self._robust(p_radius, leakage)
        self.lam = gain_array("lam", lam)
        self.kd = gain_array("kd", kd)
        self.check_stability = stability_mode(check_stability)
        self.inertia_min = scalar_array("inertia_min", inertia_min)
        if self.check_stability != "off":
            self.stability_problems = _env_problems(
                n,
                lambda i: _kd_problems(
                    env_value(self.kd, i),
                    env_value(self.lam, i),
                    self.dt,
                    _env_model(self.model, i),
                    float(env_value(self.inertia_min, i)),
                ),
            )
            report_stability(self.name, self.stability_problems, self.check_stability)
        self.gamma = _gamma("p2", p2, 12)
        self._dt_gamma = self.dt * self.gamma
        self._S = _sliding_matrix(self.lam)  # [e, e'] @ _S = s

    def _act(self, obs: NDArray) -> NDArray[np.float32]:
        q, qd = obs[:, self._cq], obs[:, self._cqd]
        E = self._error(obs)
        s_err = feedback(E, self._S)
        v = obs[:, self._cqd_des] - self.lam * E[:, 0:2]
        vd = obs[:, self._cqdd_des] - self.lam * E[:, 2:4]
        c, s = np.cos(q[:, 1]), np.sin(q[:, 1])
        p = self._p
        F = packed_regressor(c, s, qd, v, vd)
        model_term = apply_packed(F, p)
        tau = model_term - self.kd * s_err
        action, applied, delta = self._saturate(tau)
        # phi_hat: qdd_pred = M_hat^-1 (tau_applied - N_hat - F_hat qd), N_hat = C_hat qd
        bias = self._lm.bias(q, qd, (c, s))
        inv = guarded_inverse(*self._lm.mass_elements(c), self._m_min)
        self._phi_hat = applied - _solve_guarded(inv, applied - bias)
        self._model_term = model_term
        self._tau_cmd = tau
        self._update(F * s_err[:, _ROW], delta)  # eq. 16
        self._last = F
        return action

    def reference_model_term(self, model: ArmModel | LumpedModel) -> NDArray | None:
        if self._n == 0:
            return None
        return self._view(apply_packed(self._last, _as_lumped(model).coefficients))


FAT_VARIANTS: tuple[str, ...] = ("huang", "kai")


class FAT(Controller):
    """Function-approximation-technique adaptive control (regressor-free, Lyapunov-based).

    Basis: a Fourier series in time tied to the trajectory period ``P``:
    ``z(t) = [1, cos(w t), sin(w t), ..., cos(H w t), sin(H w t)]``, ``w = 2 pi / P``, size ``2 H + 1``
    (``harmonics = H``). Along a periodic reference every model term is a periodic function of time, so a finite
    Fourier series approximates it (the approximation error is ignored in the proofs, as in the paper).

    ``variant="huang"`` (default; Huang et al., paper eq. 17): ``M_hat = W_M^T Z``, ``F_hat = W_F^T Z`` (diagonal),
    ``N_hat = W_N^T Z``; with the Slotine-Li signals ``s = e' + Lambda e``, ``v = qd_d - Lambda e``,
    ``vd = qdd_d - Lambda e'``: ``tau = M_hat vd + F_hat v + N_hat - K_D s`` and (eq. 17)
    ``W_M' = -Q_M^-1 Z vd s^T``, ``W_F' = -Q_F^-1 Z v s^T``, ``W_N' = -Q_N^-1 Z s^T`` (element-wise:
    ``w_Mij' = -gamma_m z s_i vd_j``, ``w_Fi' = -gamma_f z s_i v_i``, ``w_Ni' = -gamma_n z s_i``).

    ``variant="kai"`` (Kai et al., paper eq. 18): ``psi = W^T Z`` replaces the whole model term; with the torque of
    eq. 19, ``tau = psi_hat + qdd_d - Kv e' - Kp e``, the error is ``x' = A x + B (psi_hat - phi)`` and
    ``W' = -Q^-1 Z x^T P B`` with ``P`` solving ``A^T P + P A = -I``.

    The paper takes the FAT gains "from [9]" without listing them; the defaults here are ours (huang: tracks the
    paper's circle well on the default arm; kai: the best of a scan, it still does not beat PD within 10 s because
    the gradient learns the large periodic ``phi`` slowly and the transient pushes the weights far off).

    Args:
        env: the environment (reads ``period`` unless given).
        variant: ``"huang"`` or ``"kai"``.
        harmonics: H >= 0, the basis has ``2 H + 1`` functions (default 5).
        period: basis period [s] (default: the env's trajectory period, each env's own for a VecEnv whose arms have
            different periods, in which case the controller serves exactly that VecEnv's envs; required if the env
            has none).
        lam, kd: ``Lambda`` [1/s] and ``K_D`` [N m s/rad] (huang; default 10 and (100, 75): half the paper's Slotine-Li
            ``K_D``, which exceeds the 1 kHz sampled-loop limit on this arm, see :class:`SlotineLi`).
        gamma_m, gamma_f, gamma_n: ``Q_M^-1, Q_F^-1, Q_N^-1`` (huang).
        kp, kv: PD gains of eq. 19 (kai; default 100, 10).
        gamma: ``Q^-1`` (kai).
        m_min: eigenvalue floor of ``M_hat`` when inverting it for ``phi_hat`` (huang) [kg m^2].
        m_max, f_max, n_max: bounds of the projection (huang): ``|M_hat_ij(t)| <= m_max`` [kg m^2] (default 2: three
            times the default arm's largest inertia eigenvalue, 0.61), ``|F_hat_i(t)| <= f_max`` [N m s/rad] (default
            1), ``|N_hat_i(t)| <= n_max`` [N m] per joint (default: ``tau_max``, a bias torque the motor cannot produce
            cannot be compensated). Each function's weights are projected onto the ball ``||w|| <= bound /
            sqrt(1 + H)``, which guarantees the bound because ``||z(t)||^2 = 1 + H``. On the paper's circle the
            weights stay below 0.38 (M), 0.09 (F), 0.83 (N) of the radii 0.82, 0.41, 4.1 / 3.1.
        psi_max: bound of ``|psi_hat_i(t)|`` (kai) [N m] per joint (default ``10 tau_max``; ``psi`` estimates
            ``phi = tau - qdd``, 12 times the current limit on the ``fast`` scenario; on the paper's circle the weights
            stay below 40 % of the radius).
        leakage: rate of the leakage of the weights towards zero while the current saturates [1/s] (default 1; 0 =
            conditional integration only). Without it (measured on the ``fast`` scenario, 60 s): the few unsaturated
            steps of the first seconds push ``M_hat`` far off (model term 2.0e4 N m against current limits of 10 and
            7.5 N m), the command then saturates 100 % of the time, conditional integration freezes the wound-up
            weights and the error never recovers (219 mm RMS in the first 10 s, 292-324 mm after).
        check_stability: ``"warn"`` (default), ``"raise"`` or ``"off"``: the construction-time check of the sampled
            velocity loop, ``eig(M^-1 K_D dt) + Lambda dt < 2`` (huang) or ``Kv dt / lambda_min(M) < 2`` (kai: the torque
            of eq. 19 has unit inertia), with ``M = inertia_min I`` (FAT has no model).
        inertia_min: ``lambda_min(M)`` assumed by that check [kg m^2] (default 0.08, the default arm's).

    Anti-windup: conditional integration, leakage while saturated, projection (module docstring).

    Per-env keywords: ``period`` [s] (a None entry: that env's own), ``lam`` [1/s], ``kd`` [N m s/rad], ``gamma_m``,
    ``gamma_f``, ``gamma_n``, ``gamma`` (the adaptation gains ``Q^-1`` of eqs. 17, 18), ``kp`` [1/s^2], ``kv`` [1/s], ``m_min`` [kg m^2], ``m_max`` [kg m^2], ``f_max`` [N m s/rad], ``n_max``
    and ``psi_max`` [N m] (a None entry: that env's default from its ``tau_max``), ``leakage`` [1/s], ``inertia_min``
    [kg m^2]. Not per env: ``variant``, ``harmonics`` (the basis size), ``check_stability``. With per-env periods
    :meth:`basis` takes one time per env.

    Outputs: ``model_term = M_hat vd + F_hat v + N_hat`` (huang, Fig. 6 a/c) or ``psi_hat`` (kai);
    ``phi_hat = tau_applied - M_hat^-1 (tau_applied - N_hat - F_hat qd)`` (huang) or ``psi_hat`` (kai).
    ``param_estimate()`` gives the weights.
    """

    name = "fat"
    per_env_keywords = (
        "period",
        "lam",
        "kd",
        "gamma_m",
        "gamma_f",
        "gamma_n",
        "kp",
        "kv",
        "gamma",
        "m_min",
        "m_max",
        "f_max",
        "n_max",
        "psi_max",
        "leakage",
        "inertia_min",
    )
    search_space = {
        "lam": {"log_uniform": [1.0, 200.0]},  # 1/s
        "kd": {"log_uniform": [5.0, 2000.0]},  # N m s/rad
        "gamma_m": {"log_uniform": [0.1, 100.0]},
        "gamma_n": {"log_uniform": [1.0, 1000.0]},
    }
    identification = frozenset({"phi_hat"})

    @classmethod
    def matched_gains(cls, omega: float, zeta: float, nominal: Any = None) -> dict[str, Any]:
        """Lambda = omega, K_D = M_jj omega, as Slotine-Li (zeta = 1 only).

        Args:
            omega: natural frequency [rad/s]; zeta: damping, 1 only [-]; nominal: the nominal arm (default arm if None).
        """
        check_bandwidth(cls.name, omega, zeta, real_poles=True)
        m = mean_inertia_diagonal(nominal)
        return {"lam": omega, "kd": [float(v) for v in m * omega]}

    def __init__(
        self,
        env: Any,
        *,
        variant: str = "huang",
        harmonics: int = 5,
        period: Any = None,
        lam: Any = 10.0,
        kd: Any = (100.0, 75.0),
        gamma_m: Any = 5.0,
        gamma_f: Any = 5.0,
        gamma_n: Any = 100.0,
        kp: Any = 100.0,
        kv: Any = 10.0,
        gamma: Any = 200.0,
        m_min: Any = 0.02,
        m_max: Any = 2.0,
        f_max: Any = 1.0,
        n_max: Any = None,
        psi_max: Any = None,
        leakage: Any = 1.0,
        check_stability: Any = "warn",
        inertia_min: Any = DEFAULT_INERTIA_MIN,
    ) -> None:
        super().__init__(env)
        n = self._bind_per_env(
            variant=variant,
            harmonics=harmonics,
            period=period,
            lam=lam,
            kd=kd,
            gamma_m=gamma_m,
            gamma_f=gamma_f,
            gamma_n=gamma_n,
            kp=kp,
            kv=kv,
            gamma=gamma,
            m_min=m_min,
            m_max=m_max,
            f_max=f_max,
            n_max=n_max,
            psi_max=psi_max,
            leakage=leakage,
            check_stability=check_stability,
            inertia_min=inertia_min,
        )
        if variant not in FAT_VARIANTS:
            raise ValueError(f"variant must be one of {FAT_VARIANTS}, got {variant!r}")
        self.variant = variant
        if isinstance(harmonics, bool) or not isinstance(harmonics, (int, np.integer)) or harmonics < 0:
            raise ValueError(f"harmonics must be an integer >= 0, got {harmonics!r}")
        self.harmonics = int(harmonics)
        self.n_basis = 2 * self.harmonics + 1
        self.basis_period = scalar_array("period", self._periods(env, period))
        if self.harmonics > 0:
            for p in np.ravel(self.basis_period):
                check_cutoff(
                    "the highest basis frequency harmonics / period",
                    self.harmonics / p,
                    self.dt,
                    "a basis term at or above it aliases at this control step; use fewer harmonics",
                )
        if self._ct is None:
            raise ValueError("fat needs the time 't' in the observation_layout")
        omega = 2.0 * math.pi / self.basis_period
        self._omega: Any = omega if np.ndim(omega) == 0 else np.ravel(omega)  # (n,) per env
        self._k = np.arange(1, self.harmonics + 1, dtype=np.float64)
        self.lam = gain_array("lam", lam)
        self.kd = gain_array("kd", kd)
        self.kp = gain_array("kp", kp)
        self.kv = gain_array("kv", kv)
        self.gamma_m = scalar_array("gamma_m", gamma_m)
        self.gamma_f = scalar_array("gamma_f", gamma_f)
        self.gamma_n = scalar_array("gamma_n", gamma_n)
        self.gamma = scalar_array("gamma", gamma)
        self.m_min = scalar_array("m_min", m_min)
        self._m_min: Any = self.m_min if np.ndim(self.m_min) == 0 else np.ravel(self.m_min)  # (n,) for the inverse
        self.m_max = scalar_array("m_max", m_max)
        self.f_max = scalar_array("f_max", f_max)
        # defaults from each env's own torque limit (tau_max is (n, 2) when the arms of a VecEnv differ)
        self.n_max = _bound_array("n_max", n_max, self.tau_max)
        self.psi_max = _bound_array("psi_max", psi_max, 10.0 * self.tau_max)
        self.leakage = scalar_array("leakage", leakage, allow_zero=True)
        self._keep = 1.0 - _leak_factors(self.leakage, self.dt)  # factor of the weights per saturated step
        self._leaking = bool(np.any(self._keep < 1.0))
        self.check_stability = stability_mode(check_stability)
        self.inertia_min = scalar_array("inertia_min", inertia_min)
        problems: Callable[[int], list[str]]
        if variant == "huang":
            self._rows = 8  # M11, M12, M21, M22, F1, F2, N1, N2
            self._dt_g = self.dt * _row_values((self.gamma_m, 4), (self.gamma_f, 2), (self.gamma_n, 2))
            bounds = _row_values((self.m_max, 4), (self.f_max, 2), (self.n_max, 2))
            self._S = _sliding_matrix(self.lam)

            def problems(i: int) -> list[str]:
                return _kd_problems(
                    env_value(self.kd, i), env_value(self.lam, i), self.dt, None, float(env_value(self.inertia_min, i))
                )

        else:
            self._rows = 2
            self._dt_g = self.dt * _row_values((self.gamma, 2))
            bounds = self.psi_max.copy()
            self.P = _lyapunov_p(self.kp, self.kv)
            self._PB = self.P[..., :, 2:4].copy()  # x @ PB = x^T P B
            self._K = feedback_gains(self.kp, self.kv)

            def problems(i: int) -> list[str]:
                kv_i, inertia_min_i = env_value(self.kv, i), float(env_value(self.inertia_min, i))
                ratio = velocity_loop_ratio(kv_i, self.dt, None, inertia_min_i)
                if ratio < 2.0:
                    return []
                return [
                    f"Kv = {kv_i.tolist()} at dt = {self.dt:g} s with M = inertia_min I = {inertia_min_i:g} kg m^2: "
                    f"Kv dt / lambda_min(M) = {ratio:.3f}, the sampled velocity loop needs < 2"
                ]

        #: radius of the projection ball of each row's weights: ``bound / sqrt(1 + H)`` (``||z(t)|| = sqrt(1 + H)``),
        #: (rows,) or per env (n, rows)
        self.weight_radius = bounds / math.sqrt(1.0 + self.harmonics)
        if self.check_stability != "off":
            self.stability_problems = _env_problems(n, problems)
            report_stability(self.name, self.stability_problems, self.check_stability)

    def _periods(self, env: Any, period: Any) -> Any:
        """``period`` with None (the default) replaced by the env's own trajectory period (every env's, for a VecEnv,
        or per entry of a :class:`~policies.base.PerEnv`). Envs of a VecEnv with different periods give a ``PerEnv``
        of them, and the controller then serves exactly that VecEnv's envs."""
        if not (period is None or isinstance(period, PerEnv)):
            return period
        own = [self.period] if self.spec.num_envs is None else list(env.get_attr("period"))
        if period is None:
            values = own
        else:
            values = [(own[i] if len(own) > 1 else own[0]) if p is None else p for i, p in enumerate(period)]
        if any(p is None for p in values):
            raise ValueError("fat needs the trajectory period for its Fourier basis: the env has none, pass period=")
        if period is None and all(p == values[0] for p in values):
            return values[0]
        if self.per_env_n is None:
            self.per_env_n = len(values)
        return PerEnv(values)

    def basis(self, t: NDArray) -> NDArray:
        """``z(t)`` of shape (n, 2 H + 1) for times ``t`` (n,) [s] (with per-env periods: env ``i``'s basis at ``t[i]``)."""
        ang = (self._omega * t)[:, None] * self._k
        z = np.empty((t.shape[0], self.n_basis))
        z[:, 0] = 1.0
        z[:, 1::2] = np.cos(ang)
        z[:, 2::2] = np.sin(ang)
        return z

    def _allocate(self, n: int) -> None:
        self._W = np.zeros((n, self._rows, self.n_basis))

    def _start(self, obs: NDArray, mask: NDArray[np.bool_]) -> None:
        self._W[mask] = 0.0

    def param_estimate(self) -> dict[str, NDArray] | None:
        if self._n == 0:
            return None
        W = self._W[0:1] if self._single else self._W
        if self.variant == "huang":
            out = {
                "W_M": W[:, 0:4].reshape(W.shape[0], 2, 2, -1).copy(),
                "W_F": W[:, 4:6].copy(),
                "W_N": W[:, 6:8].copy(),
            }
        else:
            out = {"W": W.copy()}
        return {k: (v[0] if self._single else v) for k, v in out.items()}

    def _act(self, obs: NDArray) -> NDArray[np.float32]:
        t = obs[:, self._ct][:, 0]
        z = self.basis(t)
        W = self._W
        est = np.matmul(W, z[:, :, None])[:, :, 0]  # (n, rows)
        E = self._error(obs)
        if self.variant == "huang":
            s_err = feedback(E, self._S)
            v = obs[:, self._cqd_des] - self.lam * E[:, 0:2]
            vd = obs[:, self._cqdd_des] - self.lam * E[:, 2:4]
            m11, m12, m21, m22 = est[:, 0], est[:, 1], est[:, 2], est[:, 3]
            f = est[:, 4:6]
            nn = est[:, 6:8]
            mt = f * v + nn
            mt[:, 0] += m11 * vd[:, 0] + m12 * vd[:, 1]
            mt[:, 1] += m21 * vd[:, 0] + m22 * vd[:, 1]
            tau = mt - self.kd * s_err
            action, applied, delta = self._saturate(tau)
            inv = guarded_inverse(m11, m12, m21, m22, self._m_min)
            self._phi_hat = applied - _solve_guarded(inv, applied - nn - f * obs[:, self._cqd])
            self._model_term = mt
            g = np.empty((E.shape[0], 8))
            g[:, 0:2] = s_err[:, 0:1] * vd
            g[:, 2:4] = s_err[:, 1:2] * vd
            g[:, 4:6] = s_err * v
            g[:, 6:8] = s_err
            self._last = (obs[:, self._cq], obs[:, self._cqd], v, vd)
        else:
            tau = est + obs[:, self._cqdd_des] + feedback(E, self._K)
            action, applied, delta = self._saturate(tau)
            self._phi_hat = self._model_term = est
            g = feedback(E, self._PB)  # x^T P B
        self._tau_cmd = tau
        step = (g * self._dt_g)[:, :, None] * z[:, None, :]
        sat = np.any(delta != 0.0, axis=1)
        if sat.any():
            step[sat] = 0.0  # conditional integration of the gradient ...
        W -= step
        if self._leaking and sat.any():
            W[sat] *= np.reshape(_at(self._keep, sat), (-1, 1, 1))  # ... and leakage towards zero while saturated
        # projection of every row onto the ball ||w|| <= radius
        norm = np.sqrt(np.einsum("nrb,nrb->nr", W, W))
        over = norm > self.weight_radius
        if over.any():
            W *= np.where(over, self.weight_radius / np.where(over, norm, 1.0), 1.0)[:, :, None]
        return action

    def reference_model_term(self, model: ArmModel | LumpedModel) -> NDArray | None:
        if self._n == 0 or self.variant != "huang":
            return None
        q, qd, v, vd = self._last
        lm = _as_lumped(model)
        M = lm.mass_matrix(q)
        out = np.einsum("nij,nj->ni", M, vd) + lm.nonlinear(q, qd) + lm.viscous(v)
        return self._view(out)

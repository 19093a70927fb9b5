"""The paper's lumped model of the two-link horizontal arm (Section V): the only place its dynamics are written.

The rigid-body dynamics ``M(q) qdd + N(q, qd) + F qd = tau`` are linear in 12 lumped coefficients
(:data:`COEFFICIENTS`, paper Section V and Table I; ``p`` = prime)::

    M = [[m11 + m11p c2, m12 + m12p c2],
         [m21 + m21p c2, m22          ]]
    N = [-n11 s2 qd2^2 - n12 s2 qd1 qd2,
          n21 s2 qd1^2]
    F = diag(f11, f22)

with ``c2, s2 = cos q2, sin q2``. Row 1 of the torque uses coefficients 0-6 (m11, m11p, m12, m12p, n11, n12,
f11), row 2 coefficients 7-11 (m21, m21p, m22, n21, f22), so each joint row has its own unknowns and the per-row
least squares of paper eq. 25 is well posed. Identified coefficients need not be physically consistent
(``m12 != m21`` is allowed); :class:`rfac_gym.model.ArmModel` produces the consistent ones of a physical arm.

Everything is built on one formula, :func:`packed_regressor`, the *Christoffel-form* regressor
``Y(q, qd, v, vd) p = M vd + C(q, qd) v + F v`` with ``C = h s2 [[-qd2, -(qd1 + qd2)], [qd1, 0]]`` (the ``n12`` term is
split symmetrically between ``qd1 v2`` and ``qd2 v1``). With ``v = qd, vd = qdd`` it is the lumped regressor of
paper eq. 8, so the torque, the bias, the Slotine-Li regressor (eqs. 14-16) and identification (eq. 25) all evaluate
the same expression. The inertia matrix is the regressor's acceleration part (:meth:`LumpedModel.mass_elements`,
checked against the regressor by the tests).

Batching: states have a trailing dimension 2 and broadcast over leading dimensions; coefficient sets are ``(12,)``
(one model) or ``(n, 12)`` (one per env, for example the parameter estimates of the adaptive laws, updated in place
by their owner). Units: angles rad, velocities rad/s, accelerations rad/s^2, torques N m, inertias kg m^2,
viscous coefficients N m s/rad.

Coulomb friction ``c tanh(qd / COULOMB_SMOOTHING)`` is outside the paper's model; a :class:`LumpedModel` may carry
known Coulomb levels (a nominal model built from an arm with Coulomb friction), which :meth:`LumpedModel.bias` and
:meth:`LumpedModel.torque` then include.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "COEFFICIENTS",
    "BASE_PARAMETERS",
    "COEFFICIENT_ROW",
    "ROW_COLUMNS",
    "COULOMB_SMOOTHING",
    "LumpedModel",
    "packed_regressor",
    "unpack_regressor",
    "apply_packed",
    "base_to_coefficients_matrix",
]

#: Names of the 12 lumped coefficients of the paper's model (Section V, Table I), ``p`` = prime.
COEFFICIENTS: tuple[str, ...] = (
    "m11",
    "m11p",
    "m12",
    "m12p",
    "n11",
    "n12",
    "f11",
    "m21",
    "m21p",
    "m22",
    "n21",
    "f22",
)

#: The columns of each torque row (joint 1: m11 .. f11, joint 2: m21 .. f22).
ROW_COLUMNS: tuple[slice, slice] = (slice(0, 7), slice(7, 12))

#: Which torque row (joint, 0 or 1) each coefficient belongs to.
COEFFICIENT_ROW: NDArray[np.intp] = np.array([0] * 7 + [1] * 5, dtype=np.intp)

#: Names of the physically minimal (base) parameter set of this arm's mechanism.
#: ``b_m11`` = I1 + I2 + m2 l1^2 (+ hubs), ``b_I2`` = inertia of link 2 about joint 2 (+ hub),
#: ``b_h`` = l1 (m2 c2 + m_payload l2), ``b_f1`` and ``b_f2`` the viscous friction coefficients.
BASE_PARAMETERS: tuple[str, ...] = ("b_m11", "b_I2", "b_h", "b_f1", "b_f2")

#: Velocity scale [rad/s] of the smoothed Coulomb friction ``tau_c = c * tanh(qd / COULOMB_SMOOTHING)``.
COULOMB_SMOOTHING: float = 0.01

_ROW_SPLIT = [0, 7]

#: (base parameter index, factor) of each lumped coefficient: ``m11 = b_m11``, ``m11p = 2 b_h``, ...
_BASE_OF = {
    "m11": (0, 1.0),
    "m11p": (2, 2.0),
    "m12": (1, 1.0),
    "m12p": (2, 1.0),
    "n11": (2, 1.0),
    "n12": (2, 2.0),
    "f11": (3, 1.0),
    "m21": (1, 1.0),
    "m21p": (2, 1.0),
    "m22": (1, 1.0),
    "n21": (2, 1.0),
    "f22": (4, 1.0),
}


def base_to_coefficients_matrix() -> NDArray[np.float64]:
    """Matrix ``P`` (12 x 5) with ``coefficients = P @ base_parameters`` for every arm of this mechanism.

    Hence the base regressor is ``regressor(q, qd, qdd) @ P``.
    """
    P = np.zeros((12, 5))
    for i, name in enumerate(COEFFICIENTS):
        col, val = _BASE_OF[name]
        P[i, col] = val
    return P


def _velocity_terms(s: Any, qd: NDArray, v: NDArray) -> tuple[Any, Any, Any, Any, Any]:
    """The velocity columns of :func:`packed_regressor` (coefficients n11, n12, f11, n21, f22): ``C(q, qd) v + F v``."""
    w1, w2 = qd[..., 0], qd[..., 1]
    v1, v2 = v[..., 0], v[..., 1]
    return -s * w2 * v2, -0.5 * s * (w1 * v2 + w2 * v1), v1, s * w1 * v1, v2


def packed_regressor(c: ArrayLike, s: ArrayLike, qd: NDArray, v: NDArray, vd: NDArray) -> NDArray[np.float64]:
    """The Christoffel-form regressor ``Y(q, qd, v, vd)`` packed as ``(..., 12)``: row 1 in columns 0-6, row 2 in 7-11.

    ``Y(q, qd, v, vd) p = M(q) vd + C(q, qd) v + F v`` [N m], with ``c, s = cos q2, sin q2`` (shape ``(...)``) and
    ``qd, v, vd`` of one shape ``(..., 2)`` (``c, s`` broadcast against it). ``Y(q, qd, qd, qdd)`` is the lumped
    regressor of paper eq. 8 (the two halves of the ``n12`` column then add up to ``-s2 qd1 qd2``). Its acceleration
    columns are the structure of ``M`` (:meth:`LumpedModel.mass_elements`), its velocity columns those of
    ``C v + F v``.
    """
    a1, a2 = vd[..., 0], vd[..., 1]
    F = np.empty(qd.shape[:-1] + (12,))
    F[..., 0] = a1
    F[..., 1] = c * a1
    F[..., 2] = a2
    F[..., 3] = c * a2
    F[..., 7] = a1
    F[..., 8] = F[..., 1]
    F[..., 9] = a2
    F[..., 4], F[..., 5], F[..., 6], F[..., 10], F[..., 11] = _velocity_terms(s, qd, v)
    return F


def unpack_regressor(F: NDArray) -> NDArray[np.float64]:
    """Packed ``(..., 12)`` -> the full regressor ``(..., 2, 12)`` (row 1 zero in columns 7-11, row 2 in 0-6)."""
    Y = np.zeros(F.shape[:-1] + (2, 12))
    Y[..., 0, :7] = F[..., :7]
    Y[..., 1, 7:] = F[..., 7:]
    return Y


def apply_packed(F: NDArray, p: NDArray) -> NDArray[np.float64]:
    """``Y p`` for a packed regressor ``F`` (..., 12) and coefficients ``p`` (12,) or (..., 12) -> (..., 2) [N m]."""
    return np.add.reduceat(F * p, _ROW_SPLIT, axis=-1)


def as_pair(x: ArrayLike, name: str) -> NDArray[np.float64]:
    """``x`` as a float64 array with a trailing dimension of 2 (a joint-space vector); ValueError naming ``name``."""
    a = np.asarray(x, dtype=np.float64)
    if a.shape[-1:] != (2,):
        raise ValueError(f"{name} must have a trailing dimension of 2, got shape {a.shape}")
    return a


class LumpedModel:
    """The arm's dynamics in the paper's 12 lumped coefficients (Section V), batched over states and coefficient sets.

    Args:
        coefficients: ``(12,)`` or ``(n, 12)`` values in the order of :data:`COEFFICIENTS` [kg m^2, N m s/rad]. A
            float64 array is kept by reference (not copied) when ``copy=False``, so an adaptive law can update its
            per-env estimates in place and evaluate them through this object.
        coulomb: Coulomb friction levels per joint [N m], (2,) or (n, 2) with ``(n, 12)`` coefficients (default
            zero: the paper's model), applied as
            ``coulomb * tanh(qd / COULOMB_SMOOTHING)``.
        copy: copy ``coefficients`` (default True).

    Raises:
        ValueError: if the coefficients are not ``(12,)``/``(n, 12)`` finite numbers, or ``coulomb`` is not two
            finite non-negative levels.
    """

    def __init__(self, coefficients: ArrayLike, coulomb: ArrayLike = (0.0, 0.0), copy: bool = True) -> None:
        try:
            p = np.array(coefficients, dtype=np.float64) if copy else np.asarray(coefficients, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"coefficients must be 12 numbers {COEFFICIENTS}, got {coefficients!r}") from None
        if p.ndim not in (1, 2) or p.shape[-1] != 12 or not np.all(np.isfinite(p)):
            raise ValueError(
                f"coefficients must be 12 finite numbers {COEFFICIENTS} (shape (12,) or (n, 12)), got "
                f"shape {p.shape}: {coefficients!r}"
            )
        try:
            fc = np.array(coulomb, dtype=np.float64)
            fc = fc.reshape(-1) if fc.ndim < 2 else fc
        except (TypeError, ValueError):
            fc = np.array([np.nan])
        shape_ok = fc.shape == (2,) or (p.ndim == 2 and fc.shape == (p.shape[0], 2))
        if not shape_ok or not np.all(np.isfinite(fc)) or np.any(fc < 0):
            raise ValueError(
                f"coulomb must be two finite non-negative levels [N m] (or (n, 2), one pair per coefficient set), "
                f"got {coulomb!r}"
            )
        self.coefficients: NDArray[np.float64] = p
        self.coulomb: NDArray[np.float64] = fc
        self._has_coulomb = bool(np.any(fc))

    def __repr__(self) -> str:
        if self.coefficients.ndim == 1:
            body = repr(dict(zip(COEFFICIENTS, np.round(self.coefficients, 6).tolist())))
        else:
            body = f"<{self.coefficients.shape[0]} coefficient sets>"
        return f"{type(self).__name__}({body}, coulomb={self.coulomb.tolist()})"

    # -- regressors (independent of the coefficients) ----------------------------------------------------
    @staticmethod
    def regressor(q: ArrayLike, qd: ArrayLike, qdd: ArrayLike) -> NDArray[np.float64]:
        """The lumped regressor ``Y`` of paper eq. 8, shape ``(..., 2, 12)``, with ``Y @ p = M qdd + N + F qd``.

        Row 1 uses columns 0-6, row 2 columns 7-11 (zeros elsewhere).
        """
        q, qd, qdd = np.broadcast_arrays(as_pair(q, "q"), as_pair(qd, "qd"), as_pair(qdd, "qdd"))
        return unpack_regressor(packed_regressor(np.cos(q[..., 1]), np.sin(q[..., 1]), qd, qd, qdd))

    @staticmethod
    def base_regressor(q: ArrayLike, qd: ArrayLike, qdd: ArrayLike) -> NDArray[np.float64]:
        """Regressor of the base parameters (:data:`BASE_PARAMETERS`), shape ``(..., 2, 5)``."""
        return LumpedModel.regressor(q, qd, qdd) @ base_to_coefficients_matrix()

    # -- dynamics -----------------------------------------------------------------------------------------
    def mass_elements(self, c: ArrayLike) -> tuple[NDArray, NDArray, NDArray, NDArray]:
        """``(M11, M12, M21, M22)`` [kg m^2] for ``c = cos q2``: the acceleration columns of the regressor.

        Broadcasts ``c`` (shape ``(...)``) against the coefficient sets (``(n, 12)`` -> ``(n,)``).
        """
        p = self.coefficients
        c = np.asarray(c, dtype=np.float64)
        m22 = p[..., 9] + 0.0 * c
        return p[..., 0] + p[..., 1] * c, p[..., 2] + p[..., 3] * c, p[..., 7] + p[..., 8] * c, m22

    def mass_matrix(self, q: ArrayLike) -> NDArray[np.float64]:
        """Inertia matrix ``M(q)`` [kg m^2], shape ``(..., 2, 2)`` (not symmetric for inconsistent coefficients)."""
        q = as_pair(q, "q")
        m11, m12, m21, m22 = self.mass_elements(np.cos(q[..., 1]))
        return np.stack([np.stack([m11, m12], -1), np.stack([m21, m22], -1)], -2)

    def christoffel_torque(
        self, q: NDArray, qd: NDArray, v: NDArray, vd: NDArray, cs: tuple[NDArray, NDArray] | None = None
    ) -> NDArray[np.float64]:
        """``M(q) vd + C(q, qd) v + F v`` [N m] (paper eq. 14's model term; no Coulomb), shape ``(..., 2)``."""
        c, s = cs if cs is not None else (np.cos(q[..., 1]), np.sin(q[..., 1]))
        return apply_packed(packed_regressor(c, s, qd, v, vd), self.coefficients)

    def torque(
        self, q: NDArray, qd: NDArray, qdd: NDArray, cs: tuple[NDArray, NDArray] | None = None
    ) -> NDArray[np.float64]:
        """Inverse dynamics ``M(q) qdd + N(q, qd) + F qd`` (+ known Coulomb) [N m], shape ``(..., 2)``.

        ``cs = (cos q2, sin q2)`` may be passed when the caller has them already.
        """
        tau = self.christoffel_torque(q, qd, qd, qdd, cs)
        if self._has_coulomb:
            tau += self.coulomb_torque(qd)
        return tau

    def bias(self, q: NDArray, qd: NDArray, cs: tuple[NDArray, NDArray] | None = None) -> NDArray[np.float64]:
        """``N(q, qd) + F qd`` (+ known Coulomb) [N m]: the torque at zero acceleration (the regressor's velocity
        columns only)."""
        s = cs[1] if cs is not None else np.sin(q[..., 1])
        p = self.coefficients
        f4, f5, f6, f10, f11 = _velocity_terms(s, qd, qd)
        same = p.ndim == 1 or p.shape[:-1] == qd.shape[:-1]
        out = np.empty_like(qd) if same else np.empty(np.broadcast_shapes(qd.shape, p.shape[:-1] + (2,)))
        out[..., 0] = p[..., 4] * f4 + p[..., 5] * f5 + p[..., 6] * f6
        out[..., 1] = p[..., 10] * f10 + p[..., 11] * f11
        if self._has_coulomb:
            out += self.coulomb_torque(qd)
        return out

    def nonlinear(self, q: ArrayLike, qd: ArrayLike) -> NDArray[np.float64]:
        """Centrifugal and Coriolis torques ``N(q, qd) = C(q, qd) qd`` [N m] (no gravity in the horizontal plane)."""
        q, qd = np.broadcast_arrays(as_pair(q, "q"), as_pair(qd, "qd"))
        F = packed_regressor(np.cos(q[..., 1]), np.sin(q[..., 1]), qd, qd, np.zeros_like(qd))
        F[..., [6, 11]] = 0.0  # the viscous columns
        return apply_packed(F, self.coefficients)

    def viscous(self, qd: ArrayLike) -> NDArray[np.float64]:
        """Viscous friction ``F qd`` [N m] (in the paper's model)."""
        qd = as_pair(qd, "qd")
        p = self.coefficients
        return np.stack([p[..., 6] * qd[..., 0], p[..., 11] * qd[..., 1]], axis=-1)

    def coulomb_torque(self, qd: ArrayLike) -> NDArray[np.float64]:
        """Smoothed Coulomb friction ``c tanh(qd / COULOMB_SMOOTHING)`` [N m] (not in the paper's model)."""
        return self.coulomb * np.tanh(as_pair(qd, "qd") / COULOMB_SMOOTHING)

    def forward_dynamics(
        self, q: ArrayLike, qd: ArrayLike, tau: ArrayLike, disturbance: ArrayLike | None = None
    ) -> NDArray[np.float64]:
        """Joint acceleration ``M^-1 (tau - N - F qd - tau_c - tau_a)`` [rad/s^2]."""
        q, qd, tau = np.broadcast_arrays(as_pair(q, "q"), as_pair(qd, "qd"), as_pair(tau, "tau"))
        rhs = tau - self.bias(q, qd)
        if disturbance is not None:
            rhs = rhs - np.asarray(disturbance, dtype=np.float64)
        return np.asarray(np.linalg.solve(self.mass_matrix(q), rhs[..., None])[..., 0], dtype=np.float64)

    def with_coefficients(self, coefficients: Any) -> LumpedModel:
        """A model with other coefficients and the same Coulomb levels."""
        return LumpedModel(coefficients, self.coulomb)

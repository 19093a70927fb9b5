"""Physical parameters and the analytic model of the two-link horizontal arm.

This module is the single place where the arm's physics is written down. The pymunk simulation
(:mod:`rfac_gym.sim`) builds its bodies from the same :class:`ArmParams`, and tests check that both agree.

Mechanism
---------
Two rigid links move in the horizontal plane (gravity does not act). Joint ``i`` is driven by a motor with
torque constant ``k_t`` [N m/A] and gear ratio ``n_r``: the joint torque is ``tau = n_r * k_t * i`` (paper
eq. 5). Each drive contributes a *hub inertia* ``n_r**2 * J_rotor`` [kg m^2] that rotates rigidly with the
link it drives:

* joint 1: a base-mounted motor whose rotor turns at ``n_r * q1``; its reflected inertia is exactly a pure
  rotational inertia added to link 1 about joint 1 (adds to ``M11`` only);
* joint 2: the elbow drive's rotating parts (rotor, gear output, flange) are modelled as carried by link 2
  (adds equally to ``M11``, ``M12``, ``M21`` and ``M22``). A geared rotor spinning relative to link 1 would add
  ``n_r**2 J`` to ``M22`` alone, but pymunk constraints are pairwise on absolute angles and cannot express it;
  this choice keeps the simulation and the analytic model identical. Consequence: ``m12 = m21 = m22``, which
  differs from the paper's Table I (``m12 = 0.009``, ``m22 = 0.222``).

Equations: ``M(q) qdd + N(q, qd) + F qd + tau_c(qd) + tau_a = tau``. ``M``, ``N`` and ``F`` are the paper's lumped
model (Section V), written once in :mod:`rfac_gym.lumped`; :meth:`ArmModel.coefficients` computes its 12
coefficients from the physical parameters and :attr:`ArmModel.lumped` evaluates the dynamics with them.

``tau_c`` is Coulomb friction and ``tau_a`` an external disturbance: both are outside the paper's model and
are not represented by the 12 lumped coefficients.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .lumped import BASE_PARAMETERS, COEFFICIENTS, COULOMB_SMOOTHING, LumpedModel, as_pair, base_to_coefficients_matrix

__all__ = [
    "ArmParams",
    "ArmModel",
    "COEFFICIENTS",
    "BASE_PARAMETERS",
    "COEFFICIENT_FORMULAS",
    "COULOMB_SMOOTHING",
]

#: The paper's "Equivalent" column of Table I, and this arm's formula (``I2j`` is link 2's inertia about
#: joint 2 including the elbow hub; ``h = m2 l1 c2``).
COEFFICIENT_FORMULAS: dict[str, tuple[str, str]] = {
    "m11": ("m1 l1^2/3 + m2 l2^2/3 + m2 l1^2", "I1j + I2j + m2 l1^2"),
    "m11p": ("m2 l1 l2", "2 h"),
    "m12": ("m2 l2^2/3", "I2j"),
    "m12p": ("m2 l1 l2/2", "h"),
    "n11": ("m2 l1 l2/2", "h"),
    "n12": ("m2 l1 l2", "2 h"),
    "f11": ("(viscous friction)", "f1"),
    "m21": ("m2 l2^2/3", "I2j"),
    "m21p": ("-m2 l1 l2/2 (sign typo)", "h"),
    "m22": ("-m2 l2^2/3 (sign typo)", "I2j"),
    "n21": ("m2 l1 l2/2", "h"),
    "f22": ("(viscous friction)", "f2"),
}

_POSITIVE = ("l1", "l2", "m1", "m2", "I1", "I2", "gear_ratio1", "gear_ratio2", "k_t1", "k_t2", "i_max1", "i_max2")
_NON_NEGATIVE = ("rotor_inertia1", "rotor_inertia2", "viscous1", "viscous2", "coulomb1", "coulomb2", "payload")


def _rod(m: float, length: float) -> float:
    return m * length * length / 12.0


@dataclass(frozen=True)
class ArmParams:
    """Every physical parameter of the two-link arm (SI units).

    The defaults are a paper-like arm: ``l1 = l2 = 0.25 m`` (Fig. 9 starts at (0.5, 0) m), ``m2 l1 c2 =
    0.014 kg m^2`` as in Table I, and hub inertias chosen so that ``m11 = 0.442`` and ``m22 = 0.222 kg m^2``
    as in Table I's "Cal." column. See the README for the full comparison with Table I.

    Attributes:
        l1, l2: link lengths [m] (joint to joint, joint 2 to end effector).
        m1, m2: link masses [kg].
        c1, c2: centre-of-mass distance of each link from its proximal joint [m], in ``[0, l]``.
        I1, I2: link moments of inertia about their own centre of mass [kg m^2].
        gear_ratio1, gear_ratio2: gear ratio ``n_r`` of each drive [-].
        k_t1, k_t2: motor torque constants [N m/A].
        i_max1, i_max2: armature current limits [A]; the joint torque limit is ``n_r k_t i_max``.
        rotor_inertia1, rotor_inertia2: rotor inertia on the motor side [kg m^2]; reflected to the joint as
            ``n_r^2 J_rotor`` (see the module docstring for where it acts).
        viscous1, viscous2: viscous friction ``f11``, ``f22`` [N m s/rad].
        coulomb1, coulomb2: Coulomb friction level [N m] (not in the paper's model; default 0).
        payload: point mass at the end effector [kg] (not in the controllers' nominal model; default 0).
    """

    l1: float = 0.25
    l2: float = 0.25
    m1: float = 0.6
    m2: float = 0.448
    c1: float = 0.125
    c2: float = 0.125
    I1: float = field(default=_rod(0.6, 0.25))
    I2: float = field(default=_rod(0.448, 0.25))
    gear_ratio1: float = 50.0
    gear_ratio2: float = 50.0
    k_t1: float = 0.1
    k_t2: float = 0.1
    i_max1: float = 2.0
    i_max2: float = 1.5
    rotor_inertia1: float = 7.2e-5
    rotor_inertia2: float = 8.5e-5
    viscous1: float = 0.001
    viscous2: float = 0.001
    coulomb1: float = 0.0
    coulomb2: float = 0.0
    payload: float = 0.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
                raise ValueError(f"ArmParams.{f.name} must be a real number, got {value!r}")
            if not math.isfinite(float(value)):
                raise ValueError(f"ArmParams.{f.name} must be finite, got {value!r}")
            object.__setattr__(self, f.name, float(value))
        for name in _POSITIVE:
            if getattr(self, name) <= 0.0:
                raise ValueError(f"ArmParams.{name} must be > 0, got {getattr(self, name)!r}")
        for name in _NON_NEGATIVE:
            if getattr(self, name) < 0.0:
                raise ValueError(f"ArmParams.{name} must be >= 0, got {getattr(self, name)!r}")
        for c, length in (("c1", "l1"), ("c2", "l2")):
            if not 0.0 <= getattr(self, c) <= getattr(self, length):
                raise ValueError(
                    f"ArmParams.{c} must lie in [0, {length}] = [0, {getattr(self, length)}], got {getattr(self, c)!r}"
                )
        try:  # the derived inertias and limits (what the simulation and the model use) must be finite too
            derived = (
                *self.link1_rigid_body(),
                *self.link2_rigid_body(),
                *self.hub_inertia,
                *self.tau_max,
                self.l1 * self.l1 * (self.m2 + self.payload),
            )
            finite = all(math.isfinite(float(v)) for v in derived)
        except OverflowError:
            finite = False
        if not finite:
            raise ValueError(
                "ArmParams: the derived link inertias, hub inertias or torque limits overflow; the values are "
                f"too large to simulate ({self!r})"
            )

    # -- construction helpers -------------------------------------------------------------------
    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ArmParams:
        """Build from a mapping of field names; unknown keys raise ``ValueError`` listing the valid ones."""
        if isinstance(data, ArmParams):
            return data
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(data) - set(names))
        if unknown:
            raise ValueError(f"unknown ArmParams field(s) {unknown}; valid fields: {names}")
        return cls(**dict(data))

    def to_dict(self) -> dict[str, float]:
        """All fields as a plain dict (JSON/TOML friendly)."""
        return dataclasses.asdict(self)

    def replace(self, **changes: float) -> ArmParams:
        """A copy with some fields changed (validated again)."""
        return self.from_dict({**self.to_dict(), **changes})

    # -- derived quantities -----------------------------------------------------------------------
    @property
    def torque_per_amp(self) -> NDArray[np.float64]:
        """``n_r k_t`` per joint [N m/A]."""
        return np.array([self.gear_ratio1 * self.k_t1, self.gear_ratio2 * self.k_t2])

    @property
    def i_max(self) -> NDArray[np.float64]:
        """Current limits per joint [A]."""
        return np.array([self.i_max1, self.i_max2])

    @property
    def tau_max(self) -> NDArray[np.float64]:
        """Joint torque limits ``n_r k_t i_max`` [N m]."""
        return self.torque_per_amp * self.i_max

    @property
    def hub_inertia(self) -> tuple[float, float]:
        """Reflected drive inertias ``n_r^2 J_rotor`` [kg m^2] of joint 1 and joint 2."""
        return (self.gear_ratio1**2 * self.rotor_inertia1, self.gear_ratio2**2 * self.rotor_inertia2)

    def link2_rigid_body(self) -> tuple[float, float, float]:
        """Link 2 with payload and hub as one rigid body: ``(mass [kg], com [m from joint 2],
        moment about its com [kg m^2])``. This is exactly what the pymunk body carries."""
        m = self.m2 + self.payload
        com = (self.m2 * self.c2 + self.payload * self.l2) / m
        moment = self.I2 + self.m2 * (self.c2 - com) ** 2 + self.payload * (self.l2 - com) ** 2 + self.hub_inertia[1]
        return m, com, moment

    def link1_rigid_body(self) -> tuple[float, float, float]:
        """Link 1 with its hub: ``(mass [kg], com [m from joint 1], moment about its com [kg m^2])``."""
        return self.m1, self.c1, self.I1 + self.hub_inertia[0]


class ArmModel:
    """Analytic rigid-body model of the arm built from :class:`ArmParams`.

    The dynamics are the paper's lumped model (:class:`rfac_gym.lumped.LumpedModel`) evaluated with this arm's
    coefficients (:meth:`coefficients`) and Coulomb levels; the kinematics are written here. All methods accept a
    single state (shape ``(2,)``) or a batch (shape ``(..., 2)``) and broadcast. Angles in rad, velocities in rad/s,
    accelerations in rad/s^2, torques in N m, lengths in m.
    """

    #: The lumped regressor of paper eq. 8 (:meth:`rfac_gym.lumped.LumpedModel.regressor`), shape ``(..., 2, 12)``.
    regressor = staticmethod(LumpedModel.regressor)
    #: The base-parameter regressor (:meth:`rfac_gym.lumped.LumpedModel.base_regressor`), shape ``(..., 2, 5)``.
    base_regressor = staticmethod(LumpedModel.base_regressor)
    #: Matrix ``P`` (12 x 5) with ``coefficients = P @ base_parameters`` (:func:`rfac_gym.lumped.base_to_coefficients_matrix`).
    base_to_coefficients_matrix = staticmethod(base_to_coefficients_matrix)

    def __init__(self, params: ArmParams | Mapping[str, Any] | None = None) -> None:
        if params is None:
            params = ArmParams()
        elif not isinstance(params, ArmParams):
            params = ArmParams.from_dict(params)
        self.params: ArmParams = params
        p = params
        m2e, _, _ = p.link2_rigid_body()
        self._h = p.l1 * (p.m2 * p.c2 + p.payload * p.l2)
        self._I2j = p.I2 + p.m2 * p.c2**2 + p.payload * p.l2**2 + p.hub_inertia[1]
        self._I1j = p.I1 + p.m1 * p.c1**2 + p.hub_inertia[0]
        self._m11 = self._I1j + self._I2j + m2e * p.l1**2
        self._f = np.array([p.viscous1, p.viscous2])
        #: the dynamics: the lumped model with this arm's coefficients and Coulomb levels
        self.lumped: LumpedModel = LumpedModel(self.coefficients(), (p.coulomb1, p.coulomb2))

    def __repr__(self) -> str:
        return f"ArmModel({self.params!r})"

    # -- lumped coefficients ---------------------------------------------------------------------
    def coefficients(self) -> NDArray[np.float64]:
        """The 12 lumped coefficients in the order of :data:`COEFFICIENTS` (paper Section V, Table I)."""
        h, I2j = self._h, self._I2j
        f1, f2 = self._f
        return np.array([self._m11, 2 * h, I2j, h, h, 2 * h, f1, I2j, h, I2j, h, f2])

    def base_parameters(self) -> NDArray[np.float64]:
        """The minimal parameter set in the order of :data:`BASE_PARAMETERS`."""
        return np.array([self._m11, self._I2j, self._h, self._f[0], self._f[1]])

    @staticmethod
    def coefficients_to_base(coefficients: ArrayLike) -> NDArray[np.float64]:
        """Least-squares projection of 12 lumped coefficients onto the base set (exact when consistent)."""
        c = np.asarray(coefficients, dtype=np.float64)
        if c.shape[-1:] != (12,):
            raise ValueError(f"coefficients must have 12 entries, got shape {c.shape}")
        P = base_to_coefficients_matrix()
        return np.asarray(np.linalg.lstsq(P, c.T, rcond=None)[0].T, dtype=np.float64)

    # -- dynamics (the lumped model) -----------------------------------------------------------------
    def mass_matrix(self, q: ArrayLike) -> NDArray[np.float64]:
        """Inertia matrix ``M(q)`` [kg m^2], shape ``(..., 2, 2)``."""
        return self.lumped.mass_matrix(q)

    def nonlinear(self, q: ArrayLike, qd: ArrayLike) -> NDArray[np.float64]:
        """Centrifugal and Coriolis torques ``N = C(q, qd) qd`` [N m] (no gravity in the horizontal plane)."""
        return self.lumped.nonlinear(q, qd)

    def viscous(self, qd: ArrayLike) -> NDArray[np.float64]:
        """Viscous friction torque ``F qd`` [N m] (in the paper's model)."""
        return self.lumped.viscous(qd)

    def coulomb(self, qd: ArrayLike) -> NDArray[np.float64]:
        """Smoothed Coulomb friction ``c tanh(qd / COULOMB_SMOOTHING)`` [N m] (not in the paper's model)."""
        return self.lumped.coulomb_torque(qd)

    def friction(self, qd: ArrayLike) -> NDArray[np.float64]:
        """Total friction torque: viscous plus Coulomb [N m]."""
        return self.viscous(qd) + self.coulomb(qd)

    def inverse_dynamics(
        self, q: ArrayLike, qd: ArrayLike, qdd: ArrayLike, include_coulomb: bool = True
    ) -> NDArray[np.float64]:
        """Joint torque ``M qdd + N + F qd (+ tau_c)`` [N m] that produces ``qdd`` (paper eq. 1, 3).

        With ``include_coulomb=False`` this equals ``regressor(q, qd, qdd) @ coefficients()``.
        """
        q, qd, qdd = np.broadcast_arrays(as_pair(q, "q"), as_pair(qd, "qd"), as_pair(qdd, "qdd"))
        tau = self.lumped.christoffel_torque(q, qd, qd, qdd)
        return tau + self.coulomb(qd) if include_coulomb else tau

    def forward_dynamics(
        self, q: ArrayLike, qd: ArrayLike, tau: ArrayLike, disturbance: ArrayLike | None = None
    ) -> NDArray[np.float64]:
        """Joint acceleration ``M^-1 (tau - N - F qd - tau_c - tau_a)`` [rad/s^2]."""
        return self.lumped.forward_dynamics(q, qd, tau, disturbance)

    def kinetic_energy(self, q: ArrayLike, qd: ArrayLike) -> NDArray[np.float64]:
        """Kinetic energy ``qd^T M qd / 2`` [J]."""
        qd = as_pair(qd, "qd")
        return 0.5 * np.einsum("...i,...ij,...j->...", qd, self.mass_matrix(q), qd)

    # -- kinematics -----------------------------------------------------------------------------------
    def forward_kinematics(self, q: ArrayLike) -> NDArray[np.float64]:
        """End-effector position ``(x, y)`` [m], shape ``(..., 2)``."""
        q = as_pair(q, "q")
        l1, l2 = self.params.l1, self.params.l2
        a1, a12 = q[..., 0], q[..., 0] + q[..., 1]
        return np.stack([l1 * np.cos(a1) + l2 * np.cos(a12), l1 * np.sin(a1) + l2 * np.sin(a12)], axis=-1)

    def elbow_position(self, q: ArrayLike) -> NDArray[np.float64]:
        """Position of joint 2 [m], shape ``(..., 2)``."""
        q = as_pair(q, "q")
        return self.params.l1 * np.stack([np.cos(q[..., 0]), np.sin(q[..., 0])], axis=-1)

    def jacobian(self, q: ArrayLike) -> NDArray[np.float64]:
        """End-effector Jacobian ``d(x, y)/dq`` [m/rad], shape ``(..., 2, 2)``."""
        q = as_pair(q, "q")
        l1, l2 = self.params.l1, self.params.l2
        a1, a12 = q[..., 0], q[..., 0] + q[..., 1]
        J = np.empty(q.shape[:-1] + (2, 2))
        J[..., 0, 1] = -l2 * np.sin(a12)
        J[..., 1, 1] = l2 * np.cos(a12)
        J[..., 0, 0] = -l1 * np.sin(a1) + J[..., 0, 1]
        J[..., 1, 0] = l1 * np.cos(a1) + J[..., 1, 1]
        return J

    def jacobian_dot_qd(self, q: ArrayLike, qd: ArrayLike) -> NDArray[np.float64]:
        """``dJ/dt qd`` [m/s^2], the velocity-product term of the end-effector acceleration."""
        q, qd = np.broadcast_arrays(as_pair(q, "q"), as_pair(qd, "qd"))
        l1, l2 = self.params.l1, self.params.l2
        a1, a12 = q[..., 0], q[..., 0] + q[..., 1]
        w1, w12 = qd[..., 0], qd[..., 0] + qd[..., 1]
        return np.stack(
            [
                -l1 * np.cos(a1) * w1**2 - l2 * np.cos(a12) * w12**2,
                -l1 * np.sin(a1) * w1**2 - l2 * np.sin(a12) * w12**2,
            ],
            axis=-1,
        )

    def inverse_kinematics(self, x: ArrayLike, y: ArrayLike, elbow: int = 1) -> NDArray[np.float64]:
        """Joint angles ``q`` [rad] placing the end effector at ``(x, y)`` [m], shape ``(..., 2)``.

        Args:
            x, y: target position [m] (scalars or arrays of the same shape).
            elbow: ``+1`` for the solution with ``q2 >= 0``, ``-1`` for ``q2 <= 0``.

        Raises:
            ValueError: if ``elbow`` is not +1 or -1, or a target lies outside the reachable annulus.
        """
        if elbow not in (1, -1):
            raise ValueError(f"elbow must be +1 or -1, got {elbow!r}")
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        l1, l2 = self.params.l1, self.params.l2
        r2 = x**2 + y**2
        c2 = (r2 - l1**2 - l2**2) / (2 * l1 * l2)
        bad = ~np.isfinite(c2) | (c2 > 1 + 1e-12) | (c2 < -1 - 1e-12)
        if np.any(bad):
            r = np.sqrt(np.atleast_1d(r2)[np.atleast_1d(bad)][0])
            raise ValueError(
                f"target at distance {r:.4f} m from the base is unreachable; reachable distances are "
                f"[{abs(l1 - l2):.4f}, {l1 + l2:.4f}] m"
            )
        c2 = np.clip(c2, -1.0, 1.0)
        q2 = elbow * np.arccos(c2)
        q1 = np.arctan2(y, x) - np.arctan2(l2 * np.sin(q2), l1 + l2 * np.cos(q2))
        return np.stack([q1, q2], axis=-1)

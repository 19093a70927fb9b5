"""Reference trajectories: the paper's circle (Section V) and the Fourier excitation of eq. 24.

A trajectory is any callable ``traj(t) -> (q_d, qd_d, qdd_d)``: given a time ``t`` [s] (a float or an array of
shape ``(T,)``) it returns desired joint angles [rad], velocities [rad/s] and accelerations [rad/s^2], each of
shape ``t.shape + (2,)``. The classes here compute every derivative analytically (no finite differences).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .model import ArmModel, ArmParams

__all__ = [
    "Trajectory",
    "CircleTrajectory",
    "FourierTrajectory",
    "SumTrajectory",
    "evaluate_trajectory",
    "make_trajectory",
    "DEFAULT_FOURIER",
]

Triple = tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]


@runtime_checkable
class Trajectory(Protocol):
    """Anything that maps time [s] to ``(q_d, qd_d, qdd_d)`` in rad, rad/s, rad/s^2."""

    def __call__(self, t: Any) -> Triple: ...


def evaluate_trajectory(traj: Callable[[Any], Any], t: NDArray[np.float64]) -> Triple:
    """Evaluate ``traj`` on a time grid, vectorised if it supports arrays, else sample by sample.

    Returns three arrays of shape ``(len(t), 2)``; raises ``ValueError`` if the callable returns anything
    else or non-finite values.
    """
    t = np.asarray(t, dtype=np.float64)
    try:
        out = traj(t)
        arrs = [np.asarray(a, dtype=np.float64) for a in out]
        if len(arrs) != 3 or any(a.shape != t.shape + (2,) for a in arrs):
            raise TypeError
    except Exception:
        rows = [traj(float(ti)) for ti in t]
        try:
            arrs = [np.array([np.asarray(r[k], dtype=np.float64) for r in rows]) for k in range(3)]
        except (TypeError, IndexError, ValueError) as exc:
            raise ValueError("a trajectory must return (q_d, qd_d, qdd_d), each of shape (2,)") from exc
        if any(a.shape != t.shape + (2,) for a in arrs):
            raise ValueError(
                f"a trajectory must return (q_d, qd_d, qdd_d) of shape (2,) each; got shapes "
                f"{[a.shape[1:] for a in arrs]}"
            ) from None
    for name, a in zip(("q_d", "qd_d", "qdd_d"), arrs):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"trajectory returned non-finite {name}")
    return arrs[0], arrs[1], arrs[2]


class CircleTrajectory:
    """End-effector circle mapped to joint space by analytic inverse kinematics (paper Section V).

    ``x_d(t) = center + radius (cos(omega t + phase), sin(omega t + phase))``. Joint velocities and
    accelerations come from ``qd = J^-1 xd`` and ``qdd = J^-1 (xdd - Jdot qd)``.

    Args:
        arm: arm whose link lengths define the kinematics (``ArmParams``, ``ArmModel`` or None = default).
        center: circle centre [m]; paper: (0.24, 0.24).
        radius: circle radius [m]; paper: 0.15.
        omega: angular rate of the reference on the circle [rad/s]; paper: 4. Negative runs clockwise.
        phase: angle of the reference point at ``t = 0`` [rad].
        elbow: +1 (``q2 >= 0``) or -1 branch of the inverse kinematics.
        margin: minimum distance [m] the circle must keep from the workspace boundary (singularities).

    Raises:
        ValueError: if the circle leaves the reachable annulus (with the margin) or a value is invalid.
    """

    def __init__(
        self,
        arm: ArmParams | ArmModel | None = None,
        center: Sequence[float] = (0.24, 0.24),
        radius: float = 0.15,
        omega: float = 4.0,
        phase: float = 0.0,
        elbow: int = 1,
        margin: float = 0.005,
    ) -> None:
        self.model = arm if isinstance(arm, ArmModel) else ArmModel(arm)
        c = np.asarray(center, dtype=np.float64)
        if c.shape != (2,) or not np.all(np.isfinite(c)):
            raise ValueError(f"center must be two finite numbers [m], got {center!r}")
        for name, val in (("radius", radius), ("omega", omega), ("phase", phase), ("margin", margin)):
            if not math.isfinite(float(val)):
                raise ValueError(f"{name} must be finite, got {val!r}")
        if radius <= 0:
            raise ValueError(f"radius must be > 0 m, got {radius!r}")
        if omega == 0:
            raise ValueError("omega must be non-zero [rad/s]")
        if elbow not in (1, -1):
            raise ValueError(f"elbow must be +1 or -1, got {elbow!r}")
        self.center, self.radius, self.omega = c, float(radius), float(omega)
        self.phase, self.elbow = float(phase), int(elbow)
        l1, l2 = self.model.params.l1, self.model.params.l2
        d = float(np.hypot(*c))
        r_min, r_max = max(d - radius, 0.0) if d > radius else radius - d, d + radius
        inner, outer = abs(l1 - l2) + margin, l1 + l2 - margin
        if r_max > outer or r_min < inner:
            raise ValueError(
                f"circle (center {tuple(c)}, radius {radius}) spans distances [{r_min:.4f}, {r_max:.4f}] m "
                f"from the base; the workspace with margin {margin} m is [{inner:.4f}, {outer:.4f}] m"
            )

    @property
    def period(self) -> float:
        """Time of one revolution [s]."""
        return 2 * math.pi / abs(self.omega)

    def cartesian(self, t: ArrayLike) -> Triple:
        """Desired end-effector position [m], velocity [m/s] and acceleration [m/s^2], shape ``t.shape+(2,)``."""
        t = np.asarray(t, dtype=np.float64)
        a = self.omega * t + self.phase
        c, s = np.cos(a), np.sin(a)
        r, w = self.radius, self.omega
        x = np.stack([self.center[0] + r * c, self.center[1] + r * s], axis=-1)
        xd = np.stack([-r * w * s, r * w * c], axis=-1)
        xdd = np.stack([-r * w * w * c, -r * w * w * s], axis=-1)
        return x, xd, xdd

    def __call__(self, t: ArrayLike) -> Triple:
        x, xd, xdd = self.cartesian(t)
        q = self.model.inverse_kinematics(x[..., 0], x[..., 1], elbow=self.elbow)
        J = self.model.jacobian(q)
        qd = np.asarray(np.linalg.solve(J, xd[..., None])[..., 0], dtype=np.float64)
        qdd = np.asarray(
            np.linalg.solve(J, (xdd - self.model.jacobian_dot_qd(q, qd))[..., None])[..., 0], dtype=np.float64
        )
        return q, qd, qdd

    def __repr__(self) -> str:
        return (
            f"CircleTrajectory(center={tuple(self.center)}, radius={self.radius}, omega={self.omega}, "
            f"phase={self.phase}, elbow={self.elbow})"
        )


class FourierTrajectory:
    """Finite Fourier series per joint, paper eq. 24 (Swevers et al. 1997), plus a constant offset.

    ``q_i(t) = q0_i + sum_{l=1}^{N} [a_il sin(omega_f l t) + b_il cos(omega_f l t)]``

    Args:
        a, b: coefficients [rad] of shape ``(2, N)`` (joint, harmonic).
        omega_f: base angular frequency [rad/s]; the trajectory has period ``2 pi / omega_f``.
        q0: constant offset [rad] per joint.
    """

    def __init__(self, a: ArrayLike, b: ArrayLike, omega_f: float, q0: ArrayLike = (0.0, 0.0)) -> None:
        self.a = np.atleast_2d(np.asarray(a, dtype=np.float64))
        self.b = np.atleast_2d(np.asarray(b, dtype=np.float64))
        self.q0 = np.asarray(q0, dtype=np.float64)
        if self.a.shape != self.b.shape or self.a.shape[0] != 2:
            raise ValueError(f"a and b must both have shape (2, N); got {self.a.shape} and {self.b.shape}")
        if self.q0.shape != (2,):
            raise ValueError(f"q0 must have shape (2,), got {self.q0.shape}")
        if not (np.all(np.isfinite(self.a)) and np.all(np.isfinite(self.b)) and np.all(np.isfinite(self.q0))):
            raise ValueError("Fourier coefficients and offset must be finite")
        if not math.isfinite(omega_f) or omega_f <= 0:
            raise ValueError(f"omega_f must be a finite positive frequency [rad/s], got {omega_f!r}")
        self.omega_f = float(omega_f)

    @property
    def harmonics(self) -> int:
        return self.a.shape[1]

    @property
    def period(self) -> float:
        return 2 * math.pi / self.omega_f

    @classmethod
    def random(
        cls,
        rng: np.random.Generator,
        harmonics: int = 5,
        omega_f: float = 2 * math.pi * 0.1,
        amplitude: float = 0.5,
        q0: ArrayLike = (0.0, 1.2),
    ) -> FourierTrajectory:
        """Random coefficients with ``|q - q0| <= amplitude`` [rad] guaranteed (scaled by the l1 bound)."""
        a = rng.normal(size=(2, harmonics)) / np.arange(1, harmonics + 1)
        b = rng.normal(size=(2, harmonics)) / np.arange(1, harmonics + 1)
        scale = amplitude / np.maximum(np.sum(np.abs(a) + np.abs(b), axis=1, keepdims=True), 1e-12)
        return cls(a * scale, b * scale, omega_f, q0)

    def __call__(self, t: ArrayLike) -> Triple:
        t = np.asarray(t, dtype=np.float64)
        k = np.arange(1, self.harmonics + 1) * self.omega_f  # (N,)
        ang = t[..., None] * k  # (..., N)
        s, c = np.sin(ang), np.cos(ang)
        # (..., 1, N) * (2, N) summed over N -> (..., 2)
        q = self.q0 + np.sum(s[..., None, :] * self.a + c[..., None, :] * self.b, axis=-1)
        qd = np.sum((c[..., None, :] * self.a - s[..., None, :] * self.b) * k, axis=-1)
        qdd = -np.sum((s[..., None, :] * self.a + c[..., None, :] * self.b) * k**2, axis=-1)
        return q, qd, qdd

    def to_dict(self) -> dict[str, Any]:
        return {"a": self.a.tolist(), "b": self.b.tolist(), "omega_f": self.omega_f, "q0": self.q0.tolist()}


class SumTrajectory:
    """Superposition of trajectories in joint space (e.g. Fourier excitation on top of the circle)."""

    def __init__(self, *parts: Callable[[Any], Any]) -> None:
        if not parts:
            raise ValueError("SumTrajectory needs at least one trajectory")
        self.parts = parts

    @property
    def period(self) -> float | None:
        periods = [getattr(p, "period", None) for p in self.parts]
        return periods[0] if len(set(periods)) == 1 else None

    def __call__(self, t: ArrayLike) -> Triple:
        outs = [evaluate_trajectory(p, np.atleast_1d(np.asarray(t, dtype=np.float64))) for p in self.parts]
        # sum from 0 + the first part (a new array, as plain sum() makes), typed as an array rather than int | array
        q, qd, qdd = (sum((o[k] for o in outs[1:]), 0 + outs[0][k]) for k in range(3))
        if np.ndim(t) == 0:
            return q[0], qd[0], qdd[0]
        return q, qd, qdd


#: Default excitation of eq. 24 (5 harmonics, base frequency 0.2 Hz, period 5 s), hand-chosen to span the
#: workspace around q = (0, 1.2) rad within |q - q0| <= 0.8 rad and |qd| below 4 rad/s.
DEFAULT_FOURIER: dict[str, Any] = {
    "a": [[0.30, -0.10, 0.08, 0.05, -0.03], [0.25, 0.12, -0.06, 0.05, 0.04]],
    "b": [[0.10, 0.12, -0.05, 0.04, 0.03], [-0.15, 0.08, 0.06, -0.04, 0.03]],
    "omega_f": 2 * math.pi * 0.2,
    "q0": [0.0, 1.2],
}


def _check_keys(cls: type, spec: dict[str, Any], kind: str) -> None:
    import inspect

    valid = [n for n in inspect.signature(cls).parameters if n not in ("self", "arm")]
    unknown = sorted(set(spec) - set(valid))
    if unknown:
        raise ValueError(f"unknown key(s) {unknown} for a {kind} trajectory; valid: {valid}")


def make_trajectory(spec: Any, arm: ArmParams | ArmModel | None = None, **circle_kwargs: Any) -> Callable[[Any], Any]:
    """Build a trajectory from a name, a dict spec or a callable.

    * ``"circle"``: :class:`CircleTrajectory` with ``circle_kwargs`` (``omega``, ``center``, ``radius``,
      ``phase``, ``elbow``).
    * ``"fourier"``: :class:`FourierTrajectory` with :data:`DEFAULT_FOURIER`.
    * ``"circle+fourier"``: the circle with the default Fourier series (offset removed) superposed in joint space.
    * a dict ``{"type": "circle"|"fourier"|"circle+fourier", ...}``: the remaining keys are the constructor
      arguments (for ``circle+fourier``: ``"circle": {...}`` and ``"fourier": {...}``).
    * any callable ``t -> (q_d, qd_d, qdd_d)`` is returned unchanged.

    Raises:
        ValueError: for an unknown name or key (the message lists the valid ones).
    """
    if callable(spec) and not isinstance(spec, (str, dict)):
        return spec
    if isinstance(spec, str):
        spec = {"type": spec}
    if not isinstance(spec, dict):
        raise ValueError(
            f"trajectory must be 'circle', 'fourier', 'circle+fourier', a dict or a callable; got {spec!r}"
        )
    spec = dict(spec)
    kind = spec.pop("type", "circle")
    if kind == "circle":
        _check_keys(CircleTrajectory, spec, "circle")
        return CircleTrajectory(arm, **{**circle_kwargs, **spec})
    if kind == "fourier":
        _check_keys(FourierTrajectory, spec, "fourier")
        return FourierTrajectory(**{**DEFAULT_FOURIER, **spec})
    if kind == "circle+fourier":
        extra = set(spec) - {"circle", "fourier"}
        if extra:
            raise ValueError(f"unknown key(s) {sorted(extra)} for circle+fourier; valid: ['circle', 'fourier']")
        fourier = {
            **DEFAULT_FOURIER,
            "q0": [0.0, 0.0],
            "a": (0.3 * np.asarray(DEFAULT_FOURIER["a"])).tolist(),
            "b": (0.3 * np.asarray(DEFAULT_FOURIER["b"])).tolist(),
            **spec.get("fourier", {}),
        }
        return SumTrajectory(
            CircleTrajectory(arm, **{**circle_kwargs, **spec.get("circle", {})}), FourierTrajectory(**fourier)
        )
    raise ValueError(f"unknown trajectory type {kind!r}; valid: 'circle', 'fourier', 'circle+fourier'")

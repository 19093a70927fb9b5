"""Reference trajectories: the paper's circle (Section V) and the Fourier excitation of eq. 24.

A trajectory is any callable ``traj(t) -> (q_d, qd_d, qdd_d)``: given a time ``t`` [s] (a float or an array of
shape ``(T,)``) it returns desired joint angles [rad], velocities [rad/s] and accelerations [rad/s^2], each of
shape ``t.shape + (2,)``. The classes here compute every derivative analytically (no finite differences).
"""

from __future__ import annotations

import functools
import inspect
import math
from collections.abc import Callable, Collection, Mapping, Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .model import ArmModel, ArmParams

__all__ = [
    "Trajectory",
    "CircleTrajectory",
    "FourierTrajectory",
    "SumTrajectory",
    "TimeScaled",
    "evaluate_trajectory",
    "make_trajectory",
    "DEFAULT_FOURIER",
    "circle_option_conflicts",
]

Triple = tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]


# -- argument checks shared with rfac_gym.env ----------------------------------------------------------------
def is_real(value: Any) -> bool:
    """True for a real number: ``int``, ``float`` or a numpy integer/floating scalar; never ``bool`` or ``str``."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def _fmt(x: float) -> str:
    return f"{x:g}"


def check_real(
    name: str,
    value: Any,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
    nonzero: bool = False,
    unit: str = "",
) -> float:
    """``value`` as a finite ``float`` in the given range, else ``ValueError`` naming ``name`` and the range.

    Accepts ``int``, ``float`` and numpy integer/floating scalars (``np.float32(0.001)``, ``np.int64(2)``);
    rejects ``bool``, strings, arrays and everything else.
    """
    rng = ""
    if low is not None and high is not None:
        rng = f" in {'(' if low_open else '['}{_fmt(low)}, {_fmt(high)}{')' if high_open else ']'}"
    elif low is not None:
        rng = f" {'>' if low_open else '>='} {_fmt(low)}"
    elif high is not None:
        rng = f" {'<' if high_open else '<='} {_fmt(high)}"
    rule = f"a finite{', non-zero' if nonzero else ''} real number{rng}" + (f" [{unit}]" if unit else "")
    if not is_real(value):
        raise ValueError(
            f"{name} must be {rule} (int, float or a numpy scalar; not bool or str), "
            f"got {value!r} ({type(value).__name__})"
        )
    try:
        v = float(value)
    except OverflowError:  # a Python int beyond the float range
        v = math.inf
    if (
        not math.isfinite(v)
        or (low is not None and (v <= low if low_open else v < low))
        or (high is not None and (v >= high if high_open else v > high))
        or (nonzero and v == 0.0)
    ):
        raise ValueError(f"{name} must be {rule}, got {value!r}")
    return v


def check_pair(name: str, value: Any, unit: str = "") -> tuple[float, float]:
    """Two finite real numbers (a list, tuple or numpy array of shape ``(2,)``) as floats, else ``ValueError``."""
    what = (
        f"{name} must be two finite real numbers{f' [{unit}]' if unit else ''} (a list, tuple or array of shape (2,))"
    )
    items: list[Any]
    if isinstance(value, np.ndarray):
        if value.shape != (2,) or value.dtype.kind not in "iuf":
            raise ValueError(f"{what}, got an array of shape {value.shape} and dtype {value.dtype}")
        items = [value[0], value[1]]
    elif isinstance(value, (str, bytes, Mapping)) or not isinstance(value, (Sequence, Collection)):
        raise ValueError(f"{what}, got {value!r} ({type(value).__name__})")
    else:
        items = list(value)
        if len(items) != 2 or not all(is_real(x) for x in items):
            raise ValueError(f"{what}, got {value!r}")
    try:
        out = (float(items[0]), float(items[1]))
    except OverflowError:
        out = (math.inf, math.inf)
    if not (math.isfinite(out[0]) and math.isfinite(out[1])):
        raise ValueError(f"{what}, got {value!r}")
    return out


def check_sign(name: str, value: Any) -> int:
    """``+1`` or ``-1`` (an int, or a real number equal to it; not bool), else ``ValueError`` naming ``name``."""
    if not is_real(value) or value not in (1, -1):
        raise ValueError(f"{name} must be +1 or -1, got {value!r}")
    return 1 if value == 1 else -1


def _real_array(name: str, value: Any) -> NDArray[np.float64]:
    if isinstance(value, (str, bytes, Mapping)):
        raise ValueError(f"{name} must be an array of real numbers, got {value!r}")
    try:
        raw = np.asarray(value)
    except (TypeError, ValueError) as exc:  # ragged nesting
        raise ValueError(f"{name} must be an array of real numbers, got {value!r}") from exc
    if raw.dtype.kind not in "iuf":
        raise ValueError(f"{name} must be an array of real numbers, got {value!r} (dtype {raw.dtype})")
    return np.asarray(raw, dtype=np.float64)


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


#: Largest ``|omega|`` of a circle [rad/s] (far beyond any samplable reference: the env needs ``|omega| <= pi / dt``).
OMEGA_MAX: float = 1e9


class CircleTrajectory:
    """End-effector circle mapped to joint space by analytic inverse kinematics (paper Section V).

    ``x_d(t) = center + radius (cos(omega t + phase), sin(omega t + phase))``. Joint velocities and
    accelerations come from ``qd = J^-1 xd`` and ``qdd = J^-1 (xdd - Jdot qd)``.

    Args:
        arm: arm whose link lengths define the kinematics (``ArmParams``, ``ArmModel`` or None = default).
        center: circle centre [m]; paper: (0.24, 0.24).
        radius: circle radius [m]; paper: 0.15.
        omega: angular rate of the reference on the circle [rad/s], ``0 < |omega| <= OMEGA_MAX`` (1e9); paper: 4.
            Negative runs clockwise.
        phase: angle of the reference point at ``t = 0`` [rad].
        elbow: +1 (``q2 >= 0``) or -1 branch of the inverse kinematics.
        margin: minimum distance [m] (> 0) the circle must keep from the workspace boundary (singularities).

    Raises:
        ValueError: if the circle leaves the reachable annulus (with the margin) or a value is invalid (not a
            finite real number, ``bool`` or ``str``, out of range); the message names the argument.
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
        c = np.array(check_pair("center", center, "m"), dtype=np.float64)
        radius = check_real("radius", radius, low=0.0, low_open=True, unit="m")
        # |omega| <= OMEGA_MAX keeps the accelerations (~ omega^2 radius / margin) finite in double precision
        omega = check_real("omega", omega, low=-OMEGA_MAX, high=OMEGA_MAX, nonzero=True, unit="rad/s")
        phase = check_real("phase", phase, unit="rad")
        margin = check_real("margin", margin, low=0.0, low_open=True, unit="m")  # 0 admits a singular point
        elbow = check_sign("elbow", elbow)
        self.center, self.radius, self.omega = c, float(radius), float(omega)
        self.phase, self.elbow = float(phase), int(elbow)
        l1, l2 = self.model.params.l1, self.model.params.l2
        d = float(np.hypot(*c))
        r_min, r_max = max(d - radius, 0.0) if d > radius else radius - d, d + radius
        inner, outer = abs(l1 - l2) + margin, l1 + l2 - margin
        if r_max > outer or r_min < inner:
            raise ValueError(
                f"circle (center {tuple(c.tolist())}, radius {radius}) spans distances [{r_min:.4f}, {r_max:.4f}] m "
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
        self.a = np.atleast_2d(_real_array("a", a))
        self.b = np.atleast_2d(_real_array("b", b))
        self.q0 = np.array(check_pair("q0", q0, "rad"), dtype=np.float64)
        if self.a.shape != self.b.shape or self.a.ndim != 2 or self.a.shape[0] != 2:
            raise ValueError(f"a and b must both have shape (2, N); got {self.a.shape} and {self.b.shape}")
        if not (np.all(np.isfinite(self.a)) and np.all(np.isfinite(self.b))):
            raise ValueError("Fourier coefficients a and b must be finite")
        omega_f = check_real("omega_f", omega_f, low=0.0, low_open=True, unit="rad/s")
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


class TimeScaled:
    """A trajectory played at ``speed`` times its own pace: ``q_d(t) = q(speed t)``, ``qd_d = speed q'(speed t)``,
    ``qdd_d = speed^2 q''(speed t)`` (same path, period divided by ``speed``; ``speed < 1`` is slower).

    Args:
        traj: any trajectory ``t -> (q, qd, qdd)`` [rad, rad/s, rad/s^2].
        speed: the time scale [-], finite and > 0.
    """

    def __init__(self, traj: Callable[[Any], Any], speed: float) -> None:
        if not (is_real(speed) and 0.0 < float(speed) < math.inf):
            raise ValueError(f"speed must be a finite number > 0, got {speed!r}")
        self.traj = traj
        self.speed = float(speed)

    @property
    def period(self) -> float | None:
        p: Any = getattr(self.traj, "period", None)
        return float(p) / self.speed if is_real(p) else None

    def __call__(self, t: ArrayLike) -> Triple:
        s = self.speed
        q, qd, qdd = evaluate_trajectory(self.traj, np.atleast_1d(np.asarray(t, dtype=np.float64)) * s)
        qd, qdd = qd * s, qdd * (s * s)
        if np.ndim(t) == 0:
            return q[0], qd[0], qdd[0]
        return q, qd, qdd


def shortest_period(traj: Any) -> float | None:
    """Period [s] of the fastest periodic component of ``traj`` (``None`` if it declares none).

    A circle: its period; a Fourier series: the period of its highest harmonic; a sum: the shortest of its parts';
    any other callable: its ``period`` attribute if it has one.
    """
    if isinstance(traj, FourierTrajectory):
        return traj.period / max(traj.harmonics, 1)
    if isinstance(traj, SumTrajectory):
        periods = [p for p in (shortest_period(part) for part in traj.parts) if p is not None]
        return min(periods) if periods else None
    if isinstance(traj, TimeScaled):
        inner = shortest_period(traj.traj)
        return None if inner is None else inner / traj.speed
    period: Any = getattr(traj, "period", None)
    return float(period) if is_real(period) else None


def _bits(x: float) -> str:
    """A float's exact bits as a hashable key (``float.hex``: tells -0.0 from 0.0, unlike ``==``)."""
    return float(x).hex()


def _array_key(a: NDArray[np.float64]) -> tuple[Any, ...]:
    return (str(a.dtype), a.shape, a.tobytes())


def table_key(traj: Any) -> tuple[Any, ...] | None:
    """A hashable key of everything that determines ``traj``'s values, or None if it cannot be keyed safely.

    Only this module's own classes, exactly (no subclasses), are keyed: :class:`CircleTrajectory` (centre,
    radius, omega, phase and elbow, and its model's link lengths ``l1``, ``l2``: the kinematics it uses; its margin
    only validates), :class:`FourierTrajectory` (``a``, ``b``, ``omega_f``, ``q0``), and :class:`SumTrajectory` /
    :class:`TimeScaled` of keyable trajectories. Floats are keyed by their bits. Two trajectories with equal keys
    return bitwise equal values on the same time grid (the environment caches its reference tables by it).
    """
    kind = type(traj)
    if kind is CircleTrajectory:
        model = traj.model
        if type(model) is not ArmModel or type(model.params) is not ArmParams:
            return None
        l1, l2 = model.params.l1, model.params.l2
        return (
            "circle",
            _array_key(traj.center),
            *(_bits(v) for v in (traj.radius, traj.omega, traj.phase, l1, l2)),
            int(traj.elbow),
        )
    if kind is FourierTrajectory:
        return ("fourier", _array_key(traj.a), _array_key(traj.b), _bits(traj.omega_f), _array_key(traj.q0))
    if kind is SumTrajectory:
        parts = tuple(table_key(p) for p in traj.parts)
        return None if any(p is None for p in parts) else ("sum", parts)
    if kind is TimeScaled:
        inner = table_key(traj.traj)
        return None if inner is None else ("scaled", inner, _bits(traj.speed))
    return None


#: Default excitation of eq. 24 (5 harmonics, base frequency 0.2 Hz, period 5 s), hand-chosen to span the
#: workspace around q = (0, 1.2) rad within |q - q0| <= 0.8 rad and |qd| below 4 rad/s.
DEFAULT_FOURIER: dict[str, Any] = {
    "a": [[0.30, -0.10, 0.08, 0.05, -0.03], [0.25, 0.12, -0.06, 0.05, 0.04]],
    "b": [[0.10, 0.12, -0.05, 0.04, 0.03], [-0.15, 0.08, 0.06, -0.04, 0.03]],
    "omega_f": 2 * math.pi * 0.2,
    "q0": [0.0, 1.2],
}


@functools.cache
def _spec_keys(cls: type) -> tuple[str, ...]:
    """The keys a dict spec of ``cls`` may set: its constructor's parameters but ``arm``."""
    return tuple(n for n in inspect.signature(cls).parameters if n not in ("self", "arm"))


def _check_keys(cls: type, spec: dict[str, Any], kind: str) -> None:
    valid = list(_spec_keys(cls))
    unknown = sorted(set(spec) - set(valid))
    if unknown:
        raise ValueError(f"unknown key(s) {unknown} for a {kind} trajectory; valid: {valid}")


_KINDS = "'circle', 'fourier', 'circle+fourier', a dict {'type': ..., ...} or a callable t -> (q_d, qd_d, qdd_d)"


def _parse_spec(spec: Any) -> tuple[str, dict[str, Any]] | None:
    """``(kind, keys)`` of a name or dict spec; ``None`` for a callable. Raises ``ValueError`` for anything else."""
    if callable(spec) and not isinstance(spec, (str, dict)):
        return None
    if isinstance(spec, str):
        spec = {"type": spec}
    if not isinstance(spec, dict):
        raise ValueError(f"trajectory must be {_KINDS}; got {spec!r} ({type(spec).__name__})")
    spec = dict(spec)
    kind = spec.pop("type", "circle")
    if kind not in ("circle", "fourier", "circle+fourier"):
        raise ValueError(f"unknown trajectory type {kind!r}; valid: 'circle', 'fourier', 'circle+fourier'")
    if kind == "circle+fourier":
        extra = set(spec) - {"circle", "fourier"}
        if extra:
            raise ValueError(f"unknown key(s) {sorted(extra)} for circle+fourier; valid: ['circle', 'fourier']")
        for part in ("circle", "fourier"):
            if not isinstance(spec.get(part, {}), dict):
                raise ValueError(f"circle+fourier: {part!r} must be a dict of {part} options, got {spec[part]!r}")
    return kind, spec


def circle_option_conflicts(spec: Any, options: Collection[str]) -> tuple[list[str], list[str]]:
    """Which circle options :func:`make_trajectory` would not take from its keywords for ``spec``.

    Returns ``(ignored, duplicated)``: the options that ``spec`` has no circle for (``"fourier"``, a fourier dict,
    a callable), and those its dict already sets (``{"type": "circle", "omega": 8}`` with ``omega=``).
    """
    parsed = _parse_spec(spec)
    if parsed is None or parsed[0] == "fourier":
        return sorted(options), []
    kind, keys = parsed
    own = keys if kind == "circle" else keys.get("circle", {})
    return [], sorted(o for o in options if o in own)


def make_trajectory(spec: Any, arm: ArmParams | ArmModel | None = None, **circle_kwargs: Any) -> Callable[[Any], Any]:
    """Build a trajectory from a name, a dict spec or a callable.

    * ``"circle"``: :class:`CircleTrajectory` with ``circle_kwargs`` (``omega``, ``center``, ``radius``,
      ``phase``, ``elbow``).
    * ``"fourier"``: :class:`FourierTrajectory` with :data:`DEFAULT_FOURIER`.
    * ``"circle+fourier"``: the circle with the default Fourier series (offset removed) superposed in joint space.
    * a dict ``{"type": "circle"|"fourier"|"circle+fourier", ...}``: the remaining keys are the constructor
      arguments (for ``circle+fourier``: ``"circle": {...}`` and ``"fourier": {...}``).
    * any callable ``t -> (q_d, qd_d, qdd_d)`` is returned unchanged.

    ``circle_kwargs`` only apply to a circle (``"circle"``, ``"circle+fourier"`` or their dict specs) and must not
    repeat a key the dict spec sets: anything that would be ignored raises instead.

    Raises:
        ValueError: for an unknown name or key (the message lists the valid ones), circle options given for a
            trajectory without a circle or given twice, or an invalid value (the message names it).
    """
    ignored, duplicated = circle_option_conflicts(spec, circle_kwargs)
    if ignored:
        raise ValueError(
            f"circle option(s) {ignored} only apply to circle trajectories ('circle', 'circle+fourier'); "
            f"trajectory {spec!r} has no circle"
        )
    if duplicated:
        raise ValueError(f"circle option(s) {duplicated} are given both as keywords and in the trajectory spec")
    parsed = _parse_spec(spec)
    if parsed is None:
        return spec
    kind, spec = parsed
    if kind == "circle":
        _check_keys(CircleTrajectory, spec, "circle")
        return CircleTrajectory(arm, **{**circle_kwargs, **spec})
    if kind == "fourier":
        _check_keys(FourierTrajectory, spec, "fourier")
        return FourierTrajectory(**{**DEFAULT_FOURIER, **spec})
    circle_spec, fourier_spec = spec.get("circle", {}), spec.get("fourier", {})
    _check_keys(CircleTrajectory, circle_spec, "circle+fourier 'circle'")
    _check_keys(FourierTrajectory, fourier_spec, "circle+fourier 'fourier'")
    fourier = {
        **DEFAULT_FOURIER,
        "q0": [0.0, 0.0],
        "a": (0.3 * np.asarray(DEFAULT_FOURIER["a"])).tolist(),
        "b": (0.3 * np.asarray(DEFAULT_FOURIER["b"])).tolist(),
        **fourier_spec,
    }
    return SumTrajectory(CircleTrajectory(arm, **{**circle_kwargs, **circle_spec}), FourierTrajectory(**fourier))

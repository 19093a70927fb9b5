"""Excitation trajectories for identification (paper eq. 24), optimised in the style of Swevers et al. 1997.

The paper excites the arm with a finite Fourier series per joint (eq. 24) superposed on its circle. A
Fourier series is periodic and band-limited, so its derivatives are analytic and the data can be averaged
over periods; its ``4 N`` coefficients ``a_il``, ``b_il`` are free design variables. Following Swevers,
Ganseman, Tukel, De Schutter and Van Brussel, "Optimal robot excitation and identification", IEEE T-RA 13(5),
1997, they are chosen to minimise the condition number of the stacked regressor on the trajectory, under
joint-angle, joint-velocity and motor-current limits (the current from the inverse dynamics of a *nominal*
model: the true arm is unknown before identification).

Public API:

* :class:`ExcitationLimits`: angle, velocity and current limits;
* :func:`excitation_period`: the period of the circle + Fourier sum (None when the two do not repeat together);
* :func:`regressor_condition`: the condition number of the stacked regressor on a time grid (the criterion);
* :func:`limit_usage`: the worst-case use of each limit along a trajectory;
* :func:`design_excitation`: build (and optionally optimise) an excitation, returning an
  :class:`ExcitationDesign` with the trajectory, the condition number used and the limit margins.

The criterion: for the 12 lumped coefficients each joint row is its own least-squares problem (eq. 25), so
the ``"lumped"`` criterion is the larger of the two per-row condition numbers; ``"base"`` is the condition
number of the stacked base regressor (``2 T x 5``). With ``scaling="nominal"`` every regressor column is
multiplied by the nominal value of its coefficient: the condition number then bounds the amplification of
*relative* errors, which is what the identification targets (a coefficient's relative error) are about;
``scaling="none"`` uses the raw columns (mixed units).

The whole horizon: the limits must hold over the whole run, not only over the window the criterion is computed
on. By default the Fourier base frequency is a third of the circle's rate (``omega_f = omega / 3``; 4/3 rad/s
for the paper's 4 rad/s circle), so the circle and the series repeat together every ``2 pi / omega_f`` s and
one period stands for a run of any length. For an ``omega_f`` that is not commensurate with the circle the
sum never repeats: the design then needs the run length (``duration``) and checks the limits over all of it.
Either way the limits of the returned design are verified on a dense grid (at most 1 ms apart) of that window,
and the Fourier part is scaled down if a peak between the optimiser's grid points exceeds them.

The optimisation is made smooth and far less sensitive to rounding: the criterion's gradient is computed analytically from the
singular vectors (``d s_i = u_i^T dA v_i``) and the regressor's derivatives, the max of the two rows is an
epigraph variable, and each limit ``max_t |u(t)| <= 1`` is a log-sum-exp smooth maximum (slightly conservative)
with its analytic gradient; the variables are scaled by ``1 / l^2`` (harmonic l enters the accelerations with
``l^2``), and SLSQP runs twice, first on a smoother (more conservative) maximum, then on the sharp one, from the first
result (continuation). So SLSQP converges to a local minimum instead of stopping wherever finite-difference noise
led it, the continuation makes that minimum much less dependent on rounding-level details of the path, and the best
of ``n_starts`` seeded random starts is kept (a start within 1 % of the best loses to an earlier one, so rounding
cannot flip the choice between two nearly equal designs).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import optimize

from rfac_gym.lumped import COULOMB_SMOOTHING, ROW_COLUMNS, LumpedModel
from rfac_gym.model import ArmModel, ArmParams
from rfac_gym.trajectories import CircleTrajectory, FourierTrajectory, SumTrajectory, evaluate_trajectory

__all__ = [
    "ExcitationLimits",
    "ExcitationDesign",
    "KINDS",
    "CRITERIA",
    "SCALINGS",
    "OMEGA_RATIO",
    "LIMIT_CHECK_DT",
    "default_omega_f",
    "excitation_period",
    "regressor_condition",
    "limit_usage",
    "design_excitation",
]

#: Excitation kinds: the Fourier series alone, or superposed on the paper's circle (the paper's choice).
KINDS: tuple[str, ...] = ("circle+fourier", "fourier", "circle")
CRITERIA: tuple[str, ...] = ("lumped", "base")
SCALINGS: tuple[str, ...] = ("nominal", "none")
#: Default ratio of the circle's rate to the Fourier base frequency: ``omega_f = omega / OMEGA_RATIO``.
OMEGA_RATIO: int = 3
#: Largest spacing [s] of the grid on which a design's limits are verified (the env's default step).
LIMIT_CHECK_DT: float = 1e-3
#: A design's limit usage is brought to at most this on the dense grid (a margin for other sample grids).
_FIT = 0.999
#: Two starts whose criteria are within this relative difference count as equal (the earlier one wins).
_TIE_RTOL = 1e-2
#: Sharpness of the log-sum-exp smooth maximum of the limit constraints in the successive SLSQP stages
#: (continuation: a smooth, conservative problem first, then close to the true maximum). Usage is ~1 at the limit;
#: the smooth maximum exceeds the true one by at most ln(number of samples near the peak) / sharpness.
_STAGES: tuple[float, ...] = (20.0, 200.0)
#: Iterates of the optimiser whose smooth limit usage exceeds 1 by at most this count as feasible (the result is
#: scaled into the limits on the dense grid afterwards).
_TRACK_TOL = 5e-3
#: Largest denominator of omega / omega_f for which the circle + Fourier sum counts as periodic.
_MAX_DENOMINATOR = 12


def default_omega_f(omega: float = 4.0) -> float:
    """The default base frequency of eq. 24 [rad/s]: ``|omega| / OMEGA_RATIO`` (4/3 rad/s for the paper's circle)."""
    return abs(float(omega)) / OMEGA_RATIO


def excitation_period(kind: str, omega_f: float, omega: float = 4.0) -> float | None:
    """The period [s] of an excitation, or None when the circle and the Fourier series never repeat together.

    ``"fourier"``: ``2 pi / omega_f``; ``"circle"``: ``2 pi / |omega|``; ``"circle+fourier"``: the common period
    when ``|omega| / omega_f = p / q`` is rational with ``q <= 12`` (to 1e-9 relative): ``q 2 pi / omega_f``.
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {list(KINDS)}, got {kind!r}")
    if kind == "circle":
        return 2 * math.pi / abs(omega)
    tf = 2 * math.pi / omega_f
    if kind == "fourier":
        return tf
    ratio = abs(omega) / omega_f
    frac = Fraction(ratio).limit_denominator(_MAX_DENOMINATOR)
    if frac.numerator == 0 or abs(float(frac) - ratio) > 1e-9 * ratio:
        return None
    return frac.denominator * tf


@dataclass(frozen=True)
class ExcitationLimits:
    """Limits the excitation must respect.

    Attributes:
        q_min, q_max: joint angle limits [rad] per joint.
        qd_max: joint speed limits [rad/s] per joint (``|qd_i| <= qd_max_i``).
        current_fraction: largest motor current of the *feed-forward* torque ``tau = M qdd + N + F qd`` of
            the nominal model as a fraction of ``i_max`` (the rest is left to feedback, model error and the
            transient), in ``(0, 1]``.
    """

    q_min: tuple[float, float] = (-math.pi, -2.9)
    q_max: tuple[float, float] = (math.pi, 2.9)
    qd_max: tuple[float, float] = (8.0, 8.0)
    current_fraction: float = 0.7

    def __post_init__(self) -> None:
        for name in ("q_min", "q_max", "qd_max"):
            v = np.asarray(getattr(self, name), dtype=np.float64)
            if v.shape != (2,) or not np.all(np.isfinite(v)):
                raise ValueError(f"ExcitationLimits.{name} must be two finite numbers, got {getattr(self, name)!r}")
            object.__setattr__(self, name, (float(v[0]), float(v[1])))
        if not all(lo < hi for lo, hi in zip(self.q_min, self.q_max)):
            raise ValueError(f"ExcitationLimits: q_min {self.q_min} must be below q_max {self.q_max}")
        if not all(v > 0 for v in self.qd_max):
            raise ValueError(f"ExcitationLimits.qd_max must be > 0 rad/s, got {self.qd_max}")
        cf = self.current_fraction
        if isinstance(cf, bool) or not isinstance(cf, (int, float)) or not 0 < cf <= 1:
            raise ValueError(f"ExcitationLimits.current_fraction must be in (0, 1], got {cf!r}")
        object.__setattr__(self, "current_fraction", float(cf))

    def to_dict(self) -> dict[str, Any]:
        return {
            "q_min": list(self.q_min),
            "q_max": list(self.q_max),
            "qd_max": list(self.qd_max),
            "current_fraction": self.current_fraction,
        }


def _grid(horizon: float, n_grid: int) -> NDArray[np.float64]:
    return np.linspace(0.0, horizon, int(n_grid), endpoint=False)


def _stacked_regressor(traj: Callable[[Any], Any], t: NDArray[np.float64]) -> NDArray[np.float64]:
    q, qd, qdd = evaluate_trajectory(traj, t)
    return LumpedModel.regressor(q, qd, qdd)


def _condition_from_regressor(Y: NDArray[np.float64], criterion: str, scale: NDArray[np.float64] | None) -> float:
    if criterion == "lumped":
        Ys = Y * scale if scale is not None else Y
        conds = []
        for cols in ROW_COLUMNS:
            A = Ys[:, :, cols][:, 0 if cols.start == 0 else 1, :]
            s = np.linalg.svd(A, compute_uv=False)
            conds.append(s[0] / s[-1] if s[-1] > 0 else math.inf)
        return float(max(conds))
    if criterion == "base":
        P = ArmModel.base_to_coefficients_matrix()
        W = (Y @ P).reshape(-1, 5)
        if scale is not None:
            W = W * scale
        s = np.linalg.svd(W, compute_uv=False)
        return float(s[0] / s[-1]) if s[-1] > 0 else math.inf
    raise ValueError(f"criterion must be one of {list(CRITERIA)}, got {criterion!r}")


def _scale_vector(criterion: str, scaling: str, nominal: ArmModel) -> NDArray[np.float64] | None:
    if scaling == "none":
        return None
    if scaling != "nominal":
        raise ValueError(f"scaling must be one of {list(SCALINGS)}, got {scaling!r}")
    p = nominal.coefficients() if criterion == "lumped" else nominal.base_parameters()
    p = np.abs(p)
    if np.any(p == 0):
        # a coefficient with nominal value 0 (e.g. no viscous friction in the nominal arm): fall back to a
        # small positive scale so the column still counts
        p = np.where(p == 0, max(float(np.max(p)) * 1e-3, 1e-6), p)
    return p


def regressor_condition(
    traj: Callable[[Any], Any],
    t: ArrayLike,
    criterion: str = "lumped",
    scaling: str = "nominal",
    nominal: ArmParams | ArmModel | None = None,
) -> float:
    """Condition number of the stacked regressor of ``traj`` sampled at times ``t`` [s].

    Args:
        criterion: ``"lumped"``: max over the two joint rows of cond(Y_row) (the 12-coefficient problem of
            eq. 25); ``"base"``: cond of the stacked base regressor (2T x 5).
        scaling: ``"nominal"``: columns multiplied by the nominal coefficient magnitudes (relative-error
            conditioning); ``"none"``: raw columns.
        nominal: the nominal arm for the scaling (default ``ArmParams()``).
    """
    model = nominal if isinstance(nominal, ArmModel) else ArmModel(nominal)
    t = np.asarray(t, dtype=np.float64)
    if t.ndim != 1 or t.size < 12:
        raise ValueError(f"t must be a 1-D time grid with at least 12 samples, got shape {t.shape}")
    Y = _stacked_regressor(traj, t)
    return _condition_from_regressor(Y, criterion, _scale_vector(criterion, scaling, model))


def limit_usage(
    traj: Callable[[Any], Any], t: ArrayLike, limits: ExcitationLimits, nominal: ArmParams | ArmModel | None = None
) -> dict[str, list[float]]:
    """Worst-case use of each limit on the grid ``t`` [s]: values <= 1 mean the limit holds.

    Returns ``{"q": [..], "qd": [..], "current": [..]}`` per joint: ``q`` is the largest excursion as a
    fraction of the distance from the centre of ``[q_min, q_max]`` to its ends, ``qd`` is ``max|qd| / qd_max``,
    ``current`` is ``max|i| / (current_fraction i_max)`` with ``i`` from the nominal inverse dynamics.
    """
    model = nominal if isinstance(nominal, ArmModel) else ArmModel(nominal)
    q, qd, qdd = evaluate_trajectory(traj, np.asarray(t, dtype=np.float64))
    return _usage(q, qd, qdd, limits, model)


def _usage(q: NDArray, qd: NDArray, qdd: NDArray, limits: ExcitationLimits, model: ArmModel) -> dict[str, list[float]]:
    lo, hi = np.asarray(limits.q_min), np.asarray(limits.q_max)
    mid, half = (lo + hi) / 2, (hi - lo) / 2
    uq = np.max(np.abs(q - mid), axis=0) / half
    uqd = np.max(np.abs(qd), axis=0) / np.asarray(limits.qd_max)
    tau = model.inverse_dynamics(q, qd, qdd)
    cur = np.abs(tau) / model.params.torque_per_amp
    ui = np.max(cur, axis=0) / (limits.current_fraction * model.params.i_max)
    return {"q": uq.tolist(), "qd": uqd.tolist(), "current": ui.tolist()}


@dataclass
class ExcitationDesign:
    """An excitation trajectory and how good it is.

    Attributes:
        trajectory: the callable ``t -> (q_d, qd_d, qdd_d)`` to pass as ``trajectory=`` to the environment.
        kind: one of :data:`KINDS`.
        fourier: the Fourier part (eq. 24), or None for ``kind="circle"``.
        circle: the circle part, or None for ``kind="fourier"``.
        condition_number: the criterion value on the design grid (the number to report).
        initial_condition_number: the criterion of the starting point (before optimisation).
        criterion, scaling: how the condition number was computed (see :func:`regressor_condition`).
        horizon: length [s] of the time grid the criterion was evaluated on (``n_grid`` samples).
        usage: worst-case limit usage over the checked window ``[0, checked_s]`` on a grid at most
            :data:`LIMIT_CHECK_DT` apart (see :func:`limit_usage`; <= 1 means within limits).
        optimized: whether the coefficients were optimised; ``success``/``message`` from scipy (of the kept start).
        limits: the :class:`ExcitationLimits` used.
        period: the excitation's period [s] (:func:`excitation_period`), or None if it does not repeat.
        checked_s: the window [s] the limits were verified on: one period for a periodic excitation (so they
            hold for any run length), else the run length the design was made for.
        nominal: the nominal arm of the current limit and the scaling.
        starts: one record per start of the optimiser (initial and final criterion, iterations, status).
        n_grid: samples of the design grid.
    """

    trajectory: Callable[[Any], Any]
    kind: str
    fourier: FourierTrajectory | None
    circle: CircleTrajectory | None
    condition_number: float
    initial_condition_number: float
    criterion: str
    scaling: str
    horizon: float
    usage: dict[str, list[float]]
    optimized: bool
    success: bool
    message: str
    limits: ExcitationLimits = field(default_factory=ExcitationLimits)
    period: float | None = None
    checked_s: float = 0.0
    nominal: ArmParams = field(default_factory=ArmParams)
    starts: list[dict[str, Any]] = field(default_factory=list)
    n_grid: int = 250

    def within_limits(self, tol: float = 1e-6) -> bool:
        return all(v <= 1.0 + tol for vals in self.usage.values() for v in vals)

    def covers(self, duration: float) -> bool:
        """Whether the verified window covers a run of ``duration`` [s] (always true for a periodic excitation)."""
        if self.period is not None and self.checked_s >= self.period * (1 - 1e-12):
            return True
        return self.checked_s >= duration - 1e-9

    def usage_over(self, duration: float, dt: float = LIMIT_CHECK_DT) -> dict[str, list[float]]:
        """Limit usage (:func:`limit_usage`) on the samples ``t = k dt``, ``0 <= t <= duration`` of a run."""
        n = int(round(duration / dt))
        return limit_usage(self.trajectory, np.arange(n + 1) * dt, self.limits, self.nominal)

    def trajectory_spec(self) -> dict[str, Any]:
        """The trajectory as a ``rfac_gym.make_trajectory`` dict spec (plain data, JSON/TOML friendly)."""
        if self.kind == "fourier":
            assert self.fourier is not None
            return {"type": "fourier", **self.fourier.to_dict()}
        circle = self.circle
        assert circle is not None
        cspec = {
            "center": circle.center.tolist(),
            "radius": circle.radius,
            "omega": circle.omega,
            "phase": circle.phase,
            "elbow": circle.elbow,
        }
        if self.kind == "circle":
            return {"type": "circle", **cspec}
        assert self.fourier is not None
        return {"type": "circle+fourier", "circle": cspec, "fourier": self.fourier.to_dict()}

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "trajectory": self.trajectory_spec(),
            "criterion": self.criterion,
            "scaling": self.scaling,
            "condition_number": self.condition_number,
            "initial_condition_number": self.initial_condition_number,
            "horizon_s": self.horizon,
            "n_grid": self.n_grid,
            "period_s": self.period,
            "limits_checked_s": self.checked_s,
            "usage": self.usage,
            "optimized": self.optimized,
            "success": self.success,
            "message": self.message,
            "starts": self.starts,
            "limits": self.limits.to_dict(),
        }

    def summary(self) -> str:
        u = self.usage
        opt = "optimised" if self.optimized else "not optimised"
        window = (
            f"over one period ({self.period:.3g} s, repeats)"
            if self.period is not None and self.checked_s >= self.period * (1 - 1e-12)
            else f"over {self.checked_s:.3g} s"
        )
        return (
            f"excitation {self.kind} ({opt}): condition number {self.condition_number:.4g} "
            f"({self.criterion}, scaling={self.scaling}; start {self.initial_condition_number:.3g}); "
            f"limit use {window}: q {max(u['q']):.2f}, qd {max(u['qd']):.2f}, current {max(u['current']):.2f}"
        )


def _packed_and_derivatives(
    q: NDArray[np.float64], qd: NDArray[np.float64], qdd: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The packed lumped regressor ``F`` (T, 12) (row 1 in columns 0-6, row 2 in 7-11; the same numbers as
    ``LumpedModel.regressor``, checked by the tests) and its exact partial derivatives (5, T, 12) with respect to
    ``q2, qd1, qd2, qdd1, qdd2`` (the regressor does not depend on ``q1``)."""
    c, s = np.cos(q[:, 1]), np.sin(q[:, 1])
    w1, w2 = qd[:, 0], qd[:, 1]
    a1, a2 = qdd[:, 0], qdd[:, 1]
    z, o = np.zeros_like(c), np.ones_like(c)
    F = np.column_stack([a1, c * a1, a2, c * a2, -s * w2 * w2, -s * w1 * w2, w1, a1, c * a1, a2, s * w1 * w1, w2])
    dF = np.stack(
        [
            np.column_stack([z, -s * a1, z, -s * a2, -c * w2 * w2, -c * w1 * w2, z, z, -s * a1, z, c * w1 * w1, z]),
            np.column_stack([z, z, z, z, z, -s * w2, o, z, z, z, 2 * s * w1, z]),
            np.column_stack([z, z, z, z, -2 * s * w2, -s * w1, z, z, z, z, z, o]),
            np.column_stack([o, c, z, z, z, z, z, o, c, z, z, z]),
            np.column_stack([z, z, o, c, z, z, z, z, z, o, z, z]),
        ]
    )
    return F, dF


#: (signal kind 0 = q, 1 = qd, 2 = qdd; joint) of the five derivatives of :func:`_packed_and_derivatives`.
_SIGNAL_OF = ((0, 1), (1, 0), (1, 1), (2, 0), (2, 1))


def _log_cond_and_gradient(A: NDArray[np.float64], dA: NDArray[np.float64]) -> tuple[float, NDArray[np.float64]]:
    """``log10 cond(A)`` and its derivative with respect to each row's signals: ``dA`` is (5, R, n), the result
    (5, R): ``d log10 cond = sum_r w[s, r] d signal_s(r)`` from ``d s_i = u_i^T dA v_i``."""
    U, sv, Vt = np.linalg.svd(A, full_matrices=False)
    if not sv[-1] > 0:
        return math.inf, np.zeros(dA.shape[:2])
    g = (dA @ Vt[0]) * (U[:, 0] / sv[0]) - (dA @ Vt[-1]) * (U[:, -1] / sv[-1])
    return float(math.log10(sv[0] / sv[-1])), g / math.log(10.0)


def _smooth_abs_max(v: NDArray[np.float64], beta: float) -> tuple[float, NDArray[np.float64]]:
    """Log-sum-exp smooth maximum of ``|v|`` (>= max |v|) and its gradient with respect to ``v``."""
    vv = np.concatenate([v, -v])
    m = float(np.max(vv))
    e = np.exp(beta * (vv - m))
    total = float(np.sum(e))
    p = e / total
    return m + math.log(total) / beta, p[: v.size] - p[v.size :]


class _Problem:
    """The smooth optimisation problem on the design grid: criterion and limits with analytic gradients in the
    Fourier coefficients ``x = [a.ravel(), b.ravel()]`` (a, b of shape (2, N))."""

    def __init__(
        self,
        t: NDArray[np.float64],
        base: tuple[NDArray, NDArray, NDArray],
        harmonics: int,
        omega_f: float,
        criterion: str,
        scale: NDArray[np.float64] | None,
        limits: ExcitationLimits,
        model: ArmModel,
    ) -> None:
        self.base = base
        self.N = harmonics
        k = np.arange(1, harmonics + 1) * omega_f
        ang = t[:, None] * k[None, :]
        S, C = np.sin(ang), np.cos(ang)
        # [a_i, b_i] -> joint i's q, qd, qdd on the grid
        self.J = np.stack([np.hstack([S, C]), np.hstack([C * k, -S * k]), np.hstack([-S * k**2, -C * k**2])])
        self.criterion = criterion
        self.scale = scale if scale is not None else np.ones(12 if criterion == "lumped" else 5)
        self.P = ArmModel.base_to_coefficients_matrix()
        lo, hi = np.asarray(limits.q_min), np.asarray(limits.q_max)
        self.mid, self.half = (lo + hi) / 2, (hi - lo) / 2
        self.qd_max = np.asarray(limits.qd_max)
        self.tau_lim = limits.current_fraction * model.params.i_max * model.params.torque_per_amp
        self.p = model.coefficients()
        self.coulomb = np.array([model.params.coulomb1, model.params.coulomb2])
        self._cache: dict[bytes, tuple[NDArray, NDArray, NDArray, NDArray]] = {}
        self.sharpness = _STAGES[-1]

    def set_sharpness(self, sharpness: float) -> None:
        """The sharpness of the smooth maxima of the limits (clears the cache)."""
        self.sharpness = float(sharpness)
        self._cache.clear()

    def signals(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """(3, T, 2): q, qd, qdd on the grid."""
        a, b = x[: 2 * self.N].reshape(2, -1), x[2 * self.N :].reshape(2, -1)
        return np.stack(self.base) + self.J @ np.hstack([a, b]).T

    def _x_gradient(self, w: NDArray[np.float64]) -> NDArray[np.float64]:
        """(3, T, 2) weights on q, qd, qdd -> gradient in x."""
        g = np.einsum("ktm,kti->im", self.J, w)  # (joint, [a_i, b_i])
        return np.concatenate([g[:, : self.N].ravel(), g[:, self.N :].ravel()])

    def _signal_weights(self, w5: NDArray[np.float64]) -> NDArray[np.float64]:
        w = np.zeros((3,) + (w5.shape[1], 2))
        for s, (kind, joint) in enumerate(_SIGNAL_OF):
            w[kind, :, joint] += w5[s]
        return w

    def evaluate(self, x: NDArray[np.float64]) -> tuple[NDArray, NDArray, NDArray, NDArray]:
        """(log10 conds, their gradients, smooth limit usages (6,), their gradients), cached per x."""
        key = np.asarray(x, dtype=np.float64).tobytes()
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        q, qd, qdd = self.signals(x)
        F, dF = _packed_and_derivatives(q, qd, qdd)
        conds, cgrads = [], []
        if self.criterion == "lumped":
            for cols in ROW_COLUMNS:
                sc = self.scale[cols]
                v, w5 = _log_cond_and_gradient(F[:, cols] * sc, dF[:, :, cols] * sc)
                conds.append(v)
                cgrads.append(self._x_gradient(self._signal_weights(w5)))
        else:
            r1, r2 = ROW_COLUMNS
            W = np.stack([F[:, r1] @ self.P[r1], F[:, r2] @ self.P[r2]], axis=1)  # (T, 2, 5)
            dW = np.stack([dF[:, :, r1] @ self.P[r1], dF[:, :, r2] @ self.P[r2]], axis=2)  # (5, T, 2, 5)
            T = W.shape[0]
            v, w5 = _log_cond_and_gradient(W.reshape(2 * T, 5) * self.scale, dW.reshape(5, 2 * T, 5) * self.scale)
            conds.append(v)
            cgrads.append(self._x_gradient(self._signal_weights(w5.reshape(5, T, 2).sum(axis=2))))
        use, ugrads = [], []
        for kind, values, lim in ((0, q - self.mid, self.half), (1, qd, self.qd_max)):
            for j in (0, 1):
                m, dv = _smooth_abs_max(values[:, j] / lim[j], self.sharpness)
                w = np.zeros((3,) + q.shape)
                w[kind, :, j] = dv / lim[j]
                use.append(m)
                ugrads.append(self._x_gradient(w))
        for j, cols in enumerate(ROW_COLUMNS):
            th = np.tanh(qd[:, j] / COULOMB_SMOOTHING) if self.coulomb[j] else None
            tau = F[:, cols] @ self.p[cols] + (self.coulomb[j] * th if th is not None else 0.0)
            dtau = dF[:, :, cols] @ self.p[cols]  # (5, T)
            if th is not None:
                dtau[1 + j] += self.coulomb[j] / COULOMB_SMOOTHING * (1 - th**2)
            m, dv = _smooth_abs_max(tau / self.tau_lim[j], self.sharpness)
            use.append(m)
            ugrads.append(self._x_gradient(self._signal_weights(dtau * (dv / self.tau_lim[j]))))
        hit = (np.array(conds), np.array(cgrads), np.array(use), np.array(ugrads))
        if len(self._cache) > 2048:
            self._cache.clear()
        self._cache[key] = hit
        return hit


def _build(
    kind: str, circle: CircleTrajectory | None, a: NDArray, b: NDArray, omega_f: float, q0: NDArray
) -> tuple[Callable[[Any], Any], FourierTrajectory | None]:
    if kind == "circle":
        assert circle is not None
        return circle, None
    f = FourierTrajectory(a, b, omega_f, q0)
    if kind == "fourier":
        return f, f
    assert circle is not None
    return SumTrajectory(circle, f), f


def _resolve_window(
    kind: str, omega_f: float, omega: float, horizon: float | None, duration: float | None
) -> tuple[float, float | None, float]:
    """(criterion horizon, period or None, window the limits are checked on) [s]."""
    period = excitation_period(kind, omega_f, omega)
    if horizon is not None:
        if isinstance(horizon, bool) or not (
            isinstance(horizon, (int, float)) and math.isfinite(horizon) and horizon > 0
        ):
            raise ValueError(f"horizon must be a positive time [s], got {horizon!r}")
        h = float(horizon)
    elif period is not None:
        h = period if duration is None else min(period, duration)
    elif duration is not None:
        h = duration
    else:
        raise ValueError(
            f"omega_f = {omega_f:g} rad/s is not commensurate with the circle's omega = {omega:g} rad/s (ratio "
            f"{abs(omega) / omega_f:.6g}): the circle + Fourier sum never repeats, so the limits must be checked over "
            f"the whole run: pass duration= (the run length [s]) or horizon=, or use omega_f = omega / k for an "
            f"integer k (default omega / {OMEGA_RATIO})"
        )
    if period is not None and h >= period * (1 - 1e-12):
        checked = period
    else:
        checked = max(h, duration or 0.0)
    return h, period, checked


def design_excitation(
    kind: str = "circle+fourier",
    harmonics: int = 5,
    omega_f: float | None = None,
    nominal: ArmParams | ArmModel | None = None,
    limits: ExcitationLimits | None = None,
    optimize_coefficients: bool = True,
    criterion: str = "lumped",
    scaling: str = "nominal",
    seed: int = 0,
    n_starts: int = 6,
    maxiter: int = 1000,
    n_grid: int | None = None,
    horizon: float | None = None,
    duration: float | None = None,
    amplitude: float = 0.5,
    q0: Sequence[float] = (0.0, 1.2),
    omega: float = 4.0,
    circle_center: Sequence[float] = (0.24, 0.24),
    circle_radius: float = 0.15,
    elbow: int = 1,
    initial: tuple[ArrayLike, ArrayLike] | None = None,
) -> ExcitationDesign:
    """Build an excitation trajectory and optionally optimise its Fourier coefficients (Swevers 1997).

    Args:
        kind: ``"circle+fourier"`` (the paper: eq. 24 superposed on the circle, zero Fourier offset),
            ``"fourier"`` (eq. 24 alone around ``q0``) or ``"circle"`` (no Fourier part; usually too poor).
        harmonics: number of harmonics N of eq. 24.
        omega_f: base angular frequency [rad/s] of eq. 24 (period ``2 pi / omega_f``); default
            :func:`default_omega_f` = ``|omega| / 3`` (4/3 rad/s), commensurate with the circle, so the
            excitation repeats every ``2 pi / omega_f`` s.
        nominal: nominal arm for the current limit and the column scaling (default ``ArmParams()``; use
            your prior knowledge, not the unknown true arm).
        limits: :class:`ExcitationLimits` (defaults if None).
        optimize_coefficients: minimise the condition number with SLSQP under the limits; otherwise the
            random start (scaled into the limits) is returned.
        criterion, scaling: see :func:`regressor_condition`.
        seed: seed of the random starting coefficients (``np.random.default_rng(seed)``).
        n_starts: random starts of the optimiser (the best is kept; within 1 % the earlier start wins).
        maxiter: SLSQP iterations per start and continuation stage.
        n_grid: samples of the design grid of the criterion and the optimiser's limits (default
            ``max(250, 50 / s x horizon)``). The limits of the result are verified on a grid at most
            :data:`LIMIT_CHECK_DT` apart.
        horizon: time span [s] of the design grid; default one period of the excitation
            (:func:`excitation_period`) or, when the circle and the Fourier series are not commensurate,
            ``duration``.
        duration: the length [s] of the run the excitation is for. Needed only when the excitation does not
            repeat (then the limits are checked over all of it); a periodic excitation is checked over one
            period, which covers any run length.
        amplitude: bound [rad] on each joint's Fourier excursion of the random start (before scaling into
            the limits).
        q0: offset [rad] of the Fourier series for ``kind="fourier"`` (kept fixed).
        omega, circle_center, circle_radius, elbow: the circle (paper: 4 rad/s, (0.24, 0.24) m, 0.15 m).
        initial: optional starting coefficients ``(a, b)`` of shape ``(2, harmonics)`` [rad], the first start
            (before the random ones).

    Returns:
        :class:`ExcitationDesign`.

    Raises:
        ValueError: invalid arguments, a non-repeating excitation without ``duration``/``horizon``, or no
            starting point within the limits could be found.
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {list(KINDS)}, got {kind!r}")
    if criterion not in CRITERIA:
        raise ValueError(f"criterion must be one of {list(CRITERIA)}, got {criterion!r}")
    if scaling not in SCALINGS:
        raise ValueError(f"scaling must be one of {list(SCALINGS)}, got {scaling!r}")
    if not isinstance(harmonics, int) or isinstance(harmonics, bool) or harmonics < 1:
        raise ValueError(f"harmonics must be an integer >= 1, got {harmonics!r}")
    if not (isinstance(omega, (int, float)) and math.isfinite(omega) and omega != 0):
        raise ValueError(f"omega must be a finite non-zero rate [rad/s], got {omega!r}")
    if omega_f is None:
        omega_f = default_omega_f(omega)
    if isinstance(omega_f, bool) or not (isinstance(omega_f, (int, float)) and math.isfinite(omega_f) and omega_f > 0):
        raise ValueError(f"omega_f must be a positive frequency [rad/s], got {omega_f!r}")
    omega_f = float(omega_f)
    if duration is not None and (
        isinstance(duration, bool)
        or not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0)
    ):
        raise ValueError(f"duration must be a positive time [s] or None, got {duration!r}")
    for name, count, lo in (("n_starts", n_starts, 1), ("maxiter", maxiter, 0)):
        if not isinstance(count, int) or isinstance(count, bool) or count < lo:
            raise ValueError(f"{name} must be an integer >= {lo}, got {count!r}")
    if n_grid is not None and (not isinstance(n_grid, int) or isinstance(n_grid, bool) or n_grid < 24):
        raise ValueError(f"n_grid must be an integer >= 24 or None, got {n_grid!r}")
    model = nominal if isinstance(nominal, ArmModel) else ArmModel(nominal)
    limits = limits if limits is not None else ExcitationLimits()
    if not isinstance(limits, ExcitationLimits):
        raise ValueError(f"limits must be an ExcitationLimits or None, got {type(limits).__name__}")
    circle = None
    if kind != "fourier":
        circle = CircleTrajectory(model, center=circle_center, radius=circle_radius, omega=omega, elbow=elbow)
    horizon, period, checked = _resolve_window(kind, omega_f, omega, horizon, duration)
    n_grid = n_grid if n_grid is not None else max(250, int(math.ceil(50.0 * horizon)))
    t = _grid(horizon, n_grid)
    t_check = np.linspace(0.0, checked, max(4 * n_grid, int(math.ceil(checked / LIMIT_CHECK_DT)) + 1))
    offset = np.zeros(2) if kind != "fourier" else np.asarray(q0, dtype=np.float64)
    if offset.shape != (2,):
        raise ValueError(f"q0 must be two angles [rad], got {q0!r}")
    scale_vec = _scale_vector(criterion, scaling, model)
    shape = (2, harmonics)
    common = dict(
        criterion=criterion,
        scaling=scaling,
        horizon=float(horizon),
        limits=limits,
        period=period,
        checked_s=float(checked),
        nominal=model.params,
        n_grid=n_grid,
    )

    if kind == "circle":
        traj, _ = _build(kind, circle, np.zeros(shape), np.zeros(shape), omega_f, offset)
        q, qd, qdd = evaluate_trajectory(traj, t)
        cond = _condition_from_regressor(LumpedModel.regressor(q, qd, qdd), criterion, scale_vec)
        return ExcitationDesign(
            trajectory=traj,
            kind=kind,
            fourier=None,
            circle=circle,
            condition_number=cond,
            initial_condition_number=cond,
            usage=_usage(*evaluate_trajectory(traj, t_check), limits, model),
            optimized=False,
            success=True,
            message="circle only (nothing to optimise)",
            **common,  # type: ignore[arg-type]
        )

    def base_signals(tt: NDArray[np.float64]) -> tuple[NDArray, NDArray, NDArray]:
        if circle is None:
            z = np.zeros((tt.size, 2))
            return z + offset, z, z.copy()
        return evaluate_trajectory(circle, tt)

    problem = _Problem(t, base_signals(t), harmonics, omega_f, criterion, scale_vec, limits, model)
    dense = _Problem(t_check, base_signals(t_check), harmonics, omega_f, criterion, scale_vec, limits, model)

    def criterion_value(x: NDArray[np.float64]) -> float:
        q, qd, qdd = problem.signals(x)
        return _condition_from_regressor(LumpedModel.regressor(q, qd, qdd), criterion, scale_vec)

    def exact_usage(x: NDArray[np.float64]) -> dict[str, list[float]]:
        """Usage on the dense check grid, from the nominal model's own inverse dynamics."""
        q, qd, qdd = dense.signals(x)
        return _usage(q, qd, qdd, limits, model)

    def worst(x: NDArray[np.float64]) -> float:
        return max(v for vals in exact_usage(x).values() for v in vals)

    def fit_scale(x: NDArray[np.float64], target: float) -> float | None:
        """Largest s in (0, 1] with the dense usage of ``s x`` at most ``target`` (bisection), or None."""
        if worst(x) <= target:
            return 1.0
        if worst(x * 1e-6) > target:
            return None  # even the pure circle/offset violates the limits
        lo, hi = 0.0, 1.0
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            if worst(x * mid) <= target:
                lo = mid
            else:
                hi = mid
        return lo

    rng = np.random.default_rng(seed)
    starts: list[NDArray[np.float64]] = []
    if initial is not None:
        a0 = np.asarray(initial[0], dtype=np.float64)
        b0 = np.asarray(initial[1], dtype=np.float64)
        if a0.shape != shape or b0.shape != shape:
            raise ValueError(f"initial (a, b) must both have shape {shape}, got {a0.shape} and {b0.shape}")
        starts.append(np.concatenate([a0.ravel(), b0.ravel()]))
    while len(starts) < n_starts:
        f = FourierTrajectory.random(rng, harmonics=harmonics, omega_f=omega_f, amplitude=amplitude)
        starts.append(np.concatenate([f.a.ravel(), f.b.ravel()]))

    records: list[dict[str, Any]] = []
    results: list[tuple[float, NDArray[np.float64], bool, str]] = []
    first_val = math.nan
    for i, x_start in enumerate(starts):
        s0 = fit_scale(x_start, 1.0)
        if s0 is None:
            records.append({"start": i, "status": "infeasible start"})
            continue
        x0 = x_start * s0 * (0.9 if s0 < 1.0 else 1.0)
        v0 = criterion_value(x0)
        if math.isnan(first_val):
            first_val = v0
        x_opt, ok, msg, nit = x0, True, "start point (not optimised)", 0
        if optimize_coefficients and maxiter > 0:
            x_opt, ok, msg, nit = _optimise(problem, x0, maxiter)
        s1 = fit_scale(x_opt, _FIT)
        if s1 is None:  # cannot happen: the start itself was feasible
            x_opt, s1 = x0, 1.0
        x_opt = x_opt * s1
        v = criterion_value(x_opt)
        records.append(
            {
                "start": i,
                "initial": v0,
                "final": v,
                "iterations": nit,
                "success": ok,
                "message": msg,
                "rescaled": s1 < 1.0,
            }
        )
        results.append((v, x_opt, ok, msg))
    if not results:
        raise ValueError(
            "no excitation within the limits: even the zero-amplitude trajectory violates them "
            f"(usage of the base trajectory: {exact_usage(np.zeros(4 * harmonics))}); relax the limits "
            "(e.g. a larger current_fraction, --current-fraction) or use kind='fourier' (--excitation fourier: no circle)"
        )
    best_val = min(r[0] for r in results)
    # the first start within _TIE_RTOL of the best: rounding-level differences cannot change the choice
    chosen = next(r for r in results if r[0] <= best_val * (1 + _TIE_RTOL))
    v, best_x, success, message = chosen
    a = best_x[: 2 * harmonics].reshape(shape)
    b = best_x[2 * harmonics :].reshape(shape)
    traj, four = _build(kind, circle, a, b, omega_f, offset)
    return ExcitationDesign(
        trajectory=traj,
        kind=kind,
        fourier=four,
        circle=circle,
        condition_number=float(v),
        initial_condition_number=float(first_val),
        usage=exact_usage(best_x),
        optimized=bool(optimize_coefficients and maxiter > 0),
        success=success,
        message=message,
        starts=records,
        **common,  # type: ignore[arg-type]
    )


def _optimise(problem: _Problem, x0: NDArray[np.float64], maxiter: int) -> tuple[NDArray[np.float64], bool, str, int]:
    """:func:`_slsqp` in the stages of :data:`_STAGES` (each from the previous result, ``maxiter`` iterations each).

    The continuation makes the result far less dependent on rounding-level details of the path: measured on the
    default design, a start perturbed by 1e-12 ends within 1e-5 of the unperturbed result for most starts, and
    different starts often reach the same minimum (a single sharp stage ends in different minima, up to 3 % apart).
    Returns the point, whether the last stage converged, its message and the iterations of all stages."""
    x, ok, msg, total = x0, True, "", 0
    for sharpness in _STAGES:
        problem.set_sharpness(sharpness)
        x, ok, msg, nit = _slsqp(problem, x, maxiter)
        total += nit
    problem.set_sharpness(_STAGES[-1])
    return x, ok, msg, total


def _slsqp(problem: _Problem, x0: NDArray[np.float64], maxiter: int) -> tuple[NDArray[np.float64], bool, str, int]:
    """SLSQP from ``x0`` on the smooth problem: minimise ``tau`` subject to ``tau >= log10 cond_r`` (epigraph of
    the max over the rows) and smooth limit usages ``<= 1``. Returns the best feasible point (the final iterate, or
    the best iterate it visited if it ended infeasible), the success flag, the message and the iterations."""
    # optimise in units of a typical coefficient size divided by the harmonic's number squared: the harmonic l
    # enters the accelerations (and so the current and the inertial columns) with l^2, and this scaling makes
    # SLSQP converge in a few hundred iterations instead of crawling along the current limit
    n = x0.size
    harmonic = np.tile(np.arange(1, n // 4 + 1), 4).astype(np.float64)
    unit = max(float(np.max(np.abs(x0))), 1e-3) * 0.3 / harmonic**2

    def split(y: NDArray[np.float64]) -> tuple[NDArray[np.float64], float]:
        return y[:n] * unit, float(y[n])

    def cons(y: NDArray[np.float64]) -> NDArray[np.float64]:
        x, tau = split(y)
        lc, _, use, _ = problem.evaluate(x)
        return np.concatenate([tau - lc, 1.0 - use])

    def cons_jac(y: NDArray[np.float64]) -> NDArray[np.float64]:
        x, _ = split(y)
        _, gc, _, gu = problem.evaluate(x)
        top = np.hstack([-gc * unit, np.ones((gc.shape[0], 1))])
        bottom = np.hstack([-gu * unit, np.zeros((gu.shape[0], 1))])
        return np.vstack([top, bottom])

    grad_f = np.zeros(n + 1)
    grad_f[n] = 1.0
    best: dict[str, Any] = {"x": x0, "v": math.inf}

    def track(y: NDArray[np.float64]) -> None:
        x, _ = split(np.asarray(y, dtype=np.float64))
        if not np.all(np.isfinite(x)):
            return
        lc, _, use, _ = problem.evaluate(x)
        v = float(np.max(lc))
        if v < best["v"] and np.all(use <= 1.0 + _TRACK_TOL):
            best["x"], best["v"] = x.copy(), v

    lc0, _, use0, _ = problem.evaluate(x0)
    if np.all(use0 <= 1.0 + _TRACK_TOL):
        best["v"] = float(np.max(lc0))
    y0 = np.concatenate([x0 / unit, [float(np.max(lc0))]])
    with np.errstate(all="ignore"):
        res = optimize.minimize(
            lambda y: float(y[n]),
            y0,
            jac=lambda y: grad_f,
            method="SLSQP",
            constraints=[{"type": "ineq", "fun": cons, "jac": cons_jac}],
            options={"maxiter": maxiter, "ftol": 1e-10},
            callback=track,
        )
    track(res.x)
    return np.asarray(best["x"], dtype=np.float64), bool(res.success), str(res.message), int(res.nit)

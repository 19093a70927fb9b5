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
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, TypedDict

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import optimize

from rfac_gym.lumped import ROW_COLUMNS, LumpedModel
from rfac_gym.model import ArmModel, ArmParams
from rfac_gym.trajectories import CircleTrajectory, FourierTrajectory, SumTrajectory, evaluate_trajectory

__all__ = [
    "ExcitationLimits",
    "ExcitationDesign",
    "KINDS",
    "CRITERIA",
    "SCALINGS",
    "regressor_condition",
    "limit_usage",
    "design_excitation",
]

#: Excitation kinds: the Fourier series alone, or superposed on the paper's circle (the paper's choice).
KINDS: tuple[str, ...] = ("circle+fourier", "fourier", "circle")
CRITERIA: tuple[str, ...] = ("lumped", "base")
SCALINGS: tuple[str, ...] = ("nominal", "none")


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
        horizon: length [s] of the time grid the criterion and the limits were evaluated on.
        usage: worst-case limit usage (see :func:`limit_usage`; <= 1 means within limits).
        optimized: whether the coefficients were optimised; ``success``/``message`` from scipy.
        limits: the :class:`ExcitationLimits` used.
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

    def within_limits(self, tol: float = 1e-6) -> bool:
        return all(v <= 1.0 + tol for vals in self.usage.values() for v in vals)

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
            "usage": self.usage,
            "optimized": self.optimized,
            "success": self.success,
            "message": self.message,
            "limits": self.limits.to_dict(),
        }

    def summary(self) -> str:
        u = self.usage
        opt = "optimised" if self.optimized else "not optimised"
        return (
            f"excitation {self.kind} ({opt}): condition number {self.condition_number:.3g} "
            f"({self.criterion}, scaling={self.scaling}; start {self.initial_condition_number:.3g}); "
            f"limit use q {max(u['q']):.2f}, qd {max(u['qd']):.2f}, current {max(u['current']):.2f}"
        )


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


class _BestPoint(TypedDict):
    """Best feasible point an SLSQP run visited: coefficients ``x`` and criterion value ``v``."""

    x: NDArray[np.float64]
    v: float


def design_excitation(
    kind: str = "circle+fourier",
    harmonics: int = 5,
    omega_f: float = 2 * math.pi * 0.2,
    nominal: ArmParams | ArmModel | None = None,
    limits: ExcitationLimits | None = None,
    optimize_coefficients: bool = True,
    criterion: str = "lumped",
    scaling: str = "nominal",
    seed: int = 0,
    n_starts: int = 3,
    maxiter: int = 100,
    n_grid: int = 250,
    horizon: float | None = None,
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
        omega_f: base angular frequency [rad/s] of eq. 24 (period ``2 pi / omega_f``).
        nominal: nominal arm for the current limit and the column scaling (default ``ArmParams()``; use
            your prior knowledge, not the unknown true arm).
        limits: :class:`ExcitationLimits` (defaults if None).
        optimize_coefficients: minimise the condition number with SLSQP under the limits; otherwise the
            random start (scaled into the limits) is returned.
        criterion, scaling: see :func:`regressor_condition`.
        seed: seed of the random starting coefficients (``np.random.default_rng(seed)``).
        n_starts: random starts of the optimiser (the best is kept).
        maxiter: SLSQP iterations per start.
        n_grid: samples of the time grid for the criterion and the limits.
        horizon: time span [s] of the grid; default: one Fourier period (and at least one circle period).
        amplitude: bound [rad] on each joint's Fourier excursion of the random start (before scaling into
            the limits).
        q0: offset [rad] of the Fourier series for ``kind="fourier"`` (kept fixed).
        omega, circle_center, circle_radius, elbow: the circle (paper: 4 rad/s, (0.24, 0.24) m, 0.15 m).
        initial: optional starting coefficients ``(a, b)`` of shape ``(2, harmonics)`` [rad] instead of the
            random start.

    Returns:
        :class:`ExcitationDesign`.

    Raises:
        ValueError: invalid arguments, or no starting point within the limits could be found.
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {list(KINDS)}, got {kind!r}")
    if criterion not in CRITERIA:
        raise ValueError(f"criterion must be one of {list(CRITERIA)}, got {criterion!r}")
    if scaling not in SCALINGS:
        raise ValueError(f"scaling must be one of {list(SCALINGS)}, got {scaling!r}")
    if not isinstance(harmonics, int) or isinstance(harmonics, bool) or harmonics < 1:
        raise ValueError(f"harmonics must be an integer >= 1, got {harmonics!r}")
    if not (isinstance(omega_f, (int, float)) and math.isfinite(omega_f) and omega_f > 0):
        raise ValueError(f"omega_f must be a positive frequency [rad/s], got {omega_f!r}")
    for name, v, lo in (("n_starts", n_starts, 1), ("maxiter", maxiter, 0), ("n_grid", n_grid, 24)):
        if not isinstance(v, int) or isinstance(v, bool) or v < lo:
            raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
    model = nominal if isinstance(nominal, ArmModel) else ArmModel(nominal)
    limits = limits if limits is not None else ExcitationLimits()
    circle = None
    if kind != "fourier":
        circle = CircleTrajectory(model, center=circle_center, radius=circle_radius, omega=omega, elbow=elbow)
    if horizon is None:
        horizon = 2 * math.pi / omega_f if kind != "circle" else circle.period  # type: ignore[union-attr]
        if circle is not None:
            horizon = max(horizon, circle.period)
    if not (math.isfinite(horizon) and horizon > 0):
        raise ValueError(f"horizon must be a positive time [s], got {horizon!r}")
    t = _grid(horizon, n_grid)
    offset = np.zeros(2) if kind != "fourier" else np.asarray(q0, dtype=np.float64)
    if offset.shape != (2,):
        raise ValueError(f"q0 must be two angles [rad], got {q0!r}")
    scale_vec = _scale_vector(criterion, scaling, model)
    shape = (2, harmonics)

    if kind == "circle":
        traj, _ = _build(kind, circle, np.zeros(shape), np.zeros(shape), omega_f, offset)
        q, qd, qdd = evaluate_trajectory(traj, t)
        cond = _condition_from_regressor(LumpedModel.regressor(q, qd, qdd), criterion, scale_vec)
        return ExcitationDesign(
            traj,
            kind,
            None,
            circle,
            cond,
            cond,
            criterion,
            scaling,
            horizon,
            _usage(q, qd, qdd, limits, model),
            False,
            True,
            "circle only (nothing to optimise)",
            limits,
        )

    # pre-evaluate the circle on the grid once (the optimiser only changes the Fourier part)
    if circle is not None:
        cq, cqd, cqdd = evaluate_trajectory(circle, t)
    else:
        cq = cqd = cqdd = np.zeros((t.size, 2))
    kgrid = np.arange(1, harmonics + 1) * omega_f
    ang = t[:, None] * kgrid[None, :]
    S, C = np.sin(ang), np.cos(ang)  # (T, N)

    def signals(x: NDArray[np.float64]) -> tuple[NDArray, NDArray, NDArray]:
        a = x[: 2 * harmonics].reshape(shape)
        b = x[2 * harmonics :].reshape(shape)
        q = cq + offset + S @ a.T + C @ b.T
        qd = cqd + (C * kgrid) @ a.T - (S * kgrid) @ b.T
        qdd = cqdd - (S * kgrid**2) @ a.T - (C * kgrid**2) @ b.T
        return q, qd, qdd

    cache: dict[bytes, tuple[float, NDArray[np.float64]]] = {}

    def evaluate(x: NDArray[np.float64]) -> tuple[float, NDArray[np.float64]]:
        """(criterion, limit margins) at x, cached (SLSQP asks for both at the same points)."""
        key = np.asarray(x, dtype=np.float64).tobytes()
        hit = cache.get(key)
        if hit is None:
            q, qd, qdd = signals(x)
            u = _usage(q, qd, qdd, limits, model)
            hit = (
                _condition_from_regressor(LumpedModel.regressor(q, qd, qdd), criterion, scale_vec),
                1.0 - np.array(u["q"] + u["qd"] + u["current"]),
            )
            if len(cache) > 4096:
                cache.clear()
            cache[key] = hit
        return hit

    def criterion_value(x: NDArray[np.float64]) -> float:
        return evaluate(x)[0]

    def usage_of(x: NDArray[np.float64]) -> dict[str, list[float]]:
        return _usage(*signals(x), limits, model)

    def margins(x: NDArray[np.float64]) -> NDArray[np.float64]:
        return evaluate(x)[1]

    def feasible_scale(x: NDArray[np.float64]) -> NDArray[np.float64] | None:
        """Largest scaling s in (0, 1] with x * s within the limits (bisection), or None."""
        if np.all(margins(x) >= 0):
            return x
        lo, hi = 0.0, 1.0
        if np.any(margins(x * 1e-6) < 0):
            return None  # even the pure circle/offset violates the limits
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            if np.all(margins(x * mid) >= 0):
                lo = mid
            else:
                hi = mid
        return x * lo * 0.9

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

    best_x: NDArray[np.float64] | None = None
    best_val = math.inf
    first_val = math.nan
    success, message = False, "no feasible start"
    for i, x0 in enumerate(starts):
        x0f = feasible_scale(x0)
        if x0f is None:
            continue
        v0 = criterion_value(x0f)
        if i == 0 or math.isnan(first_val):
            first_val = v0
        x_opt, v_opt, ok, msg = x0f, v0, True, "start point (not optimised)"
        if optimize_coefficients and maxiter > 0:
            seen: _BestPoint = {"x": x0f, "v": v0}

            def objective(x: NDArray[np.float64]) -> float:
                if not np.all(np.isfinite(x)):
                    return 1e6
                v = criterion_value(x)
                # SLSQP may end on an infeasible iterate: keep the best feasible point it visited
                if v < seen["v"] and np.all(margins(x) >= 0):
                    seen["x"], seen["v"] = x.copy(), v
                return math.log10(v) if v > 0 and math.isfinite(v) else 1e6

            # optimise in units of a typical coefficient size (well-scaled first SLSQP steps)
            unit = max(float(np.max(np.abs(x0f))), 1e-3) * 0.3
            with np.errstate(all="ignore"):
                res = optimize.minimize(
                    lambda z: objective(z * unit),
                    x0f / unit,
                    method="SLSQP",
                    constraints=[{"type": "ineq", "fun": lambda z: margins(z * unit)}],
                    options={"maxiter": maxiter, "ftol": 1e-6},
                )
            xr = res.x * unit
            if np.all(np.isfinite(xr)) and np.all(margins(xr) >= 0):
                vc = criterion_value(xr)
                if vc < seen["v"]:
                    seen["x"], seen["v"] = xr, vc
            x_opt, v_opt = seen["x"], seen["v"]
            ok, msg = bool(res.success), str(res.message)
        if v_opt < best_val:
            best_x, best_val, success, message = x_opt, v_opt, ok, msg
    if best_x is None:
        raise ValueError(
            "no excitation within the limits: even the zero-amplitude trajectory violates them "
            f"(usage of the base trajectory: {usage_of(np.zeros(4 * harmonics))}); relax ExcitationLimits "
            "(e.g. a larger current_fraction) or use kind='fourier' (no circle)"
        )
    a = best_x[: 2 * harmonics].reshape(shape)
    b = best_x[2 * harmonics :].reshape(shape)
    traj, four = _build(kind, circle, a, b, omega_f, offset)
    return ExcitationDesign(
        traj,
        kind,
        four,
        circle,
        float(best_val),
        float(first_val),
        criterion,
        scaling,
        float(horizon),
        usage_of(best_x),
        bool(optimize_coefficients and maxiter > 0),
        success,
        message,
        limits,
    )

"""Model identification from the regressor-free adaptive controller (paper Section IV, eq. 24-25, Table I).

The paper's procedure: run the regressor-free adaptive controller (``rfac``) on a rich excitation (a Fourier
series, eq. 24, superposed on the circle), take ``phi_hat`` at the samples where the closed loop satisfies
``X = e'' + Kv e' + Kp e ~ 0`` (then ``phi_hat ~ phi = tau - qdd``), and solve the least-squares problem of
eq. 25 for the 12 lumped coefficients of Section V. Since ``phi = tau - qdd`` and the model is
``M qdd + N + F qd = Y(q, qd, qdd) p``, the regression is ``Y p = phi_hat + qdd``.

This module provides, from the bottom up:

* signal processing: :class:`LowPass` (zero-phase or causal Butterworth), :func:`estimate_acceleration`
  (low-pass + differentiation of sampled velocities), and :class:`DiscreteFilter` /
  :func:`estimator_lag_filter` (the transfer function ``phi -> phi_hat`` of the adaptation law, used to
  "filter the regressor the same way" and remove the estimator lag, see NOTES.md section 1);
* estimators on stacked data ``Y (N, 2, 12)``, ``B (N, 2)``: :func:`per_row_ls` (eq. 25, one problem per
  joint row), :func:`weighted_ls`, :func:`total_ls` (the paper's suggested improvement), :func:`base_ls`
  (the physically minimal parameter set, with Gautier-Khalil per-joint weighting), and :func:`estimate`
  dispatching by name;
* the experiment: :func:`collect_data` (runs a controller in ``RFAC-Arm2-v0`` and records everything a real
  experiment would have), :func:`build_regression` (midpoint alignment, filtering, regime mask) and
  :func:`identify` / :func:`run_identification` (the whole pipeline) returning an
  :class:`IdentificationResult` that prints Table I as Markdown and JSON;
* parameter files: :func:`save_parameters` / :func:`load_parameters` (plain JSON, never pickle), read by
  ``policies.make("ctc", env, model=FILE)``;
* the ``rfac-bench identify`` subcommand: :func:`add_arguments` and :func:`run`.

What the numbers say (measured with ``rfac-bench identify``, see the README): ``phi_hat`` is a *filtered*
``phi``: with ``X = phi_hat - phi`` (eq. 20) the update law (22) gives ``phi_hat = H(s) phi`` with
``H = 1 - s^m / A(s)`` (first-order low-pass ``a / (s + a)`` for m = 1), so on a rich excitation the
estimator lags (measured ``|X|`` RMS 0.7-1 N m for m = 1, a = 80, against torques of 4-6 N m RMS). Because
``phi = tau - qdd`` and ``M < I`` on this arm, ``phi`` is dominated by ``-qdd`` and the lag on ``qdd`` is
what biases the paper's plain regression (``phi_*`` methods: tens of percent on inertia, thousands of
percent on friction). Filtering the regressor with the same ``H`` (``phi_lag_*``) removes most of it; what
is left is a sampled-data effect (the zero-order hold of the torque over a step, about ``dt/2`` times the
reference jerk) that this continuous-time lag model does not describe. Modelling the sampled law
*exactly* is possible but is algebraically the torque method: ``phi_hat - X + qdd = tau``. The
torque-based IDIM (``torque_*``) is therefore both the anchor and the best the phi route can reach.

Units: angles rad, velocities rad/s, accelerations rad/s^2, torques N m, time s, frequencies Hz unless a
name says ``omega`` (rad/s). The lumped coefficients are in kg m^2 (inertial) and N m s/rad (viscous).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import signal

from rfac_gym.io import COEFFICIENT_FILE_KEYS, coefficients_dict, load_coefficients, save_coefficients, to_jsonable
from rfac_gym.io import atomic_write_text as _atomic_write_text
from rfac_gym.model import COEFFICIENT_FORMULAS, COEFFICIENTS, BASE_PARAMETERS, ArmModel, ArmParams

__all__ = [
    "ROW_COLUMNS",
    "INERTIAL",
    "VISCOUS",
    "ESTIMATORS",
    "SOURCES",
    "METHODS",
    "DEFAULT_METHODS",
    "TARGETS",
    "PAPER_NOISY_SENSORS",
    "LowPass",
    "DiscreteFilter",
    "estimator_lag_filter",
    "lag_filter_for",
    "estimate_acceleration",
    "per_row_ls",
    "weighted_ls",
    "total_ls",
    "base_ls",
    "instrumental_ls",
    "estimate",
    "parse_method",
    "relative_error",
    "coefficients_dict",
    "save_parameters",
    "load_parameters",
    "load_arm_file",
    "ExperimentData",
    "Regression",
    "build_regression",
    "collect_data",
    "IdentificationResult",
    "identify",
    "run_identification",
    "add_arguments",
    "run",
]

#: Columns of the lumped regressor used by each joint row (paper Section V): row 1 has m11, m11p, m12,
#: m12p, n11, n12, f11; row 2 has m21, m21p, m22, n21, f22.
ROW_COLUMNS: tuple[slice, slice] = (slice(0, 7), slice(7, 12))
#: Inertial (kg m^2) and viscous-friction (N m s/rad) coefficient names.
VISCOUS: tuple[str, ...] = ("f11", "f22")
INERTIAL: tuple[str, ...] = tuple(n for n in COEFFICIENTS if n not in VISCOUS)
#: Estimator names accepted by :func:`estimate`.
ESTIMATORS: tuple[str, ...] = ("ls", "wls", "tls", "base", "iv")
#: Data sources: ``phi`` = the adaptive controller's ``phi_hat`` (paper), ``phi_lag`` = the same with the
#: regressor filtered by the estimator's transfer function, ``torque`` = measured torque (IDIM, the anchor).
SOURCES: tuple[str, ...] = ("phi", "phi_lag", "torque")


# =====================================================================================================
# Signal processing
# =====================================================================================================
@dataclass(frozen=True)
class LowPass:
    """Butterworth low-pass filter applied along the time axis.

    Args:
        cutoff_hz: cut-off frequency [Hz]; ``None`` disables filtering (identity).
        order: filter order (for the zero-phase form the effective order is doubled by ``filtfilt``).
        causal: ``False`` (default) filters forward and backward (``sosfiltfilt``: zero phase, offline);
            ``True`` filters forward only (``sosfilt``: realisable online, with a group delay). Identification
            stays consistent with a causal filter as long as the *same* filter is applied to every signal of
            the regression (regressor columns and right-hand side), which :func:`build_regression` does.
    """

    cutoff_hz: float | None = 20.0
    order: int = 4
    causal: bool = False

    def __post_init__(self) -> None:
        if self.cutoff_hz is not None:
            if isinstance(self.cutoff_hz, bool) or not isinstance(self.cutoff_hz, (int, float)) \
                    or not math.isfinite(self.cutoff_hz) or self.cutoff_hz <= 0:
                raise ValueError(f"cutoff_hz must be a positive frequency [Hz] or None, got {self.cutoff_hz!r}")
        if not isinstance(self.order, int) or isinstance(self.order, bool) or not 1 <= self.order <= 12:
            raise ValueError(f"order must be an integer in [1, 12], got {self.order!r}")

    def sos(self, dt: float) -> NDArray[np.float64] | None:
        """Second-order sections for sample time ``dt`` [s] (``None`` when filtering is off)."""
        if self.cutoff_hz is None:
            return None
        nyquist = 0.5 / dt
        if self.cutoff_hz >= nyquist:
            raise ValueError(f"cutoff_hz={self.cutoff_hz} must be below the Nyquist frequency {nyquist:g} Hz "
                             f"of dt={dt} s")
        return signal.butter(self.order, self.cutoff_hz, btype="low", fs=1.0 / dt, output="sos")

    def apply(self, x: ArrayLike, dt: float, axis: int = 0) -> NDArray[np.float64]:
        """Filter ``x`` along ``axis`` (time, sample step ``dt`` [s]). Returns a new float64 array."""
        x = np.asarray(x, dtype=np.float64)
        sos = self.sos(dt)
        if sos is None:
            return x.copy()
        if self.causal:
            # start in steady state at the first sample (no start-up step)
            xm = np.moveaxis(x, axis, 0)
            flat = xm.reshape(xm.shape[0], -1)
            zi = signal.sosfilt_zi(sos)[:, :, None] * flat[0][None, None, :]  # (sections, 2, columns)
            y, _ = signal.sosfilt(sos, flat, axis=0, zi=zi)
            return np.moveaxis(y.reshape(xm.shape), 0, axis)
        if x.shape[axis] < 2:
            raise ValueError("need at least 2 samples to filter")
        padlen = min(3 * (2 * sos.shape[0] + 1), x.shape[axis] - 1)
        return signal.sosfiltfilt(sos, x, axis=axis, padlen=padlen)

    def describe(self) -> str:
        if self.cutoff_hz is None:
            return "no filter"
        kind = "causal" if self.causal else "zero-phase (forward-backward)"
        return f"Butterworth order {self.order}, {self.cutoff_hz:g} Hz, {kind}"


@dataclass(frozen=True)
class DiscreteFilter:
    """A discrete-time SISO filter ``y = (b(z^-1) / a(z^-1)) x`` applied along the time axis with zero
    initial state (``scipy.signal.lfilter``). Used for the estimator lag ``phi -> phi_hat``."""

    b: tuple[float, ...]
    a: tuple[float, ...]

    def __post_init__(self) -> None:
        b = tuple(float(v) for v in self.b)
        a = tuple(float(v) for v in self.a)
        if not b or not a or a[0] == 0.0 or not all(map(math.isfinite, b + a)):
            raise ValueError(f"invalid filter coefficients b={self.b!r}, a={self.a!r} (a[0] must be non-zero)")
        roots = np.roots(a) if len(a) > 1 else np.array([])
        if np.any(np.abs(roots) >= 1.0):
            raise ValueError(f"filter with denominator {a} is unstable (poles {roots})")
        object.__setattr__(self, "b", b)
        object.__setattr__(self, "a", a)

    def apply(self, x: ArrayLike, axis: int = 0) -> NDArray[np.float64]:
        return signal.lfilter(self.b, self.a, np.asarray(x, dtype=np.float64), axis=axis)

    def dc_gain(self) -> float:
        return float(sum(self.b) / sum(self.a))


def estimator_lag_filter(a: Sequence[float], dt: float, method: str = "euler", delay: int = 0) -> DiscreteFilter:
    """Transfer function from ``phi`` to ``phi_hat`` of the update law (eq. 22) with ``f(e, e')`` neglected.

    With ``X = phi_hat - phi`` (eq. 20), the update law ``d^m phi_hat/dt^m = -sum_{i<m} a_i d^i X/dt^i`` gives

        ``phi_hat = H(s) phi``,  ``H(s) = (A(s) - s^m) / A(s)``,  ``A(s) = s^m + a_{m-1} s^{m-1} + ... + a_0``

    (for m = 1: ``H = a / (s + a)``, a first-order low-pass: phi_hat lags phi). The identification filters the
    regressor with the same ``H`` so that the lag does not bias the estimate ("filter the regressor the
    same way", NOTES.md section 1).

    Args:
        a: ``(a_0, ..., a_{m-1})`` of eq. 21-22 (``a_m = 1``), e.g. ``(80.0,)`` for the paper's m = 1 law.
        dt: sample time [s].
        method: discretisation matching the controller's integrators: ``"euler"`` (forward Euler, one
            sample of delay per integrator), ``"bilinear"`` (Tustin) or ``"zoh"``.
        delay: extra pure delay in samples (``z^-delay``) between the controller's use of a sample and its
            effect on ``phi_hat``.
    """
    coeffs = [float(v) for v in a]
    if not coeffs or not all(math.isfinite(v) for v in coeffs):
        raise ValueError(f"a must be a non-empty sequence of finite numbers, got {a!r}")
    if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive time step [s], got {dt!r}")
    if not isinstance(delay, int) or delay < 0:
        raise ValueError(f"delay must be a non-negative integer number of samples, got {delay!r}")
    m = len(coeffs)
    den = np.array([1.0] + coeffs[::-1])  # s^m + a_{m-1} s^{m-1} + ... + a_0
    num = den.copy()
    num[0] = 0.0  # A(s) - s^m
    if method == "euler":
        # s -> (z - 1)/dt: substitute in both polynomials (same degree m), expressed in powers of z
        def poly_in_z(p: NDArray[np.float64]) -> NDArray[np.float64]:
            out = np.zeros(1)
            base = np.array([1.0, -1.0]) / dt  # (z - 1)/dt as poly in z (descending)
            for k, c in enumerate(p):  # p descending in s: p[0] s^m + ...
                power = m - k
                term = np.array([1.0])
                for _ in range(power):
                    term = np.polymul(term, base)
                out = np.polyadd(out, c * term)
            return out
        bz, az = poly_in_z(num), poly_in_z(den)
        # descending powers of z with equal length -> same coefficients in powers of z^-1
        n = max(len(bz), len(az))
        bz = np.concatenate([np.zeros(n - len(bz)), bz])
        az = np.concatenate([np.zeros(n - len(az)), az])
    elif method in ("bilinear", "zoh"):
        bz, az, _ = signal.cont2discrete((np.trim_zeros(num, "f"), den), dt, method=method)
        bz = np.atleast_1d(np.squeeze(bz))
        az = np.atleast_1d(np.squeeze(az))
    else:
        raise ValueError(f"method must be 'euler', 'bilinear' or 'zoh', got {method!r}")
    bz = np.trim_zeros(np.asarray(bz, dtype=np.float64), "b") if np.any(bz) else np.zeros(1)
    az = np.asarray(az, dtype=np.float64)
    bz = bz / az[0]
    az = az / az[0]
    if delay:
        bz = np.concatenate([np.zeros(delay), bz])
    return DiscreteFilter(tuple(bz), tuple(az))


def estimate_acceleration(qd: ArrayLike, dt: float, lowpass: LowPass | None = None) -> NDArray[np.float64]:
    """Joint accelerations [rad/s^2] from sampled velocities [rad/s] (shape ``(T, 2)``, step ``dt`` [s]).

    The velocities are low-pass filtered (zero-phase by default, or causal) and differentiated: central
    differences for the zero-phase filter (no delay), backward differences for the causal filter (the
    half-sample delay of the backward difference adds to the filter's group delay).
    """
    qd = np.asarray(qd, dtype=np.float64)
    if qd.ndim < 1 or qd.shape[0] < 3:
        raise ValueError(f"need at least 3 velocity samples along axis 0, got shape {qd.shape}")
    lp = lowpass if lowpass is not None else LowPass()
    v = lp.apply(qd, dt)
    if lp.causal:
        out = np.empty_like(v)
        out[1:] = np.diff(v, axis=0) / dt
        out[0] = out[1]
        return out
    return np.gradient(v, dt, axis=0)


# =====================================================================================================
# Estimators (paper eq. 25 and the standard alternatives)
# =====================================================================================================
def _check_stack(Y: ArrayLike, B: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    Y = np.asarray(Y, dtype=np.float64)
    B = np.asarray(B, dtype=np.float64)
    if Y.ndim != 3 or Y.shape[1:] != (2, 12):
        raise ValueError(f"Y must have shape (N, 2, 12), got {Y.shape}")
    if B.shape != Y.shape[:2]:
        raise ValueError(f"B must have shape (N, 2) = {Y.shape[:2]}, got {B.shape}")
    if not (np.all(np.isfinite(Y)) and np.all(np.isfinite(B))):
        raise ValueError("Y and B must be finite (remove NaN/inf samples first)")
    return Y, B


def _row_problem(Y: NDArray[np.float64], B: NDArray[np.float64], row: int) -> tuple[NDArray, NDArray, list[str]]:
    cols = ROW_COLUMNS[row]
    return Y[:, row, cols], B[:, row], list(COEFFICIENTS[cols])


def _check_rank(A: NDArray[np.float64], names: list[str], row: int, rcond: float = 1e-10) -> float:
    """Condition number of the column-normalised ``A``; raise when a column is not excited.

    ``row`` is 0 or 1 for a joint row, -1 for the stacked base-parameter problem (for the message)."""
    where = f"row {row + 1}" if row >= 0 else "base regressor"
    norms = np.linalg.norm(A, axis=0)
    dead = [n for n, v in zip(names, norms) if v == 0.0]
    if A.shape[0] < A.shape[1]:
        raise ValueError(f"{where}: {A.shape[0]} samples for {A.shape[1]} unknowns; need more data")
    if dead:
        raise ValueError(f"{where}: regressor column(s) {dead} are zero: the excitation does not excite "
                         "them (use a richer trajectory, e.g. circle+fourier)")
    s = np.linalg.svd(A / norms, compute_uv=False)
    cond = float(s[0] / s[-1]) if s[-1] > 0 else math.inf
    if not cond < 1.0 / rcond:
        raise ValueError(f"{where}: regressor is rank deficient (condition number {cond:.3g} of the "
                         f"column-normalised regressor for {names}); the excitation is not rich enough")
    return cond


def _lstsq_scaled(A: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    norms = np.linalg.norm(A, axis=0)
    x, *_ = np.linalg.lstsq(A / norms, b, rcond=None)
    return x / norms


def per_row_ls(Y: ArrayLike, B: ArrayLike) -> NDArray[np.float64]:
    """Ordinary least squares of paper eq. 25, ``p = (Y^T Y)^-1 Y^T B``, solved per joint row.

    Args:
        Y: stacked lumped regressors, shape ``(N, 2, 12)`` (``ArmModel.regressor``).
        B: right-hand sides, shape ``(N, 2)`` [N m]: ``phi_hat + qdd`` for the paper's method, measured
            torque for IDIM.

    Returns:
        The 12 coefficients in the order of ``rfac_gym.COEFFICIENTS``. Row 1 of the model determines
        columns 0-6 and row 2 columns 7-11 (they share no coefficient), so the two rows are independent
        problems. Solved by SVD on column-normalised data.

    Raises:
        ValueError: wrong shapes, non-finite data, or a rank-deficient (insufficiently excited) regressor.
    """
    Y, B = _check_stack(Y, B)
    p = np.empty(12)
    for row in (0, 1):
        A, b, names = _row_problem(Y, B, row)
        _check_rank(A, names, row)
        p[ROW_COLUMNS[row]] = _lstsq_scaled(A, b)
    return p


def weighted_ls(Y: ArrayLike, B: ArrayLike, weights: ArrayLike | None = None) -> NDArray[np.float64]:
    """Weighted least squares per joint row: minimise ``sum_k w_k,i (B_k,i - Y_k,i p)^2``.

    Args:
        weights: per-sample, per-row weights ``(N, 2)`` (or ``(N,)`` shared by both rows), > 0, e.g.
            inverse error variances. ``None``: iteratively reweighted LS with weights
            ``1 / (sigma_i^2 + r_k,i^2)`` from the OLS residuals ``r`` (a robust Cauchy-like reweighting that
            down-weights samples far from the model; sigma_i is the residual RMS of row i).

    Returns and raises as :func:`per_row_ls`.
    """
    Y, B = _check_stack(Y, B)
    if weights is None:
        p0 = per_row_ls(Y, B)
        r = B - np.einsum("nij,j->ni", Y, p0)
        sigma2 = np.mean(r**2, axis=0, keepdims=True)
        w = 1.0 / (sigma2 + r**2 + 1e-300)
    else:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape == (Y.shape[0],):
            w = np.repeat(w[:, None], 2, axis=1)
        if w.shape != B.shape:
            raise ValueError(f"weights must have shape (N,) or (N, 2) = {B.shape}, got {w.shape}")
        if not np.all(np.isfinite(w)) or np.any(w < 0) or np.any(np.sum(w > 0, axis=0) < 7):
            raise ValueError("weights must be finite, >= 0, and positive on enough samples")
    sw = np.sqrt(w)
    p = np.empty(12)
    for row in (0, 1):
        A, b, names = _row_problem(Y, B, row)
        Aw, bw = A * sw[:, row, None], b * sw[:, row]
        _check_rank(Aw, names, row)
        p[ROW_COLUMNS[row]] = _lstsq_scaled(Aw, bw)
    return p


def _tls(A: NDArray[np.float64], b: NDArray[np.float64], col_err: NDArray[np.float64] | None = None,
         b_err: float | None = None) -> NDArray[np.float64]:
    """(Mixed LS-)total least squares of ``A x ~ b`` (Golub and Van Loan; Van Huffel and Vandewalle).

    Every column is divided by its error scale before the SVD (TLS is not scale invariant): ``col_err``
    (one per column, same units as the column; 0 marks an exact, error-free column) and ``b_err``. Without
    scales, all columns and ``b`` are normalised to unit RMS (equal *relative* errors). Exact columns are
    eliminated by a QR factorisation first and solved by least squares (mixed LS-TLS)."""
    n = A.shape[1]
    if col_err is None:
        col_err = np.sqrt(np.mean(A**2, axis=0))
        b_err = math.sqrt(float(np.mean(b**2)))
    col_err = np.asarray(col_err, dtype=np.float64)
    if b_err is None or b_err <= 0:
        b_err = math.sqrt(float(np.mean(b**2))) or 1.0
    exact = col_err <= 0
    noisy = ~exact
    cn = np.sqrt(np.mean(A**2, axis=0))
    cn = np.where(cn > 0, cn, 1.0)
    scale = np.where(exact, cn, col_err)  # exact columns: any scaling (they are solved by LS)
    As = A / scale
    bs = b / b_err
    order = np.concatenate([np.flatnonzero(exact), np.flatnonzero(noisy)])
    n1 = int(exact.sum())
    Z = np.column_stack([As[:, order], bs])
    R = np.linalg.qr(Z, mode="r")
    if R.shape[0] < n + 1:
        raise ValueError("total least squares needs more samples than unknowns")
    R22 = R[n1:, n1:]  # [R22 r2] of the noisy columns and b
    _, _, vt = np.linalg.svd(R22, full_matrices=False)
    v = vt[-1]
    if abs(v[-1]) < 1e-12:
        raise ValueError("total least squares has no solution (the smallest singular vector has no b part)")
    x2 = -v[:-1] / v[-1]
    if n1:
        R11, R12, r1 = R[:n1, :n1], R[:n1, n1:n], R[:n1, n]
        x1 = np.linalg.solve(R11, r1 - R12 @ x2)
    else:
        x1 = np.zeros(0)
    xs = np.empty(n)
    xs[order] = np.concatenate([x1, x2])
    return xs * b_err / scale


def total_ls(Y: ArrayLike, B: ArrayLike, column_error: ArrayLike | None = None,
             b_error: ArrayLike | None = None) -> NDArray[np.float64]:
    """Total least squares per joint row (paper Section IV: "the estimation process can still be improved
    using total least square approximation, which also considers uncertainties in the regressor matrix").

    Args:
        column_error: error standard deviation of each of the 12 regressor columns (same units as the
            column; 0 = exact column, solved by least squares: mixed LS-TLS). None: scaled TLS with every
            column and ``B`` normalised to unit RMS, i.e. errors of equal *relative* size everywhere.
        b_error: error standard deviation of ``B`` per row [N m] (used with ``column_error``).

    Returns and raises as :func:`per_row_ls`.
    """
    Y, B = _check_stack(Y, B)
    ce = None if column_error is None else np.asarray(column_error, dtype=np.float64).reshape(12)
    be = None if b_error is None else np.broadcast_to(np.asarray(b_error, dtype=np.float64), (2,))
    if ce is not None and (not np.all(np.isfinite(ce)) or np.any(ce < 0)):
        raise ValueError(f"column_error must be 12 finite values >= 0, got {column_error!r}")
    p = np.empty(12)
    for row in (0, 1):
        A, b, names = _row_problem(Y, B, row)
        _check_rank(A, names, row)
        cols = ROW_COLUMNS[row]
        p[cols] = _tls(A, b, None if ce is None else ce[cols], None if be is None else float(be[row]))
    return p


def base_ls(Y: ArrayLike, B: ArrayLike, weighting: bool = True,
            return_base: bool = False) -> NDArray[np.float64] | tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Least squares on the physically minimal (base) parameters, then mapped back to the 12 coefficients.

    The regressor of the base parameters is ``Y @ P`` with ``P = ArmModel.base_to_coefficients_matrix()``
    (12 x 5); both joint rows are stacked into one problem of ``2N`` equations (Gautier & Khalil's IDIM).
    With ``weighting=True`` the rows of each joint are weighted by ``1 / sigma_i`` from a first OLS pass
    (Gautier & Khalil's weighted LS), so that a noisier joint does not dominate.

    Returns:
        the 12 coefficients ``P @ beta`` (consistent by construction), and ``beta`` (5,) in the order of
        ``rfac_gym.BASE_PARAMETERS`` when ``return_base=True``.
    """
    Y, B = _check_stack(Y, B)
    P = ArmModel.base_to_coefficients_matrix()
    W = Y @ P  # (N, 2, 5)
    A = W.reshape(-1, 5)
    b = B.reshape(-1)
    names = list(BASE_PARAMETERS)
    _check_rank(A, names, -1)
    beta = _lstsq_scaled(A, b)
    if weighting:
        r = B - np.einsum("nij,j->ni", W, beta)
        sigma = np.sqrt(np.mean(r**2, axis=0))
        sigma = np.where(sigma > 0, sigma, 1.0)
        A = (W / sigma[None, :, None]).reshape(-1, 5)
        b = (B / sigma[None, :]).reshape(-1)
        beta = _lstsq_scaled(A, b)
    p = P @ beta
    return (p, beta) if return_base else p


def instrumental_ls(Y: ArrayLike, B: ArrayLike, Z: ArrayLike) -> NDArray[np.float64]:
    """Instrumental-variable estimate per joint row, ``p = (Z^T Y)^-1 Z^T B``.

    In closed loop the measurement noise enters the regressor (through ``q``, ``qd`` and the differentiated
    ``qdd``) *and* the torque (through the feedback), so the errors are correlated and least squares is
    biased. Instruments ``Z`` correlated with the true regressor but not with the noise remove that bias;
    :func:`build_regression` uses the regressor of the *reference* trajectory ``Y(q_d, qd_d, qdd_d)``,
    filtered the same way (the reference is independent of the sensor noise). This is the simplest member of
    the IDIM-IV family (Janot, Vandanjon and Gautier use simulated outputs as instruments).

    Args:
        Z: instruments, same shape as ``Y`` ``(N, 2, 12)``.
    """
    Y, B = _check_stack(Y, B)
    Z = np.asarray(Z, dtype=np.float64)
    if Z.shape != Y.shape or not np.all(np.isfinite(Z)):
        raise ValueError(f"instruments Z must be finite with the shape of Y {Y.shape}, got {Z.shape}")
    p = np.empty(12)
    for row in (0, 1):
        A, b, names = _row_problem(Y, B, row)
        cols = ROW_COLUMNS[row]
        Zr = Z[:, row, cols]
        _check_rank(A, names, row)
        G = Zr.T @ A
        n = np.sqrt(np.abs(np.diag(G))) + 1e-300
        x, *_ = np.linalg.lstsq(G / n[:, None] / n[None, :], (Zr.T @ b) / n, rcond=None)
        p[cols] = x / n
    return p


def estimate(Y: ArrayLike, B: ArrayLike, estimator: str = "ls", weights: ArrayLike | None = None,
             instruments: ArrayLike | None = None) -> NDArray[np.float64]:
    """Dispatch to an estimator by name: ``"ls"`` (:func:`per_row_ls`), ``"wls"`` (:func:`weighted_ls`),
    ``"tls"`` (:func:`total_ls`), ``"base"`` (:func:`base_ls`) or ``"iv"`` (:func:`instrumental_ls`, needs
    ``instruments``). Returns the 12 coefficients."""
    if estimator == "ls":
        return per_row_ls(Y, B)
    if estimator == "wls":
        return weighted_ls(Y, B, weights)
    if estimator == "tls":
        return total_ls(Y, B)
    if estimator == "base":
        return base_ls(Y, B)  # type: ignore[return-value]
    if estimator == "iv":
        if instruments is None:
            raise ValueError("estimator 'iv' needs instruments (the reference regressor, see build_regression)")
        return instrumental_ls(Y, B, instruments)
    raise ValueError(f"unknown estimator {estimator!r}; valid: {list(ESTIMATORS)}")


def relative_error(estimate_: ArrayLike, true: ArrayLike) -> NDArray[np.float64]:
    """``(estimate - true) / |true|`` per coefficient (signed, dimensionless; NaN where true is 0)."""
    e = np.asarray(estimate_, dtype=np.float64)
    t = np.asarray(true, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(t != 0, (e - t) / np.abs(t), np.nan)


# =====================================================================================================
# Parameter files (plain JSON)
# =====================================================================================================
_FILE_KEYS = COEFFICIENT_FILE_KEYS
_validate_coefficients = coefficients_dict
#: The coefficient file lives in :mod:`rfac_gym.io` (one format for ``identify`` and ``policies.make(model=FILE)``).
save_parameters = save_coefficients
load_parameters = load_coefficients


# =====================================================================================================
# Experiment data
# =====================================================================================================
@dataclass
class ExperimentData:
    """What an identification experiment records, one row per control step ``k`` (step ``dt`` [s]).

    Signals with ``K + 1`` rows are sampled at the observations ``t_k = k dt`` (including the last one);
    signals with ``K`` rows belong to step ``k`` (held constant over ``[t_k, t_k + dt)``).

    Attributes:
        dt: control step [s].
        q, qd: measured joint angles [rad] and velocities [rad/s] from the observations, ``(K+1, 2)``.
        q_d, qd_d, qdd_d: the reference [rad, rad/s, rad/s^2], ``(K+1, 2)``.
        tau: applied joint torque [N m] during step k (``info["tau"]``), ``(K, 2)``.
        phi_hat: the controller's estimate of ``phi = tau - qdd`` [N m] used in step k, ``(K, 2)``.
        saturated: per-joint current saturation during step k, ``(K, 2)`` bool.
        phi_true: the environment's true phi [N m] of step k (diagnostics only; never used to estimate).
        q_true, qd_true: the true state (diagnostics only), ``(K+1, 2)``.
        meta: free-form description (controller, env keywords, seed) stored with results.
    """

    dt: float
    q: NDArray[np.float64]
    qd: NDArray[np.float64]
    q_d: NDArray[np.float64]
    qd_d: NDArray[np.float64]
    qdd_d: NDArray[np.float64]
    tau: NDArray[np.float64]
    phi_hat: NDArray[np.float64]
    saturated: NDArray[np.bool_]
    phi_true: NDArray[np.float64] | None = None
    q_true: NDArray[np.float64] | None = None
    qd_true: NDArray[np.float64] | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        K = np.asarray(self.tau).shape[0]
        for name in ("q", "qd", "q_d", "qd_d", "qdd_d", "q_true", "qd_true"):
            v = getattr(self, name)
            if v is None:
                continue
            v = np.asarray(v, dtype=np.float64)
            if v.shape != (K + 1, 2):
                raise ValueError(f"ExperimentData.{name} must have shape (K+1, 2) = {(K + 1, 2)}, got {v.shape}")
            setattr(self, name, v)
        for name in ("tau", "phi_hat", "phi_true"):
            v = getattr(self, name)
            if v is None:
                continue
            v = np.asarray(v, dtype=np.float64)
            if v.shape != (K, 2):
                raise ValueError(f"ExperimentData.{name} must have shape (K, 2) = {(K, 2)}, got {v.shape}")
            setattr(self, name, v)
        self.saturated = np.asarray(self.saturated, dtype=bool).reshape(K, 2)
        if not (isinstance(self.dt, (int, float)) and math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"dt must be a positive time step [s], got {self.dt!r}")

    @property
    def steps(self) -> int:
        return int(self.tau.shape[0])

    @property
    def t(self) -> NDArray[np.float64]:
        """Start time [s] of each step, ``(K,)``."""
        return np.arange(self.steps) * self.dt

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Save as a compressed ``.npz`` of plain float/bool arrays (no pickle), atomically."""
        path = Path(path)
        arrays = {k: v for k, v in dataclasses.asdict(self).items()
                  if k != "meta" and v is not None and k != "dt"}
        arrays["dt"] = np.array(self.dt)
        arrays["meta_json"] = np.array(json.dumps(self.meta, default=str))
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".npz", dir=str(path.parent))
        os.close(fd)
        try:
            np.savez_compressed(tmp, **arrays)
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
        return path

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> "ExperimentData":
        with np.load(path, allow_pickle=False) as z:
            kw = {k: z[k] for k in z.files if k not in ("dt", "meta_json")}
            dt = float(z["dt"])
            meta = json.loads(str(z["meta_json"])) if "meta_json" in z.files else {}
        return cls(dt=dt, meta=meta, **kw)


def collect_data(env: Any, controller: Any, seed: int | None = 0, steps: int | None = None) -> ExperimentData:
    """Run ``controller`` (SB3-style ``predict``, exposing ``phi_hat`` after each call) in ``env`` for one
    episode and record what a real experiment would have: measured ``q``, ``qd`` (the observation, with the
    env's sensor noise), the reference, the applied torque ``info["tau"]`` and the controller's
    ``phi_hat``. The true phi and state are stored for diagnostics only.

    Args:
        env: an ``RFAC-Arm2-v0`` environment (wrapped or not), e.g. built with ``trajectory=`` an excitation.
        controller: e.g. ``policies.make("rfac", env)``; its ``phi_hat`` is NaN for laws without a model.
        seed: passed to ``env.reset(seed=...)`` (sensor noise); ``steps``: stop early (default: full episode).
    """
    u = env.unwrapped
    layout = u.observation_layout
    obs, info = env.reset(seed=seed)
    if hasattr(controller, "reset"):
        controller.reset()
    n = int(steps) if steps is not None else int(getattr(u, "n_steps", round(u.duration / u.dt)))
    if n < 1:
        raise ValueError(f"steps must be >= 1, got {n}")
    obs_rows = [np.asarray(obs, dtype=np.float64)]
    q_true = [np.asarray(info["q"], dtype=np.float64)]
    qd_true = [np.asarray(info["qd"], dtype=np.float64)]
    tau, phi_hat, sat, phi_true = [], [], [], []
    for _ in range(n):
        action, _ = controller.predict(obs, deterministic=True)
        ph = getattr(controller, "phi_hat", None)
        phi_hat.append(np.full(2, np.nan) if ph is None else np.asarray(ph, dtype=np.float64).reshape(2))
        obs, _, terminated, truncated, info = env.step(action)
        if info.get("diverged", False):
            raise RuntimeError(f"the closed loop diverged at t = {info['t']:.3f} s; identification data would be "
                               "meaningless (check the controller gains for this arm, NOTES.md section 1)")
        obs_rows.append(np.asarray(obs, dtype=np.float64))
        tau.append(np.asarray(info["tau"], dtype=np.float64))
        sat.append(np.asarray(info["saturated"], dtype=bool))
        phi_true.append(np.asarray(info["phi"], dtype=np.float64))
        q_true.append(np.asarray(info["q"], dtype=np.float64))
        qd_true.append(np.asarray(info["qd"], dtype=np.float64))
        if terminated or truncated:
            break
    O = np.array(obs_rows)
    return ExperimentData(
        dt=float(u.dt), q=O[:, layout["q"]], qd=O[:, layout["qd"]], q_d=O[:, layout["q_d"]],
        qd_d=O[:, layout["qd_d"]], qdd_d=O[:, layout["qdd_d"]], tau=np.array(tau), phi_hat=np.array(phi_hat),
        saturated=np.array(sat), phi_true=np.array(phi_true), q_true=np.array(q_true), qd_true=np.array(qd_true),
        meta={"controller": getattr(controller, "name", type(controller).__name__), "seed": seed},
    )


# =====================================================================================================
# Regression assembly
# =====================================================================================================
@dataclass
class Regression:
    """Stacked regression ``Y p = B`` on the selected samples, plus what was selected and why.

    Attributes:
        Y: ``(n, 2, 12)`` regressor on the selected samples; B: ``(n, 2)`` right-hand side [N m].
        Z: ``(n, 2, 12)`` instruments for :func:`instrumental_ls`: the reference trajectory's regressor,
            processed exactly like ``Y``.
        source: ``"phi"``, ``"phi_lag"`` or ``"torque"``.
        mask: ``(K,)`` bool, the selected steps; X: ``(K, 2)`` measured mismatch ``phi_hat - phi`` [N m]
            (``phi_hat - tau + qdd`` from measured signals; the paper's regime is ``|X|`` small).
        selection: counts and thresholds of the sample selection (for the report).
    """

    Y: NDArray[np.float64]
    B: NDArray[np.float64]
    Z: NDArray[np.float64]
    source: str
    mask: NDArray[np.bool_]
    X: NDArray[np.float64]
    selection: dict[str, Any]


def _dilate(mask: NDArray[np.bool_], width: int) -> NDArray[np.bool_]:
    """True where any sample within ``width`` steps is True."""
    if width <= 0 or not mask.any():
        return mask.copy()
    kernel = np.ones(2 * width + 1)
    return np.convolve(mask.astype(float), kernel, mode="same") > 0.5


def _memory(lag: DiscreteFilter | None, dt: float) -> int:
    """Samples for the lag filter's response to decay to about e^-5."""
    if lag is None or len(lag.a) < 2:
        return 0
    rho = float(np.max(np.abs(np.roots(lag.a))))
    return int(math.ceil(5.0 / max(-math.log(rho), 1e-6))) if rho > 0 else 1


def _midpoints(q: NDArray, qd: NDArray, dt: float) -> tuple[NDArray, NDArray, NDArray]:
    return 0.5 * (q[:-1] + q[1:]), 0.5 * (qd[:-1] + qd[1:]), np.diff(qd, axis=0) / dt


def build_regression(data: ExperimentData, source: str = "phi", lowpass: LowPass | None = None,
                     lag: DiscreteFilter | None = None, transient: float = 2.0,
                     x_threshold: float | None = 0.5, exclude_saturated: bool = False) -> Regression:
    """Assemble ``Y p = B`` from an experiment (paper eq. 25 for ``source="phi"``).

    Steps:

    1. Midpoint alignment: step k holds ``tau_k`` and ``phi_hat_k`` over ``[t_k, t_k + dt)``; its average
       acceleration is ``(qd_{k+1} - qd_k) / dt`` and the state is taken at the midpoint
       ``(q_k + q_{k+1}) / 2``, ``(qd_k + qd_{k+1}) / 2`` (second-order accurate in ``dt``).
    2. Low-pass filtering (``lowpass``, zero-phase or causal) of *every* signal of the regression: q, qd,
       qdd (so qdd is the filtered derivative of the sampled velocities), tau and phi_hat. Applying one
       linear filter to both sides keeps ``Y p = B`` consistent even for a causal filter with delay
       (Gautier's parallel filtering).
    3. Right-hand side: ``torque``: ``B = tau`` (IDIM, Gautier & Khalil); ``phi``: ``B = phi_hat + qdd``
       (``phi = tau - qdd``, paper eq. 19 and 25); ``phi_lag``: ``B = phi_hat + H[qdd]`` with
       ``Y = H[Y(q, qd, qdd)]``, where ``H = lag`` is the estimator's transfer function ``phi -> phi_hat``
       (:func:`estimator_lag_filter`): ``phi_hat = H[phi] = H[Y p - qdd]``, so the lag cancels.
    4. Selection (the same rule for every source): steps after ``transient`` [s], away from the filters'
       edge effects; with ``exclude_saturated``, not within a filter length of a step where a current
       saturated (the applied torque is still known, so this is off by default); and, when
       ``x_threshold`` [N m] is given, only steps with ``|X_i| <= x_threshold`` on both joints, with
       ``X = phi_hat - tau + qdd`` the measured mismatch ``phi_hat - phi`` (the paper: "take the values of
       phi_hat whenever [X = 0] is true").

    Raises:
        ValueError: unknown source, ``phi`` sources without ``phi_hat`` data, ``phi_lag`` without a lag
            filter, or too few selected samples.
    """
    if source not in SOURCES:
        raise ValueError(f"unknown source {source!r}; valid: {list(SOURCES)}")
    if source == "phi_lag" and lag is None:
        raise ValueError("source 'phi_lag' needs the estimator's lag filter (lag=estimator_lag_filter(...))")
    if isinstance(transient, bool) or not (isinstance(transient, (int, float)) and math.isfinite(transient)
                                           and transient >= 0):
        raise ValueError(f"transient must be a time >= 0 [s], got {transient!r}")
    if x_threshold is not None and not (isinstance(x_threshold, (int, float)) and math.isfinite(x_threshold)
                                        and x_threshold > 0):
        raise ValueError(f"x_threshold must be a positive torque [N m] or None, got {x_threshold!r}")
    lp = lowpass if lowpass is not None else LowPass()
    dt, K = data.dt, data.steps
    has_phi = bool(np.all(np.isfinite(data.phi_hat)))
    if not has_phi and (source != "torque" or x_threshold is not None):
        raise ValueError("the controller provided no finite phi_hat (a law without a model estimate?); only "
                         "source='torque' with x_threshold=None is possible")
    qm, qdm, qddm = _midpoints(data.q, data.qd, dt)
    rq, rqd, rqdd = _midpoints(data.q_d, data.qd_d, dt)
    stacked = np.concatenate([qm, qdm, qddm, data.tau, np.nan_to_num(data.phi_hat), rq, rqd, rqdd], axis=1)
    Fs = lp.apply(stacked, dt, axis=0)
    qF, qdF, qddF, tauF, phF = Fs[:, 0:2], Fs[:, 2:4], Fs[:, 4:6], Fs[:, 6:8], Fs[:, 8:10]
    Y0 = ArmModel.regressor(qF, qdF, qddF)  # (K, 2, 12)
    Z0 = ArmModel.regressor(Fs[:, 10:12], Fs[:, 12:14], Fs[:, 14:16])
    X = phF - tauF + qddF
    if source == "torque":
        Y, B, Z = Y0, tauF, Z0
    elif source == "phi":
        Y, B, Z = Y0, phF + qddF, Z0
    else:
        assert lag is not None
        Y = lag.apply(Y0.reshape(K, 24), axis=0).reshape(K, 2, 12)
        Z = lag.apply(Z0.reshape(K, 24), axis=0).reshape(K, 2, 12)
        B = phF + lag.apply(qddF, axis=0)

    # --- selection
    t = data.t + 0.5 * dt
    mask = t >= transient
    edge = 0 if lp.cutoff_hz is None else int(math.ceil(3.0 / (lp.cutoff_hz * dt)))
    if edge:
        mask[-edge:] = False
        if not lp.causal:
            mask[:edge] = False
    n_after_transient = int(mask.sum())
    sat_any = data.saturated.any(axis=1)
    if exclude_saturated and sat_any.any():
        mask &= ~_dilate(sat_any, max(edge, 1) + _memory(lag, dt))
    n_unsaturated = int(mask.sum())
    if x_threshold is not None:
        mask &= np.all(np.abs(X) <= x_threshold, axis=1)
    n = int(mask.sum())
    if n < 24:
        raise ValueError(
            f"only {n} samples selected for identification (after the transient: {n_after_transient}, "
            f"unsaturated: {n_unsaturated}, |X| <= {x_threshold} N m: {n}); use a longer experiment, a larger "
            "x_threshold or a gentler excitation")
    after = t >= transient
    Xs = X[after]
    selection = {
        "transient_s": float(transient), "x_threshold_nm": x_threshold, "exclude_saturated": exclude_saturated,
        "filter": lp.describe(), "steps": K, "after_transient": n_after_transient,
        "unsaturated": n_unsaturated, "selected": n,
        "saturated_fraction": data.saturated[after].mean(axis=0).tolist() if after.any() else [0.0, 0.0],
        "x_rms_nm": np.sqrt(np.mean(Xs**2, axis=0)).tolist() if len(Xs) else [math.nan, math.nan],
        "x_max_nm": np.max(np.abs(Xs), axis=0).tolist() if len(Xs) else [math.nan, math.nan],
        "b_rms_nm": np.sqrt(np.mean(B[mask] ** 2, axis=0)).tolist(),
    }
    return Regression(Y[mask], B[mask], Z[mask], source, mask, X, selection)


# =====================================================================================================
# Methods, results and the whole procedure
# =====================================================================================================
#: Every method name ``SOURCE_ESTIMATOR`` understood by :func:`identify`.
METHODS: tuple[str, ...] = tuple(f"{s}_{e}" for s in SOURCES for e in ESTIMATORS)
#: The default set: the paper's method and its improvements from phi_hat, and the torque anchor (IDIM).
DEFAULT_METHODS: tuple[str, ...] = ("phi_ls", "phi_wls", "phi_tls", "phi_base", "phi_lag_ls", "phi_lag_base",
                                    "torque_ls", "torque_base")
#: Accuracy targets of issue 5 (noise-free): relative error of inertial and viscous coefficients.
TARGETS: dict[str, float] = {"inertial": 0.01, "viscous": 0.10, "inertial_noisy": 0.05}


def parse_method(method: str) -> tuple[str, str]:
    """Split ``"phi_lag_ls"`` into ``("phi_lag", "ls")``; ValueError listing the valid names otherwise."""
    if method in METHODS:
        source, _, est = method.rpartition("_")
        return source, est
    raise ValueError(f"unknown identification method {method!r}; valid: {list(METHODS)}")


@dataclass
class IdentificationResult:
    """Table I reproduced: the true coefficients of the simulated arm and every method's estimate.

    Attributes:
        true: ``(12,)`` true coefficients (``ArmModel(arm).coefficients()``), order ``rfac_gym.COEFFICIENTS``.
        estimates: ``{METHOD: (12,)}``.
        arm: the true ``ArmParams`` of the simulation.
        selection: ``{SOURCE: selection info}`` from :func:`build_regression` (threshold, counts, X stats).
        condition: condition numbers of the regressor actually used (column-normalised, per row).
        settings: every setting of the run (excitation, controller, filter, noise, durations).
        excitation: the excitation design summary (or None when the data came from elsewhere).
        data: the :class:`ExperimentData` (not serialised); design: the
            :class:`eval.excitation.ExcitationDesign` (not serialised).
    """

    true: NDArray[np.float64]
    estimates: dict[str, NDArray[np.float64]]
    arm: ArmParams
    selection: dict[str, Any] = field(default_factory=dict)
    condition: dict[str, Any] = field(default_factory=dict)
    settings: dict[str, Any] = field(default_factory=dict)
    excitation: dict[str, Any] | None = None
    data: ExperimentData | None = field(default=None, repr=False)
    design: Any = field(default=None, repr=False)

    @property
    def methods(self) -> list[str]:
        return list(self.estimates)

    def relative_error(self, method: str) -> NDArray[np.float64]:
        return relative_error(self.estimates[method], self.true)

    def max_error(self, method: str, group: str = "inertial") -> float:
        """Largest |relative error| of a method over ``group`` = ``"inertial"``, ``"viscous"`` or ``"all"``."""
        names = {"inertial": INERTIAL, "viscous": VISCOUS, "all": COEFFICIENTS}[group]
        e = self.relative_error(method)
        return float(np.nanmax(np.abs([e[COEFFICIENTS.index(n)] for n in names])))

    def coefficients(self, method: str) -> dict[str, float]:
        return coefficients_dict(self.estimates[method])

    def save_parameters(self, path: str | os.PathLike[str], method: str = "phi_lag_base") -> Path:
        """Write one method's coefficients as a parameter file for ``policies.make("ctc", env, model=FILE)``."""
        if method not in self.estimates:
            raise ValueError(f"method {method!r} was not run; available: {self.methods}")
        base = ArmModel.coefficients_to_base(self.estimates[method])
        return save_parameters(path, self.estimates[method], method=method, arm=self.arm,
                               base_parameters=dict(zip(BASE_PARAMETERS, base.tolist())),
                               source="rfac-bench identify")

    def to_dict(self) -> dict[str, Any]:
        coeffs: dict[str, Any] = {}
        for i, name in enumerate(COEFFICIENTS):
            entry: dict[str, Any] = {"true": float(self.true[i]),
                                     "formula_paper": COEFFICIENT_FORMULAS[name][0],
                                     "formula_arm": COEFFICIENT_FORMULAS[name][1]}
            for m, p in self.estimates.items():
                entry[m] = float(p[i])
            coeffs[name] = entry
        rel = {m: {n: _json_float(v) for n, v in zip(COEFFICIENTS, self.relative_error(m))} for m in self.estimates}
        worst = {m: {g: self.max_error(m, g) for g in ("inertial", "viscous")} for m in self.estimates}
        base_true = ArmModel(self.arm).base_parameters()
        base = {"true": dict(zip(BASE_PARAMETERS, base_true.tolist()))}
        for m, p in self.estimates.items():
            base[m] = dict(zip(BASE_PARAMETERS, ArmModel.coefficients_to_base(p).tolist()))
        return {"coefficients": coeffs, "relative_error": rel, "max_relative_error": worst,
                "targets": TARGETS, "base_parameters": base, "selection": self.selection,
                "condition": self.condition, "excitation": self.excitation, "settings": self.settings,
                "arm": self.arm.to_dict()}

    def to_json(self, path: str | os.PathLike[str] | None = None) -> str:
        text = json.dumps(_jsonable(self.to_dict()), indent=2) + "\n"
        if path is not None:
            _atomic_write_text(path, text)
        return text

    def markdown(self) -> str:
        """Table I as Markdown: coefficient, the paper's formula, the true value, each estimate with its
        relative error, then the worst inertial and viscous error of each method."""
        head = ["Var.", "Paper's equivalent", "This arm", "True"] + self.methods
        lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * len(head)) + "|"]
        for i, name in enumerate(COEFFICIENTS):
            row = [f"`{name}`", COEFFICIENT_FORMULAS[name][0], COEFFICIENT_FORMULAS[name][1], f"{self.true[i]:.5g}"]
            for m in self.methods:
                e = self.relative_error(m)[i]
                row.append(f"{self.estimates[m][i]:.5g} ({100 * e:+.2f} %)")
            lines.append("| " + " | ".join(row) + " |")
        lines.append("| **max \\|err\\| inertial** | | | " + "".join(
            f"| {100 * self.max_error(m, 'inertial'):.2f} % " for m in self.methods) + "|")
        lines.append("| **max \\|err\\| viscous** | | | " + "".join(
            f"| {100 * self.max_error(m, 'viscous'):.1f} % " for m in self.methods) + "|")
        return "\n".join(lines) + "\n"

    def summary(self) -> str:
        """Plain-text table for the terminal: estimate and relative error per coefficient and method."""
        cells = {m: [f"{self.estimates[m][i]:.4g} ({100 * self.relative_error(m)[i]:+.2f}%)"
                     for i in range(12)] for m in self.methods}
        w = {m: max(len(m), *(len(c) for c in cells[m])) for m in self.methods}
        out = [f"{'coef':16s} {'true':>9s}  " + "  ".join(f"{m:>{w[m]}s}" for m in self.methods)]
        for i, name in enumerate(COEFFICIENTS):
            out.append(f"{name:16s} {self.true[i]:9.4g}  " + "  ".join(f"{cells[m][i]:>{w[m]}s}" for m in self.methods))
        for g, fmt in (("inertial", ".2f"), ("viscous", ".1f")):
            out.append(f"{'max |err| ' + g:16s} {'':9s}  " + "  ".join(
                f"{format(100 * self.max_error(m, g), fmt) + ' %':>{w[m]}s}" for m in self.methods))
        return "\n".join(out)


def _json_float(v: float) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


_jsonable = to_jsonable


def _row_conditions(Y: NDArray[np.float64]) -> list[float]:
    out = []
    for row, cols in enumerate(ROW_COLUMNS):
        A = Y[:, row, cols]
        n = np.linalg.norm(A, axis=0)
        s = np.linalg.svd(A / np.where(n > 0, n, 1.0), compute_uv=False)
        out.append(float(s[0] / s[-1]) if s[-1] > 0 else math.inf)
    return out


def identify(data: ExperimentData, arm: ArmParams | Mapping[str, float] | None,
             methods: Sequence[str] = DEFAULT_METHODS, lowpass: LowPass | None = None,
             lag: DiscreteFilter | None = None, transient: float = 2.0, x_threshold: float | None = 0.5,
             exclude_saturated: bool = False) -> IdentificationResult:
    """Estimate the 12 lumped coefficients from one experiment with several methods.

    All ``phi*`` methods use the same samples: those in the paper's regime ``|X| <= x_threshold`` [N m]
    after the ``transient`` [s] (see :func:`build_regression`); the ``torque*`` methods (IDIM needs no regime)
    use every step after the transient of the same experiment. A method is ``SOURCE_ESTIMATOR`` with SOURCE in ``phi``
    (the paper: ``Y p = phi_hat + qdd``, eq. 25), ``phi_lag`` (the same with the regressor filtered by the
    estimator's lag ``lag``) or ``torque`` (IDIM from the applied torque), and ESTIMATOR in ``ls``, ``wls``,
    ``tls``, ``base``, ``iv`` (see :func:`estimate`).

    Args:
        data: the experiment (:func:`collect_data`).
        arm: the true arm of the simulation (for the "true" column only; None = default arm).
        lag: the estimator's transfer function (needed for ``phi_lag_*``, :func:`lag_filter_for`).

    Returns:
        :class:`IdentificationResult`.
    """
    arm = arm if isinstance(arm, ArmParams) else ArmParams.from_dict(arm or {})
    methods = list(dict.fromkeys(methods))
    if not methods:
        raise ValueError(f"methods must name at least one of {list(METHODS)}")
    parsed = [parse_method(m) for m in methods]
    sources = sorted({s for s, _ in parsed}, key=SOURCES.index)
    lp = lowpass if lowpass is not None else LowPass()
    # the regime |X| <= x_threshold is the paper's requirement on phi_hat; the torque method needs no regime
    # and uses every step after the transient of the same experiment
    regs = {s: build_regression(data, s, lp, lag, transient, None if s == "torque" else x_threshold,
                                exclude_saturated) for s in sources}
    phi_sources = [s for s in sources if s != "torque"]
    phi_mask = np.logical_and.reduce([regs[s].mask for s in phi_sources]) if phi_sources else None
    if phi_mask is not None and int(phi_mask.sum()) < 24:
        raise ValueError(f"only {int(phi_mask.sum())} samples are common to the selections of {phi_sources}")
    estimates: dict[str, NDArray[np.float64]] = {}
    condition: dict[str, Any] = {}
    selection: dict[str, Any] = {}
    for s, r in regs.items():
        mask = r.mask if s == "torque" else phi_mask
        assert mask is not None
        keep = mask[r.mask]
        Y, B, Z = r.Y[keep], r.B[keep], r.Z[keep]
        condition[s] = {"row_condition_column_normalised": _row_conditions(Y), "samples": int(len(B))}
        selection[s] = {**r.selection, "selected": int(keep.sum()),
                        "b_rms_nm": np.sqrt(np.mean(B**2, axis=0)).tolist()}
        for (src, est), m in zip(parsed, methods):
            if src == s:
                estimates[m] = estimate(Y, B, est, instruments=Z)
    settings = {"methods": methods, "filter": lp.describe(), "cutoff_hz": lp.cutoff_hz, "causal": lp.causal,
                "transient_s": transient, "x_threshold_nm": x_threshold, "exclude_saturated": exclude_saturated,
                "lag_filter": None if lag is None else {"b": list(lag.b), "a": list(lag.a)}}
    return IdentificationResult(ArmModel(arm).coefficients(), {m: estimates[m] for m in methods}, arm,
                                selection, condition, settings, data=data)


def lag_filter_for(controller: Any, dt: float) -> DiscreteFilter | None:
    """The estimator's transfer function ``phi -> phi_hat`` of a regressor-free adaptive controller.

    Reads the update-law coefficients ``a_0..a_{m-1}`` of eq. 21-22 from the controller (attribute
    ``acoef`` of ``policies.rfac.RFAC``) and discretises
    ``H(s) = 1 - s^m / A(s)`` (:func:`estimator_lag_filter`) with forward Euler, the discretisation of a
    sampled integrator chain. Returns None for a controller without such a law.
    """
    coeffs = getattr(controller, "acoef", None)
    if coeffs is None:
        return None
    c = np.asarray(coeffs, dtype=np.float64).reshape(-1)
    return estimator_lag_filter(c.tolist(), dt, "euler")


def _parse_arm(arm: ArmParams | Mapping[str, Any] | str | os.PathLike[str] | None) -> ArmParams:
    """An ``ArmParams`` from an instance, a dict of fields or a TOML/JSON file of fields."""
    if arm is None:
        return ArmParams()
    if isinstance(arm, ArmParams):
        return arm
    if isinstance(arm, Mapping):
        return ArmParams.from_dict(arm)
    return load_arm_file(arm)


def load_arm_file(path: str | os.PathLike[str]) -> ArmParams:
    """Read ``ArmParams`` fields from a TOML file (``tomllib``) or a JSON file.

    The fields may be at the top level (``m2 = 0.6``) or in an ``[arm]`` table (or ``[env.arm]`` as in a
    scenario file); unset fields keep their defaults. Unknown fields raise ``ValueError`` naming them.
    """
    import tomllib

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"arm file {str(path)!r} does not exist")
    text = path.read_bytes()
    try:
        if path.suffix.lower() == ".json":
            data = json.loads(text.decode("utf-8"))
        else:
            data = tomllib.loads(text.decode("utf-8"))
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"arm file {str(path)!r} cannot be parsed: {exc}") from exc
    if not isinstance(data, dict):
        raise ValueError(f"arm file {str(path)!r} must hold a table of ArmParams fields")
    if isinstance(data.get("env"), dict) and isinstance(data["env"].get("arm"), dict):
        data = data["env"]["arm"]
    elif isinstance(data.get("arm"), dict):
        data = data["arm"]
    try:
        return ArmParams.from_dict(data)
    except ValueError as exc:
        raise ValueError(f"arm file {str(path)!r}: {exc}") from exc


def run_identification(
    arm: ArmParams | Mapping[str, Any] | str | os.PathLike[str] | None = None,
    excitation: str = "circle+fourier",
    optimize_excitation: bool = True,
    harmonics: int = 5,
    omega_f: float = 2 * math.pi * 0.2,
    duration: float = 12.0,
    transient: float = 2.0,
    controller: str = "rfac",
    controller_kwargs: Mapping[str, Any] | None = None,
    methods: Sequence[str] = DEFAULT_METHODS,
    lowpass: LowPass | None = None,
    x_threshold: float | None = 0.5,
    exclude_saturated: bool = False,
    env_kwargs: Mapping[str, Any] | None = None,
    nominal: ArmParams | Mapping[str, Any] | None = None,
    limits: Any = None,
    seed: int = 0,
    design: Any = None,
) -> IdentificationResult:
    """The paper's identification procedure end to end (Section IV).

    1. Excitation (eq. 24): :func:`eval.excitation.design_excitation` of ``kind=excitation`` (default: the
       Fourier series on the circle, as the paper does), optimised for the condition number of the stacked
       regressor under angle, speed and current limits (the current and the column scaling from the *nominal*
       arm ``nominal``; default: the simulated arm itself, i.e. a designer who knows the geometry, the drives
       and roughly the inertias) unless ``optimize_excitation=False``.
    2. Experiment: ``RFAC-Arm2-v0`` with ``trajectory=`` the excitation, starting on the reference
       (``initial_q="reference"``), ``duration`` [s], sensor noise etc. from ``env_kwargs``; the
       ``controller`` (default ``"rfac"``, built by ``policies.make``) closes the loop.
    3. Estimation: :func:`identify` with every method in ``methods`` on the same samples (after
       ``transient`` [s], unsaturated, ``|X| <= x_threshold`` [N m]).

    Args:
        arm: the true (simulated) arm: ``ArmParams``, a dict of fields, or a TOML/JSON file of fields.
        design: an existing :class:`eval.excitation.ExcitationDesign` to use instead of designing one.

    Returns:
        :class:`IdentificationResult` with ``.data`` (the :class:`ExperimentData`) and ``.design`` attached.
    """
    from rfac_gym.env import RFACArm2Env

    from .excitation import design_excitation

    true_arm = _parse_arm(arm)
    nominal_arm = _parse_arm(nominal) if nominal is not None else true_arm
    if design is None:
        design = design_excitation(kind=excitation, harmonics=harmonics, omega_f=omega_f, nominal=nominal_arm,
                                   limits=limits, optimize_coefficients=optimize_excitation, seed=seed,
                                   horizon=None)
    kw = dict(env_kwargs or {})
    for k in ("arm", "trajectory", "duration"):
        if k in kw:
            raise ValueError(f"env_kwargs must not set {k!r} (run_identification sets it)")
    kw.setdefault("initial_q", "reference")
    env = RFACArm2Env(arm=true_arm, trajectory=design.trajectory, duration=duration, **kw)
    import policies

    ctrl_kwargs = dict(controller_kwargs or {})
    ctrl = policies.make(controller, env, **ctrl_kwargs)
    data = collect_data(env, ctrl, seed=seed)
    data.meta.update({"controller": controller, "controller_kwargs": ctrl_kwargs, "duration_s": duration})
    lag = lag_filter_for(ctrl, env.dt)
    if lag is None and any(parse_method(m)[0] == "phi_lag" for m in methods):
        raise ValueError(f"controller {controller!r} has no regressor-free update law to take the lag from; "
                         "drop the phi_lag_* methods")
    result = identify(data, true_arm, methods, lowpass, lag, transient, x_threshold, exclude_saturated)
    result.excitation = design.to_dict()
    result.settings.update({
        "controller": controller, "controller_kwargs": ctrl_kwargs, "duration_s": duration, "seed": seed,
        "env": _jsonable({k: v for k, v in kw.items() if not callable(v)}), "dt_s": env.dt,
        "nominal_arm_for_excitation": nominal_arm.to_dict(),
    })
    result.design = design
    env.close()
    return result


# =====================================================================================================
# rfac-bench identify
# =====================================================================================================
#: Sensor noise of the shipped ``paper-noisy`` scenario (``eval/scenarios/paper-noisy.toml``).
PAPER_NOISY_SENSORS: dict[str, float] = {"encoder_resolution": 2 * math.pi / 65536, "qd_noise_std": 0.02}

_SENSOR_KEYS = ("q_noise_std", "qd_noise_std", "encoder_resolution")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``rfac-bench identify`` (the paper's procedure on the default arm with no options)."""
    parser.description = (
        "Identify the arm's 12 lumped coefficients (paper Sec. IV, eq. 24-25, Table I) from the regressor-free "
        "adaptive controller's phi_hat, next to the standard torque-based IDIM; prints Table I and writes "
        "Markdown, JSON and parameter files that `policies.make('ctc', env, model=FILE)` loads.")
    g = parser.add_argument_group("scenario")
    g.add_argument("--scenario", default=None, metavar="NAME|FILE",
                   help="take the true arm and the sensor settings (noise, dt) from a scenario (e.g. paper, "
                        "paper-noisy); the trajectory is replaced by the excitation")
    g.add_argument("--arm", default=None, metavar="FILE",
                   help="TOML (or JSON) file of ArmParams fields for the simulated arm (top level, [arm] or "
                        "[env.arm]); overrides the scenario's arm")
    g.add_argument("--noisy", action="store_true",
                   help="add the paper-noisy sensors (encoder 2 pi/2^16 rad, velocity noise 0.02 rad/s)")
    g.add_argument("--q-noise-std", type=float, default=None, metavar="RAD", help="joint-angle noise std [rad]")
    g.add_argument("--qd-noise-std", type=float, default=None, metavar="RAD_S",
                   help="joint-velocity noise std [rad/s]")
    g.add_argument("--encoder-resolution", type=float, default=None, metavar="RAD",
                   help="angle quantisation step [rad]")
    g.add_argument("--seed", type=int, default=0, help="seed of the sensor noise and the excitation start")
    e = parser.add_argument_group("excitation (eq. 24)")
    e.add_argument("--excitation", choices=["circle+fourier", "fourier", "circle"], default="circle+fourier",
                   help="Fourier series on the paper's circle (default, as the paper), alone, or the circle only")
    e.add_argument("--no-optimize", action="store_true",
                   help="do not optimise the Fourier coefficients for the regressor's condition number")
    e.add_argument("--harmonics", type=int, default=5, help="harmonics N of eq. 24 (default 5)")
    e.add_argument("--omega-f", type=float, default=2 * math.pi * 0.2, metavar="RAD_S",
                   help="base frequency of eq. 24 [rad/s] (default 2 pi 0.2)")
    e.add_argument("--current-fraction", type=float, default=0.7, metavar="F",
                   help="feed-forward current limit of the design as a fraction of i_max (default 0.7)")
    e.add_argument("--duration", type=float, default=12.0, metavar="S", help="experiment length [s] (default 12)")
    e.add_argument("--transient", type=float, default=2.0, metavar="S",
                   help="discarded start of the experiment [s] (default 2)")
    c = parser.add_argument_group("controller")
    c.add_argument("--order", type=int, default=1, help="order m of the rfac update law (default 1, the paper)")
    c.add_argument("--pole", type=float, default=None, metavar="RAD_S",
                   help="rfac pole a [rad/s] (default: 80 for m = 1, the paper; 50 for m > 1)")
    s = parser.add_argument_group("estimation")
    s.add_argument("--methods", nargs="+", default=None, metavar="METHOD",
                   help=f"methods SOURCE_ESTIMATOR (comma or space separated; default: {' '.join(DEFAULT_METHODS)}; "
                        f"all: {' '.join(METHODS)})")
    s.add_argument("--x-threshold", type=float, default=0.5, metavar="NM",
                   help="keep samples with |X| <= this [N m] (the paper's regime; default 0.5; 0 = keep all)")
    s.add_argument("--cutoff", type=float, default=10.0, metavar="HZ",
                   help="low-pass cut-off of the parallel filter [Hz] (default 10; 0 = no filter)")
    s.add_argument("--causal", action="store_true", help="causal (online) filter instead of zero-phase")
    s.add_argument("--exclude-saturated", action="store_true", help="drop samples near current saturation")
    o = parser.add_argument_group("output")
    o.add_argument("--out", default=None, metavar="DIR",
                   help="output folder (default: rfac-bench-runs/identify-<date>-<time>)")
    o.add_argument("--json", default=None, metavar="FILE", help="also write the result JSON to FILE ('-' = stdout)")
    o.add_argument("--save-method", default=None, metavar="METHOD",
                   help="method whose coefficients go to identified.json (default: phi_lag_base if run, else "
                        "the first method)")


def _methods_from(values: Sequence[str] | None) -> list[str]:
    if not values:
        return list(DEFAULT_METHODS)
    out: list[str] = []
    for v in values:
        out.extend(p.strip() for p in v.split(",") if p.strip())
    for m in out:
        parse_method(m)
    return out


def run(args: argparse.Namespace) -> int:
    """Run ``rfac-bench identify``: returns the exit code (0 on success; bad usage raises ValueError)."""
    import datetime

    from .excitation import ExcitationLimits

    methods = _methods_from(args.methods)
    env_kwargs: dict[str, Any] = {}
    arm: ArmParams | None = None
    nominal: ArmParams | None = None
    scenario_name = "default"
    if args.scenario is not None:
        from .scenarios import load_scenario

        sc = load_scenario(args.scenario)
        scenario_name = sc.name
        arm = sc.true_arm()
        for k in (*_SENSOR_KEYS, "dt", "substeps", "disturbance"):
            if k in sc.env:
                env_kwargs[k] = sc.env[k]
    if args.arm is not None:
        arm = load_arm_file(args.arm)
        scenario_name = Path(args.arm).stem
    if args.noisy:
        env_kwargs.update(PAPER_NOISY_SENSORS)
    for k in _SENSOR_KEYS:
        v = getattr(args, k)
        if v is not None:
            env_kwargs[k] = v
    for name in ("duration", "transient", "omega_f", "current_fraction"):
        v = getattr(args, name)
        if not math.isfinite(v) or v < 0 or (v == 0 and name != "transient"):
            raise ValueError(f"--{name.replace('_', '-')} must be a positive number, got {v!r}")
    if args.transient >= args.duration:
        raise ValueError(f"--transient ({args.transient} s) must be shorter than --duration ({args.duration} s)")
    if args.current_fraction > 1:
        raise ValueError(f"--current-fraction must be in (0, 1], got {args.current_fraction}")
    ctrl_kwargs: dict[str, Any] = {"order": args.order}
    if args.pole is not None:
        ctrl_kwargs["a"] = args.pole
    lowpass = LowPass(None if args.cutoff == 0 else args.cutoff, causal=args.causal)
    x_thr = None if args.x_threshold == 0 else args.x_threshold
    arm_used = arm if arm is not None else ArmParams()
    # the excitation is designed on the simulated arm itself (limits and scaling need only rough values)
    result = run_identification(
        arm=arm_used, excitation=args.excitation, optimize_excitation=not args.no_optimize,
        harmonics=args.harmonics, omega_f=args.omega_f, duration=args.duration, transient=args.transient,
        controller="rfac", controller_kwargs=ctrl_kwargs, methods=methods, lowpass=lowpass, x_threshold=x_thr,
        exclude_saturated=args.exclude_saturated, env_kwargs=env_kwargs, nominal=nominal,
        limits=ExcitationLimits(current_fraction=args.current_fraction), seed=args.seed)
    result.settings["scenario"] = scenario_name
    result.settings["cli_args"] = {k: v for k, v in vars(args).items() if not k.startswith("_") and k != "command"}

    if args.out is not None:
        out = Path(args.out)
    else:
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        out = Path("rfac-bench-runs") / f"identify-{scenario_name}-{stamp}"
    out.mkdir(parents=True, exist_ok=True)
    save_method = args.save_method or ("phi_lag_base" if "phi_lag_base" in methods else methods[0])
    if save_method not in result.estimates:
        raise ValueError(f"--save-method {save_method!r} was not run; methods: {methods}")
    md = _report_markdown(result)
    _atomic_write_text(out / "table1.md", md)
    result.to_json(out / "identification.json")
    for m in methods:
        result.save_parameters(out / "params" / f"{m}.json", m)
    result.save_parameters(out / "identified.json", save_method)
    print(_report_text(result))
    print(f"\nwrote {out / 'table1.md'}, {out / 'identification.json'}, {out / 'identified.json'} ({save_method}) "
          f"and one parameter file per method in {out / 'params'}")
    print(f"use it: policies.make('ctc', env, model='{out / 'identified.json'}')")
    if args.json is not None:
        if args.json == "-":
            sys.stdout.write(result.to_json())
        else:
            result.to_json(args.json)
    return 0


def _report_header(result: IdentificationResult) -> list[str]:
    s = result.settings
    ex = result.excitation or {}
    lines = [
        f"arm: {s.get('scenario', 'default')}; controller: {s.get('controller')} {s.get('controller_kwargs')}; "
        f"dt {s.get('dt_s')} s; env settings: {s.get('env', {})}",
        f"excitation: {ex.get('kind')} (optimised: {ex.get('optimized')}), condition number "
        f"{ex.get('condition_number', float('nan')):.4g} ({ex.get('criterion')}, scaling {ex.get('scaling')}), "
        f"duration {s.get('duration_s')} s; filter: {s.get('filter')}; transient {s.get('transient_s')} s discarded",
    ]
    for src, sel in result.selection.items():
        regime = (f"|X| <= {sel.get('x_threshold_nm')} N m" if sel.get("x_threshold_nm") is not None
                  else "no regime selection")
        lines.append(f"{src} samples: {sel.get('selected')} of {sel.get('steps')} ({regime}); measured |X| RMS "
                     f"{_fmt_pair(sel.get('x_rms_nm'))} N m; right-hand side RMS {_fmt_pair(sel.get('b_rms_nm'))} N m")
    return lines


def _fmt_pair(v: Any) -> str:
    try:
        return "(" + ", ".join(f"{float(x):.3g}" for x in v) + ")"
    except TypeError:
        return str(v)


def _report_text(result: IdentificationResult) -> str:
    return "\n".join(_report_header(result)) + "\n\n" + result.summary()


def _report_markdown(result: IdentificationResult) -> str:
    return ("# Table I reproduced\n\n" + "\n".join(f"- {l}" for l in _report_header(result)) + "\n\n"
            + result.markdown())

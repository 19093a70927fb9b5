"""Estimators of the 12 lumped coefficients on stacked data (paper eq. 25 and the standard alternatives).

Every estimator takes the stacked regressor ``Y`` of shape ``(N, 2, 12)`` (``LumpedModel.regressor``, columns in
the order of ``rfac_gym.COEFFICIENTS``) and the right-hand sides ``B`` of shape ``(N, 2)`` [N m], and returns
the 12 coefficients (kg m^2 for the inertial ones, N m s/rad for the viscous ones):

* :func:`per_row_ls`: ordinary least squares of eq. 25, one problem per joint row (the rows share no
  coefficient);
* :func:`weighted_ls`: weighted (or iteratively reweighted) least squares per row;
* :func:`total_ls`: (mixed LS-)total least squares, the paper's suggested improvement;
* :func:`base_ls`: least squares on the 5 physically minimal base parameters, both rows stacked, with
  Gautier-Khalil per-joint weighting;
* :func:`instrumental_ls`: instrumental variables (the reference trajectory's regressor as instruments);
* :func:`consistent_ls`: the base form under the physical-consistency constraints (mass matrix positive
  semi-definite for every elbow angle, friction >= 0), in the spirit of Wensing, Kim and Slotine 2017;
* :func:`physical_consistency`: whether a set of coefficients is physically consistent (positive-definite
  mass matrix over a joint range, non-negative friction);
* :func:`estimate`: dispatch by name (:data:`ESTIMATORS`); :func:`relative_error`: signed relative errors.

Rank-deficient (insufficiently excited) problems raise ``ValueError`` naming the unexcited columns.
"""

from __future__ import annotations

import math
from typing import cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rfac_gym.lumped import BASE_PARAMETERS, COEFFICIENTS, ROW_COLUMNS
from rfac_gym.model import ArmModel

__all__ = [
    "ROW_COLUMNS",
    "INERTIAL",
    "VISCOUS",
    "ESTIMATORS",
    "per_row_ls",
    "weighted_ls",
    "total_ls",
    "base_ls",
    "instrumental_ls",
    "consistent_ls",
    "physical_consistency",
    "estimate",
    "relative_error",
]

#: Columns of the lumped regressor used by each joint row (paper Section V): row 1 has m11, m11p, m12,
#: m12p, n11, n12, f11; row 2 has m21, m21p, m22, n21, f22.
#: Inertial (kg m^2) and viscous-friction (N m s/rad) coefficient names.
VISCOUS: tuple[str, ...] = ("f11", "f22")
INERTIAL: tuple[str, ...] = tuple(n for n in COEFFICIENTS if n not in VISCOUS)
#: Estimator names accepted by :func:`estimate`.
ESTIMATORS: tuple[str, ...] = ("ls", "wls", "tls", "base", "iv", "phys")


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
        raise ValueError(
            f"{where}: regressor column(s) {dead} are zero: the excitation does not excite "
            "them (use a richer trajectory, e.g. circle+fourier)"
        )
    s = np.linalg.svd(A / norms, compute_uv=False)
    cond = float(s[0] / s[-1]) if s[-1] > 0 else math.inf
    if not cond < 1.0 / rcond:
        raise ValueError(
            f"{where}: regressor is rank deficient (condition number {cond:.3g} of the "
            f"column-normalised regressor for {names}); the excitation is not rich enough"
        )
    return cond


def _lstsq_scaled(A: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    norms = np.linalg.norm(A, axis=0)
    x, *_ = np.linalg.lstsq(A / norms, b, rcond=None)
    return x / norms


def per_row_ls(Y: ArrayLike, B: ArrayLike) -> NDArray[np.float64]:
    """Ordinary least squares of paper eq. 25, ``p = (Y^T Y)^-1 Y^T B``, solved per joint row.

    Args:
        Y: stacked lumped regressors, shape ``(N, 2, 12)`` (``LumpedModel.regressor``).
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


def _tls(
    A: NDArray[np.float64],
    b: NDArray[np.float64],
    col_err: NDArray[np.float64] | None = None,
    b_err: float | None = None,
) -> NDArray[np.float64]:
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
    # mode="r" returns only R; the numpy stubs type every mode as the (Q, R) QRResult
    R = cast(NDArray[np.float64], np.linalg.qr(Z, mode="r"))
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


def total_ls(
    Y: ArrayLike, B: ArrayLike, column_error: ArrayLike | None = None, b_error: ArrayLike | None = None
) -> NDArray[np.float64]:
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


def _base_problem(
    Y: NDArray[np.float64], B: NDArray[np.float64], weighting: bool
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """The stacked (and, with ``weighting``, per-joint weighted) base-parameter problem ``A beta ~ b`` of
    :func:`base_ls` and its least-squares solution ``beta`` (5,)."""
    W = Y @ ArmModel.base_to_coefficients_matrix()  # (N, 2, 5)
    A = W.reshape(-1, 5)
    b = B.reshape(-1)
    _check_rank(A, list(BASE_PARAMETERS), -1)
    beta = _lstsq_scaled(A, b)
    if weighting:
        r = B - np.einsum("nij,j->ni", W, beta)
        sigma = np.sqrt(np.mean(r**2, axis=0))
        sigma = np.where(sigma > 0, sigma, 1.0)
        A = (W / sigma[None, :, None]).reshape(-1, 5)
        b = (B / sigma[None, :]).reshape(-1)
        beta = _lstsq_scaled(A, b)
    return A, b, beta


def base_ls(
    Y: ArrayLike, B: ArrayLike, weighting: bool = True, return_base: bool = False
) -> NDArray[np.float64] | tuple[NDArray[np.float64], NDArray[np.float64]]:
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
    _, _, beta = _base_problem(Y, B, weighting)
    p = ArmModel.base_to_coefficients_matrix() @ beta
    return (p, beta) if return_base else p


#: The constrained fit keeps ``J`` this far inside the cone: its Cholesky diagonal is at least ``_MARGIN`` times the
#: square root of the inertia scale, so the mass matrix is strictly positive definite (relative margin 1e-8).
_MARGIN = 1e-4


def _base_is_consistent(beta: NDArray[np.float64]) -> bool:
    """``J = [[b_m11 - b_I2, b_h], [b_h, b_I2]]`` positive definite and ``b_f1, b_f2 >= 0``."""
    m11, i2, h, f1, f2 = (float(v) for v in beta)
    return i2 > 0 and m11 - i2 > 0 and (m11 - i2) * i2 - h * h > 0 and f1 >= 0 and f2 >= 0


def consistent_ls(Y: ArrayLike, B: ArrayLike, weighting: bool = True) -> NDArray[np.float64]:
    """Base-parameter least squares (:func:`base_ls`, same weighting) under the physical-consistency constraints.

    For this mechanism the mass matrix is ``M(q2) = [[b_m11 + 2 b_h c2, b_I2 + b_h c2], [b_I2 + b_h c2, b_I2]]``
    (paper Section V with the base parameters of ``rfac_gym.BASE_PARAMETERS``), whose determinant is
    ``b_I2 (b_m11 - b_I2) - b_h^2 c2^2``. It is positive semi-definite for *every* elbow angle exactly when
    ``J = [[b_m11 - b_I2, b_h], [b_h, b_I2]]`` is (``b_m11 - b_I2 = I1j + m2 l1^2`` and ``b_I2 = I2j`` of a real
    arm, so ``J >= 0`` also says that the link inertias are those of a real mass distribution: the planar case of
    the linear matrix inequalities of Wensing, Kim and Slotine, "Linear matrix inequalities for physically
    consistent inertial parameter identification", IEEE RA-L 3(1), 2017), and viscous friction must be >= 0.

    The problem ``min |A beta - b|^2`` subject to ``J(beta) >= 0``, ``b_f1, b_f2 >= 0`` is convex. When the
    unconstrained :func:`base_ls` solution satisfies the constraints it is returned unchanged; otherwise ``J`` is
    parametrised by its Cholesky factor ``J = L L^T`` (``L11, L22`` at least 1e-4 times the square root of the
    inertia scale, so that ``M`` stays strictly positive definite) and the friction by bounds, and the
    bounded nonlinear least squares (``scipy.optimize.least_squares``, trust-region reflective) starts from the
    unconstrained solution projected onto the constraints.

    Returns:
        the 12 coefficients (kg m^2, N m s/rad), physically consistent by construction.
    """
    from scipy import optimize

    Y, B = _check_stack(Y, B)
    A, b, beta0 = _base_problem(Y, B, weighting)
    P = ArmModel.base_to_coefficients_matrix()
    if _base_is_consistent(beta0):
        return P @ beta0
    norms = np.linalg.norm(A, axis=0)
    As = A / norms  # column-scaled: beta_s = beta * norms

    def beta_of(x: NDArray[np.float64]) -> NDArray[np.float64]:
        l11, l21, l22, f1, f2 = x
        return np.array([l11 * l11 + l21 * l21 + l22 * l22, l21 * l21 + l22 * l22, l11 * l21, f1, f2])

    def dbeta(x: NDArray[np.float64]) -> NDArray[np.float64]:
        l11, l21, l22, _, _ = x
        D = np.zeros((5, 5))
        D[0, :3] = (2 * l11, 2 * l21, 2 * l22)
        D[1, 1:3] = (2 * l21, 2 * l22)
        D[2, :2] = (l21, l11)
        D[3, 3] = D[4, 4] = 1.0
        return D

    # start: J of the unconstrained solution with its negative eigenvalues clipped, friction clipped at 0
    m11, i2, h, f1, f2 = beta0
    scale = max(abs(m11), abs(i2), 1e-12)
    low = _MARGIN * math.sqrt(scale)
    w, V = np.linalg.eigh(np.array([[m11 - i2, h], [h, i2]]))
    J0 = (V * np.maximum(w, 1e-4 * scale)) @ V.T
    l11 = math.sqrt(J0[0, 0])
    l21 = J0[0, 1] / l11
    l22 = math.sqrt(max(J0[1, 1] - l21 * l21, 0.0))
    x0 = np.array([max(l11, 2 * low), l21, max(l22, 2 * low), max(f1, 0.0), max(f2, 0.0)])
    res = optimize.least_squares(
        lambda x: As @ (beta_of(x) * norms) - b,
        x0,
        jac=lambda x: As @ (norms[:, None] * dbeta(x)),
        bounds=([low, -np.inf, low, 0.0, 0.0], [np.inf] * 5),
        method="trf",
        x_scale="jac",
        ftol=1e-14,
        xtol=1e-14,
        gtol=1e-14,
        max_nfev=2000,
    )
    return P @ beta_of(res.x)


def physical_consistency(
    coefficients: ArrayLike, q2_range: tuple[float, float] = (-math.pi, math.pi), n_grid: int = 721
) -> dict[str, object]:
    """Whether 12 lumped coefficients describe a physically possible arm (paper Section V's ``M`` and ``F``).

    Checks (Wensing, Kim and Slotine 2017 give the general conditions; for this planar model they reduce to these):

    * the mass matrix ``M(q2)`` is positive definite for every elbow angle ``q2`` in ``q2_range`` [rad]: the
      smallest eigenvalue of its symmetric part ``(M + M^T) / 2`` (the kinetic energy ``qd^T M qd / 2`` must be
      positive; per-row estimates need not give ``m12 = m21``) on a grid of ``n_grid`` angles plus ``q2 = 0``
      and ``+-pi`` where they lie in the range;
    * viscous friction ``f11, f22 >= 0``.

    Returns:
        ``{"consistent": bool, "mass_matrix_positive_definite": bool, "min_eigenvalue": float [kg m^2],
        "at_q2": float [rad], "q2_range": [lo, hi], "friction_nonnegative": bool, "f11": float, "f22": float,
        "symmetric": bool (m12 = m21 to 1e-6 relative), "problems": [sentences]}``.
    """
    p = np.asarray(coefficients, dtype=np.float64).reshape(-1)
    if p.shape != (12,) or not np.all(np.isfinite(p)):
        raise ValueError(f"coefficients must be 12 finite numbers, got {coefficients!r}")
    lo, hi = (float(v) for v in q2_range)
    if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
        raise ValueError(f"q2_range must be (lo, hi) with finite lo <= hi [rad], got {q2_range!r}")
    m11, m11p, m12, m12p, _, _, f11, m21, m21p, m22, _, f22 = p
    extra = [v for v in (0.0, math.pi, -math.pi) if lo <= v <= hi]
    q2 = np.concatenate([np.linspace(lo, hi, n_grid), extra])
    c = np.cos(q2)
    s11 = m11 + m11p * c
    s12 = 0.5 * (m12 + m21 + (m12p + m21p) * c)
    eig = 0.5 * (s11 + m22) - np.sqrt((0.5 * (s11 - m22)) ** 2 + s12**2)
    k = int(np.argmin(eig))
    pd = bool(eig[k] > 0)
    fric = bool(f11 >= 0 and f22 >= 0)
    problems = []
    if not pd:
        bad = q2[eig <= 0]
        problems.append(
            f"the mass matrix is not positive definite for q2 in [{bad.min():.3g}, {bad.max():.3g}] rad (smallest "
            f"eigenvalue {eig[k]:.3g} kg m^2 at q2 = {q2[k]:.3g} rad)"
        )
    for name, v in (("f11", f11), ("f22", f22)):
        if v < 0:
            problems.append(f"viscous friction {name} = {v:.3g} N m s/rad < 0")
    return {
        "consistent": pd and fric,
        "mass_matrix_positive_definite": pd,
        "min_eigenvalue": float(eig[k]),
        "at_q2": float(q2[k]),
        "q2_range": [lo, hi],
        "friction_nonnegative": fric,
        "f11": float(f11),
        "f22": float(f22),
        "symmetric": bool(abs(m12 - m21) <= 1e-6 * max(abs(m12), abs(m21), 1e-300)),
        "problems": problems,
    }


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


def estimate(
    Y: ArrayLike,
    B: ArrayLike,
    estimator: str = "ls",
    weights: ArrayLike | None = None,
    instruments: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """Dispatch to an estimator by name: ``"ls"`` (:func:`per_row_ls`), ``"wls"`` (:func:`weighted_ls`),
    ``"tls"`` (:func:`total_ls`), ``"base"`` (:func:`base_ls`), ``"iv"`` (:func:`instrumental_ls`, needs
    ``instruments``) or ``"phys"`` (:func:`consistent_ls`). Returns the 12 coefficients."""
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
    if estimator == "phys":
        return consistent_ls(Y, B)
    raise ValueError(f"unknown estimator {estimator!r}; valid: {list(ESTIMATORS)}")


def relative_error(estimate_: ArrayLike, true: ArrayLike) -> NDArray[np.float64]:
    """``(estimate - true) / |true|`` per coefficient (signed, dimensionless; NaN where true is 0)."""
    e = np.asarray(estimate_, dtype=np.float64)
    t = np.asarray(true, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(t != 0, (e - t) / np.abs(t), np.nan)

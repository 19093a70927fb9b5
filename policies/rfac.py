r"""The regressor-free adaptive controller (RFAC) of the paper, Section III, eqs. 19-23.

Control law (eq. 19), with ``e = q - q_d``::

    tau = phi_hat + qdd_d - Kv e' - Kp e                                          [N m]

where ``phi_hat`` estimates ``phi = tau - qdd`` (``phi = (M - I) qdd + N + F qd + tau_a``). Then (eq. 20)::

    X := e'' + Kv e' + Kp e = phi_hat - phi = phi_tilde

Update law (eqs. 21-22): ``phi_tilde`` is driven by ``sum_{i=0}^{m} a_i d^i phi_tilde / dt^i = f(e, e')`` with
``a_m = 1``, i.e. ``d^m phi_hat / dt^m = -sum_{i<m} a_i d^i X / dt^i + f(e, e')``. The coefficients ``a_i``
come from a pole placement: ``s^m + a_{m-1} s^{m-1} + ... + a_0 = prod_i (s + p_i)``; the keyword ``a`` is
the pole (an m-fold pole at ``-a``, "critically damped" as in the paper) or the m poles.

Realisations (``realisation=``)
-------------------------------
``"integrator"`` (default, needs no acceleration: X enters the update only after at least one integration). Integrating the update law m times,
``phi_hat = -sum_i a_i I^{m-i}[X] + I^m[f]`` (``I^k`` = k-fold integral from the episode start), and the first
integral of X is known exactly from measured signals::

    y1 := I[X] = e' + Kv e + Kp I[e] - (e'(0) + Kv e(0))

so the law is a chain of m integrators fed by ``e`` and ``e'`` only (minimal Horner form, see
:func:`_integrator_law`; e.g. for m = 1: ``phi_hat = -a_0 (e' + Kv e) + K2 e + r``, ``r' = -a_0 Kp e + K1 e``,
``r(0) = a_0 (e'(0) + Kv e(0)) - K2 e(0)``: a PID on the joint error plus the feedforward ``qdd_d``).

Note that ``phi_hat`` contains ``-a_{m-1} e'``: the law acts on the joint velocity with total gain
``a_{m-1} + Kv``. Since ``dX / d phi_hat = M^-1``, the estimator poles sit near ``-a / lambda(M)`` and a
zero-order-hold loop at step ``T`` needs roughly ``(a_{m-1} + Kv) T < 2 lambda_min(M)``; on the default arm
(``lambda(M)`` in [0.080, 0.61] kg m^2 over the circle, 1 kHz) that is ``a_{m-1} + Kv < ~160``: ``m = 1, a = 80``
(90) and ``m = 2, a = 50`` (110) are stable, ``m = 2, a = 80`` (170) is not (``tests/test_rfac.py`` checks the
eigenvalues of the linearised sampled closed loop). Hence the defaults: ``a = 80`` for ``m = 1`` (the paper's
experiment) and, for ``m > 1``, poles five times the PD natural frequency ``sqrt(Kp)`` (the paper's "at least five
times faster"): 50 for ``Kp = 100``.

Construction-time checks. ``order`` must be an integer in ``1 .. MAX_ORDER`` (6): the Lyapunov design below solves a
Lyapunov equation with the companion matrix of ``(s + a)^m``, whose conditioning grows like ``a^(2m-2)``; with the paper's
pole rule (``a >= 5 sqrt(Kp)`` = 50) its relative residual is 4e-10 for m = 3, 5e-4 for m = 5 and 8 (meaningless) for
m = 6, and already with poles at ``2 sqrt(Kp)`` (20) it is 0.3 for m = 7; orders above 6 are therefore refused, and so is
any design whose residual exceeds :data:`LYAPUNOV_TOLERANCE` (lower the order or the poles). Because the velocity gain ``a_{m-1} + Kv`` grows with the order (``m a``
for an m-fold pole), at 1 kHz on the default arm only ``m <= 3`` is stable with ``a = 50``: the law checks the sampled
closed loop when it is made (``check_stability``; :func:`inertia_loop_radius`: the same linearised, zero-order-hold loop as
:func:`closed_loop_matrix`, on the worst-case decoupled plant ``lambda_min(M) qdd = tau`` with ``lambda_min(M) =
inertia_min``, default 0.08 kg m^2 = the default arm's; on the paper's circle this reproduces the arm's spectral radius
to 1e-4) and warns (or refuses) when an eigenvalue modulus reaches 1, quoting the bound above. The law is model-free, so
``inertia_min`` is the one piece of arm knowledge this check needs; pass your arm's value.

``"acceleration"`` (the paper's experimental form): ``X`` is computed from the measured acceleration, the backward
difference of ``e'``, low-pass filtered (first order, ``accel_cutoff`` Hz), and the update law is integrated
numerically through m integrators. Its extra filter lag costs stability margin.

Both realisations are linear time-invariant per joint; the readable scalar laws below are the specification, and
the vectorised matrices used by ``predict`` are extracted from them exactly (by linearity).

f(e, e') = K x from actual Lyapunov solutions (eq. 23, corrected)
-----------------------------------------------------------------
Per joint, ``x = [e, e']``, ``z = [phi_tilde, ..., phi_tilde^(m-1)]`` (companion form of eq. 21)::

    x' = A x + B z,   A = [[0, 1], [-Kp, -Kv]],  B = [[0, 0, ...], [1, 0, ...]]          (2 x m)
    z' = H z + E K x, H = companion(a_0..a_{m-1}),   E = [0, ..., 0, 1]^T               (input in the LAST row)

``P1 = lyap(A, Q1)`` and ``P2 = lyap(H, Q2)`` solve ``A^T P1 + P1 A = -Q1``, ``H^T P2 + P2 H = -Q2``
(``scipy.linalg.solve_continuous_lyapunov``; the paper's ``P1 = P2 = I`` are not solutions). With
``V = x^T P1 x / 2 + z^T P2 z / 2``::

    V' = -x^T Q1 x / 2 - z^T Q2 z / 2 + z^T C x,      C = B^T P1 + P2 E K.

* ``m = 1``: ``E = 1`` and ``K = -P2^-1 B^T P1`` cancels ``C`` exactly: ``V' < 0`` (Theorem 1 holds).
* ``m >= 2``: ``B^T P1`` lives in the FIRST row of ``z`` while ``P2 E K`` spans the column ``P2 E``, so ``C = 0``
  is impossible (it would make ``1/p(s)``, relative degree m, strictly positive real). We take the least-squares
  ``K = -(P2 E)^+ B^T P1`` and scale ``Q2, P2`` by the smallest ``mu >= 1`` (times a margin of 2) that makes
  ``[[Q1, -C^T], [-C, mu Q2]] > 0``; then ``V`` is again a strict Lyapunov function.

This certifies the paper's idealised loop (``phi`` treated as exogenous with ``phi^(m) = 0``, i.e. ``M = I``). The real
loop differs (``X = M^-1 (phi_hat - phi*)``); :func:`closed_loop_matrix` linearises the sampled real loop with the arm's
model and the tests check its eigenvalues. ``f`` is small; ``f = 0`` is also stable (cascade).

Anti-windup (back-calculation of the saturation deficit)
--------------------------------------------------------
When the current saturates the arm receives ``tau_applied = tau_cmd + delta``; then ``X = phi_tilde + delta``. The
estimator is told the deficit it caused: it integrates ``X - delta`` (``anti_windup=True``), which equals
``phi_hat - phi`` exactly, so ``phi_hat`` keeps estimating ``phi`` (bounded) while the current is saturated instead of
integrating the deficit.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from rfac_gym.model import ArmModel

from .base import (
    DEFAULT_INERTIA_MIN,
    Controller,
    PerEnv,
    check_bandwidth,
    check_cutoff,
    gain_vector,
    per_env_split,
    positive_scalar,
    report_stability,
    stability_mode,
)

__all__ = [
    "RFAC",
    "LyapunovDesign",
    "pole_coefficients",
    "lyapunov_design",
    "paper_closed_loop",
    "closed_loop_matrix",
    "sampled_closed_loop",
    "inertia_loop_radius",
    "REALISATIONS",
    "MAX_ORDER",
    "LYAPUNOV_TOLERANCE",
]

REALISATIONS: tuple[str, ...] = ("integrator", "acceleration")

#: Largest order m of eq. 21 a controller accepts (see the module docstring: beyond it the Lyapunov design of eq. 23
#: is not accurate in double precision for poles faster than the PD poles).
MAX_ORDER = 6

#: Largest relative residual ``|H^T P2 + P2 H + Q2| / |Q2|`` of the Lyapunov design a controller accepts.
LYAPUNOV_TOLERANCE = 1e-3


def pole_coefficients(order: int, poles: float | Sequence[float]) -> NDArray[np.float64]:
    """``a_0 .. a_{m-1}`` with ``s^m + a_{m-1} s^{m-1} + ... + a_0 = prod (s + p_i)`` (eq. 21, ``a_m = 1``).

    Args:
        order: m >= 1.
        poles: a positive number (an m-fold pole at ``-a`` [rad/s]) or m positive numbers.
    """
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or order < 1:
        raise ValueError(f"order must be an integer >= 1, got {order!r}")
    p = np.asarray(poles, dtype=np.float64).reshape(-1)
    if p.size == 1:
        p = np.repeat(p, order)
    if p.shape != (order,) or not np.all(np.isfinite(p)) or np.any(p <= 0):
        raise ValueError(f"a must be a positive pole [rad/s] or {order} positive poles, got {poles!r}")
    return np.asarray(np.poly(-p)[::-1][:-1].real.copy(), dtype=np.float64)


def _companion(acoef: NDArray) -> NDArray:
    m = acoef.size
    H = np.zeros((m, m))
    H[np.arange(m - 1), np.arange(1, m)] = 1.0
    H[-1, :] = -acoef
    return H


@dataclass(frozen=True)
class LyapunovDesign:
    """Result of :func:`lyapunov_design` for one joint.

    Attributes:
        K: ``f = K[0] e + K[1] e'`` (eq. 23 corrected).
        P1, P2: the Lyapunov solutions (``P2`` already scaled by ``mu``).
        Q1, Q2: the right-hand sides (``Q2`` scaled by ``mu``).
        mu: scale applied to ``Q2, P2`` (1 for m = 1).
        residual: ``C = B^T P1 + P2 E K`` (zero for m = 1).
        A, B, H, E: the matrices of the idealised loop.
    """

    K: NDArray[np.float64]
    P1: NDArray[np.float64]
    P2: NDArray[np.float64]
    Q1: NDArray[np.float64]
    Q2: NDArray[np.float64]
    mu: float
    residual: NDArray[np.float64]
    A: NDArray[np.float64]
    B: NDArray[np.float64]
    H: NDArray[np.float64]
    E: NDArray[np.float64]

    def vdot_matrix(self) -> NDArray[np.float64]:
        """``W`` with ``V' = -[x; z]^T W [x; z] / 2``; positive definite means V certifies stability."""
        C = self.residual
        return np.block([[self.Q1, -C.T], [-C, self.Q2]])


def lyapunov_design(kp: float, kv: float, acoef: ArrayLike, q1: float = 1.0, q2: float = 1.0) -> LyapunovDesign:
    """Gain ``K`` of ``f(e, e') = K x`` from actual Lyapunov solutions, for one joint (see the module docstring).

    Args:
        kp, kv: PD gains of eq. 19 [1/s^2], [1/s].
        acoef: ``a_0 .. a_{m-1}``.
        q1, q2: ``Q1 = q1 I``, ``Q2 = q2 I`` (before the scale ``mu``).
    """
    a = np.asarray(acoef, dtype=np.float64).reshape(-1)
    m = a.size
    A = np.array([[0.0, 1.0], [-kp, -kv]])
    B = np.zeros((2, m))
    B[1, 0] = 1.0
    H = _companion(a)
    E = np.zeros((m, 1))
    E[-1, 0] = 1.0
    Q1 = q1 * np.eye(2)
    Q2 = q2 * np.eye(m)
    P1 = scipy.linalg.solve_continuous_lyapunov(A.T, -Q1)
    P2 = scipy.linalg.solve_continuous_lyapunov(H.T, -Q2)
    BtP1 = B.T @ P1  # (m, 2), only the first row is non-zero
    if m == 1:
        K = -np.linalg.solve(P2 @ E, BtP1)
        mu = 1.0
    else:
        col = P2 @ E  # (m, 1)
        C0 = BtP1 - col @ np.linalg.lstsq(col, BtP1, rcond=None)[0]  # residual, invariant under P2 -> mu P2
        mu_star = float(np.max(np.linalg.eigvalsh(C0 @ np.linalg.solve(Q1, C0.T) @ np.linalg.inv(Q2))))
        mu = max(1.0, 2.0 * mu_star)
        P2, Q2 = mu * P2, mu * Q2
        K = -np.linalg.lstsq(P2 @ E, BtP1, rcond=None)[0]
    C = BtP1 + P2 @ E @ K
    return LyapunovDesign(K.reshape(2), P1, P2, Q1, Q2, mu, C, A, B, H, E)


def paper_closed_loop(design: LyapunovDesign) -> NDArray[np.float64]:
    """The idealised continuous closed loop of the proof, ``[[A, B], [E K, H]]`` acting on ``[x; z]``."""
    d = design
    return np.block([[d.A, d.B], [d.E @ d.K.reshape(1, 2), d.H]])


# ---------------------------------------------------------------------------------------------------------
# the scalar per-joint laws (the specification of the two realisations)
# ---------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _JointLaw:
    T: float
    kp: float
    kv: float
    a: tuple[float, ...]
    k1: float
    k2: float
    aw: float  # 1.0 with anti-windup
    beta: float  # filter coefficient (acceleration realisation)


def _integrator_law(p: _JointLaw, xi: Sequence[float], e: float, d: float, delta: float) -> tuple[float, list[float]]:
    """Integrator-chain realisation (minimal, m states ``xi = [r_1 .. r_m]``).

    ``phi_hat = -sum_{i<m} a_i I^{m-i}[X - delta] + I^m[f]`` with ``I[X - delta] = e' + Kv e + I[Kp e - delta]``
    (+ constants fixed at the episode start) expands into a direct term and nested integrals (Horner form)::

        phi_hat = -a_{m-1} (e' + Kv e) + [m = 1] K2 e + r_1
        r_j'    = c_j + r_{j+1}   (r_{m+1} = 0),   j = 1..m
        c_j     = -a_{m-j} (Kp e - delta) - [j < m] a_{m-1-j} (e' + Kv e) + [j = m-1] K2 e + [j = m] K1 e

    integrated with forward Euler (``r`` of step k uses inputs up to k-1).
    """
    m = len(p.a)
    r = list(xi)
    y = d + p.kv * e
    u = -p.a[m - 1] * y + (p.k2 * e if m == 1 else 0.0) + r[0]
    r_n = []
    for j in range(1, m + 1):
        c = -p.a[m - j] * (p.kp * e - p.aw * delta)
        if j < m:
            c -= p.a[m - 1 - j] * y
        if j == m - 1:
            c += p.k2 * e
        if j == m:
            c += p.k1 * e
        r_n.append(r[j - 1] + p.T * (c + (r[j] if j < m else 0.0)))
    return u, r_n


def _integrator_init(p: _JointLaw, e: float, d: float) -> list[float]:
    """``r_j(0) = a_{m-j} (e'(0) + Kv e(0)) - [j = m] K2 e(0)``: zero integrals at the episode start (phi_hat = 0)."""
    m = len(p.a)
    return [p.a[m - j] * (d + p.kv * e) - (p.k2 * e if j == m else 0.0) for j in range(1, m + 1)]


def _acceleration_law(p: _JointLaw, xi: Sequence[float], e: float, d: float, delta: float) -> tuple[float, list[float]]:
    """Measured-acceleration realisation; ``xi = [e'_prev, delta_prev, X_filtered, r_1 .. r_m]``, ``phi_hat = r_1``."""
    m = len(p.a)
    d_prev, dl_prev, xf, r = xi[0], xi[1], xi[2], list(xi[3:])
    x_raw = (d - d_prev) / p.T + p.kv * d + p.kp * e - p.aw * dl_prev  # X - delta of the last step
    xf_n = xf + p.beta * (x_raw - xf)
    f = p.k1 * e + p.k2 * d
    r_n = [0.0] * m
    r_n[m - 1] = r[m - 1] + p.T * (-p.a[0] * xf_n + f)
    for i in range(m - 2, -1, -1):
        r_n[i] = r[i] + p.T * (-p.a[m - 1 - i] * xf_n + r_n[i + 1])
    return r_n[0], [d, delta, xf_n, *r_n]


def _acceleration_init(p: _JointLaw, e: float, d: float) -> list[float]:
    return [d, 0.0, 0.0] + [0.0] * len(p.a)


def _probe(law: Callable, init: Callable, p: _JointLaw, ns: int) -> dict[str, NDArray]:
    """Exact matrices of a linear scalar law: ``u = C xi + D [e, d]``, ``xi+ = A xi + B [e, d] + Bd delta``."""
    zero = [0.0] * ns
    A = np.zeros((ns, ns))
    B = np.zeros((ns, 2))
    C = np.zeros(ns)
    D = np.zeros(2)
    for k in range(ns):
        unit = list(zero)
        unit[k] = 1.0
        C[k], A[:, k] = law(p, unit, 0.0, 0.0, 0.0)
    for k, (e, d) in enumerate(((1.0, 0.0), (0.0, 1.0))):
        D[k], B[:, k] = law(p, zero, e, d, 0.0)
    Bd = np.asarray(law(p, zero, 0.0, 0.0, 1.0)[1])
    N0 = np.array([init(p, 1.0, 0.0), init(p, 0.0, 1.0)]).T
    return {"A": A, "B": B, "C": C, "D": D, "Bd": Bd, "N0": N0}


@dataclass(frozen=True)
class _Config:
    """One configuration of the law (the keyword values of one env), validated: the per-joint Lyapunov designs, scalar
    laws and their exact matrices, and the blocks of the vectorised law over ``[e, e', xi]`` (:meth:`RFAC._build`)."""

    kp: NDArray[np.float64]
    kv: NDArray[np.float64]
    acoef: NDArray[np.float64]
    poles: NDArray[np.float64]
    accel_cutoff: float | None
    q1: float
    q2: float
    inertia_min: float
    designs: list[LyapunovDesign]
    f_gain: NDArray[np.float64]
    laws: list[_JointLaw]
    matrices: list[dict[str, NDArray]]
    g_tau: NDArray[np.float64]  # (4 + nx, 2): tau - qdd_d = [e, e', xi] @ g_tau
    g_phi: NDArray[np.float64]  # (4 + nx, 2): phi_hat = [e, e', xi] @ g_phi
    g_x: NDArray[np.float64]  # (4 + nx, nx): xi_next = [e, e', xi] @ g_x + delta @ Bd
    Bd: NDArray[np.float64]  # (2, nx)
    N0: NDArray[np.float64]  # (4, nx): xi at an episode start = [e, e'] @ N0


def _configure(
    dt: float,
    order: int,
    realisation: str,
    anti_windup: bool,
    *,
    a: float | Sequence[float] | None,
    kp: Any,
    kv: Any,
    accel_cutoff: float | None,
    f_gain: Any,
    q1: float,
    q2: float,
    inertia_min: float,
) -> _Config:
    """Validate one env's keyword values (see :class:`RFAC`) and derive its laws and their matrices."""
    kp_ = gain_vector("kp", kp)
    kv_ = gain_vector("kv", kv)
    if a is None:
        a = 80.0 if order == 1 else 5.0 * math.sqrt(float(np.max(kp_)))
    acoef = pole_coefficients(order, a)
    poles = np.broadcast_to(np.asarray(a, dtype=np.float64).reshape(-1), (order,)).copy()
    cutoff = None if accel_cutoff is None else positive_scalar("accel_cutoff", accel_cutoff)
    if cutoff is not None:
        check_cutoff("accel_cutoff", cutoff, dt)
    inertia = positive_scalar("inertia_min", inertia_min)
    w1 = positive_scalar("q1", q1)
    w2 = positive_scalar("q2", q2)
    designs = [lyapunov_design(kp_[j], kv_[j], acoef, w1, w2) for j in range(2)]
    for j, d in enumerate(designs):
        res = max(
            float(np.abs(X.T @ P + P @ X + Q).max() / np.abs(Q).max())
            for P, Q, X in ((d.P1, d.Q1, d.A), (d.P2, d.Q2, d.H))
        )
        if not res <= LYAPUNOV_TOLERANCE:
            raise ValueError(
                f"order={order} with poles at -{poles.tolist()} rad/s: "
                f"the Lyapunov design of eq. 23 (joint {j + 1}) cannot be solved accurately in double precision "
                f"(relative residual {res:.2g} > {LYAPUNOV_TOLERANCE:g}); use a lower order or slower poles a"
            )
    if isinstance(f_gain, str):
        if f_gain == "lyapunov":
            K = np.array([d.K for d in designs])
        elif f_gain == "zero":
            K = np.zeros((2, 2))
        else:
            raise ValueError(f"f_gain must be 'lyapunov', 'zero' or a (2, 2) array, got {f_gain!r}")
    else:
        K = np.asarray(f_gain, dtype=np.float64)
        if K.shape != (2, 2) or not np.all(np.isfinite(K)):
            raise ValueError(f"f_gain must be 'lyapunov', 'zero' or a finite (2, 2) array, got {f_gain!r}")
    beta = 1.0 if cutoff is None else 1.0 - math.exp(-2.0 * math.pi * cutoff * dt)
    aw = 1.0 if anti_windup else 0.0
    laws = [
        _JointLaw(dt, float(kp_[j]), float(kv_[j]), tuple(acoef), float(K[j, 0]), float(K[j, 1]), aw, beta)
        for j in range(2)
    ]
    law, init, ns = _REALISATIONS[realisation](order)
    matrices = [_probe(law, init, p, ns) for p in laws]
    nx = 2 * ns
    g_phi = np.zeros((4 + nx, 2))  # over [e, e', xi]
    g_x = np.zeros((4 + nx, nx))
    Bd = np.zeros((2, nx))
    N0 = np.zeros((4, nx))
    for j, mat in enumerate(matrices):
        rin = np.array([j, 2 + j])
        rx = 4 + j * ns + np.arange(ns)
        cx = j * ns + np.arange(ns)
        g_phi[rx, j] = mat["C"]
        g_phi[rin, j] = mat["D"]
        g_x[np.ix_(rx, cx)] = mat["A"].T
        g_x[np.ix_(rin, cx)] = mat["B"].T
        Bd[j, cx] = mat["Bd"]
        N0[np.ix_(rin, cx)] = mat["N0"].T
    g_tau = g_phi.copy()
    g_tau[[0, 1], [0, 1]] -= kp_
    g_tau[[2, 3], [0, 1]] -= kv_
    return _Config(
        kp_, kv_, acoef, poles, cutoff, w1, w2, inertia, designs, K, laws, matrices, g_tau, g_phi, g_x, Bd, N0
    )


#: realisation -> (order -> (scalar law, its initialisation, number of states per joint))
_REALISATIONS: dict[str, Callable[[int], tuple[Callable, Callable, int]]] = {
    "integrator": lambda m: (_integrator_law, _integrator_init, m),
    "acceleration": lambda m: (_acceleration_law, _acceleration_init, m + 3),
}


def _stability_problems(c: _Config, order: int, dt: float) -> list[str]:
    """The construction-time check of one configuration (module docstring): the sampled loop on
    ``inertia_min qdd = tau``."""
    rho = inertia_loop_radius(c.g_tau.T, c.g_x.T, c.inertia_min, dt)
    if rho < 1.0:
        return []
    vel = (c.acoef[-1] + c.kv) * dt
    j = int(np.argmax(vel))
    bound = 2.0 * c.inertia_min
    verdict = ">=" if vel[j] >= bound else "<"
    return [
        f"order={order}, a_{{m-1}} = {c.acoef[-1]:g}, Kv = {c.kv[j]:g}, dt = {dt:g} s on an arm with "
        f"lambda_min(M) = inertia_min = {c.inertia_min:g} kg m^2: largest eigenvalue modulus of the sampled closed "
        f"loop {rho:.4f} (must be < 1); the bound (a_{{m-1}} + Kv) dt < 2 lambda_min(M) gives "
        f"({c.acoef[-1]:g} + {c.kv[j]:g}) * {dt:g} = {vel[j]:.4g} {verdict} {bound:.4g}"
    ]


class RFAC(Controller):
    """Regressor-free adaptive control, paper eqs. 19-23 (see the module docstring for the derivation).

    Args:
        env: the environment (reads dt, tau_max, observation_layout; no model).
        order: m >= 1, the order of eq. 21.
        a: the pole [rad/s] (an m-fold pole at ``-a``) or m poles. Default: 80 for m = 1 (the paper), else
            ``5 sqrt(max Kp)`` (five times the PD poles; 50 for Kp = 100).
        kp: PD gain of eq. 19 per joint [1/s^2] (default 100, the paper's).
        kv: PD gain per joint [1/s] (default 10, the paper's).
        realisation: ``"integrator"`` (default; no acceleration needed) or ``"acceleration"`` (the paper's
            experimental form with measured, low-pass filtered acceleration).
        accel_cutoff: cutoff [Hz] of the first-order acceleration filter of the ``"acceleration"`` realisation
            (default 50; None = no filter; unused by ``"integrator"``).
        f_gain: ``"lyapunov"`` (default; eq. 23 from actual Lyapunov solutions), ``"zero"`` (f = 0), or a (2, 2)
            array ``[[K_e, K_e'] per joint]``.
        q1, q2: weights ``Q1 = q1 I``, ``Q2 = q2 I`` of the Lyapunov design.
        anti_windup: tell the estimator the saturation deficit (default True; see the module docstring).
        check_stability: check the sampled closed loop when the controller is made: ``"warn"`` (default; a
            :class:`policies.base.StabilityWarning`), ``"raise"`` (``ValueError``) or ``"off"`` (``True`` = ``"warn"``,
            ``False`` = ``"off"``); the problems found are in ``stability_problems``.
        inertia_min: ``lambda_min(M)`` the stability check assumes [kg m^2] (default 0.08, the default arm's smallest
            inertia eigenvalue over the paper's circle; the law itself never uses it).

    Per-env keywords (:class:`policies.PerEnv`, one value per env): ``kp`` [1/s^2], ``kv`` [1/s], ``a`` [rad/s] (a
    pole or ``order`` poles per env; None entries take the default from that env's ``kp``), ``f_gain`` ((2, 2)
    arrays [1/s^3, 1/s^2]; the choices ``"lyapunov"`` and ``"zero"`` are common to every env), ``q1``, ``q2`` [-],
    ``inertia_min`` [kg m^2], ``accel_cutoff`` [Hz] (or None). ``order``, ``realisation``, ``anti_windup`` and
    ``check_stability`` are structural and common. Each env's Lyapunov design and stability check are computed from
    its own values; the attributes ``kp``, ``kv``, ``acoef``, ``poles``, ``f_gain`` then get a leading env axis, ``q1``,
    ``q2``, ``inertia_min`` are (n, 1) columns, ``accel_cutoff`` a tuple, ``designs`` and ``matrices`` lists per env.

    Raises:
        ValueError: ``order`` outside ``1 .. MAX_ORDER`` (6), a Lyapunov design that cannot be solved accurately
            (relative residual above :data:`LYAPUNOV_TOLERANCE`), an ``accel_cutoff`` at or above the Nyquist
            frequency ``1 / (2 dt)``, or (``check_stability="raise"``) a predictably unstable sampled loop; with
            per-env values the message names the env.

    Needs to know: nothing about the arm (dt and the torque per unit action only). ``phi_hat`` is the estimate of
    eq. 19; ``model_term = phi_hat``; no parameter estimates.
    """

    name = "rfac"
    per_env_keywords = ("a", "kp", "kv", "accel_cutoff", "f_gain", "q1", "q2", "inertia_min")
    search_space = {
        "order": {"choice": [1, 2]},
        "kp": {"log_uniform": [10.0, 20000.0]},  # 1/s^2
        "kv": {"log_uniform": [1.0, 300.0]},  # 1/s
        "a": {"log_uniform": [5.0, 300.0]},  # rad/s
    }
    identification = frozenset({"phi_hat", "estimator_lag"})
    default_variants = ({"order": 2},)  # the paper's higher-order law (m = 2)
    derived_defaults = {"a": 80.0}  # order 1 (the default): a = 80 rad/s, the paper's experiment

    @classmethod
    def matched_gains(cls, omega: float, zeta: float, nominal: Any = None) -> dict[str, Any]:
        """Kp = omega^2, Kv = 2 zeta omega (eq. 20: X = e'' + Kv e' + Kp e -> 0); the estimator poles a stay at the
        default 80 rad/s.

        Args:
            omega: natural frequency [rad/s]; zeta: damping [-]; nominal: unused.
        """
        check_bandwidth(cls.name, omega, zeta)
        return {"kp": omega**2, "kv": 2.0 * zeta * omega}

    def estimator_lag(self) -> NDArray[np.float64] | None:
        """The update law's coefficients ``a_0 .. a_{m-1}`` (eqs. 21-22), (m,) or per env (n, m)."""
        return np.asarray(self.acoef, dtype=np.float64)

    def __init__(
        self,
        env: Any,
        *,
        order: int = 1,
        a: float | Sequence[float] | None = None,
        kp: Any = 100.0,
        kv: Any = 10.0,
        realisation: str = "integrator",
        accel_cutoff: float | None = 50.0,
        f_gain: Any = "lyapunov",
        q1: float = 1.0,
        q2: float = 1.0,
        anti_windup: bool = True,
        check_stability: Any = "warn",
        inertia_min: float = DEFAULT_INERTIA_MIN,
    ) -> None:
        super().__init__(env)
        values: dict[str, Any] = dict(
            a=a, kp=kp, kv=kv, accel_cutoff=accel_cutoff, f_gain=f_gain, q1=q1, q2=q2, inertia_min=inertia_min
        )
        n = self._bind_per_env(
            order=order, realisation=realisation, anti_windup=anti_windup, check_stability=check_stability, **values
        )
        if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or not 1 <= order <= MAX_ORDER:
            raise ValueError(
                f"order must be an integer in 1 .. {MAX_ORDER} (the order m of eq. 21; above {MAX_ORDER} the Lyapunov "
                f"design of eq. 23 is not accurate in double precision for poles faster than the PD poles), got {order!r}"
            )
        self.order = int(order)
        if realisation not in REALISATIONS:
            raise ValueError(f"realisation must be one of {REALISATIONS}, got {realisation!r}")
        self.realisation = realisation
        self.check_stability = stability_mode(check_stability)
        if not isinstance(anti_windup, (bool, np.bool_)):
            raise ValueError(f"anti_windup must be True or False, got {anti_windup!r}")
        self.anti_windup = bool(anti_windup)
        if isinstance(f_gain, PerEnv) and any(isinstance(v, str) for v in f_gain):
            raise ValueError(
                f"{self.name}: f_gain='lyapunov' or 'zero' is a choice common to every env; per-env f_gain values must "
                f"be (2, 2) arrays, got {f_gain!r}"
            )
        self._law, self._init, ns = _REALISATIONS[realisation](self.order)
        self.n_states = ns
        structure = (self.dt, self.order, realisation, self.anti_windup)
        if n is None:
            self._configs = [_configure(*structure, **values)]
        else:
            self._configs = []
            for i, v in enumerate(per_env_split(values, n)):
                try:
                    self._configs.append(_configure(*structure, **v))
                except ValueError as exc:
                    raise ValueError(f"{self.name}: env {i}: {exc}") from None
        cs = self._configs
        c0 = cs[0]
        self.kp: NDArray = c0.kp if n is None else np.array([c.kp for c in cs])
        self.kv: NDArray = c0.kv if n is None else np.array([c.kv for c in cs])
        self.acoef: NDArray = c0.acoef if n is None else np.array([c.acoef for c in cs])
        #: the poles of eq. 21 [rad/s] (positive numbers: the roots are at ``-poles``)
        self.poles: NDArray = c0.poles if n is None else np.array([c.poles for c in cs])
        self.f_gain: NDArray = c0.f_gain if n is None else np.array([c.f_gain for c in cs])
        self.q1: float | NDArray = c0.q1 if n is None else np.array([[c.q1] for c in cs])
        self.q2: float | NDArray = c0.q2 if n is None else np.array([[c.q2] for c in cs])
        self.inertia_min: float | NDArray = c0.inertia_min if n is None else np.array([[c.inertia_min] for c in cs])
        self.accel_cutoff: float | None | tuple[float | None, ...] = (
            c0.accel_cutoff if n is None else tuple(c.accel_cutoff for c in cs)
        )
        self.designs: list[Any] = c0.designs if n is None else [c.designs for c in cs]
        self.matrices: list[Any] = c0.matrices if n is None else [c.matrices for c in cs]
        self._build(ns)
        if self.check_stability != "off":
            self.stability_problems = [
                p if n is None else f"env {i}: {p}"
                for i, c in enumerate(cs)
                for p in _stability_problems(c, self.order, self.dt)
            ]
            report_stability(self.name, self.stability_problems, self.check_stability)

    def _build(self, ns: int) -> None:
        """Assemble the vectorised law from the per-joint matrices (one matrix per env with per-env values).

        Buffer layout per env (width ``W = 6 + 2 ns + 6``): ``[e1, e2, e1', e2' | qdd_d | xi (joint 1, joint 2) | tau |
        tau / tau_max | phi_hat]``. One matrix product ``Y = Z @ G`` gives the next buffer: torque, normalised command,
        ``phi_hat`` and the next state (its first 6 columns are refilled from the next observation). With anti-windup
        the deficit term ``(tau_applied - tau) @ Bd`` is split into ``-tau @ Bd`` (folded into ``G``) and
        ``u_clipped @ (tau_max Bd)``, so saturation costs one clip and one small product. A uniform law with per-env
        ``tau_max`` saturates explicitly instead (``_G_slow``).

        With per-env values ``G`` is (n, W, W), with ``tau_max`` folded per env (also when it differs between envs), and
        the product a batched one restricted to the live block (``_G_live``: rows ``[e, e', qdd_d, xi]``, columns ``[xi,
        tau, u, phi_hat]``; the other rows and columns of ``G`` are zero); the deficit term is an elementwise product
        (``_bu``, (n, 2, ns): each state is fed by its own joint's deficit only, so ``u @ Bu`` has one non-zero term).
        """
        nx = 2 * ns
        W = 6 + nx + 6
        iQ, iX = np.arange(4, 6), 6 + np.arange(nx)
        iT, iU, iP = 6 + nx + np.arange(2), 8 + nx + np.arange(2), 10 + nx + np.arange(2)
        rows = np.concatenate([np.arange(4), iX])

        def law_matrix(c: _Config) -> NDArray:
            G = np.zeros((W, W))
            G[np.ix_(rows, iT)] = c.g_tau
            G[iQ, iT] = 1.0
            G[np.ix_(rows, iP)] = c.g_phi
            G[np.ix_(rows, iX)] = c.g_x
            return G

        blocks = ("g_tau", "g_phi", "g_x", "Bd", "N0")
        if self.per_env_n is None:
            c = self._configs[0]
            G = law_matrix(c)
            self._g_tau, self._g_phi, self._g_x, self._Bd, self._N0 = (getattr(c, b) for b in blocks)
        else:
            G = np.array([law_matrix(c) for c in self._configs])
            self._g_tau, self._g_phi, self._g_x, self._Bd, self._N0 = (
                np.array([getattr(c, b) for c in self._configs]) for b in blocks
            )
        self._G_slow = G.copy()
        #: the uniform law with one tau_max (the fast path, unchanged by per-env support)
        self._fast = self._uniform_tau and self.per_env_n is None
        self._batched = self.per_env_n is not None
        if self._uniform_tau or self._batched:
            G[..., iU] = G[..., iT] * self._inv_tau_max[..., None, :]
            if self.anti_windup:
                G[..., iX] -= G[..., iT] @ self._Bd
            self._Bu = self.tau_max[..., :, None] * self._Bd
        self._G = G
        if self._batched:
            self._G_live = np.ascontiguousarray(G[:, : 6 + nx, 6:])
            self._bu = np.stack([self._Bu[:, j, j * ns : (j + 1) * ns] for j in range(2)], axis=1)
        self._W = W
        self._sl = (
            slice(0, 4),
            slice(4, 6),
            slice(6, 6 + nx),
            slice(6 + nx, 8 + nx),
            slice(8 + nx, 10 + nx),
            slice(10 + nx, 12 + nx),
        )

    # -- state -------------------------------------------------------------------------------------
    def _allocate(self, n: int) -> None:
        self._buf = (np.zeros((n, self._W)), np.zeros((n, self._W)))
        self._views = tuple(tuple(b[:, s] for s in self._sl) for b in self._buf)
        self._cur = 0
        if self._batched:  # views of the batched product: (n, 1, .) inputs and outputs, (n, 2, ns) states, (n, 2, 1) u
            ns = self.n_states
            nl = 6 + 2 * ns
            self._live = tuple(
                (b[:, None, :nl], b[:, None, 6:], b[:, 6:nl].reshape(n, 2, ns), b[:, nl + 2 : nl + 4, None])
                for b in self._buf
            )
            self._aw_tmp = np.zeros((n, 2, ns))

    def _start(self, obs: NDArray, mask: NDArray[np.bool_]) -> None:
        err = self._error(obs[mask])
        xi = err @ self._N0 if self.per_env_n is None else np.matmul(err[:, None, :], self._N0[mask])[:, 0]
        self._buf[self._cur][mask, self._sl[2]] = xi

    def _act(self, obs: NDArray) -> NDArray[np.float32]:
        cur = self._cur
        Z, Y = self._buf[cur], self._buf[1 - cur]
        vE, vQ = self._views[cur][0], self._views[cur][1]
        _, _, yX, yT, yU, yP = self._views[1 - cur]
        np.subtract(obs[:, self._cx], obs[:, self._cr], out=vE)
        np.copyto(vQ, obs[:, self._cqdd_des])
        self._cur = 1 - cur
        self._tau_cmd = yT
        self._phi_hat = self._model_term = yP
        if self._fast:
            np.matmul(Z, self._G, out=Y)
            np.maximum(yU, -1.0, out=yU)
            np.minimum(yU, 1.0, out=yU)
            if self.anti_windup:
                yX += yU @ self._Bu
            return yU.astype(np.float32)
        if self._batched:  # per-env values: one law matrix per env, tau_max folded per env
            _, yL, yX3, yU3 = self._live[1 - cur]
            np.matmul(self._live[cur][0], self._G_live, out=yL)
            np.maximum(yU, -1.0, out=yU)
            np.minimum(yU, 1.0, out=yU)
            if self.anti_windup:
                yX3 += np.multiply(yU3, self._bu, out=self._aw_tmp)
            return yU.astype(np.float32)
        np.matmul(Z, self._G_slow, out=Y)  # per-env tau_max: plain saturation and deficit
        action, _, delta = self._saturate(yT)
        if self.anti_windup:
            yX += delta @ self._Bd
        return action

    def state_vector(self) -> NDArray[np.float64]:
        """The internal states ``xi`` per env, shape (n_envs, 2 * n_states) (joint 1's states first)."""
        return self._views[self._cur][2].copy()

    # -- analysis ----------------------------------------------------------------------------------
    def scalar_step(
        self, joint: int, xi: Sequence[float], e: float, de: float, delta: float = 0.0, env: int = 0
    ) -> tuple[float, list[float]]:
        """The readable scalar law of one joint (of env ``env`` with per-env values): returns ``(phi_hat - 0,
        xi_next)`` (for tests and documentation)."""
        return self._law(self._configs[env].laws[joint], xi, e, de, delta)

    def scalar_init(self, joint: int, e: float, de: float, env: int = 0) -> list[float]:
        """The states of :meth:`scalar_step` at an episode start with error ``e``, ``e' = de``."""
        return self._init(self._configs[env].laws[joint], e, de)

    def feedback_matrices(self) -> tuple[NDArray, NDArray]:
        """``(G_tau, G_state)``: ``tau - qdd_d = G_tau @ [e, e', xi]``, ``xi_next = G_state @ [e, e', xi]`` (no
        saturation); with per-env values one pair per env (a leading env axis)."""
        return np.swapaxes(self._g_tau, -1, -2).copy(), np.swapaxes(self._g_x, -1, -2).copy()


def closed_loop_matrix(
    g_tau: NDArray,
    g_state: NDArray,
    model: ArmModel,
    q: ArrayLike,
    qd: ArrayLike,
    qdd: ArrayLike,
    dt: float,
    eps: float = 1e-6,
) -> NDArray[np.float64]:
    """Sampled closed loop of a controller that is linear in ``[e, e', xi]``, linearised on the arm.

    The plant ``qdd = M^-1 (tau - N - F qd)`` is linearised at ``(q, qd)`` with the torque that produces ``qdd``
    (central differences), discretised exactly with a zero-order hold at ``dt``, and closed with
    ``delta_tau = g_tau @ [e, e', xi]``, ``xi+ = g_state @ [e, e', xi]``. The loop is locally stable iff every
    eigenvalue of the returned matrix lies strictly inside the unit circle.
    """
    q = np.asarray(q, dtype=np.float64)
    qd = np.asarray(qd, dtype=np.float64)
    tau0 = model.inverse_dynamics(q, qd, qdd)
    Jq = np.zeros((2, 2))
    Jqd = np.zeros((2, 2))
    Jt = np.zeros((2, 2))
    for k in range(2):
        dv = np.zeros(2)
        dv[k] = eps
        Jq[:, k] = (model.forward_dynamics(q + dv, qd, tau0) - model.forward_dynamics(q - dv, qd, tau0)) / (2 * eps)
        Jqd[:, k] = (model.forward_dynamics(q, qd + dv, tau0) - model.forward_dynamics(q, qd - dv, tau0)) / (2 * eps)
        Jt[:, k] = (model.forward_dynamics(q, qd, tau0 + dv) - model.forward_dynamics(q, qd, tau0 - dv)) / (2 * eps)
    Ac = np.block([[np.zeros((2, 2)), np.eye(2)], [Jq, Jqd]])
    Bc = np.vstack([np.zeros((2, 2)), Jt])
    return sampled_closed_loop(g_tau, g_state, Ac, Bc, dt)


def sampled_closed_loop(g_tau: NDArray, g_state: NDArray, Ac: NDArray, Bc: NDArray, dt: float) -> NDArray[np.float64]:
    """The zero-order-hold discretisation at ``dt`` of the linear plant ``[e, e']' = Ac [e, e'] + Bc delta_tau`` (4 x 4,
    4 x 2) closed with ``delta_tau = g_tau @ [e, e', xi]``, ``xi+ = g_state @ [e, e', xi]``."""
    big = np.zeros((6, 6))
    big[:4, :4] = Ac
    big[:4, 4:] = Bc
    Ed = scipy.linalg.expm(big * dt)
    Phi, Gam = Ed[:4, :4], Ed[:4, 4:]
    ns = g_state.shape[0]
    top = np.hstack([Phi, np.zeros((4, ns))]) + Gam @ g_tau
    return np.asarray(np.vstack([top, g_state]), dtype=np.float64)


def inertia_loop_radius(g_tau: NDArray, g_state: NDArray, inertia: float | ArrayLike, dt: float) -> float:
    """Spectral radius of the sampled closed loop on the decoupled plant ``diag(inertia) qdd = tau`` [kg m^2].

    The worst case of the velocity-gain bound is the smallest inertia, so with ``inertia = lambda_min(M)`` this is the
    model-free stability check of :class:`RFAC` (Coriolis and friction terms are neglected; on the default arm along
    the paper's circle it agrees with :func:`closed_loop_matrix` to 1e-4). Stable iff the result is below 1.
    """
    inv = 1.0 / np.broadcast_to(np.asarray(inertia, dtype=np.float64), (2,))
    Ac = np.block([[np.zeros((2, 2)), np.eye(2)], [np.zeros((2, 2)), np.zeros((2, 2))]])
    Bc = np.vstack([np.zeros((2, 2)), np.diag(inv)])
    return float(np.max(np.abs(np.linalg.eigvals(sampled_closed_loop(g_tau, g_state, Ac, Bc, dt)))))

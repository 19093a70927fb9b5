"""Online (streaming) identification of the 12 lumped coefficients during an episode (paper eq. 19, 25).

The evaluation harness (:mod:`eval.harness`) feeds one control step at a time to an :class:`OnlineIdentifier`:
the measured state after the step, the applied torque and the controller's ``phi_hat`` of that step. The
identifier is the causal, streaming form of :func:`~eval.identification.regression.build_regression` with
:func:`~eval.identification.estimators.per_row_ls` (the ``*_ls`` methods of ``rfac-bench identify --causal``):

1. midpoint alignment of each step (``q``, ``qd`` at the midpoint, ``qdd = (qd_{k+1} - qd_k) / dt``);
2. the same causal Butterworth low-pass (:class:`~eval.identification.signals.LowPass` with ``causal=True``)
   on every signal, started in steady state at the first sample, run in batches of ``batch`` steps with its
   state carried over (so the output equals one ``sosfilt`` over the whole episode);
3. right-hand sides of every source of :data:`~eval.identification.regression.SOURCES`: ``phi``:
   ``B = phi_hat + qdd`` (eq. 25), ``phi_lag``: ``B = phi_hat + H[qdd]`` with the regressor filtered by the
   estimator lag ``H`` (only with a lag filter, i.e. for ``rfac``), ``torque``: ``B = tau`` (IDIM-LS);
4. the same sample selection: after ``transient`` [s], for the ``phi*`` sources ``|X| <= x_threshold`` [N m]
   on both joints with ``X = phi_hat - tau + qdd`` (``torque`` takes every step after the transient, as
   :func:`~eval.identification.report.identify` does), and not within the filter's edge length of the end (a sample is accumulated
   only once ``edge`` newer samples exist, so the samples of the final estimate are exactly those of
   ``build_regression``);
5. per joint row an exact streaming accumulation of the normal equations (:class:`RowNormalEquations`:
   information matrix ``A^T A`` and vector ``A^T b``), solved on demand after column scaling.

The evaluation harness and the lockstep batches (:mod:`eval.lockstep`) use :class:`BatchIdentification`, the same
computation for all the episodes of a batch at once (:class:`EpisodeIdentification` is its one-episode view; per
episode the numbers do not depend on the batch), and :func:`identification_mode` to choose what an episode identifies.

Identifiability: a column that contributes less than :data:`IDENT_MIN_SHARE` of the right-hand side (with the
true coefficient as its scale) is not excited (flagged, but kept in the solve). Then the column-scaled information matrix ``D^-1 A^T A D^-1`` (``D`` = column norms) has the squared
singular values of the column-normalised regressor. A singular value below :data:`IDENT_RCOND` times the largest
is a direction the data do not determine; every coefficient whose loading on such a direction is at least
:data:`IDENT_LOADING` is *not identifiable* (its estimate is NaN), and a zero column is not identifiable either.
The rest is solved in the well-determined subspace. The condition number reported is that of the
column-normalised row regressor (``inf`` when rank deficient).

Units: coefficients kg m^2 (inertial) and N m s/rad (viscous), torques N m, time s.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import signal

from rfac_gym.lumped import COEFFICIENTS, ROW_COLUMNS, LumpedModel

from .estimators import INERTIAL, VISCOUS

try:  # the gufunc of numpy.linalg.solve (for a stacked solve that gives NaN, not an error, for a singular matrix)
    from numpy.linalg import _umath_linalg
except ImportError:  # pragma: no cover - numpy always has it; the fallback solves one by one
    _umath_linalg = None  # type: ignore[assignment]
from .signals import DiscreteFilter, LowPass

__all__ = [
    "IDENT_RCOND",
    "IDENT_LOADING",
    "IDENT_MIN_SHARE",
    "RowNormalEquations",
    "Solution",
    "OnlineIdentifier",
    "BatchIdentification",
    "EpisodeIdentification",
    "MODES",
    "identification_mode",
    "solve_rows",
    "group_error",
]

#: Singular values of the column-normalised row regressor below ``IDENT_RCOND * s_max`` count as zero
#: (condition number above 1e3, identify's ``COND_WARN``): the data do not determine that direction.
IDENT_RCOND: float = 1e-3
#: A column whose contribution ``|p_j| ||A_j||`` (``p_j`` the true coefficient) is below this share of the
#: right-hand side's norm ``||b||`` is not excited (column scaling alone would blow a near-zero column up to unit
#: norm: e.g. ``qdd1 = 0`` on a circle at constant speed about the base).
IDENT_MIN_SHARE: float = 1e-3
#: A coefficient whose (unit-vector) loading on an undetermined direction is at least this is not identifiable.
IDENT_LOADING: float = 0.05

#: The coefficient indices of each joint row (``ROW_COLUMNS`` as index arrays).
_ROWS: tuple[NDArray[np.intp], ...] = tuple(np.arange(12)[c] for c in ROW_COLUMNS)
_INERTIAL_IDX = np.array([COEFFICIENTS.index(n) for n in INERTIAL])
_VISCOUS_IDX = np.array([COEFFICIENTS.index(n) for n in VISCOUS])


@dataclass
class Solution:
    """One solve of the per-row normal equations.

    Attributes:
        p: ``(12,)`` coefficients in the order of ``rfac_gym.COEFFICIENTS``, NaN where not identifiable.
        identifiable: ``(12,)`` bool.
        condition: ``(2,)`` condition number of each column-normalised row regressor (``inf``: rank deficient,
            NaN: fewer samples than unknowns).
        samples: number of accumulated samples.
    """

    p: NDArray[np.float64]
    identifiable: NDArray[np.bool_]
    condition: NDArray[np.float64]
    samples: int


class RowNormalEquations:
    """Exact streaming least squares of paper eq. 25, one problem per joint row (:func:`per_row_ls` online).

    :meth:`add` accumulates ``G_i += A_i^T A_i`` and ``h_i += A_i^T b_i`` for each row ``i`` (``A_i`` the row's
    regressor columns, ``ROW_COLUMNS[i]``); :meth:`solve` scales the columns by ``D = sqrt(diag(G))`` (the
    column norms of the stacked regressor, as ``per_row_ls`` does) and solves ``(D^-1 G D^-1) x = D^-1 h``,
    ``p = D^-1 x``, by a symmetric eigen-decomposition, keeping only the well-determined directions.
    """

    def __init__(self) -> None:
        self.G = [np.zeros((len(c), len(c))) for c in _ROWS]
        self.h = [np.zeros(len(c)) for c in _ROWS]
        self.bb = np.zeros(2)
        self.n = 0

    def add(self, Y: ArrayLike, B: ArrayLike) -> None:
        """Accumulate samples: ``Y`` ``(m, 2, 12)`` regressor rows, ``B`` ``(m, 2)`` right-hand sides [N m]."""
        Y = np.asarray(Y, dtype=np.float64)
        B = np.asarray(B, dtype=np.float64)
        if Y.shape[0] == 0:
            return
        for row, cols in enumerate(_ROWS):
            A = Y[:, row, cols]
            self.G[row] += A.T @ A
            self.h[row] += A.T @ B[:, row]
            self.bb[row] += float(B[:, row] @ B[:, row])
        self.n += int(Y.shape[0])

    def quick_solve(self) -> NDArray[np.float64]:
        """The full-rank column-scaled estimate ``(12,)`` without the identifiability analysis (a Cholesky-free
        ``numpy.linalg.solve`` per row; NaN for a row that is singular or has too few samples): the cheap solve of
        the recording instants, whose identifiability is the final :meth:`solve`'s."""
        p = np.full(12, np.nan)
        for row, cols in enumerate(_ROWS):
            G = self.G[row]
            if self.n < len(cols):
                continue
            d = np.sqrt(np.maximum(np.diag(G), 0.0))
            if not np.all(d > 0):
                continue
            try:
                x = np.linalg.solve(G / d[:, None] / d[None, :], self.h[row] / d)
            except np.linalg.LinAlgError:
                continue
            p[cols] = x / d
        return p

    def solve(
        self,
        scale: ArrayLike | None = None,
        rcond: float = IDENT_RCOND,
        loading: float = IDENT_LOADING,
        min_share: float = IDENT_MIN_SHARE,
    ) -> Solution:
        """The current estimate, identifiability and condition numbers (see the module docstring).

        Args:
            scale: ``(12,)`` typical magnitudes of the coefficients (the true or nominal ones): a column whose
                contribution ``|scale_j| ||A_j||`` is below ``min_share`` of ``||b||`` counts as not excited
                (None: only the singular-value test). Such a column stays in the solve (dropping it would bias
                the others when it does contribute) but its coefficient is reported as not identifiable.
        """
        sc = None if scale is None else np.abs(np.asarray(scale, dtype=np.float64).reshape(12))
        p = np.full(12, np.nan)
        ident = np.zeros(12, dtype=bool)
        cond = np.full(2, np.nan)  # NaN: too few samples to say
        n = np.array([self.n])
        for row, cols in enumerate(ROW_COLUMNS):
            est, ok, c = solve_rows(
                self.G[row][None],
                self.h[row][None],
                self.bb[row : row + 1],
                n,
                None if sc is None else sc[None, cols],
                rcond,
                loading,
                min_share,
            )
            p[cols], ident[cols], cond[row] = est[0], ok[0], c[0]
        return Solution(p, ident, cond, self.n)


def solve_rows(
    G: NDArray[np.float64],
    h: NDArray[np.float64],
    bb: NDArray[np.float64],
    n: NDArray[np.integer[Any]],
    scale: NDArray[np.float64] | None = None,
    rcond: float = IDENT_RCOND,
    loading: float = IDENT_LOADING,
    min_share: float = IDENT_MIN_SHARE,
) -> tuple[NDArray[np.float64], NDArray[np.bool_], NDArray[np.float64]]:
    """:meth:`RowNormalEquations.solve` of one joint row for a stack of ``k`` problems (the one implementation).

    Args:
        G: ``(k, p, p)`` information matrices; h: ``(k, p)``; bb: ``(k,)`` ``b^T b``; n: ``(k,)`` sample counts.
        scale: ``(k, p)`` ``|typical coefficient|`` of the row's columns, or None (see
            :meth:`RowNormalEquations.solve`).

    Returns:
        ``(estimate (k, p)`` NaN where not identifiable, ``identifiable (k, p)``, ``condition (k,))``.

    Every problem gets exactly the numbers it gets alone: the eigen-decompositions are one LAPACK call per matrix
    and the products over the well-determined directions (a suffix of the ascending eigenvalues) are stacked over
    the problems with the same number of such directions, each as the single problem's BLAS call.
    """
    k, p = h.shape
    est = np.full((k, p), np.nan)
    ident = np.zeros((k, p), dtype=bool)
    cond = np.full(k, np.nan)  # NaN: too few samples to say
    d = np.sqrt(np.maximum(np.diagonal(G, axis1=1, axis2=2), 0.0))
    live = d > 0
    excited = live.copy()
    if scale is not None:
        excited &= d * scale >= (min_share * np.sqrt(np.maximum(bb, 0.0)))[:, None]
    enough = np.asarray(n) >= p
    cond[enough & ~live.any(axis=1)] = math.inf
    i = np.flatnonzero(enough & live.any(axis=1))
    if i.size == 0:
        return est, ident, cond
    ds = np.where(live[i], d[i], 1.0)
    Gs = G[i] / ds[:, :, None] / ds[:, None, :]
    dead = ~live[i]
    Gs[dead[:, :, None] | dead[:, None, :]] = 0.0
    w, V = np.linalg.eigh(Gs)
    s = np.sqrt(np.maximum(w, 0.0))
    smax = s[:, -1]
    pos = smax > 0
    cond[i[~pos]] = math.inf
    c = np.full(i.size, math.inf)
    np.divide(smax, s[:, 0], out=c, where=pos & (s[:, 0] > 0))
    cond[i[pos]] = c[pos]
    good = s > rcond * smax[:, None]
    ok = excited[i] & ~np.any((np.abs(V) >= loading) & ~good[:, None, :], axis=2)
    ng = good.sum(axis=1)
    for g in np.unique(ng[pos]):
        j = np.flatnonzero(pos & (ng == g))
        # the g well-determined directions (largest eigenvalues), laid out as V[:, good] of one problem (F order)
        VgT = np.ascontiguousarray(V[j, :, p - g :].transpose(0, 2, 1))
        y = np.matmul(VgT, (h[i[j]] / ds[j])[:, :, None])[:, :, 0] / w[j, p - g :]
        x = np.matmul(VgT.transpose(0, 2, 1), y[:, :, None])[:, :, 0] / ds[j]
        x[~ok[j]] = np.nan
        est[i[j]] = x
        ident[i[j]] = ok[j]
    return est, ident, cond


def group_error(rel_err: ArrayLike) -> tuple[float, float]:
    """Worst ``|relative error|`` over the inertial and over the viscous coefficients (``estimators.INERTIAL``,
    ``estimators.VISCOUS``), ignoring NaN (not identifiable) entries; NaN when a group has none."""
    r = np.abs(np.asarray(rel_err, dtype=np.float64).reshape(-1, 12))

    def worst(idx: NDArray[np.intp]) -> float:
        v = r[:, idx]
        v = v[np.isfinite(v)]
        return float(v.max()) if v.size else math.nan

    return worst(_INERTIAL_IDX), worst(_VISCOUS_IDX)


class OnlineIdentifier:
    """Causal streaming identification from one episode (module docstring: the steps and their equations).

    Usage: :meth:`start` with the measured state before the first step, then :meth:`push` after every control
    step; :meth:`solve` at any time (the estimate of every accumulated sample), :meth:`finish` at the end
    (flushes the buffers and drops the last ``edge`` samples, like ``build_regression``).

    Args:
        dt: control step [s].
        lowpass: the low-pass filter (must be causal; default ``LowPass(20.0, causal=True)``, identify's cut-off).
        lag: the estimator lag ``phi -> phi_hat`` (:func:`~eval.identification.experiment.lag_filter_for`) or
            None (then the ``phi_lag`` source is off).
        transient: samples with midpoint time before this [s] are not used.
        x_threshold: the paper's regime ``|phi_hat - tau + qdd| <= x_threshold`` [N m] (None: no selection).
        sources: which right-hand sides to accumulate (subset of ``("phi", "phi_lag", "torque")``).
        batch: steps buffered before filtering and accumulating (the per-step work is a copy into a buffer).
    """

    def __init__(
        self,
        dt: float,
        lowpass: LowPass | None = None,
        lag: DiscreteFilter | None = None,
        transient: float = 2.0,
        x_threshold: float | None = 0.5,
        sources: Sequence[str] = ("phi", "phi_lag", "torque"),
        batch: int = 100,
    ) -> None:
        lp = lowpass if lowpass is not None else LowPass(20.0, causal=True)
        if lp.cutoff_hz is not None and not lp.causal:
            raise ValueError("online identification needs a causal low-pass (LowPass(..., causal=True))")
        self.dt = float(dt)
        self.lowpass = lp
        self.sos = lp.sos(self.dt)
        self.lag = lag
        self.transient = float(transient)
        self.x_threshold = x_threshold
        srcs = [s for s in sources if s != "phi_lag" or lag is not None]
        self.sources: tuple[str, ...] = tuple(srcs)
        self.eqs = {s: RowNormalEquations() for s in self.sources}
        self.edge = 0 if lp.cutoff_hz is None else int(math.ceil(3.0 / (lp.cutoff_hz * self.dt)))
        self.batch = int(batch)
        self._state = np.zeros((self.batch + 1, 4))  # measured (q, qd) before the batch, then after each step
        self._inputs = np.empty((self.batch, 4))  # (tau, phi_hat) of each step
        self._nbuf = 0
        self._k = 0  # steps pushed
        self._zi: NDArray[np.float64] | None = None
        self._lag_zi_y: NDArray[np.float64] | None = None
        self._lag_zi_q: NDArray[np.float64] | None = None
        self._pending: list[tuple[NDArray[np.float64], ...]] = []
        self._npending = 0
        if lag is not None:
            nz = max(len(lag.a), len(lag.b)) - 1
            self._lag_zi_y = np.zeros((nz, 24))
            self._lag_zi_q = np.zeros((nz, 2))

    def start(self, q: ArrayLike, qd: ArrayLike) -> None:
        """The measured state [rad, rad/s] before the first step."""
        self._state[0, 0:2] = np.asarray(q, dtype=np.float64).reshape(2)
        self._state[0, 2:4] = np.asarray(qd, dtype=np.float64).reshape(2)

    def push(self, q: ArrayLike, qd: ArrayLike, tau: ArrayLike, phi_hat: ArrayLike) -> None:
        """One control step: the measured state after it, the applied torque [N m] and ``phi_hat`` [N m] of it.

        Only copies into the batch buffers; the midpoints, filters and accumulation run once per ``batch``."""
        i = self._nbuf
        st = self._state[i + 1]
        st[0:2] = q
        st[2:4] = qd
        io = self._inputs[i]
        io[0:2] = tau
        io[2:4] = phi_hat
        self._nbuf = i + 1
        self._k += 1
        if self._nbuf == self.batch:
            self._flush()

    def room(self) -> int:
        """Steps :meth:`push_block` accepts before the next flush (``batch`` minus the steps buffered)."""
        return self.batch - self._nbuf

    def push_block(self, q: ArrayLike, qd: ArrayLike, tau: ArrayLike, phi_hat: ArrayLike) -> None:
        """``m <= room()`` consecutive steps at once (rows of ``(m, 2)`` arrays): the same as ``m`` calls of
        :meth:`push` (the lockstep harness feeds recorded blocks this way)."""
        q = np.asarray(q, dtype=np.float64)
        m = q.shape[0]
        if m > self.room():
            raise ValueError(f"push_block got {m} steps but only {self.room()} fit before the next flush")
        i = self._nbuf
        st = self._state[i + 1 : i + 1 + m]
        st[:, 0:2] = q
        st[:, 2:4] = qd
        io = self._inputs[i : i + m]
        io[:, 0:2] = tau
        io[:, 2:4] = phi_hat
        self._nbuf = i + m
        self._k += m
        if self._nbuf == self.batch:
            self._flush()

    def _flush(self) -> None:
        m = self._nbuf
        if m == 0:
            return
        S = self._state[: m + 1]
        raw = np.empty((m, 10))
        raw[:, 0:4] = 0.5 * (S[:-1] + S[1:])  # midpoint q, qd
        raw[:, 4:6] = (S[1:, 2:4] - S[:-1, 2:4]) / self.dt  # average acceleration of the step
        raw[:, 6:10] = self._inputs[:m]
        raw = np.nan_to_num(raw)
        self._state[0] = S[m]
        k0 = self._k - m
        self._nbuf = 0
        if self.sos is None:
            Fs = raw.copy()
        else:
            if self._zi is None:
                self._zi = signal.sosfilt_zi(self.sos)[:, :, None] * raw[0][None, None, :]
            Fs, self._zi = signal.sosfilt(self.sos, raw, axis=0, zi=self._zi)
        qF, qdF, qddF, tauF, phF = Fs[:, 0:2], Fs[:, 2:4], Fs[:, 4:6], Fs[:, 6:8], Fs[:, 8:10]
        Y0 = LumpedModel.regressor(qF, qdF, qddF)
        X = phF - tauF + qddF
        tmid = np.asarray((np.arange(k0, k0 + m) + 0.5) * self.dt, dtype=np.float64)
        parts: list[NDArray[np.float64]] = [Y0.reshape(m, 24), tauF, phF + qddF, X, tmid[:, None]]
        if self.lag is not None and "phi_lag" in self.sources:
            YL, self._lag_zi_y = signal.lfilter(self.lag.b, self.lag.a, Y0.reshape(m, 24), axis=0, zi=self._lag_zi_y)
            qL, self._lag_zi_q = signal.lfilter(self.lag.b, self.lag.a, qddF, axis=0, zi=self._lag_zi_q)
            parts += [YL, phF + qL]
        self._pending.append(tuple(parts))
        self._npending += m
        ready = self._npending - self.edge
        if ready > 0:
            cat = [np.concatenate(c, axis=0) for c in zip(*self._pending)]
            self._accumulate([c[:ready] for c in cat])
            self._pending = [tuple(c[ready:] for c in cat)]
            self._npending -= ready

    def _accumulate(self, parts: list[NDArray[np.float64]]) -> None:
        Y0f, tauF, Bphi, X, tmid = parts[:5]
        after = tmid[:, 0] >= self.transient
        if not after.any():
            return
        if "torque" in self.eqs:  # IDIM needs no regime: every step after the transient (as identify)
            self.eqs["torque"].add(Y0f[after].reshape(-1, 2, 12), tauF[after])
        mask = after
        if self.x_threshold is not None:
            mask = after & np.all(np.abs(X) <= self.x_threshold, axis=1)
        if not mask.any():
            return
        Y0 = Y0f[mask].reshape(-1, 2, 12)
        if "phi" in self.eqs:
            self.eqs["phi"].add(Y0, Bphi[mask])
        if "phi_lag" in self.eqs:
            YL, BL = parts[5], parts[6]
            self.eqs["phi_lag"].add(YL[mask].reshape(-1, 2, 12), BL[mask])

    def solve(self, source: str = "phi", scale: ArrayLike | None = None) -> Solution:
        """The estimate of ``source`` from the samples accumulated so far (the last ``edge`` pushed steps and
        the partial batch are not yet in); ``scale`` as :meth:`RowNormalEquations.solve`."""
        return self.eqs[source].solve(scale)

    def finish(self, scale: ArrayLike | None = None) -> dict[str, Solution]:
        """Flush the partial batch (the last ``edge`` samples stay out) and solve every source."""
        self._flush()
        return {s: e.solve(scale) for s, e in self.eqs.items()}


#: Identification modes of :class:`EpisodeIdentification` / :class:`BatchIdentification`: the law's own coefficient
#: estimates, or regression on the law's ``phi_hat``.
MODES: tuple[str, ...] = ("params", "phi")


def identification_mode(policy: Any, phi_hat0: ArrayLike, has_reference_term: bool) -> str | None:
    """Which identification an episode of ``policy`` gets (the one place this is decided; the harness and the
    lockstep batches ask here after the episode's first ``predict``).

    * ``"params"``: the law estimates the 12 coefficients itself (it, or a hybrid agent's ``base``, declares
      ``"coefficients"`` in its ``identification``: ``regressor``, ``slotine-li``);
    * ``"phi"``: its first ``phi_hat`` is finite and it has no reference model term (``reference_model_term``
      missing or None): its ``phi_hat`` estimates ``phi`` itself (``rfac``, ``tdc``, ``adrc``, hybrids on them);
    * None: nothing to identify (``pd``, ``ctc``'s fixed model, ``fat``'s time-domain weights, plain RL agents).

    Args:
        policy: the policy (a controller or an agent; for a hybrid its ``base`` is read).
        phi_hat0: its ``phi_hat`` after the first step ``(2,)`` (NaN when it has none).
        has_reference_term: whether its ``reference_model_term`` gave a value at the first step.
    """
    from policies.batch import coefficient_law

    if coefficient_law(policy) is not None:
        return "params"
    if not has_reference_term and bool(np.all(np.isfinite(np.asarray(phi_hat0, dtype=np.float64)))):
        return "phi"
    return None


def _row_group_errors(rel: NDArray[np.float64]) -> NDArray[np.float64]:
    """:func:`group_error` of every row of ``rel`` ``(n, 12)`` at once -> ``(n, 2)`` (the same numbers)."""
    out = np.full((rel.shape[0], 2), np.nan)
    for j, idx in enumerate((_INERTIAL_IDX, _VISCOUS_IDX)):
        v = np.abs(rel[:, idx])
        fin = np.isfinite(v)
        worst = np.where(fin, v, -np.inf).max(axis=1, initial=-np.inf)
        out[:, j] = np.where(fin.any(axis=1), worst, np.nan)
    return out


#: Columns of the per-block sample table of :class:`BatchIdentification` (time, episode, column): the packed
#: regressor (row 1 in 0-6, row 2 in 7-11, :func:`rfac_gym.lumped.packed_regressor`), ``tau``, ``phi_hat + qdd``,
#: ``X``, then with a lag filter the filtered regressor and ``phi_hat + H[qdd]``.
_COL_Y, _COL_TAU, _COL_BPHI, _COL_X, _COL_YL, _COL_BL = 0, 12, 14, 16, 18, 30
#: The distinct columns of the packed regressor (:func:`rfac_gym.lumped.packed_regressor`): columns 7, 8, 9 (row 2's
#: ``qdd1``, ``c2 qdd1``, ``qdd2``) repeat columns 0, 1, 2, and columns 0 and 2 are ``qdd1``, ``qdd2`` themselves. The
#: estimator lag filters only these nine (a filter gives bitwise the same output for the same input) and spreads
#: them back to the 12 regressor columns; its columns 0 and 2 are ``H[qdd]``.
_LAG_IN = np.array([0, 1, 2, 3, 4, 5, 6, 10, 11], dtype=np.intp)
#: Channels of the per-window filter input (time last): ``q2``, ``qd1``, ``qd2`` at the step midpoints, ``qdd1``,
#: ``qdd2`` (average acceleration of the step), ``tau`` (2), ``phi_hat`` (2). ``q1`` is not needed (the regressor
#: depends on ``q2`` only).
_RAW_Q2, _RAW_QD, _RAW_QDD, _RAW_TAU, _RAW_PHI, _RAW_N = 0, 1, 3, 5, 7, 9
#: Blocks of raw steps the feeding buffer holds beyond the filter's edge length (moved to its front when full).
_BUFFER_BLOCKS = 4
#: Up to this many distinct estimator-lag filters in a batch, each is one ``scipy.signal.lfilter`` call on its
#: episodes; more: one vectorised recursion for all.
_LFILTER_GROUPS = 8


def _packed_regressor_rows(
    q2: NDArray[np.float64],
    qd1: NDArray[np.float64],
    qd2: NDArray[np.float64],
    qdd: NDArray[np.float64],
    out: NDArray[np.float64],
) -> None:
    """:func:`rfac_gym.lumped.packed_regressor` ``(q2, qd, qd, qdd)`` (paper eq. 8) written time last: ``out``
    ``(E, 12, L)`` from ``q2``, ``qd1``, ``qd2`` ``(E, L)`` and ``qdd`` ``(E, 2, L)`` (rad, rad/s, rad/s^2). The same
    operations in the same order as ``packed_regressor``, so the numbers are bitwise its own (tested), without its
    ``(..., 12)`` result and the transposed copy of it."""
    c, s = np.cos(q2), np.sin(q2)
    a1, a2 = qdd[:, 0], qdd[:, 1]
    out[:, 0] = a1
    np.multiply(c, a1, out=out[:, 1])
    out[:, 2] = a2
    np.multiply(c, a2, out=out[:, 3])
    v = out[:, 4]
    np.negative(s, out=v)
    v *= qd2
    v *= qd2  # -s w2 v2
    v = out[:, 5]
    np.multiply(qd1, qd2, out=v)
    v += qd2 * qd1
    np.multiply(-0.5 * s, v, out=v)  # -0.5 s (w1 v2 + w2 v1)
    out[:, 6] = qd1
    out[:, 7:10] = out[:, 0:3]
    v = out[:, 10]
    np.multiply(s, qd1, out=v)
    v *= qd1  # s w1 v1
    out[:, 11] = qd2


def _solve_stack(A: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """``numpy.linalg.solve`` of a stack ``A`` ``(k, p, p)``, ``b`` ``(k, p)``, NaN rows for the singular matrices
    (where ``numpy.linalg.solve`` of that matrix alone raises ``LinAlgError``). The gufunc behind
    ``numpy.linalg.solve`` (the same LAPACK ``gesv`` per matrix) called without its raise-on-singular error state."""
    if _umath_linalg is not None:
        with np.errstate(invalid="ignore", over="ignore", divide="ignore", under="ignore"):
            return np.asarray(_umath_linalg.solve(A, b[:, :, None], signature="dd->d"))[:, :, 0]
    try:
        return np.linalg.solve(A, b[:, :, None])[:, :, 0]
    except np.linalg.LinAlgError:  # one singular matrix: solve one by one (that one NaN)
        x = np.full(b.shape, np.nan)
        for j in range(b.shape[0]):
            try:
                x[j] = np.linalg.solve(A[j], b[j])
            except np.linalg.LinAlgError:
                pass
        return x


class BatchIdentification:
    """The online identification of the E episodes of one lockstep batch that identify in the same mode.

    The episodes start together and step together (one batch of :func:`eval.lockstep.run_batch`; or one episode:
    :class:`EpisodeIdentification`), each with its own length, true coefficients, transient and (``"phi"``) estimator
    lag. The formulas are those of :class:`OnlineIdentifier` and :class:`EpisodeIdentification` (module docstring),
    computed for all episodes at once. The pushed steps are only copied into an (episodes, channels, steps) buffer;
    each completed block of ``batch`` steps (a flush) processes the samples that now have ``edge`` newer ones (an
    accumulation window of ``batch`` steps, lagging the block by the filter's edge length), in time-last arrays:
    the midpoints, one ``sosfilt`` of all episodes' signals with its state carried from window to window, the
    packed regressor rows, the estimator lags (scipy's ``lfilter`` per distinct filter, its state carried, or one
    recursion with each episode's coefficients: lfilter's arithmetic) on the nine distinct regressor columns, and
    per source and joint row a few stacked ``matmul`` updates of the ``(E, p, p)`` information matrices (one stack
    per number of selected samples, see :meth:`_add`; the phi sources share one gather of their samples); in
    ``"phi"`` mode the recorded estimate is one stacked ``numpy.linalg.solve`` per flush.

    Per episode the result equals :class:`OnlineIdentifier` / the former one-episode identification fed that episode
    alone (information matrices bitwise, ``A^T b`` to rounding; tested to 1e-12), and it never depends on the other
    episodes of the batch: every operation is elementwise or one BLAS / LAPACK call per episode's matrix, so an
    episode gives bitwise the same numbers in a batch of one (:func:`eval.lockstep.run_episode`) and of many.

    Usage: :meth:`start`, then :meth:`push` / :meth:`push_block` for all episodes (rows of an episode after its
    end are ignored: say :meth:`end` when it ends, before pushing further blocks), in ``"params"`` mode
    :meth:`record_params` at the recording instants (or ``params`` in :meth:`push_block`) and :attr:`final_params`
    at the end; :meth:`close` after the last step; :meth:`summary` per episode (what
    :meth:`EpisodeIdentification.finish` returns), :meth:`rel_err_of` its recorded history; :meth:`episode` its
    one-episode view for :func:`eval.harness.finish_episode`.

    Args:
        n_steps: ``(E,)`` each episode's step count (its largest length).
        dt: control step [s] (common: lockstep); true: ``(E, 12)`` true coefficients; transient: start of the samples
            [s], one or ``(E,)``.
        mode: one of :data:`MODES`.
        lags: ``"phi"`` only: each episode's estimator lag filter or None (no ``phi_lag`` source for it).
        record_every: decimation of the recorded estimate [steps]; lowpass, x_threshold: as :class:`OnlineIdentifier`.
        batch: steps per block (flush).
    """

    def __init__(
        self,
        n_steps: ArrayLike,
        dt: float,
        true: ArrayLike,
        transient: ArrayLike,
        mode: str,
        *,
        lags: Sequence[DiscreteFilter | None] | None = None,
        record_every: int = 10,
        lowpass: LowPass | None = None,
        x_threshold: float | None = 0.5,
        batch: int = 100,
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        steps = np.asarray(n_steps, dtype=np.int64).reshape(-1)
        E = int(steps.size)
        if E == 0:
            raise ValueError("BatchIdentification needs at least one episode")
        lp = lowpass if lowpass is not None else LowPass(20.0, causal=True)
        if lp.cutoff_hz is not None and not lp.causal:
            raise ValueError("online identification needs a causal low-pass (LowPass(..., causal=True))")
        if int(batch) < 1:
            raise ValueError(f"batch must be >= 1 step, got {batch!r}")
        self.n_episodes = E
        self.mode = mode
        self.n_steps = steps.copy()
        self.dt = float(dt)
        self.true = np.array(true, dtype=np.float64).reshape(E, 12)
        self._abs_true = np.where(self.true != 0, np.abs(self.true), np.nan)
        self.transient = np.broadcast_to(np.asarray(transient, dtype=np.float64), (E,)).copy()
        self.record_every = max(1, int(record_every))
        self.x_threshold = x_threshold
        self.lowpass = lp
        self.sos = lp.sos(self.dt)
        self.edge = 0 if lp.cutoff_hz is None else int(math.ceil(3.0 / (lp.cutoff_hz * self.dt)))
        self.batch = int(batch)
        lag_list: list[DiscreteFilter | None] = [None] * E if lags is None or mode != "phi" else list(lags)
        if len(lag_list) != E:
            raise ValueError(f"lags must have one entry per episode ({E}), got {len(lag_list)}")
        #: ``(E,)`` whether the episode has an estimator lag (a ``phi_lag`` source).
        self.has_lag = np.array([lag is not None for lag in lag_list], dtype=bool)
        if mode == "params":
            self.sources: tuple[str, ...] = ("torque",)
        else:
            self.sources = ("phi", "phi_lag", "torque") if self.has_lag.any() else ("phi", "torque")
        self._lag_b: NDArray[np.float64] | None = None
        self._lag_a: NDArray[np.float64] | None = None
        self._lag_z: NDArray[np.float64] | None = None
        self._lag_groups: list[tuple[NDArray[np.intp] | slice, tuple[float, ...], tuple[float, ...]]] | None = None
        self._lag_zi: list[NDArray[np.float64]] = []
        if self.has_lag.any():
            # scipy's lfilter (direct form II transposed): b, a zero padded to one length and divided by a[0]; a
            # longer common length only adds exact zero terms, so every episode filters as lfilter alone would
            n = max(max(len(f.a), len(f.b)) for f in lag_list if f is not None)
            b = np.zeros((n, E))
            a = np.zeros((n, E))
            a[0] = 1.0
            for e, f in enumerate(lag_list):
                if f is None:
                    continue  # b = 0: its phi_lag columns stay zero (and are never solved)
                fb, fa = np.asarray(f.b, dtype=np.float64), np.asarray(f.a, dtype=np.float64)
                b[: len(fb), e] = fb
                a[: len(fa), e] = fa
                a0 = a[0, e]
                b[:, e] /= a0
                a[:, e] /= a0
            self._lag_b, self._lag_a = b[:, :, None], a[:, :, None]
            self._lag_z = np.zeros((n - 1, E, _LAG_IN.size))
            # few distinct filters (a sweep over gains shares the poles; a single episode has one): scipy's lfilter
            # once per filter on its episodes, its state kept between windows; many: one recursion for all (both
            # give lfilter's numbers)
            by_filter: dict[tuple[tuple[float, ...], tuple[float, ...]], list[int]] = {}
            for e, f in enumerate(lag_list):
                if f is not None:
                    by_filter.setdefault((tuple(f.b), tuple(f.a)), []).append(e)
            if len(by_filter) <= _LFILTER_GROUPS:
                self._lag_groups = []
                for (gb, ga), m in by_filter.items():
                    members = np.array(m, dtype=np.intp)
                    rows: NDArray[np.intp] | slice = members
                    if members.size == members[-1] - members[0] + 1:  # a run of episodes: a view, no copy
                        rows = slice(int(members[0]), int(members[-1]) + 1)
                    self._lag_groups.append((rows, gb, ga))
                    nz = max(len(gb), len(ga)) - 1
                    self._lag_zi.append(np.zeros((members.size, _LAG_IN.size, nz)))
        self._width = _COL_BL + 2 if self._lag_b is not None else _COL_YL
        # episode-major, time-last buffers (E, channel, step): every elementwise operation, the filters and the
        # products run along contiguous time rows, and an episode's regressor block (p, steps) is already A^T.
        # The raw steps are kept until they are accumulated: the filters, regressor and products run once per
        # accumulation window (steps acc .. ready - 1), never on a block that would have to be re-cut.
        self._cap = self.edge + _BUFFER_BLOCKS * self.batch
        self._state = np.zeros((E, 4, self._cap + 1))  # measured (q, qd) before step base + j at column j
        self._inputs = np.zeros((E, 4, self._cap))  # (tau, phi_hat) of step base + j at column j
        self._base = 0  # first step held in the buffers
        self._nbuf = 0  # steps of the current block pushed
        self._k = 0  # steps pushed
        self._nflush = 0  # blocks completed
        self._acc = 0  # first step not yet accumulated
        self._zi: NDArray[np.float64] | None = None
        self._raw = np.empty((E, _RAW_N, self.batch))  # reused per full-length window
        self._table = np.empty((E, self._width, self.batch))
        self._closed = False
        self._solved: dict[str, tuple[NDArray[np.float64], NDArray[np.bool_], NDArray[np.float64]]] = {}
        #: ``(E,)`` steps each episode has run (its ``n_steps`` until :meth:`end` says otherwise).
        self.ends = self.n_steps.copy()
        self._ended_early = False
        sizes = [c.stop - c.start for c in ROW_COLUMNS]
        self._G = {s: [np.zeros((E, p, p)) for p in sizes] for s in self.sources}
        self._h = {s: [np.zeros((E, p)) for p in sizes] for s in self.sources}
        self._bb = {s: np.zeros((E, 2)) for s in self.sources}
        self._n = {s: np.zeros(E, dtype=np.int64) for s in self.sources}
        self._n_rec = int(self.n_steps.max()) // self.record_every
        self._rec = np.full((E, self._n_rec, 12), np.nan)  # relative error at steps every-1, 2 every-1, ...
        #: ``(E, 12)`` ``"params"``: each law's final estimate (set by the caller when the episode ends).
        self.final_params = np.full((E, 12), np.nan)

    # -- feeding ------------------------------------------------------------------------------------------
    def start(self, q: ArrayLike, qd: ArrayLike) -> None:
        """The measured state ``(E, 2)`` [rad, rad/s] of every episode before the first step."""
        j = self._k - self._base
        self._state[:, 0:2, j] = q
        self._state[:, 2:4, j] = qd

    def room(self) -> int:
        """Steps :meth:`push_block` takes before the next flush."""
        return self.batch - self._nbuf

    def push(
        self, q: ArrayLike, qd: ArrayLike, tau: ArrayLike, phi_hat: ArrayLike, params: ArrayLike | None = None
    ) -> None:
        """One control step of every episode: measured state after it, applied torque [N m] and ``phi_hat`` [N m]
        of it, ``(E, 2)`` each; ``params`` ``(E, 12)``: ``"params"`` mode, the laws' estimates (read at recording
        instants only, see :meth:`record_params`). Only copies into the step buffers."""
        if self._closed:
            raise RuntimeError("BatchIdentification is closed")
        k = self._k
        if params is not None:
            self.record_params(k, params)
        j = k - self._base
        st = self._state[:, :, j + 1]
        st[:, 0:2] = q
        st[:, 2:4] = qd
        io = self._inputs[:, :, j]
        io[:, 0:2] = tau
        io[:, 2:4] = phi_hat
        if self._ended_early:  # rows after an episode's end: zeros (never used, kept finite)
            gone = self.ends <= k
            st[gone] = 0.0
            io[gone] = 0.0
        self._nbuf += 1
        self._k = k + 1
        if self._nbuf == self.batch:
            self._flush()

    def push_block(
        self, q: ArrayLike, qd: ArrayLike, tau: ArrayLike, phi_hat: ArrayLike, params: ArrayLike | None = None
    ) -> None:
        """``m`` consecutive steps of every episode at once (``(m, E, 2)`` arrays, ``params`` ``(m, E, 12)``): the
        same as ``m`` calls of :meth:`push`. The block may cross flushes."""
        if self._closed:
            raise RuntimeError("BatchIdentification is closed")
        arrays = [np.asarray(v, dtype=np.float64) for v in (q, qd, tau, phi_hat)]
        m = int(arrays[0].shape[0])
        if params is not None:
            par = np.asarray(params, dtype=np.float64)
            every = self.record_every
            for j in range(-(self._k + 1) % every, m, every):  # the recording instants of the block
                self.record_params(self._k + j, par[j])
        done = 0
        while done < m:
            step = min(m - done, self.room())
            lo, hi = done, done + step
            i = self._k - self._base
            st = self._state[:, :, i + 1 : i + 1 + step]
            io = self._inputs[:, :, i : i + step]
            for dst, src in ((st[:, 0:2], arrays[0]), (st[:, 2:4], arrays[1]), (io[:, 0:2], arrays[2])):
                dst[...] = src[lo:hi].transpose(1, 2, 0)
            io[:, 2:4] = arrays[3][lo:hi].transpose(1, 2, 0)
            if self._ended_early:  # rows after an episode's end: zeros (never used, kept finite)
                gone = ((self._k + np.arange(step))[None, :] >= self.ends[:, None])[:, None, :]
                st[...] = np.where(gone, 0.0, st)
                io[...] = np.where(gone, 0.0, io)
            self._nbuf += step
            self._k += step
            done = hi
            if self._nbuf == self.batch:
                self._flush()

    def record_params(self, k: int, params: ArrayLike) -> None:
        """``"params"`` mode: the laws' estimates ``(E, 12)`` at step ``k`` (recorded when ``(k + 1)`` is a multiple
        of ``record_every``, ignored otherwise)."""
        if self.mode != "params":
            raise ValueError("record_params is for mode 'params'")
        if (k + 1) % self.record_every:
            return
        i = (k + 1) // self.record_every - 1
        if 0 <= i < self._n_rec:
            p = np.asarray(params, dtype=np.float64).reshape(self.n_episodes, 12)
            self._rec[:, i] = (p - self.true) / self._abs_true

    def end(self, episodes: ArrayLike, steps: int | ArrayLike) -> None:
        """Episodes ``episodes`` (indices) ended after ``steps`` steps: their later rows are ignored. Must come
        before the rows of their last ``edge`` steps are accumulated (the lockstep harness says it at once)."""
        idx = np.asarray(episodes, dtype=np.intp).reshape(-1)
        s = np.broadcast_to(np.asarray(steps, dtype=np.int64), idx.shape)
        if idx.size == 0:
            return
        if np.any((s < self.ends[idx]) & (np.maximum(s - self.edge, 0) < self._acc)):
            raise ValueError("BatchIdentification.end: samples after those episodes' ends are already accumulated")
        self.ends[idx] = np.minimum(self.ends[idx], s)
        self._ended_early = bool(np.any(self.ends < self.n_steps))

    def close(self) -> None:
        """After the last step: complete the partial block with zero steps and flush it (the rows after each
        episode's end, and its last ``edge`` samples, stay out, as in ``build_regression``). Idempotent."""
        if self._closed:
            return
        self._closed = True
        m = self._nbuf
        if m == 0:
            return
        j = self._k - self._base
        pad = self.batch - m
        self._state[:, :, j + 1 : j + 1 + pad] = 0.0
        self._inputs[:, :, j : j + pad] = 0.0
        self._nbuf = self.batch
        self._flush()

    # -- per block ----------------------------------------------------------------------------------------
    def _lag_filter(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """Each episode's lag filter along the last (time) axis of ``x`` ``(E, 9, L)``, state carried over: scipy's
        ``lfilter`` per group of episodes with one filter, or for many filters its recursion term by term
        (``y = z_0 + b_0 x``, ``z_j = z_{j+1} + b_{j+1} x - a_{j+1} y``), so the numbers are lfilter's; one time
        loop for all episodes, each with its own coefficients."""
        b, a, z = self._lag_b, self._lag_a, self._lag_z
        assert b is not None and a is not None and z is not None
        n = b.shape[0]
        if self._lag_groups is not None:
            rows0 = self._lag_groups[0][0]
            whole = len(self._lag_groups) == 1 and isinstance(rows0, slice) and rows0 == slice(0, self.n_episodes)
            y = None if whole else np.zeros_like(x)  # episodes without a lag: zeros (never solved)
            for g, (rows, fb, fa) in enumerate(self._lag_groups):
                zi = self._lag_zi[g]
                if zi.shape[-1] == 0:
                    yg = signal.lfilter(fb, fa, x[rows], axis=-1)
                else:
                    yg, self._lag_zi[g] = signal.lfilter(fb, fa, x[rows], axis=-1, zi=zi)
                if y is None:
                    return np.asarray(yg)
                y[rows] = yg
            assert y is not None
            return y
        if n == 1:
            return x * b[0][:, :, None]
        xt = x.transpose(2, 0, 1)  # (L, E, 9): the recursion steps through time
        xb = [xt * b[j] for j in range(n)]  # the products b_j x of every step at once
        y = np.empty_like(xt)
        for t in range(xt.shape[0]):
            yn = y[t]
            np.add(z[0], xb[0][t], out=yn)
            for j in range(n - 2):
                z[j] = z[j + 1] + xb[j + 1][t] - yn * a[j + 1]
            z[n - 2] = xb[n - 1][t] - yn * a[n - 1]
        return y.transpose(1, 2, 0)

    def _flush(self) -> None:
        """A block of ``batch`` steps is complete: accumulate the samples that now have ``edge`` newer ones
        (build_regression's end trim), record the estimate, and make room in the buffers for the next block."""
        B = self.batch
        if self._nbuf != B:
            return
        self._nbuf = 0
        self._nflush += 1
        ready = self._nflush * B - self.edge
        if ready > self._acc:
            self._accumulate(self._samples(self._acc, ready), self._acc)
            self._acc = ready
        if self.mode == "phi":
            self._record_estimates()
        keep = min(self._acc, self._k)  # the state before step keep onwards is still needed
        if self._k - self._base + B > self._cap:  # the next block does not fit: move the kept steps to the front
            j0, j1 = keep - self._base, self._k - self._base
            self._state[:, :, : j1 - j0 + 1] = self._state[:, :, j0 : j1 + 1]
            self._inputs[:, :, : j1 - j0] = self._inputs[:, :, j0:j1]
            self._base = keep

    def _samples(self, lo: int, hi: int) -> NDArray[np.float64]:
        """The sample table of steps ``lo .. hi - 1`` ``(E, C, hi - lo)`` (columns ``_COL_*``): midpoints, the causal
        low-pass (its state carried from the previous window; steady state at each episode's first sample), the
        packed regressor, the right-hand sides and ``X``, with a lag filter its filtered regressor and ``phi_hat +
        H[qdd]``."""
        E, L = self.n_episodes, hi - lo
        j = lo - self._base
        S = self._state[:, :, j : j + L + 1]
        raw = self._raw if L == self.batch else np.empty((E, _RAW_N, L))
        mid = raw[:, _RAW_Q2:_RAW_QDD]
        np.add(S[:, 1:4, :-1], S[:, 1:4, 1:], out=mid)
        mid *= 0.5  # midpoint q2, qd
        qdd = raw[:, _RAW_QDD:_RAW_TAU]
        np.subtract(S[:, 2:4, 1:], S[:, 2:4, :-1], out=qdd)
        qdd /= self.dt  # average acceleration of the step
        raw[:, _RAW_TAU:] = self._inputs[:, :, j : j + L]
        if not np.isfinite(raw).all():
            np.nan_to_num(raw, copy=False)
        if self.sos is None:
            Fs = raw
        else:
            if self._zi is None:  # steady state at each episode's first sample
                self._zi = signal.sosfilt_zi(self.sos)[:, None, None, :] * raw[None, :, :, 0:1]
            Fs, self._zi = signal.sosfilt(self.sos, raw, axis=-1, zi=self._zi)
        tauF, phF, qddF = Fs[:, _RAW_TAU:_RAW_PHI], Fs[:, _RAW_PHI:], Fs[:, _RAW_QDD:_RAW_TAU]
        P = self._table if L == self.batch else np.empty((E, self._width, L))
        _packed_regressor_rows(Fs[:, _RAW_Q2], Fs[:, _RAW_QD], Fs[:, _RAW_QD + 1], qddF, P[:, _COL_Y:_COL_TAU])
        P[:, _COL_TAU:_COL_BPHI] = tauF
        np.add(phF, qddF, out=P[:, _COL_BPHI:_COL_X])
        X = P[:, _COL_X:_COL_YL]
        np.subtract(phF, tauF, out=X)
        X += qddF
        if self._lag_b is not None:
            yl = self._lag_filter(P[:, _LAG_IN])  # the nine distinct columns (E, 9, L)
            YL = P[:, _COL_YL:_COL_BL]
            YL[:, 0:7] = yl[:, 0:7]
            YL[:, 7:10] = yl[:, 0:3]
            YL[:, 10:12] = yl[:, 7:9]
            np.add(phF, yl[:, 0:3:2], out=P[:, _COL_BL : _COL_BL + 2])  # H[qdd]: the filtered columns 0 and 2
        return P

    def _accumulate(self, W: NDArray[np.float64], lo: int) -> None:
        """Add the samples of steps ``lo .. lo + L - 1`` (``W`` ``(E, C, L)``) to every episode's equations."""
        L = W.shape[-1]
        idx = np.arange(lo, lo + L)
        tmid = (idx + 0.5) * self.dt
        sel = (tmid[None, :] >= self.transient[:, None]) & (idx[None, :] < (self.ends - self.edge)[:, None])
        if not sel.any():
            return
        if "torque" in self._G:  # IDIM needs no regime: every step after the transient (as identify)
            self._add(W[:, :_COL_BPHI], sel, [("torque", _COL_Y, _COL_TAU)])
        if self.mode != "phi":
            return
        if self.x_threshold is not None:
            sel = sel & np.all(np.abs(W[:, _COL_X:_COL_YL]) <= self.x_threshold, axis=1)
        if not sel.any():
            return
        srcs = [("phi", _COL_Y, _COL_BPHI)]
        if "phi_lag" in self._G:
            srcs.append(("phi_lag", _COL_YL, _COL_BL))
        self._add(W, sel, srcs)

    def _add(self, W: NDArray[np.float64], sel: NDArray[np.bool_], sources: Sequence[tuple[str, int, int]]) -> None:
        """Add the selected samples of the window ``W`` ``(E, C, L)`` to the equations of every episode, for each
        ``(source, regressor column, right-hand side column)`` of ``sources`` (all with the same selection ``sel``
        ``(E, L)``): ``G += A^T A``, ``h += A^T b``, ``bb += b^T b`` per joint row, ``A`` the episode's selected
        regressor rows in time order.

        Stacked over the episodes with the same number of selected samples (one stack in a window where all are
        selected: ``W`` itself), each episode's matrices laid out as :class:`RowNormalEquations` gets them (``A^T``
        C-contiguous, ``b`` a column of the ``(n, 2)`` right-hand sides): every product is then the very BLAS call
        of the single-episode code, so the sums are bitwise the same and an episode never depends on the others
        (zero-padding the shorter ones instead would change how BLAS groups the terms of ``A^T b``). The selected
        samples of all episodes are gathered in one boolean-mask copy (episode by episode, channels, then time),
        whose per-episode pieces are already those contiguous stacks."""
        E, C, L = W.shape
        nsel = sel.sum(axis=1)
        stacks: list[tuple[NDArray[np.intp] | None, NDArray[np.float64]]] = []
        if bool((nsel == L).all()):
            stacks.append((None, W))  # every episode, no copy
        else:
            flat = W[np.broadcast_to(sel[:, None, :], W.shape)]  # each episode's (C, n_e) selected samples in turn
            some = np.flatnonzero(nsel)
            counts = nsel[some]
            start = np.zeros(some.size, dtype=np.intp)
            np.cumsum(C * counts[:-1], out=start[1:])
            groups = np.unique(counts)
            for c in groups.tolist():
                j = np.flatnonzero(counts == c)
                if groups.size == 1:
                    X = flat.reshape(j.size, C, c)
                else:
                    X = np.take(flat, start[j][:, None] + np.arange(C * c)).reshape(j.size, C, c)
                stacks.append((some[j], X))
        for source, ycol, bcol in sources:
            G, h, bb = self._G[source], self._h[source], self._bb[source]
            for idx, X in stacks:
                Bc = np.ascontiguousarray(X[:, bcol : bcol + 2].transpose(0, 2, 1))  # (g, c, 2)
                for r, cs in enumerate(ROW_COLUMNS):
                    At = X[:, ycol + cs.start : ycol + cs.stop]  # (g, p, c): A^T of each episode
                    b = Bc[:, :, r : r + 1]
                    dG = np.matmul(At, At.transpose(0, 2, 1))  # one buffer: BLAS syrk, as A.T @ A
                    dh = np.matmul(At, b)[:, :, 0]
                    dbb = np.matmul(Bc[:, None, :, r], b)[:, 0, 0]
                    if idx is None:
                        G[r] += dG
                        h[r] += dh
                        bb[:, r] += dbb
                    else:
                        G[r][idx] += dG
                        h[r][idx] += dh
                        bb[idx, r] += dbb
            self._n[source] += nsel

    def _quick_solve(self, source: str) -> NDArray[np.float64]:
        """:meth:`RowNormalEquations.quick_solve` of every episode ``(E, 12)``: one stacked solve per row."""
        E = self.n_episodes
        p = np.full((E, 12), np.nan)
        n = self._n[source]
        for r, c in enumerate(ROW_COLUMNS):
            G, h = self._G[source][r], self._h[source][r]
            d = np.sqrt(np.maximum(np.diagonal(G, axis1=1, axis2=2), 0.0))
            ok = (n >= G.shape[-1]) & np.all(d > 0, axis=1)
            i = np.flatnonzero(ok)
            if i.size == 0:
                continue
            dd = d[i]
            Gs = G[i] / dd[:, :, None] / dd[:, None, :]
            rhs = h[i] / dd
            x = _solve_stack(Gs, rhs)
            p[i, c] = x / dd
        return p

    def _record_estimates(self) -> None:
        """``"phi"``: the estimate after this flush is the recorded one until the next flush (steps ``f B - 1``
        .. ``(f + 1) B - 2``, ``f`` flushes done): one stacked solve, written for all those recording instants."""
        f, B, every = self._nflush, self.batch, self.record_every
        lo = min(-(-f * B // every) - 1, self._n_rec)
        hi = min(-(-(f + 1) * B // every) - 1, self._n_rec)
        if hi <= lo:
            return
        est = self._quick_solve("phi")
        self._rec[:, lo:hi] = ((est - self.true) / self._abs_true)[:, None, :]

    # -- results ------------------------------------------------------------------------------------------
    def rel_err_of(self, e: int) -> NDArray[np.float64]:
        """Episode ``e``'s recorded signed relative error ``(n_steps, 12)``, NaN between recording instants and
        after the steps pushed (and after its end)."""
        out = np.full((int(self.n_steps[e]), 12), np.nan)
        n = int(min(self.n_steps[e], self.ends[e], self._k))
        c = n // self.record_every
        if c:
            out[self.record_every - 1 : c * self.record_every : self.record_every] = self._rec[e, :c]
        return out

    def solution(self, source: str, e: int) -> Solution:
        """Episode ``e``'s solve of ``source`` (:meth:`RowNormalEquations.solve` with the true coefficients as
        scale), after :meth:`close`: all episodes are solved at once (:func:`solve_rows`) the first time."""
        self.close()
        if source not in self._solved:
            E = self.n_episodes
            p, ident, cond = np.full((E, 12), np.nan), np.zeros((E, 12), dtype=bool), np.full((E, 2), np.nan)
            sc = np.abs(self.true)
            n = self._n[source]
            for r, c in enumerate(ROW_COLUMNS):
                p[:, c], ident[:, c], cond[:, r] = solve_rows(
                    self._G[source][r], self._h[source][r], self._bb[source][:, r], n, sc[:, c]
                )
            self._solved[source] = (p, ident, cond)
        p, ident, cond = self._solved[source]
        return Solution(p[e].copy(), ident[e].copy(), cond[e].copy(), int(self._n[source][e]))

    def summary(self, e: int, steps: int, t: ArrayLike, estimate: ArrayLike | None = None) -> dict[str, Any]:
        """Episode ``e``'s final solve: the summary :func:`eval.metrics.identification_metrics` turns into metrics
        (closes the batch first).

        Args:
            steps: steps it ran; t: ``(steps,)`` time after each step [s]; estimate: ``"params"``: the law's final
                estimate ``(12,)`` (default :attr:`final_params`).
        """
        self.close()
        sols = {s: self.solution(s, e) for s in self.sources if s != "phi_lag" or self.has_lag[e]}
        true, abs_true = self.true[e], self._abs_true[e]
        if self.mode == "params":
            est = np.asarray(self.final_params[e] if estimate is None else estimate, dtype=np.float64).reshape(12)
            anchor = sols["torque"]
            ident, cond = anchor.identifiable, anchor.condition
        else:
            head = sols["phi"]
            est, ident, cond = head.p, head.identifiable, head.condition
        est = np.where(ident, est, np.nan)
        rel_final = (est - true) / abs_true
        tt = np.asarray(t, dtype=np.float64)[:steps]
        # the rows of rel_err_of(e)[:steps] with a finite entry after the transient: recording instants only
        every = self.record_every
        c = int(min(self.n_steps[e], self.ends[e], self._k, steps, tt.size)) // every
        rec = self._rec[e, :c]
        at = np.arange(every - 1, c * every, every)
        rows = np.flatnonzero((tt[at] > self.transient[e]) & np.any(np.isfinite(rec), axis=1))
        masked = np.where(ident[None, :], rec[rows], np.nan) if rows.size else np.full((0, 12), np.nan)
        over_time = _row_group_errors(masked) if rows.size else np.full((0, 2), np.nan)
        out: dict[str, Any] = {
            "mode": self.mode,
            "estimate": est,
            "true": true.copy(),
            "rel_err": rel_final,
            "identifiable": ident.copy(),
            "condition": cond.copy(),
            "group_final": group_error(rel_final),
            "group_mean": tuple(float(np.nanmean(c)) if np.any(np.isfinite(c)) else math.nan for c in over_time.T)
            if over_time.size
            else (math.nan, math.nan),
        }
        for s in ("phi_lag", "torque"):
            sol = sols.get(s)
            if sol is not None and self.mode == "phi":
                out[f"group_{s}"] = group_error((sol.p - true) / abs_true)
            else:
                out[f"group_{s}"] = (math.nan, math.nan)
        return out

    def episode(self, e: int) -> EpisodeIdentification:
        """Episode ``e``'s one-episode view (``mode``, ``true``, ``rel_err``, ``finish``) for
        :func:`eval.harness.finish_episode`; it is fed through this batch."""
        return EpisodeIdentification._view(self, e)


class EpisodeIdentification:
    """Identification accuracy of one episode, recorded online by the evaluation harness.

    The one-episode form of :class:`BatchIdentification` (a batch of one, fed step by step by
    :func:`eval.lockstep.run_episode`), or, from :meth:`BatchIdentification.episode`, the view of one episode of a
    lockstep batch (then fed through the batch: its ``push`` methods refuse).

    Two modes:

    * ``"params"``: the law estimates the 12 coefficients itself (``regressor``, ``slotine-li``:
      ``param_estimate()``); the estimate is read every ``record_every`` steps. The episode's identifiability
      (which coefficients its motion excites) comes from the torque regression (IDIM) of the same episode.
    * ``"phi"``: the law estimates ``phi = tau - qdd`` (``rfac``, ``tdc``, ``adrc``, hybrids through their base);
      the streaming regression of :class:`OnlineIdentifier` on ``phi_hat + qdd`` (eq. 25, the headline), the
      lag-modelled ``phi_lag`` (when ``lag`` is given: ``rfac``) and the applied torque (IDIM-LS, the anchor) on the
      episode's samples, solving the ``phi`` source every ``record_every`` steps (:meth:`RowNormalEquations.quick_solve`:
      the samples accumulated so far, i.e. up to one batch plus the filter's edge length, 0.25 s at 1 kHz, behind).

    :func:`identification_mode` says which mode a policy gets.

    Args:
        n_steps: the episode's step count (size of the recorded arrays).
        dt: control step [s]; true: the true 12 coefficients; transient: start of the samples [s].
        mode: one of :data:`MODES`; param_fn: ``() -> (12,)`` the law's current estimate (``"params"``).
        lag: the estimator lag filter (``"phi"`` only; None: no ``phi_lag`` source).
        record_every: decimation of the recorded estimate [steps] (10 ms at 1 kHz by default).
        lowpass, x_threshold: as :class:`OnlineIdentifier` (identify's defaults, causal).
    """

    def __init__(
        self,
        n_steps: int,
        dt: float,
        true: ArrayLike,
        transient: float,
        mode: str,
        *,
        param_fn: Callable[[], ArrayLike] | None = None,
        lag: DiscreteFilter | None = None,
        record_every: int = 10,
        lowpass: LowPass | None = None,
        x_threshold: float | None = 0.5,
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if mode == "params" and param_fn is None:
            raise ValueError("mode 'params' needs param_fn")
        batch = BatchIdentification(
            [int(n_steps)],
            dt,
            np.asarray(true, dtype=np.float64).reshape(1, 12),
            transient,
            mode,
            lags=[lag] if mode == "phi" else None,
            record_every=record_every,
            lowpass=lowpass,
            x_threshold=x_threshold,
        )
        self._bind(batch, 0, param_fn, own=True)

    @classmethod
    def _view(cls, batch: BatchIdentification, e: int) -> EpisodeIdentification:
        self = cls.__new__(cls)
        self._bind(batch, int(e), None, own=False)
        return self

    def _bind(self, batch: BatchIdentification, e: int, param_fn: Callable[[], ArrayLike] | None, *, own: bool) -> None:
        self.batch = batch
        self.index = e
        self.param_fn = param_fn
        self._own = own
        self.mode = batch.mode
        self.true = batch.true[e].copy()
        self.dt = batch.dt
        self.transient = float(batch.transient[e])
        self.record_every = batch.record_every

    @property
    def rel_err(self) -> NDArray[np.float64]:
        """``(n_steps, 12)`` signed relative error of the estimate, NaN between recording instants."""
        return self.batch.rel_err_of(self.index)

    def _fed_here(self) -> None:
        if not self._own:
            raise TypeError("this episode is fed through its BatchIdentification (a lockstep batch)")

    def start(self, q: ArrayLike, qd: ArrayLike) -> None:
        """The measured state [rad, rad/s] before the first step."""
        self._fed_here()
        self.batch.start(np.reshape(q, (1, 2)), np.reshape(qd, (1, 2)))

    def push(self, k: int, q: ArrayLike, qd: ArrayLike, tau: ArrayLike, phi_hat: ArrayLike) -> None:
        """Step ``k`` done: measured state after it, applied torque [N m], the law's ``phi_hat`` of it [N m]."""
        self._fed_here()
        b = self.batch
        if b.mode == "params" and (k + 1) % b.record_every == 0:
            assert self.param_fn is not None
            b.record_params(k, self.param_fn())
        b.push(q, qd, tau, phi_hat)

    def push_block(
        self,
        k0: int,
        q: ArrayLike,
        qd: ArrayLike,
        tau: ArrayLike,
        phi_hat: ArrayLike,
        params: ArrayLike | None = None,
    ) -> None:
        """Steps ``k0 .. k0 + m - 1`` at once (rows of ``(m, 2)`` arrays), equal to ``m`` calls of :meth:`push`.

        In ``"params"`` mode ``params`` holds the law's estimate ``(m, 12)`` recorded at each step (only the rows at
        recording instants are read); ``param_fn`` is not called.
        """
        self._fed_here()
        b = self.batch
        if k0 != b._k:
            raise ValueError(f"push_block: step {k0} given, but {b._k} steps were pushed")
        if b.mode == "params" and params is None:
            raise ValueError("mode 'params' needs params in push_block")
        q = np.asarray(q, dtype=np.float64)
        b.push_block(
            q[:, None],
            np.asarray(qd, dtype=np.float64)[:, None],
            np.asarray(tau, dtype=np.float64)[:, None],
            np.asarray(phi_hat, dtype=np.float64)[:, None],
            None if params is None else np.asarray(params, dtype=np.float64)[:, None],
        )

    def finish(self, steps: int, t: ArrayLike) -> dict[str, Any]:
        """Final solve; returns the summary :func:`eval.metrics.identification_metrics` turns into metrics.

        Args:
            steps: steps actually run; t: ``(steps,)`` time after each step [s].
        """
        b = self.batch
        if self._own:
            b.end([self.index], int(steps))
        estimate = None
        if b.mode == "params" and self.param_fn is not None:
            estimate = self.param_fn()
        return b.summary(self.index, int(steps), t, estimate)

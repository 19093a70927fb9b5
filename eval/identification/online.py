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
from .signals import DiscreteFilter, LowPass

__all__ = [
    "IDENT_RCOND",
    "IDENT_LOADING",
    "IDENT_MIN_SHARE",
    "RowNormalEquations",
    "Solution",
    "OnlineIdentifier",
    "EpisodeIdentification",
    "MODES",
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
        for row, cols in enumerate(_ROWS):
            G, h = self.G[row], self.h[row]
            nc = len(cols)
            if self.n < nc:
                continue
            d = np.sqrt(np.maximum(np.diag(G), 0.0))
            live = d > 0
            excited = live.copy()
            if sc is not None:
                excited &= d * sc[cols] >= min_share * math.sqrt(max(float(self.bb[row]), 0.0))
            if not live.any():
                cond[row] = math.inf
                continue
            ds = np.where(live, d, 1.0)
            Gs = G / ds[:, None] / ds[None, :]
            Gs[~live, :] = 0.0
            Gs[:, ~live] = 0.0
            w, V = np.linalg.eigh(Gs)
            s = np.sqrt(np.maximum(w, 0.0))
            smax = float(s[-1])
            if smax <= 0:
                cond[row] = math.inf
                continue
            cond[row] = smax / float(s[0]) if s[0] > 0 else math.inf
            good = s > rcond * smax
            ok = excited.copy()
            weak = V[:, ~good]
            if weak.size:
                ok &= ~np.any(np.abs(weak) >= loading, axis=1)
            Vg = V[:, good]
            x = Vg @ ((Vg.T @ (h / ds)) / w[good])
            est = x / ds
            est[~ok] = np.nan
            p[cols] = est
            ident[cols] = ok
        return Solution(p, ident, cond, self.n)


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


#: Identification modes of :class:`EpisodeIdentification`: the law's own coefficient estimates, or regression
#: on the law's ``phi_hat``.
MODES: tuple[str, ...] = ("params", "phi")


class EpisodeIdentification:
    """Identification accuracy of one episode, recorded online by the evaluation harness.

    Two modes:

    * ``"params"``: the law estimates the 12 coefficients itself (``regressor``, ``slotine-li``:
      ``param_estimate()``); the estimate is read every ``record_every`` steps. The episode's identifiability
      (which coefficients its motion excites) comes from the torque regression (IDIM) of the same episode.
    * ``"phi"``: the law estimates ``phi = tau - qdd`` (``rfac``, ``tdc``, ``adrc``, hybrids through their base);
      an :class:`OnlineIdentifier` regresses ``phi_hat + qdd`` (eq. 25, the headline), the lag-modelled
      ``phi_lag`` (when ``lag`` is given: ``rfac``) and the applied torque (IDIM-LS, the anchor) on the
      episode's samples, solving the ``phi`` source every ``record_every`` steps (:meth:`RowNormalEquations.quick_solve`:
      the samples accumulated so far, i.e. up to one batch plus the filter's edge length, 0.25 s at 1 kHz, behind).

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
        self.mode = mode
        self.true = np.asarray(true, dtype=np.float64).reshape(12)
        self.param_fn = param_fn
        self.record_every = max(1, int(record_every))
        self.transient = float(transient)
        self.dt = float(dt)
        sources: tuple[str, ...] = ("torque",) if mode == "params" else ("phi", "phi_lag", "torque")
        self.ident = OnlineIdentifier(
            dt, lowpass, lag if mode == "phi" else None, transient, x_threshold, sources=sources
        )
        #: ``(n_steps, 12)`` signed relative error of the estimate, NaN between recording instants.
        self.rel_err = np.full((int(n_steps), 12), np.nan)
        self._abs_true = np.where(self.true != 0, np.abs(self.true), np.nan)

    def start(self, q: ArrayLike, qd: ArrayLike) -> None:
        """The measured state [rad, rad/s] before the first step."""
        self.ident.start(q, qd)

    def _estimate_now(self) -> NDArray[np.float64]:
        if self.mode == "params":
            assert self.param_fn is not None
            return np.asarray(self.param_fn(), dtype=np.float64).reshape(12)
        return self.ident.eqs["phi"].quick_solve()

    def push(self, k: int, q: ArrayLike, qd: ArrayLike, tau: ArrayLike, phi_hat: ArrayLike) -> None:
        """Step ``k`` done: measured state after it, applied torque [N m], the law's ``phi_hat`` of it [N m]."""
        self.ident.push(q, qd, tau, phi_hat)
        if (k + 1) % self.record_every == 0:
            self.rel_err[k] = (self._estimate_now() - self.true) / self._abs_true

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

        The block may cross flushes of the identifier. In ``"params"`` mode ``params`` holds the law's estimate
        ``(m, 12)`` recorded at each step (only the rows at recording instants are read); ``param_fn`` is not called.
        """
        q = np.asarray(q, dtype=np.float64)
        qd = np.asarray(qd, dtype=np.float64)
        tau = np.asarray(tau, dtype=np.float64)
        phi_hat = np.asarray(phi_hat, dtype=np.float64)
        m = q.shape[0]
        every = self.record_every
        done = 0
        while done < m:
            step = min(m - done, self.ident.room())
            lo, hi = done, done + step
            rec = [j for j in range(lo, hi) if (k0 + j + 1) % every == 0]
            if self.mode == "phi" and rec:  # estimates before this block's flush (if any) ...
                before = self.ident.eqs["phi"].quick_solve()
            self.ident.push_block(q[lo:hi], qd[lo:hi], tau[lo:hi], phi_hat[lo:hi])
            for j in rec:
                if self.mode == "params":
                    if params is None:
                        raise ValueError("mode 'params' needs params in push_block")
                    est = np.asarray(np.asarray(params, dtype=np.float64)[j])
                elif j == hi - 1 and self.ident.room() == self.ident.batch:
                    est = self.ident.eqs["phi"].quick_solve()  # ... and after it, for the step that flushed
                else:
                    est = before
                self.rel_err[k0 + j] = (est - self.true) / self._abs_true
            done = hi

    def finish(self, steps: int, t: ArrayLike) -> dict[str, Any]:
        """Final solve; returns the summary :func:`eval.metrics.identification_metrics` turns into metrics.

        Args:
            steps: steps actually run; t: ``(steps,)`` time after each step [s].
        """
        sols = self.ident.finish(self.true)
        rel = self.rel_err[:steps]
        if self.mode == "params":
            est = self._estimate_now()
            anchor = sols["torque"]
            ident, cond = anchor.identifiable, anchor.condition
        else:
            head = sols["phi"]
            est, ident, cond = head.p, head.identifiable, head.condition
        est = np.where(ident, est, np.nan)
        rel_final = (est - self.true) / self._abs_true
        tt = np.asarray(t, dtype=np.float64)[:steps]
        rows = np.flatnonzero((tt > self.transient) & np.any(np.isfinite(rel), axis=1))
        masked = np.where(ident[None, :], rel[rows], np.nan) if rows.size else np.full((0, 12), np.nan)
        over_time = np.array([group_error(r) for r in masked]) if rows.size else np.full((0, 2), np.nan)
        out: dict[str, Any] = {
            "mode": self.mode,
            "estimate": est,
            "true": self.true.copy(),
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
                out[f"group_{s}"] = group_error((sol.p - self.true) / self._abs_true)
            else:
                out[f"group_{s}"] = (math.nan, math.nan)
        return out

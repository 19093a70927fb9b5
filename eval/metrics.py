"""Tracking, model-mismatch, actuation and cost metrics of one episode, and their aggregation over seeds.

Everything here is a pure function of recorded arrays, so it can be checked on synthetic data with known
answers. The recorded arrays of one episode (see :class:`eval.results.Trace`) are aligned per control step
``k``: ``t[k]`` is the time *after* step ``k`` [s], the errors are those of the state reached by step ``k``,
and ``tau``/``current``/``saturated``/``phi`` are what happened during step ``k``. ``phi_hat[k]`` is the
controller's estimate output by the ``predict`` call of step ``k``, compared with the env's true
``phi = tau - qdd`` of the same step (paper eq. 19-20: ``phi_tilde = phi_hat - phi``).

Metric keys (units in the name; "after the transient" = samples with ``t > transient``):

===============================  =======  ===============================================================
key                              shape    meaning
===============================  =======  ===============================================================
ee_rms_mm                        scalar   RMS Cartesian end-effector error after the transient [mm]
ee_max_mm                        scalar   max Cartesian error after the transient [mm]
ee_rms_mm_total                  scalar   RMS Cartesian error over the whole episode [mm]
ee_max_mm_total                  scalar   max Cartesian error over the whole episode [mm]
q_rms_rad                        (2,)     RMS joint error ``q - q_d`` after the transient [rad]
q_max_rad                        (2,)     max ``|q - q_d|`` after the transient [rad]
q_rms_rad_total                  (2,)     RMS joint error over the whole episode [rad]
q_max_rad_total                  (2,)     max joint error over the whole episode [rad]
phi_tilde_rms                    (2,)     RMS of ``phi_hat - phi`` after the transient [N m] (NaN: no estimate)
phi_tilde_rel                    (2,)     ``phi_tilde_rms / RMS(phi)`` after the transient [-]
phi_tilde_rms_final              (2,)     RMS of ``phi_hat - phi`` over the final trajectory period [N m]
model_tilde_rms                  (2,)     RMS of the law's own model-term mismatch after the transient [N m]:
                                          ``model_term - model_term_ref`` (``Y p_tilde``, ``W^T Z`` error, ...; the
                                          quantity of the paper's Fig. 8), or ``phi_hat - phi`` for laws whose model
                                          term has no true counterpart (NaN: no model term)
current_peak_a                   (2,)     peak ``|i|`` over the whole episode [A]
current_rms_a                    (2,)     RMS current over the whole episode [A]
current_chatter_a                scalar   current chatter after the transient: RMS over the steps of the norm of the
                                          change of the current vector from one control step to the next,
                                          ``sqrt(mean_k |i_k - i_(k-1)|^2)`` [A] (the control effort noise excites)
saturation_fraction              scalar   fraction of steps with at least one saturated motor [-]
compute_us                       scalar   mean wall time of one ``predict`` call [us]
diverged                         scalar   1.0 if the simulation diverged (episode cut short), else 0.0
ident_inertial_rel_err           scalar   identification: worst ``|p_hat - p| / |p|`` over the identifiable inertial
                                          coefficients (``INERTIAL`` of :mod:`eval.identification.estimators`) at the
                                          end of the episode [-] (NaN: the law identifies nothing, see below)
ident_viscous_rel_err            scalar   the same over the identifiable viscous coefficients f11, f22 [-]
ident_inertial_rel_err_mean      scalar   mean over the recording instants (every 10 ms) after the transient of the
                                          worst inertial error [-]
ident_viscous_rel_err_mean       scalar   the same for the viscous group [-]
ident_condition                  (2,)     condition number of each joint row's column-normalised regressor over the
                                          episode's samples [-] (inf: rank deficient, NaN: no samples)
ident_n_identifiable             scalar   number of the 12 coefficients the episode identifies
ident_inertial_rel_err_phi_lag   scalar   worst inertial error of the lag-modelled regression (``phi_lag``, rfac only)
                                          on the same episode [-] (NaN for the other laws)
ident_viscous_rel_err_phi_lag    scalar   the same for the viscous group [-]
ident_inertial_rel_err_torque    scalar   worst inertial error of the torque regression (IDIM-LS, the anchor) on the
                                          same episode [-] (laws that estimate ``phi`` only)
ident_viscous_rel_err_torque     scalar   the same for the viscous group [-]
ident_estimate                   (12,)    the final estimate of each coefficient (order of ``rfac_gym.COEFFICIENTS``;
                                          kg m^2, N m s/rad; NaN: not identifiable) [#coefficient]_
ident_true                       (12,)    the true coefficients of the simulated arm
ident_rel_err                    (12,)    signed relative error ``(p_hat - p) / |p|`` of each coefficient [-]
ident_identifiable               (12,)    1 if the episode identifies the coefficient, 0 if not, NaN: no estimate
===============================  =======  ===============================================================

.. [#coefficient] In the tidy CSV (``episodes.csv``) the ``joint`` column of a ``(12,)`` metric is the
   coefficient's position 1-12 in ``rfac_gym.COEFFICIENTS``.

Identification (the ``ident_*`` keys) follows the law: laws with their own coefficient estimates
(``regressor``, ``slotine-li``: ``param_estimate()``) are scored on those; laws that estimate ``phi`` (``rfac``,
``tdc``, ``adrc``, and hybrids through their base) on the online least squares of their ``phi_hat`` along the
episode (paper eq. 25, :mod:`eval.identification.online`), with the lag-modelled and the torque regressions
beside it. ``pd`` (no model), ``ctc`` (a fixed nominal model, nothing is estimated) and ``fat`` (its Fourier
weights approximate ``M(q(t))``, ``F`` and ``N`` as functions of *time*, with no map to the 12 coefficients
short of a second regression along the trajectory) identify nothing: every ``ident_*`` value is NaN (null in
JSON). A coefficient the episode does not excite (a singular value of the column-normalised regressor below
``IDENT_RCOND`` = 1e-3 of the largest, see :mod:`eval.identification.online`) is not identifiable: its
estimate and error are NaN and it is left out of the group errors.

Over seeds (:func:`aggregate`): the mean, a 95 % confidence interval of the mean (Student t, ``n - 1``
degrees of freedom; ``None`` for a single seed) and the worst case (the maximum: every metric here is
"smaller is better").
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "METRICS",
    "METRIC_UNITS",
    "episode_metrics",
    "aggregate",
    "rms",
    "current_chatter",
    "t_quantile",
    "mean_interval",
    "resolve_transient",
    "identification_metrics",
    "IDENT_KEYS",
]

#: Metric key -> (shape, unit, one-line description). The single source of truth for the metric names.
METRICS: dict[str, tuple[tuple[int, ...], str, str]] = {
    "ee_rms_mm": ((), "mm", "RMS Cartesian error after the transient"),
    "ee_max_mm": ((), "mm", "max Cartesian error after the transient"),
    "ee_rms_mm_total": ((), "mm", "RMS Cartesian error over the whole episode"),
    "ee_max_mm_total": ((), "mm", "max Cartesian error over the whole episode"),
    "q_rms_rad": ((2,), "rad", "RMS joint error after the transient"),
    "q_max_rad": ((2,), "rad", "max joint error after the transient"),
    "q_rms_rad_total": ((2,), "rad", "RMS joint error over the whole episode"),
    "q_max_rad_total": ((2,), "rad", "max joint error over the whole episode"),
    "phi_tilde_rms": ((2,), "N m", "RMS of phi_hat - phi after the transient"),
    "phi_tilde_rel": ((2,), "-", "RMS(phi_hat - phi) / RMS(phi) after the transient"),
    "phi_tilde_rms_final": ((2,), "N m", "RMS of phi_hat - phi over the final trajectory period"),
    "model_tilde_rms": ((2,), "N m", "RMS of the law's own model-term mismatch after the transient (Fig. 8)"),
    "current_peak_a": ((2,), "A", "peak |current| over the whole episode"),
    "current_rms_a": ((2,), "A", "RMS current over the whole episode"),
    "current_chatter_a": ((), "A", "RMS step-to-step change of the current vector after the transient"),
    "saturation_fraction": ((), "-", "fraction of steps with a saturated motor"),
    "compute_us": ((), "us", "mean wall time of one predict call"),
    "diverged": ((), "-", "1 if the simulation diverged, else 0"),
    "ident_inertial_rel_err": ((), "-", "worst relative error of the identifiable inertial coefficients, end"),
    "ident_viscous_rel_err": ((), "-", "worst relative error of the identifiable viscous coefficients, end"),
    "ident_inertial_rel_err_mean": ((), "-", "worst inertial relative error, mean after the transient"),
    "ident_viscous_rel_err_mean": ((), "-", "worst viscous relative error, mean after the transient"),
    "ident_condition": ((2,), "-", "condition number of each row's column-normalised regressor"),
    "ident_n_identifiable": ((), "-", "number of coefficients the episode identifies"),
    "ident_inertial_rel_err_phi_lag": ((), "-", "worst inertial relative error, lag-modelled regression"),
    "ident_viscous_rel_err_phi_lag": ((), "-", "worst viscous relative error, lag-modelled regression"),
    "ident_inertial_rel_err_torque": ((), "-", "worst inertial relative error, torque regression (IDIM-LS)"),
    "ident_viscous_rel_err_torque": ((), "-", "worst viscous relative error, torque regression (IDIM-LS)"),
    "ident_estimate": ((12,), "kg m^2 | N m s/rad", "final estimate of each lumped coefficient"),
    "ident_true": ((12,), "kg m^2 | N m s/rad", "true value of each lumped coefficient"),
    "ident_rel_err": ((12,), "-", "signed relative error of each coefficient"),
    "ident_identifiable": ((12,), "-", "1 if the episode identifies the coefficient, else 0"),
}

#: The ``ident_*`` metric keys (:func:`identification_metrics`).
IDENT_KEYS: tuple[str, ...] = tuple(k for k in METRICS if k.startswith("ident_"))

#: Metric key -> unit string, for labels and table headers.
METRIC_UNITS: dict[str, str] = {k: v[1] for k, v in METRICS.items()}


def rms(x: ArrayLike, axis: int | None = 0) -> NDArray[np.float64] | float:
    """Root mean square along ``axis``; NaN for an empty selection (no warning)."""
    a = np.asarray(x, dtype=np.float64)
    if a.size == 0 or (axis is not None and a.shape[axis] == 0):
        shape = () if axis is None else a.shape[:axis] + a.shape[axis + 1 :]
        out = np.full(shape, np.nan)
        return float(out) if out.ndim == 0 else out
    out = np.sqrt(np.mean(np.square(a), axis=axis))
    return float(out) if np.ndim(out) == 0 else out


def _max_abs(x: NDArray[np.float64]) -> NDArray[np.float64] | float:
    if x.shape[0] == 0:
        out = np.full(x.shape[1:], np.nan)
    elif x.ndim == 2:  # column by column: the same maxima, about 10x faster than a reduction over axis 0
        a = np.abs(x)
        out = np.array([np.max(a[:, j]) for j in range(a.shape[1])])
    else:
        out = np.max(np.abs(x), axis=0)
    return float(out) if np.ndim(out) == 0 else out


def resolve_transient(transient: float | str | None, period: float | None, duration: float) -> float:
    """The start [s] of the after-transient window.

    Args:
        transient: seconds, or ``"period"`` (one period of the reference; 1 s when it has none), or None
            (= ``"period"``).
        period: the reference trajectory's period [s] or None.
        duration: episode length [s] (only used for the warning when the window would be empty).
    """
    if transient is None or transient == "period":
        value = float(period) if period is not None else 1.0
    elif isinstance(transient, str):
        raise ValueError(f"transient must be a number of seconds or 'period', got {transient!r}")
    else:
        value = float(transient)
        if not math.isfinite(value) or value < 0:
            raise ValueError(f"transient must be a finite number of seconds >= 0, got {transient!r}")
    if value >= duration:
        warnings.warn(
            f"the after-transient window is empty: transient {value:.4g} s >= episode duration "
            f"{duration:.4g} s, so after-transient metrics are NaN (set [metrics] transient in the scenario)",
            RuntimeWarning,
            stacklevel=2,
        )
    return value


def current_chatter(current: ArrayLike, mask: ArrayLike | None = None) -> float:
    """``sqrt(mean_k |i_k - i_(k-1)|^2)`` [A] over the steps ``k >= 1`` where ``mask[k]`` is true (default all):
    the RMS of the step-to-step change of the current vector (``current`` ``(T, 2)`` [A]); NaN without two samples."""
    cur = np.asarray(current, dtype=np.float64).reshape(-1, 2)
    if cur.shape[0] < 2:
        return math.nan
    d = np.diff(cur, axis=0)
    sel = d if mask is None else d[np.asarray(mask, dtype=bool).reshape(-1)[1:]]
    if sel.shape[0] == 0:
        return math.nan
    return float(np.sqrt(np.mean(np.sum(sel * sel, axis=1))))


def _window(mask: NDArray[np.bool_]) -> NDArray[np.bool_] | slice:
    """``mask`` as a slice when it selects one tail ``mask[i:]`` of the samples (indexing with it then gives views
    of the same elements in the same order), else ``mask`` itself."""
    i = int(np.argmax(mask)) if mask.size else 0
    if mask.size and mask[i] and mask[i:].all():
        return slice(i, None)
    return mask


def episode_metrics(
    t: ArrayLike,
    ee_error: ArrayLike,
    q_error: ArrayLike,
    phi: ArrayLike,
    phi_hat: ArrayLike,
    current: ArrayLike,
    saturated: ArrayLike,
    compute_s: ArrayLike,
    transient: float = 0.0,
    final_window: float | None = None,
    diverged: bool = False,
    model_term: ArrayLike | None = None,
    model_term_ref: ArrayLike | None = None,
    identification: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Metrics of one episode (see the module docstring for the keys and units).

    Args:
        t: time after each control step [s], shape ``(T,)``.
        ee_error: Cartesian end-effector error norm [m], ``(T,)``.
        q_error: joint error ``q - q_d`` [rad], ``(T, 2)``.
        phi: the env's true ``phi = tau - qdd`` [N m], ``(T, 2)`` (paper eq. 19).
        phi_hat: the controller's estimate [N m], ``(T, 2)``; all-NaN when the law has no model estimate,
            which makes the phi-tilde metrics NaN.
        current: applied motor current [A], ``(T, 2)``.
        saturated: per-joint saturation flags, ``(T, 2)`` bool.
        compute_s: wall time of each ``predict`` call [s], ``(T,)``.
        transient: start of the after-transient window [s] (samples with ``t > transient``).
        final_window: length [s] of the final window for ``phi_tilde_rms_final`` (default: the last
            ``max(t) - transient`` seconds, i.e. the whole after-transient window).
        diverged: whether the simulation diverged.
        model_term: the law's estimated model term [N m], ``(T, 2)`` (NaN/None: none).
        model_term_ref: the same term evaluated with the true model [N m], ``(T, 2)``; where it is NaN (laws
            whose model term has no true counterpart, e.g. it estimates ``phi`` itself) the mismatch is
            ``phi_hat - phi``.
        identification: the summary of :meth:`eval.identification.online.EpisodeIdentification.finish`, or
            None (the law identifies nothing: every ``ident_*`` key is NaN); see :func:`identification_metrics`.

    Returns:
        dict metric key -> float (scalars) or list of 2 floats (per joint); NaN where undefined.
    """
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    n = t.shape[0]
    ee = np.asarray(ee_error, dtype=np.float64).reshape(-1)
    qe = np.asarray(q_error, dtype=np.float64).reshape(n, 2)
    ph = np.asarray(phi, dtype=np.float64).reshape(n, 2)
    phh = np.asarray(phi_hat, dtype=np.float64).reshape(n, 2)
    cur = np.asarray(current, dtype=np.float64).reshape(n, 2)
    sat = np.asarray(saturated, dtype=bool).reshape(n, 2)
    cs = np.asarray(compute_s, dtype=np.float64).reshape(-1)
    if ee.shape[0] != n or cs.shape[0] != n:
        raise ValueError(f"all arrays must have {n} samples; got ee_error {ee.shape}, compute_s {cs.shape}")

    w_mask = t > transient
    w = _window(w_mask)  # (a slice when the window is the episode's tail, as for increasing t: views, no copies)
    tilde = phh - ph  # (T, 2); NaN where the controller has no estimate
    t_end = float(t[-1]) if n else 0.0
    fw = (t_end - transient) if final_window is None else float(final_window)
    wf = _window(t > t_end - fw)

    def tilde_rms(mask: NDArray[np.bool_] | slice, values: NDArray[np.float64] | None = None) -> list[float]:
        sel = (tilde if values is None else values)[mask]
        out = []
        for j in range(2):
            col = sel[:, j]
            if col.size == 0 or np.all(np.isnan(col)):
                out.append(math.nan)
            else:
                # a law either always reports an estimate or never; a partial NaN is a real gap in the data
                out.append(float(np.sqrt(np.nanmean(col**2))))
        return out

    phi_rms = rms(ph[w]) if np.any(w_mask) else np.full(2, np.nan)
    tr = tilde_rms(w)
    if model_term is None:
        model_rms = [math.nan, math.nan]
    else:
        mt = np.asarray(model_term, dtype=np.float64).reshape(n, 2)
        ref = (
            np.full((n, 2), np.nan)
            if model_term_ref is None
            else np.asarray(model_term_ref, dtype=np.float64).reshape(n, 2)
        )
        # where the law's term has no true counterpart its phi estimate is what it claims to know
        model_rms = tilde_rms(w, np.where(np.isnan(ref), tilde, mt - ref))
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = [float(a / b) if b > 0 else math.nan for a, b in zip(tr, np.atleast_1d(phi_rms))]

    def vec(x: Any) -> list[float]:
        return [float(v) for v in np.atleast_1d(x)]

    return {
        "ee_rms_mm": 1e3 * rms(ee[w]),
        "ee_max_mm": 1e3 * _max_abs(ee[w]),
        "ee_rms_mm_total": 1e3 * rms(ee),
        "ee_max_mm_total": 1e3 * _max_abs(ee),
        "q_rms_rad": vec(rms(qe[w])),
        "q_max_rad": vec(_max_abs(qe[w])),
        "q_rms_rad_total": vec(rms(qe)),
        "q_max_rad_total": vec(_max_abs(qe)),
        "phi_tilde_rms": tr,
        "phi_tilde_rel": rel,
        "phi_tilde_rms_final": tilde_rms(wf),
        "model_tilde_rms": model_rms,
        "current_peak_a": vec(_max_abs(cur)),
        "current_rms_a": vec(rms(cur)),
        "current_chatter_a": current_chatter(cur, w_mask),
        "saturation_fraction": float(np.mean(np.any(sat, axis=1))) if n else math.nan,
        "compute_us": float(1e6 * np.mean(cs)) if n else math.nan,
        "diverged": 1.0 if diverged else 0.0,
        **identification_metrics(identification),
    }


def identification_metrics(summary: Mapping[str, Any] | None) -> dict[str, Any]:
    """The ``ident_*`` metrics (module docstring) from an identification summary (None: all NaN).

    ``summary`` has ``estimate``, ``true``, ``rel_err``, ``identifiable`` (12 each), ``condition`` (2),
    ``group_final``, ``group_mean``, ``group_phi_lag``, ``group_torque`` (each ``(inertial, viscous)`` worst
    ``|relative error|``), as :meth:`eval.identification.online.EpisodeIdentification.finish` returns.
    """
    nan12 = [math.nan] * 12
    if summary is None:
        out: dict[str, Any] = {}
        for key in IDENT_KEYS:
            shape = METRICS[key][0]
            out[key] = [math.nan] * shape[0] if shape else math.nan
        return out

    def vec(x: Any) -> list[float]:
        return [float(v) for v in np.asarray(x, dtype=np.float64).reshape(-1)]

    ident = np.asarray(summary["identifiable"], dtype=bool).reshape(12)
    fi, fv = summary["group_final"]
    mi, mv = summary["group_mean"]
    li, lv = summary["group_phi_lag"]
    ti, tv = summary["group_torque"]
    return {
        "ident_inertial_rel_err": float(fi),
        "ident_viscous_rel_err": float(fv),
        "ident_inertial_rel_err_mean": float(mi),
        "ident_viscous_rel_err_mean": float(mv),
        "ident_condition": vec(summary["condition"]),
        "ident_n_identifiable": float(ident.sum()),
        "ident_inertial_rel_err_phi_lag": float(li),
        "ident_viscous_rel_err_phi_lag": float(lv),
        "ident_inertial_rel_err_torque": float(ti),
        "ident_viscous_rel_err_torque": float(tv),
        "ident_estimate": vec(summary.get("estimate", nan12)),
        "ident_true": vec(summary.get("true", nan12)),
        "ident_rel_err": vec(summary.get("rel_err", nan12)),
        "ident_identifiable": vec(ident.astype(float)),
    }


_T975 = {
    1: 12.706204736,
    2: 4.302652730,
    3: 3.182446305,
    4: 2.776445105,
    5: 2.570581836,
    6: 2.446911851,
    7: 2.364624252,
    8: 2.306004135,
    9: 2.262157163,
    10: 2.228138852,
}


def t_quantile(df: int, q: float = 0.975) -> float:
    """Quantile ``q`` of Student's t distribution with ``df`` degrees of freedom."""
    if df < 1:
        raise ValueError(f"df must be >= 1, got {df}")
    if q == 0.975 and df in _T975:
        return _T975[df]
    from scipy.special import stdtrit  # lazy: scipy.special imports fast, scipy.stats does not

    return float(stdtrit(df, q))


def mean_interval(
    values: Sequence[float] | NDArray[np.float64], level: float = 0.95
) -> tuple[float, tuple[float, float] | None, float]:
    """Mean, two-sided ``level`` confidence interval of the mean (Student t) and worst case (max).

    NaN samples are ignored; if all are NaN every output is NaN (interval None). With fewer than two
    finite samples the interval is None.
    """
    a = np.asarray(values, dtype=np.float64).reshape(-1)
    a = a[~np.isnan(a)]
    if a.size == 0:
        return math.nan, None, math.nan
    m = float(np.mean(a))
    worst = float(np.max(a))
    if a.size < 2:
        return m, None, worst
    half = t_quantile(a.size - 1, 0.5 + level / 2) * float(np.std(a, ddof=1)) / math.sqrt(a.size)
    return m, (m - half, m + half), worst


def aggregate(per_seed: Sequence[Mapping[str, Any]], level: float = 0.95) -> dict[str, dict[str, Any]]:
    """Combine per-seed metric dicts into ``{"mean": {...}, "interval95": {...}, "worst": {...}}``.

    Per-joint metrics are aggregated joint by joint; ``interval95[key]`` is ``[low, high]`` (a list per
    joint for per-joint metrics) or None for fewer than two seeds.
    """
    if not per_seed:
        raise ValueError("aggregate needs at least one episode's metrics")
    keys = list(per_seed[0].keys())
    mean: dict[str, Any] = {}
    interval: dict[str, Any] = {}
    worst: dict[str, Any] = {}
    for key in keys:
        vals = np.array([np.asarray(m[key], dtype=np.float64) for m in per_seed])  # (n,) or (n, 2)
        if vals.ndim == 1:
            mu, ci, wc = mean_interval(vals, level)
            mean[key], interval[key], worst[key] = mu, (list(ci) if ci else None), wc
        else:
            cols = [mean_interval(vals[:, j], level) for j in range(vals.shape[1])]
            mean[key] = [c[0] for c in cols]
            bounds = [list(c[1]) for c in cols if c[1] is not None]
            interval[key] = bounds if len(bounds) == len(cols) else None
            worst[key] = [c[2] for c in cols]
    return {"mean": mean, "interval95": interval, "worst": worst}

"""Assembly of the regression ``Y p = B`` from an experiment (paper eq. 19 and 25, IDIM).

:func:`build_regression` aligns each control step at its midpoint, low-pass filters every signal with the
same filter, builds the right-hand side of the chosen source (:data:`SOURCES`: ``phi`` = ``phi_hat + qdd``,
the paper; ``phi_lag`` = the same with the estimator lag applied to the regressor; ``torque`` = measured
torque, IDIM) and selects the samples (after the transient, optionally away from saturation, and in the
paper's regime ``|X| <= x_threshold`` [N m]). The result is a :class:`Regression`.

The regressor is ``LumpedModel.regressor(q, qd, qdd)`` (``(K, 2, 12)``, columns in the order of
``rfac_gym.COEFFICIENTS``); torques N m, time s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rfac_gym.lumped import LumpedModel

from .data import ExperimentData
from .signals import DiscreteFilter, LowPass

__all__ = ["SOURCES", "Regression", "build_regression"]

#: Data sources: ``phi`` = the adaptive controller's ``phi_hat`` (paper), ``phi_lag`` = the same with the
#: regressor filtered by the estimator's transfer function, ``torque`` = measured torque (IDIM, the anchor).
SOURCES: tuple[str, ...] = ("phi", "phi_lag", "torque")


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


def build_regression(
    data: ExperimentData,
    source: str = "phi",
    lowpass: LowPass | None = None,
    lag: DiscreteFilter | None = None,
    transient: float = 2.0,
    x_threshold: float | None = 0.5,
    exclude_saturated: bool = False,
    decimate: int = 1,
) -> Regression:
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
    5. Decimation (``decimate = r > 1``, Gautier's parallel decimation): every r-th step is kept (``k % r == 0``).
       The parallel low-pass of step 2 is the anti-aliasing filter, so the decimated rate ``1 / (r dt)`` must
       be at least 4 times its cut-off (the zero-phase 4th-order Butterworth then attenuates everything above
       the new Nyquist frequency by 48 dB or more). It thins the strongly correlated filtered samples of a fast
       log (4 kHz) without changing what they say.

    Raises:
        ValueError: unknown source, ``phi`` sources without ``phi_hat`` data, ``phi_lag`` without a lag
            filter, a decimation the filter does not allow, or too few selected samples.
    """
    if source not in SOURCES:
        raise ValueError(f"unknown source {source!r}; valid: {list(SOURCES)}")
    if source == "phi_lag" and lag is None:
        raise ValueError("source 'phi_lag' needs the estimator's lag filter (lag=estimator_lag_filter(...))")
    if isinstance(transient, bool) or not (
        isinstance(transient, (int, float)) and math.isfinite(transient) and transient >= 0
    ):
        raise ValueError(f"transient must be a time >= 0 [s], got {transient!r}")
    if x_threshold is not None and not (
        isinstance(x_threshold, (int, float)) and math.isfinite(x_threshold) and x_threshold > 0
    ):
        raise ValueError(f"x_threshold must be a positive torque [N m] or None, got {x_threshold!r}")
    lp = lowpass if lowpass is not None else LowPass()
    dt, K = data.dt, data.steps
    if isinstance(decimate, bool) or not isinstance(decimate, (int, np.integer)) or decimate < 1:
        raise ValueError(f"decimate must be an integer >= 1 (keep every decimate-th step), got {decimate!r}")
    decimate = int(decimate)
    if decimate > 1:
        rate = 1.0 / (decimate * dt)
        if lp.cutoff_hz is None or rate < 4.0 * lp.cutoff_hz:
            allowed = (
                "needs a low-pass filter"
                if lp.cutoff_hz is None
                else f"allows at most {int(1.0 / (4.0 * lp.cutoff_hz * dt))}"
            )
            raise ValueError(
                f"decimate={decimate} leaves {rate:g} Hz of the {1.0 / dt:g} Hz data, which must be at least 4 times "
                f"the parallel filter's cut-off ({lp.describe()}) to avoid aliasing: this filter {allowed}"
            )
    has_phi = bool(np.all(np.isfinite(data.phi_hat)))
    if not has_phi and (source != "torque" or x_threshold is not None):
        raise ValueError(
            "the controller provided no finite phi_hat (a law without a model estimate?); only "
            "source='torque' with x_threshold=None is possible"
        )
    qm, qdm, qddm = _midpoints(data.q, data.qd, dt)
    rq, rqd, rqdd = _midpoints(data.q_d, data.qd_d, dt)
    stacked = np.concatenate([qm, qdm, qddm, data.tau, np.nan_to_num(data.phi_hat), rq, rqd, rqdd], axis=1)
    Fs = lp.apply(stacked, dt, axis=0)
    qF, qdF, qddF, tauF, phF = Fs[:, 0:2], Fs[:, 2:4], Fs[:, 4:6], Fs[:, 6:8], Fs[:, 8:10]
    Y0 = LumpedModel.regressor(qF, qdF, qddF)  # (K, 2, 12)
    Z0 = LumpedModel.regressor(Fs[:, 10:12], Fs[:, 12:14], Fs[:, 14:16])
    X = phF - tauF + qddF if has_phi else np.full_like(tauF, np.nan)  # no phi_hat: no mismatch to measure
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
    sat_any = np.asarray(data.saturated.any(axis=1), dtype=np.bool_)
    if exclude_saturated and sat_any.any():
        mask &= ~_dilate(sat_any, max(edge, 1) + _memory(lag, dt))
    n_unsaturated = int(mask.sum())
    if x_threshold is not None:
        mask &= np.all(np.abs(X) <= x_threshold, axis=1)
    n_regime = int(mask.sum())
    if decimate > 1:
        mask &= np.arange(K) % decimate == 0
    n = int(mask.sum())
    if n < 24:
        thinned = f", decimated by {decimate}: {n}" if decimate > 1 else ""
        raise ValueError(
            f"only {n} samples selected for identification (after the transient: {n_after_transient}, "
            f"unsaturated: {n_unsaturated}, |X| <= {x_threshold} N m: {n_regime}{thinned}); use a longer experiment, "
            "a larger x_threshold or a gentler excitation"
        )
    after = t >= transient
    Xs = X[after]
    selection = {
        "transient_s": float(transient),
        "x_threshold_nm": x_threshold,
        "exclude_saturated": exclude_saturated,
        "filter": lp.describe(),
        "decimate": decimate,
        "steps": K,
        "after_transient": n_after_transient,
        "unsaturated": n_unsaturated,
        "selected": n,
        "saturated_fraction": data.saturated[after].mean(axis=0).tolist() if after.any() else [0.0, 0.0],
        "x_rms_nm": np.sqrt(np.mean(Xs**2, axis=0)).tolist() if len(Xs) and has_phi else [math.nan, math.nan],
        "x_max_nm": np.max(np.abs(Xs), axis=0).tolist() if len(Xs) and has_phi else [math.nan, math.nan],
        "b_rms_nm": np.sqrt(np.mean(B[mask] ** 2, axis=0)).tolist(),
    }
    return Regression(Y[mask], B[mask], Z[mask], source, mask, X, selection)

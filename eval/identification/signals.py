"""Signal processing for identification: low-pass filtering, differentiation and the estimator lag.

* :class:`LowPass`: Butterworth low-pass along the time axis, zero-phase (offline) or causal (online);
  :func:`build_regression <eval.identification.regression.build_regression>` applies the same filter to
  every signal of the regression (Gautier's parallel filtering), so even a causal filter's delay cancels.
* :func:`estimate_acceleration`: joint accelerations [rad/s^2] from sampled velocities [rad/s] (low-pass,
  then central or backward differences).
* :class:`DiscreteFilter` and :func:`estimator_lag_filter`: the transfer function ``phi -> phi_hat`` of the
  regressor-free update law (paper eq. 20-22), ``H(s) = 1 - s^m / A(s)``, discretised like the controller's
  integrators. Filtering the regressor with the same ``H`` removes the estimator lag from the regression
  (the ``phi_lag_*`` methods).

Units: time s, frequencies Hz (``cutoff_hz``), sample step ``dt`` s.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import signal

__all__ = ["LowPass", "DiscreteFilter", "estimator_lag_filter", "estimate_acceleration"]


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
            if (
                isinstance(self.cutoff_hz, bool)
                or not isinstance(self.cutoff_hz, (int, float))
                or not math.isfinite(self.cutoff_hz)
                or self.cutoff_hz <= 0
            ):
                raise ValueError(f"cutoff_hz must be a positive frequency [Hz] or None, got {self.cutoff_hz!r}")
        if not isinstance(self.order, int) or isinstance(self.order, bool) or not 1 <= self.order <= 12:
            raise ValueError(f"order must be an integer in [1, 12], got {self.order!r}")

    def sos(self, dt: float) -> NDArray[np.float64] | None:
        """Second-order sections for sample time ``dt`` [s] (``None`` when filtering is off)."""
        if self.cutoff_hz is None:
            return None
        nyquist = 0.5 / dt
        if self.cutoff_hz >= nyquist:
            raise ValueError(
                f"cutoff_hz={self.cutoff_hz} must be below the Nyquist frequency {nyquist:g} Hz of dt={dt} s"
            )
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
    regressor with the same ``H`` so that the lag does not bias the estimate: ``phi_hat = H[phi] =
    H[Y p - qdd]`` gives ``phi_hat + H[qdd] = H[Y] p`` exactly (the ``phi_lag`` source of
    :func:`~eval.identification.regression.build_regression`).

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

r"""Residual reinforcement learning on top of a controller: the composition, and a Gymnasium wrapper.

A *hybrid* agent commands ``action = base(s) + residual``: a controller of :mod:`policies` runs every 1 kHz
control step, and a learned policy adds a residual ``r = scale * f(s)`` (Silver et al. 2018, "Residual Policy
Learning"; Johannink et al. 2019) at a lower rate. :class:`ResidualEnv` exposes ``f`` as the action of a
Gymnasium environment so that any Stable-Baselines3 algorithm can learn it; :class:`ResidualComposer` is the one
place where the base and the residual are combined, used both by the wrapper (training) and by
:class:`policies.hybrid.HybridAgent` (deployment), so a trained agent behaves in the benchmark exactly as it did
in training.

Where the residual enters (``injection=``)
------------------------------------------
An adaptive controller *cancels* a residual added to its output: with the RFAC law (paper eq. 19)
``tau = phi_hat + qdd_d - Kv e' - Kp e`` and an extra torque ``r``, the mismatch becomes
``X = e'' + Kv e' + Kp e = phi_hat + r - phi`` (eq. 20), and the update law drives ``X -> 0``, i.e.
``phi_hat -> phi - r``: below the estimator bandwidth the residual is absorbed.
Two injection points are offered:

``"reference"`` (the default whenever there is a base controller)
    The residual shifts the reference the base controller is given, consistently in position, velocity and
    acceleration: the offset ``delta`` obeys (per joint, ``r`` held over each control step, exact zero-order
    hold discretisation)::

        delta'' + Kv delta' + Kp delta = r          (Kp, Kv = the base controller's own gains)

    and the base sees ``q_d + delta``, ``qd_d + delta'``, ``qdd_d + delta''``. For the RFAC law this adds
    *exactly* ``r`` to its reference term: ``tau - phi_hat = qdd_d - Kv e' - Kp e + r`` with ``e`` the error to the
    true reference (because ``delta'' + Kv delta' + Kp delta = r``), and the estimator, which only ever sees a
    consistent reference, computes ``X_base = X - r = phi_hat - phi``: it is *told* the residual it applied and
    keeps estimating ``phi`` instead of cancelling ``r``. The tracking error then obeys
    ``e'' + Kv e' + Kp e = phi_tilde + r`` (unit-inertia idealisation of eq. 20): a residual ``r = -phi_tilde``
    removes the error left by the estimator's lag. A constant ``r`` moves the arm to ``q_d + r / Kp`` in steady
    state (``tests/test_residual.py`` checks both statements). For ``ctc`` the added torque is ``M_hat r``
    (``r`` is a reference acceleration); for ``pd`` it is ``Kp delta + Kv delta' = r - delta''``.
    The base's anti-windup sees the residual too, because the residual is part of its own command.

``"output"``
    ``action = base_action + r / tau_max`` (clipped to the current limits). Kept for non-adaptive bases and to
    demonstrate the cancellation (with ``rfac`` a constant residual leaves the steady tracking error unchanged
    and shifts ``phi_hat`` by ``-r``). The only choice without a base controller (``base=None``: the policy
    commands the whole action, the "RL from scratch" baseline).

Units and scale
---------------
The residual action is a Box in ``[-1, 1]^2``. With ``units="torque"`` ``r = scale * action`` [N m] (per joint,
``scale`` a number or two); with ``units="current"`` ``r = scale * action * tau_max`` (``scale`` a fraction of
the current limit ``i_max``, so ``base=None, units="current", scale=1`` is the raw environment action).

Safety near the limits (guards)
-------------------------------
A residual trained where the base tracks to sub-millimetre errors has only seen small errors and unsaturated
motors; when the motors saturate (the start from rest, a large disturbance) or the error is far outside what it
saw, it extrapolates, and with the reference injection the offset filter integrates a residual the arm cannot
follow (windup). Two optional guards act on the *effective* residual ``r_eff`` (what is injected) only; the held
decision ``r`` / ``action`` of the policy, and the ``residual`` and ``offset`` features, are unchanged (the offset
filter integrates ``r_eff``). Both are off by default (the composition is then unchanged, bit for bit):

``saturation_guard=True`` (conditional integration, the classic anti-windup)
    Per env and joint: when the env action commanded at the previous control step on joint ``j`` was at the
    current limit (``|action_j| >= 1 - 1e-6``; the base's action with the reference injection, the composed
    clipped action with the output injection), ``r_eff_j = 0`` at this control step: the offset filter gets no
    input (``delta`` decays with the base's own gains instead of winding up), resp. nothing is added to the
    output. The first control step of an episode applies the residual normally. It needs a base controller
    (without one the residual is the whole command, and zeroing it would switch the motors off: ``ValueError``).
``error_guard=E`` [rad]
    Fade the residual by ``g = clip(2 - max_j |e_j| / E, 0, 1)`` with ``e = q - q_d`` the joint error to the
    true reference (from the env observation): the full residual while the error is below ``E``, none at ``2 E``
    and beyond, linear in between.

``r_eff = g * r`` with the saturated joints set to 0. The composer counts, per env, the control steps, the steps
where the held residual action is at its bound (``|action_j| >= 0.99`` on a joint, whether or not a guard is on:
:attr:`ResidualComposer.bound_fraction`) and the steps where a guard reduced the residual (``g < 1`` or a
saturated joint: :attr:`ResidualComposer.guarded_fraction`).

Observation of the residual policy (``features=``)
--------------------------------------------------
Built from the environment's observation (``q``, ``qd``, ``q_d``, ``qd_d``, ``qdd_d``, ``t``, ``phase``) and the
composer's own state, in this order, float32, clipped to ``[-FEATURE_BOUND, FEATURE_BOUND]``:

=============  ====  =================================================================================
name           size  content (scaling)
=============  ====  =================================================================================
``error``      4     ``asinh(e / 1e-3 rad)``, ``asinh(e' / 1e-2 rad/s)``, ``e = q - q_d`` (log-like
                     compression: linear below 1 mrad, logarithmic for the transient's large errors)
``state``      4     ``q`` [rad], ``qd / 5 rad/s``
``reference``  6     ``q_d`` [rad], ``qd_d / 5 rad/s``, ``qdd_d / 50 rad/s^2``
``phase``      2     sin, cos of the trajectory phase (from the env's observation)
``offset``     4     ``Kp delta / scale``, ``Kv delta' / scale`` (``"reference"`` injection only)
``phi_hat``    2     the base controller's last ``phi_hat / tau_max`` (0 where it has none)
``residual``   2     the residual action currently held
``time``       1     ``t / duration``
=============  ====  =================================================================================

Default: ``error, state, reference, phase`` plus ``offset`` with the reference injection (the filter state is part
of the closed loop's state). The residual gets the state, not the base action
(residual policy learning reports that this works best: Silver et al. 2018; Johannink et al. 2019).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import scipy.linalg
from gymnasium import spaces
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "ResidualComposer",
    "ResidualEnv",
    "make_base",
    "INJECTIONS",
    "UNITS",
    "FEATURES",
    "FEATURE_SIZES",
    "REWARDS",
    "FEATURE_BOUND",
    "SATURATION_TOL",
    "BOUND_THRESHOLD",
    "default_features",
]

INJECTIONS: tuple[str, ...] = ("reference", "output")
UNITS: tuple[str, ...] = ("torque", "current")
#: Feature name -> number of entries (see the module docstring).
FEATURE_SIZES: dict[str, int] = {
    "error": 4,
    "state": 4,
    "reference": 6,
    "phase": 2,
    "offset": 4,
    "phi_hat": 2,
    "residual": 2,
    "time": 1,
}
FEATURES: tuple[str, ...] = tuple(FEATURE_SIZES)
REWARDS: tuple[str, ...] = ("log", "linear", "env")
#: Every feature is clipped to +-FEATURE_BOUND (finite observation bounds).
FEATURE_BOUND: float = 50.0
#: An env action with ``|action_j| >= 1 - SATURATION_TOL`` is at the current limit (``saturation_guard``).
SATURATION_TOL: float = 1e-6
#: A held residual action with ``|action_j| >= BOUND_THRESHOLD`` is at its bound (``bound_fraction``).
BOUND_THRESHOLD: float = 0.99

_E_SCALE = 1e-3  # rad
_ED_SCALE = 1e-2  # rad/s
_QD_SCALE = 5.0  # rad/s
_QDD_SCALE = 50.0  # rad/s^2


def default_features(injection: str) -> tuple[str, ...]:
    """The default residual observation for an injection point."""
    base = ("error", "state", "reference", "phase")
    return base + ("offset",) if injection == "reference" else base


def make_base(base: Any, env: Any, base_kwargs: Mapping[str, Any] | None = None) -> Any:
    """The base controller: None / ``"none"`` (no base), a name for :func:`policies.make`, or a controller object."""
    if base is None or (isinstance(base, str) and base == "none"):
        if base_kwargs:
            raise ValueError(f"base_kwargs {dict(base_kwargs)!r} given without a base controller")
        return None
    if isinstance(base, str):
        import policies  # lazy: policies/__init__ may import this module

        return policies.make(base, env, **dict(base_kwargs or {}))
    if base_kwargs:
        raise ValueError("base_kwargs only apply when base is a controller name")
    if not hasattr(base, "predict"):
        raise TypeError(f"base must be None, a controller name or an object with predict(); got {type(base).__name__}")
    return base


def _pair(name: str, value: Any) -> NDArray[np.float64]:
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive number or two (one per joint), got {value!r}") from None
    if arr.size == 1:
        arr = np.repeat(arr, 2)
    if arr.shape != (2,) or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ValueError(f"{name} must be a positive number or two (one per joint), got {value!r}")
    return arr


def _check_guards(saturation_guard: Any, error_guard: Any) -> tuple[bool, float | None]:
    """The validated guard settings ``(saturation_guard, error_guard)``; raises ValueError naming the keyword."""
    if not isinstance(saturation_guard, (bool, np.bool_)):
        raise ValueError(f"saturation_guard must be True or False, got {saturation_guard!r}")
    if error_guard is not None:
        if (
            isinstance(error_guard, (bool, np.bool_))
            or not isinstance(error_guard, (int, float, np.integer, np.floating))
            or not math.isfinite(float(error_guard))
            or error_guard <= 0
        ):
            raise ValueError(f"error_guard must be None or a finite number > 0 [rad], got {error_guard!r}")
        error_guard = float(error_guard)
    return bool(saturation_guard), error_guard


class ResidualComposer:
    """Combine a base controller and a residual, per env, one control step at a time.

    Args:
        env: the environment (a gymnasium Env, wrapped or not); reads ``dt``, ``tau_max``,
            ``observation_layout`` and ``duration`` from ``env.unwrapped``.
        base: the base controller (an object with ``predict``, e.g. from :func:`policies.make`) or None.
        scale: residual per unit action: N m (``units="torque"``) or a fraction of ``i_max`` (``"current"``);
            a number or one per joint, > 0.
        units: ``"torque"`` or ``"current"``.
        injection: ``"reference"`` or ``"output"`` (see the module docstring); None: ``"reference"`` with a base,
            ``"output"`` without.
        features: names from :data:`FEATURES` (None: :func:`default_features`).
        filter_kp, filter_kv: gains [1/s^2], [1/s] of the reference-offset filter; None reads the base's ``kp`` /
            ``kv`` (rfac, ctc, pd have them), falling back to 100 and 10 (the paper's).
        saturation_guard: per env and joint, do not apply the residual (``r_eff_j = 0``) at a control step whose
            previous env action was at the current limit on that joint (``|action_j| >= 1 - 1e-6``): conditional
            integration of the offset filter (anti-windup) with the reference injection, nothing added with the
            output injection. Off by default. See "Safety near the limits" in the module docstring.
        error_guard: joint error [rad] above which the residual fades out: ``r_eff = g r`` with
            ``g = clip(2 - max_j |q_j - q_d,j| / error_guard, 0, 1)`` (full below ``error_guard``, none from twice
            it). None (default): no fading; else a finite number > 0.

    Per env ``k`` the composer holds the residual ``r[k]`` [N m] set by :meth:`set_residual` and, for the
    reference injection, the offset state ``delta[k], delta'[k]``. After each :meth:`control` step,
    ``r_eff[k]`` [N m] is the residual actually injected (``r[k]`` when no guard acts), ``guard_gain[k]`` the
    error guard's ``g`` (1 without it) and ``saturation_mask[k]`` the joints the saturation guard blanked.
    ``control_steps``, ``bound_steps`` and ``guarded_steps`` (int, per env, since :meth:`reset` or
    :meth:`start`) count the control steps, those with the held residual action at its bound
    (``|action_j| >= 0.99`` on a joint) and those where a guard reduced the residual.
    """

    def __init__(
        self,
        env: Any,
        base: Any = None,
        *,
        scale: Any = 1.0,
        units: str = "torque",
        injection: str | None = None,
        features: Sequence[str] | None = None,
        filter_kp: Any = None,
        filter_kv: Any = None,
        saturation_guard: bool = False,
        error_guard: float | None = None,
    ) -> None:
        u = getattr(env, "unwrapped", env)
        for attr in ("dt", "tau_max", "observation_layout"):
            if not hasattr(u, attr):
                raise TypeError(f"the environment has no attribute {attr!r} (RFAC-Arm2-v0 provides it)")
        self.dt = float(u.dt)
        self.tau_max = np.asarray(u.tau_max, dtype=np.float64).reshape(2)
        self.duration = float(getattr(u, "duration", 1.0) or 1.0)
        lay = dict(u.observation_layout)
        for key in ("q", "qd", "q_d", "qd_d", "qdd_d", "phase"):
            if key not in lay:
                raise ValueError(f"observation_layout lacks {key!r}")
        self._lay = lay
        self.base = base
        if units not in UNITS:
            raise ValueError(f"units must be one of {UNITS}, got {units!r}")
        self.units = units
        self.scale = _pair("scale", scale)
        self.scale_torque = self.scale * (self.tau_max if units == "current" else 1.0)  # N m per unit action
        if injection is None:
            injection = "reference" if base is not None else "output"
        if injection not in INJECTIONS:
            raise ValueError(f"injection must be one of {INJECTIONS}, got {injection!r}")
        if injection == "reference" and base is None:
            raise ValueError(
                "injection='reference' needs a base controller (the residual shifts its reference); "
                "use injection='output' without a base"
            )
        self.injection = injection
        feats = tuple(default_features(injection) if features is None else features)
        if isinstance(features, str):
            raise ValueError(f"features must be a list of names from {FEATURES}, got the string {features!r}")
        bad = [f for f in feats if f not in FEATURE_SIZES]
        if bad or not feats or len(set(feats)) != len(feats):
            raise ValueError(f"features must be distinct names from {FEATURES}, got {list(feats)!r}")
        if "offset" in feats and injection != "reference":
            raise ValueError("the 'offset' feature exists only with injection='reference'")
        self.features = feats
        self.saturation_guard, self.error_guard = _check_guards(saturation_guard, error_guard)
        if self.saturation_guard and base is None:
            raise ValueError(
                "saturation_guard=True needs a base controller: without one the residual is the whole command, and "
                "the guard would switch the motors off for a step after every saturated step"
            )
        self.feature_dim = int(sum(FEATURE_SIZES[f] for f in feats))
        kp = filter_kp if filter_kp is not None else getattr(base, "kp", None)
        kv = filter_kv if filter_kv is not None else getattr(base, "kv", None)
        self.filter_kp = _pair("filter_kp", 100.0 if kp is None else kp)
        self.filter_kv = _pair("filter_kv", 10.0 if kv is None else kv)
        # exact ZOH discretisation of x' = [[0, 1], [-kp, -kv]] x + [0, 1] r per joint
        ad = np.zeros((2, 2, 2))
        bd = np.zeros((2, 2))
        for j in range(2):
            big = np.zeros((3, 3))
            big[0, 1] = 1.0
            big[1, 0], big[1, 1] = -self.filter_kp[j], -self.filter_kv[j]
            big[1, 2] = 1.0
            E = scipy.linalg.expm(big * self.dt)
            ad[j], bd[j] = E[:2, :2], E[:2, 2]
        self._a00, self._a01, self._a10, self._a11 = ad[:, 0, 0], ad[:, 0, 1], ad[:, 1, 0], ad[:, 1, 1]
        self._b0, self._b1 = bd[:, 0], bd[:, 1]
        self.n = 0
        self.reset(0)

    # -- state ------------------------------------------------------------------------------------
    def settings(self) -> dict[str, Any]:
        """The keywords that rebuild this composer (JSON-friendly; the base is described by the caller)."""
        return {
            "scale": self.scale.tolist(),
            "units": self.units,
            "injection": self.injection,
            "features": list(self.features),
            "filter_kp": self.filter_kp.tolist(),
            "filter_kv": self.filter_kv.tolist(),
            "saturation_guard": self.saturation_guard,
            "error_guard": self.error_guard,
        }

    def reset(self, n: int) -> None:
        """Allocate state for ``n`` envs, all zero (no residual, no offset)."""
        self.n = int(n)
        z = np.zeros((self.n, 2))
        self.r = z.copy()  # residual torque [N m] (or reference acceleration for the offset filter)
        self.action = z.copy()  # residual action in [-1, 1]
        self.delta = z.copy()  # reference offset [rad]
        self.delta_d = z.copy()  # [rad/s]
        self.last_phi_hat = z.copy()  # base's phi_hat after the last control step [N m] (0 if none)
        self.phi_hat = np.full((self.n, 2), np.nan)  # the same, NaN where the base has no estimate
        self.last_base_action = z.copy()
        self._r_eff = z.copy()  # residual injected at the last control step [N m] (after the guards; see r_eff)
        self.last_action = z.copy()  # env action commanded at the last control step (kept with a guard on)
        self._at_bound = np.zeros(self.n, dtype=bool)  # the held action is at its bound on a joint
        self.guard_gain = np.ones(self.n)  # the error guard's g at the last control step
        self.saturation_mask = np.zeros((self.n, 2), dtype=bool)  # joints the saturation guard blanked
        self.control_steps = np.zeros(self.n, dtype=np.int64)
        self.bound_steps = np.zeros(self.n, dtype=np.int64)
        self.guarded_steps = np.zeros(self.n, dtype=np.int64)

    def start(self, mask: NDArray[np.bool_]) -> None:
        """Zero the residual, the offset and the counters of the envs flagged in ``mask`` (a new episode)."""
        for arr in (
            self.r,
            self.action,
            self.delta,
            self.delta_d,
            self.last_phi_hat,
            self.last_base_action,
            self._r_eff,
            self.last_action,
        ):
            arr[mask] = 0.0
        self.phi_hat[mask] = np.nan
        self.guard_gain[mask] = 1.0
        self.saturation_mask[mask] = False
        self._at_bound[mask] = False
        for counter in (self.control_steps, self.bound_steps, self.guarded_steps):
            counter[mask] = 0

    @property
    def bound_fraction(self) -> NDArray[np.float64]:
        """Per env (n,): the fraction of control steps with the held residual action at its bound on a joint."""
        return self.bound_steps / np.maximum(self.control_steps, 1)

    @property
    def guarded_fraction(self) -> NDArray[np.float64]:
        """Per env (n,): the fraction of control steps where a guard reduced the residual on a joint."""
        return self.guarded_steps / np.maximum(self.control_steps, 1)

    @property
    def guarded(self) -> bool:
        """Whether a guard is on (``saturation_guard`` or ``error_guard``)."""
        return self.saturation_guard or self.error_guard is not None

    @property
    def r_eff(self) -> NDArray[np.float64]:
        """The residual injected at the last control step (n, 2) [N m]: after the guards, or the held ``r``
        itself when no guard is on."""
        return self._r_eff if self.guarded else self.r

    def set_residual(self, action: ArrayLike, mask: NDArray[np.bool_] | None = None) -> None:
        """Hold the residual ``action`` (shape (n, 2), in [-1, 1], clipped) for the envs in ``mask`` (all if None)."""
        a = np.asarray(action, dtype=np.float64).reshape(self.n, 2)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"the residual action must be finite, got {a!r}")
        a = np.clip(a, -1.0, 1.0)
        if mask is None:
            self.action[...] = a
            self.r[...] = a * self.scale_torque
        else:
            self.action[mask] = a[mask]
            self.r[mask] = a[mask] * self.scale_torque
        # counted per control step in control(); the held action changes only here
        self._at_bound = np.any(np.abs(self.action) >= BOUND_THRESHOLD, axis=1)

    # -- features ---------------------------------------------------------------------------------
    def observe(self, obs: NDArray) -> NDArray[np.float32]:
        """The residual policy's observation (n, feature_dim) from the env observations ``obs`` (n, obs_dim)."""
        lay = self._lay
        parts = []
        for f in self.features:
            if f == "error":
                e = obs[:, lay["q"]] - obs[:, lay["q_d"]]
                ed = obs[:, lay["qd"]] - obs[:, lay["qd_d"]]
                parts += [np.arcsinh(e / _E_SCALE), np.arcsinh(ed / _ED_SCALE)]
            elif f == "state":
                parts += [obs[:, lay["q"]], obs[:, lay["qd"]] / _QD_SCALE]
            elif f == "reference":
                parts += [obs[:, lay["q_d"]], obs[:, lay["qd_d"]] / _QD_SCALE, obs[:, lay["qdd_d"]] / _QDD_SCALE]
            elif f == "phase":
                parts.append(obs[:, lay["phase"]])
            elif f == "offset":
                parts += [
                    self.filter_kp * self.delta / self.scale_torque,
                    self.filter_kv * self.delta_d / self.scale_torque,
                ]
            elif f == "phi_hat":
                parts.append(self.last_phi_hat / self.tau_max)
            elif f == "residual":
                parts.append(self.action)
            elif f == "time":
                t = obs[:, lay["t"]] if "t" in lay else np.zeros((obs.shape[0], 1))
                parts.append(t / self.duration)
        out = np.concatenate(parts, axis=1)
        np.clip(out, -FEATURE_BOUND, FEATURE_BOUND, out=out)
        return out.astype(np.float32)

    # -- one control step --------------------------------------------------------------------------
    def effective_residual(self, obs: NDArray, episode_start: NDArray[np.bool_]) -> NDArray[np.float64]:
        """The residual to inject at this control step (n, 2) [N m]: the held ``r`` after the guards.

        Sets :attr:`guard_gain` and :attr:`saturation_mask`; does not change any other state. ``episode_start``
        flags the envs whose episode begins here (no previous command: the saturation guard does not act). Without
        a guard it returns ``r`` itself (not a copy: do not modify it).
        """
        n = self.n
        if not self.guarded:  # guard_gain and saturation_mask keep their neutral values (1, False) from reset()
            return self.r
        r_eff = self.r.copy()
        if self.saturation_guard:
            es = np.asarray(episode_start, dtype=bool).reshape(-1)
            if es.size == 1 and n != 1:
                es = np.repeat(es, n)
            sat = (np.abs(self.last_action) >= 1.0 - SATURATION_TOL) & ~es[:, None]
            r_eff[sat] = 0.0
        else:
            sat = np.zeros((n, 2), dtype=bool)
        if self.error_guard is not None:
            lay = self._lay
            ob = np.asarray(obs, dtype=np.float64)
            e = ob[:, lay["q"]] - ob[:, lay["q_d"]]  # the error to the true reference [rad]
            g = np.clip(2.0 - np.max(np.abs(e), axis=1) / self.error_guard, 0.0, 1.0)
            r_eff *= g[:, None]
        else:
            g = np.ones(n)
        self.guard_gain = g
        self.saturation_mask = sat
        return r_eff

    def control(self, obs: NDArray, episode_start: NDArray[np.bool_]) -> NDArray[np.float32]:
        """The env action (n, 2) for observations ``obs`` (n, obs_dim), holding the current residual.

        ``episode_start`` flags the envs whose episode begins with this observation (the base controller is
        re-initialised there; call :meth:`start` beforehand to zero the composer's own state). The residual
        injected is :meth:`effective_residual` (the held one when no guard is on), kept in :attr:`r_eff`; the
        counters advance by one step.
        """
        base = self.base
        r = self.effective_residual(obs, episode_start)
        self.control_steps += 1
        self.bound_steps += self._at_bound
        if self.guarded:
            self._r_eff = r
            self.guarded_steps += (self.guard_gain < 1.0) | np.any(self.saturation_mask, axis=1)
        if self.injection == "reference":
            lay = self._lay
            ob = np.array(obs, dtype=np.float64)
            kp, kv = self.filter_kp, self.filter_kv
            d, dd = self.delta, self.delta_d
            ob[:, lay["q_d"]] += d
            ob[:, lay["qd_d"]] += dd
            ob[:, lay["qdd_d"]] += r - kv * dd - kp * d
            act, _ = base.predict(ob, episode_start=episode_start, deterministic=True)
            # advance the offset filter over this step (r_eff held)
            d_new = self._a00 * d + self._a01 * dd + self._b0 * r
            self.delta_d = self._a10 * d + self._a11 * dd + self._b1 * r
            self.delta = d_new
            out = np.asarray(act, dtype=np.float64).reshape(self.n, 2)
            self.last_base_action = out
        else:
            if base is not None:
                act, _ = base.predict(obs, episode_start=episode_start, deterministic=True)
                ba = np.asarray(act, dtype=np.float64).reshape(self.n, 2)
            else:
                ba = np.zeros((self.n, 2))
            self.last_base_action = ba
            out = np.clip(ba + r / self.tau_max, -1.0, 1.0)
        if self.guarded:  # the saturation guard's input (kept with any guard on, for inspection)
            self.last_action = out.copy()
        if base is not None:
            ph = getattr(base, "phi_hat", None)
            if ph is not None:
                ph = np.array(ph, dtype=np.float64).reshape(self.n, 2)
                self.phi_hat = ph
                self.last_phi_hat = np.where(np.isfinite(ph), ph, 0.0)
        return out.astype(np.float32)


def rate_to_decimation(rate: float, dt: float) -> int:
    """Control steps per residual decision for a residual rate [Hz]; ``1 / (rate dt)`` must be an integer."""
    if isinstance(rate, bool) or not isinstance(rate, (int, float, np.integer, np.floating)):
        raise ValueError(f"rate must be a number of Hz, got {rate!r}")
    rate = float(rate)
    if not math.isfinite(rate) or rate <= 0:
        raise ValueError(f"rate must be a positive number of Hz, got {rate!r}")
    ratio = 1.0 / (rate * dt)
    k = int(round(ratio))
    if k < 1 or abs(ratio - k) > 1e-6 * max(1.0, ratio):
        raise ValueError(
            f"rate {rate} Hz must divide the control rate {1.0 / dt:g} Hz (1 / (rate * dt) = {ratio:g} "
            f"is not an integer >= 1); e.g. {1.0 / dt:g}, {0.1 / dt:g}, {0.02 / dt:g} Hz"
        )
    return k


class ResidualEnv(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """
    ## Description

    Runs a base controller inside an ``RFAC-Arm2-v0`` environment at every control step and exposes the
    *residual* as the action, so that any Stable-Baselines3 algorithm can learn it (residual policy learning).
    One step of this wrapper is one residual decision: the residual is held for ``1 / (rate dt)`` control steps
    while the base controller runs at the env's rate. See the module docstring for where the residual enters
    (``injection``) and what it means.

    ## Action Space

    ``Box(-1, 1, (2,), float32)``: the residual per joint, scaled by ``scale`` in ``units``.

    ## Observation Space

    ``Box(-50, 50, (feature_dim,), float32)``: the features listed in the module docstring.

    ## Rewards

    The mean over the held control steps of a per-step tracking reward, minus ``residual_penalty |action|^2`` and
    ``smoothness_penalty |action - previous action|^2`` (the previous action is 0 at the episode start; add the
    ``residual`` feature so that the policy observes it):

    * ``"log"`` (default): ``-log(1 + |x - x_d| / reward_scale)`` (``reward_scale`` in m): sensitive to sub-mm
      improvements and bounded in the saturated transient;
    * ``"linear"``: ``-|x - x_d| / reward_scale``;
    * ``"env"``: the environment's own reward.

    ## Episode End

    As the wrapped env (truncation after ``duration``). The last ``info`` of an episode holds
    ``"residual_episode"``: ``ee_rms_mm`` (after ``transient``), ``ee_rms_mm_total``, ``phi_tilde_rms``
    (``phi_hat - phi`` of the base, N m, both joints, after the transient; NaN without an estimate),
    ``saturation_fraction``, ``residual_rms`` (N m, of the held residual), ``residual_bound_fraction`` (control
    steps with the residual action at its bound, ``|action_j| >= 0.99`` on a joint), ``guarded_fraction``
    (control steps where a guard reduced the residual), ``steps``.

    ## Arguments

    * ``env``: an ``RFAC-Arm2-v0`` env (wrapped or not).
    * ``base``: a controller name (built with :func:`policies.make`), a controller object, or None (the
      policy commands the whole action).
    * ``base_kwargs``: keywords for ``policies.make`` (e.g. ``{"model": ...}`` for ``ctc``).
    * ``scale`` = 1.0: residual per unit action (N m, or a fraction of ``i_max`` with ``units="current"``).
    * ``units`` = ``"torque"``: ``"torque"`` or ``"current"``.
    * ``injection`` = None: ``"reference"`` (default with a base) or ``"output"``.
    * ``rate`` = 100.0: residual decisions per second [Hz]; must divide the control rate.
    * ``features`` = None: residual observation (names of :data:`FEATURES`; None = the default).
    * ``filter_kp``, ``filter_kv`` = None: gains of the reference-offset filter (None: the base's own).
    * ``saturation_guard`` = False: do not apply the residual on a joint whose previous command was at the current
      limit (anti-windup of the offset filter); see the module docstring ("Safety near the limits").
    * ``error_guard`` = None: joint error [rad] from which the residual fades out (none from twice it); None: off.
    * ``reward`` = ``"log"``, ``reward_scale`` = 1e-3 (m), ``residual_penalty`` = 0.0,
      ``smoothness_penalty`` = 0.0: see Rewards.
    * ``transient`` = None: start [s] of the after-transient window of the episode summary (None: one
      trajectory period, 1 s if none).
    """

    def __init__(
        self,
        env: gym.Env,
        base: Any = "rfac",
        *,
        base_kwargs: Mapping[str, Any] | None = None,
        scale: Any = 1.0,
        units: str = "torque",
        injection: str | None = None,
        rate: float = 100.0,
        features: Sequence[str] | None = None,
        filter_kp: Any = None,
        filter_kv: Any = None,
        saturation_guard: bool = False,
        error_guard: float | None = None,
        reward: str = "log",
        reward_scale: float = 1e-3,
        residual_penalty: float = 0.0,
        smoothness_penalty: float = 0.0,
        transient: float | None = None,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self,
            base=base,
            base_kwargs=base_kwargs,
            scale=scale,
            units=units,
            injection=injection,
            rate=rate,
            features=features,
            filter_kp=filter_kp,
            filter_kv=filter_kv,
            saturation_guard=saturation_guard,
            error_guard=error_guard,
            reward=reward,
            reward_scale=reward_scale,
            residual_penalty=residual_penalty,
            smoothness_penalty=smoothness_penalty,
            transient=transient,
        )
        gym.Wrapper.__init__(self, env)
        u = env.unwrapped
        self.base_name = base if isinstance(base, str) or base is None else getattr(base, "name", type(base).__name__)
        self.base_kwargs = dict(base_kwargs or {})
        controller = make_base(base, env, base_kwargs)
        self.composer = ResidualComposer(
            env,
            controller,
            scale=scale,
            units=units,
            injection=injection,
            features=features,
            filter_kp=filter_kp,
            filter_kv=filter_kv,
            saturation_guard=saturation_guard,
            error_guard=error_guard,
        )
        self.rate = float(rate) if not isinstance(rate, bool) and isinstance(rate, (int, float)) else rate
        self.decimation = rate_to_decimation(rate, self.composer.dt)
        if reward not in REWARDS:
            raise ValueError(f"reward must be one of {REWARDS}, got {reward!r}")
        self.reward_mode = reward
        for name, val, strict in (
            ("reward_scale", reward_scale, True),
            ("residual_penalty", residual_penalty, False),
            ("smoothness_penalty", smoothness_penalty, False),
        ):
            if (
                isinstance(val, bool)
                or not isinstance(val, (int, float))
                or not math.isfinite(val)
                or val < 0
                or (strict and val == 0)
            ):
                raise ValueError(f"{name} must be a finite number {'> 0' if strict else '>= 0'}, got {val!r}")
        self.reward_scale = float(reward_scale)
        self.residual_penalty = float(residual_penalty)
        self.smoothness_penalty = float(smoothness_penalty)
        if transient is None:
            period = getattr(u, "period", None)
            transient = float(period) if period else 1.0
        elif (
            isinstance(transient, bool)
            or not isinstance(transient, (int, float))
            or not math.isfinite(transient)
            or transient < 0
        ):
            raise ValueError(f"transient must be seconds >= 0 or None, got {transient!r}")
        self.transient = float(transient)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.observation_space = spaces.Box(
            -FEATURE_BOUND, FEATURE_BOUND, shape=(self.composer.feature_dim,), dtype=np.float32
        )
        self._raw: NDArray[np.float64] | None = None
        self._fresh = True
        self._stats = self._new_stats()
        self.composer.reset(1)

    @property
    def base(self) -> Any:
        """The base controller (or None)."""
        return self.composer.base

    def settings(self) -> dict[str, Any]:
        """Everything that rebuilds the same composition for another env (JSON-friendly, without base kwargs)."""
        return {
            "base": self.base_name if self.base_name is not None else "none",
            **self.composer.settings(),
            "rate": self.rate,
        }

    @staticmethod
    def _new_stats() -> dict[str, Any]:
        return {
            "n": 0,
            "ee2": 0.0,
            "n_after": 0,
            "ee2_after": 0.0,
            "phit2": np.zeros(2),
            "n_phit": 0,
            "sat": 0,
            "res2": 0.0,
        }

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._raw = np.asarray(obs, dtype=np.float64).reshape(1, -1)
        self.composer.reset(1)
        self._fresh = True
        self._stats = self._new_stats()
        return self.composer.observe(self._raw)[0], info

    def step(self, action: Any) -> tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        if self._raw is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=np.float64)
        if a.size != 2:
            raise ValueError(f"the residual action must have 2 entries, got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"the residual action must be finite, got {action!r}")
        comp = self.composer
        previous = comp.action[0].copy()
        comp.set_residual(a.reshape(1, 2))
        st = self._stats
        total = 0.0
        k = 0
        terminated = truncated = False
        info: dict[str, Any] = {}
        mode, rs = self.reward_mode, self.reward_scale
        start = np.array([self._fresh])
        for k in range(1, self.decimation + 1):
            act = comp.control(self._raw, start)
            if self._fresh:
                self._fresh = False
                start = np.array([False])
            phi_hat = comp.phi_hat[0]
            obs, rew, terminated, truncated, info = self.env.step(act[0])
            self._raw = np.asarray(obs, dtype=np.float64).reshape(1, -1)
            err = float(info["ee_error"])
            if mode == "log":
                total += -math.log1p(err / rs)
            elif mode == "linear":
                total += -err / rs
            else:
                total += float(rew)
            st["n"] += 1
            st["ee2"] += err * err
            if float(info["t"]) > self.transient:
                st["n_after"] += 1
                st["ee2_after"] += err * err
                if phi_hat[0] == phi_hat[0]:  # finite estimate (NaN: the base has none)
                    st["phit2"] += (phi_hat - np.asarray(info["phi"])) ** 2
                    st["n_phit"] += 1
            st["sat"] += bool(np.any(info["saturated"]))
            st["res2"] += float(np.sum(comp.r[0] ** 2))
            if terminated or truncated:
                break
        reward = total / k - self.residual_penalty * float(np.sum(comp.action[0] ** 2))
        if self.smoothness_penalty:
            reward -= self.smoothness_penalty * float(np.sum((comp.action[0] - previous) ** 2))
        info = dict(info)
        info["residual_torque"] = comp.r[0].copy()
        info["residual_action"] = comp.action[0].copy()
        info["control_steps"] = k
        if terminated or truncated:
            n = max(st["n"], 1)
            info["residual_episode"] = {
                "ee_rms_mm": 1e3 * math.sqrt(st["ee2_after"] / st["n_after"]) if st["n_after"] else math.nan,
                "ee_rms_mm_total": 1e3 * math.sqrt(st["ee2"] / n),
                "phi_tilde_rms": (np.sqrt(st["phit2"] / st["n_phit"]) if st["n_phit"] else np.full(2, np.nan)),
                "saturation_fraction": st["sat"] / n,
                "residual_rms": math.sqrt(st["res2"] / (2 * n)),
                "residual_bound_fraction": float(comp.bound_fraction[0]),
                "guarded_fraction": float(comp.guarded_fraction[0]),
                "steps": st["n"],
            }
        return comp.observe(self._raw)[0], float(reward), bool(terminated), bool(truncated), info

"""Unmodelled actuator dynamics of ``RFAC-Arm2-v0``: an input delay and a first-order current-loop lag.

The paper's plant takes the commanded current as the motor current (``tau = n_r k_t i``, eq. 5). A real drive
has a transport delay between the controller's output and the power stage (computation, bus) and a current loop
of finite bandwidth. Two env keywords add them; both are off by default, and the env then runs exactly the code
it ran before they existed (bitwise the same episodes):

* ``action_delay`` = d [control steps], an integer in ``[0, MAX_ACTION_DELAY]``: the command given to
  ``step()`` at control step ``k`` reaches the current loop at step ``k + d``. The first ``d`` steps after a
  reset apply the drive's initial set-point, zero current (the arm starts at rest with no command in flight).
* ``current_bandwidth`` = f [Hz], None (off) or a finite number > 0: the current follows its set-point ``u``
  through a first-order lag ``T di/dt = u - i`` with the time constant ``T = 1 / (2 pi f)`` [s] (the -3 dB
  bandwidth of the closed current loop is ``f``), starting from zero current at reset.

The chain is ``action -> clip to [-1, 1] (the current limit) -> delay -> lag -> applied current``; the clip comes
first, so ``info["saturated"]`` flags the *command* given to that ``step()`` (whether or not it has been applied
yet), while ``info["current"]`` and ``info["tau"]`` are the *applied* values. A lag of a clipped set-point never
leaves ``[-1, 1]``, so the applied current respects the limit too.

**Discretisation (exact, zero-order hold).** The set-point is constant over a control step of length ``dt``
[s]. With ``beta = 2 pi f dt`` [-] and the lag's state ``x_k`` (the current at the start of step ``k``,
normalised by ``i_max``), the exact solution over the step gives

* the state at the end of the step, ``x_{k+1} = u_k + (x_k - u_k) a`` with ``a = exp(-beta)`` [-]
  (:attr:`ActuatorDynamics.decay`), and
* the mean current over the step, ``i_k = u_k + (x_k - u_k) w`` with ``w = (1 - a) / beta`` [-]
  (:attr:`ActuatorDynamics.mean_weight`), which the env applies during step ``k`` (a constant torque per step,
  ``tau_k = i_k tau_max``, with the same impulse as the continuous lag's).

So ``f -> inf`` gives ``a, w -> 0`` (no lag) and ``f -> 0`` holds the current at its initial value. The phase lag
of the current at a frequency ``F`` [Hz] is ``atan(F / f)``; a delay of ``d`` steps adds ``2 pi F d dt`` [rad].

:class:`Actuator` is the single env's per-episode state and :class:`BatchActuator` the vector env's (one row per
arm, each arm with its own delay and bandwidth); both apply the same float operations in the same order, so a
lockstep batch equals single-env runs bitwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "MAX_ACTION_DELAY",
    "ActuatorDynamics",
    "Actuator",
    "BatchActuator",
    "check_action_delay",
    "check_current_bandwidth",
]

#: Largest ``action_delay`` [control steps] (10 s at the default 1 kHz; the vector env keeps one command per step
#: of the delay for every arm).
MAX_ACTION_DELAY = 10_000
_NOT_NUMBERS = (str, bytes, bool, np.bool_)


def check_action_delay(value: Any) -> int:
    """``action_delay`` as an ``int`` in ``[0, MAX_ACTION_DELAY]`` [control steps], else ``ValueError`` naming it.

    Accepts ``int`` and numpy integers (not ``bool``, not floats: a delay is a whole number of control steps).
    """
    rule = f"an integer number of control steps in [0, {MAX_ACTION_DELAY}] (int or a numpy integer; not bool)"
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"action_delay must be {rule}, got {value!r} ({type(value).__name__})")
    if not 0 <= int(value) <= MAX_ACTION_DELAY:
        raise ValueError(f"action_delay must be {rule}, got {value!r}")
    return int(value)


def check_current_bandwidth(value: Any) -> float | None:
    """``current_bandwidth`` as None (no lag) or a finite ``float`` > 0 [Hz], else ``ValueError`` naming it."""
    if value is None:
        return None
    rule = "None (no current-loop lag) or a finite real number > 0 [Hz] (int, float or a numpy scalar)"
    if isinstance(value, _NOT_NUMBERS) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"current_bandwidth must be {rule}, got {value!r} ({type(value).__name__})")
    try:
        v = float(value)
    except OverflowError:  # a Python int beyond the float range
        v = math.inf
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"current_bandwidth must be {rule}, got {value!r}")
    return v


@dataclass(frozen=True)
class ActuatorDynamics:
    """The validated actuator keywords of one env and their discretisation (see the module docstring).

    Attributes:
        delay: ``action_delay`` [control steps].
        bandwidth: ``current_bandwidth`` [Hz], or None (no lag).
        dt: the control step [s].
        decay: ``a = exp(-2 pi f dt)`` [-], the lag state's decay per step (0 without a lag).
        mean_weight: ``w = (1 - a) / (2 pi f dt)`` [-], the weight of the start-of-step state in the step's mean
            current (0 without a lag).
    """

    delay: int = 0
    bandwidth: float | None = None
    dt: float = 0.001
    decay: float = 0.0
    mean_weight: float = 0.0

    @classmethod
    def from_keywords(cls, action_delay: Any, current_bandwidth: Any, dt: float) -> ActuatorDynamics:
        """Check the two env keywords (``ValueError`` naming the bad one) and discretise the lag for ``dt`` [s]."""
        delay = check_action_delay(action_delay)
        f = check_current_bandwidth(current_bandwidth)
        if f is None:
            return cls(delay, None, float(dt))
        beta = 2.0 * math.pi * f * float(dt)  # [-]; expm1 keeps w accurate for a lag much slower than a step
        if beta == 0.0:  # a bandwidth so low that 2 pi f dt underflows: the current never moves
            return cls(delay, f, float(dt), 1.0, 1.0)
        return cls(delay, f, float(dt), math.exp(-beta), -math.expm1(-beta) / beta)

    @property
    def active(self) -> bool:
        """Whether the actuator changes anything (a delay or a lag); False at the defaults."""
        return self.delay > 0 or self.bandwidth is not None

    @property
    def time_constant(self) -> float | None:
        """The lag's time constant ``1 / (2 pi f)`` [s], or None."""
        return None if self.bandwidth is None else 1.0 / (2.0 * math.pi * self.bandwidth)

    @property
    def delay_s(self) -> float:
        """The input delay in seconds, ``delay * dt`` [s]."""
        return self.delay * self.dt


class Actuator:
    """The per-episode state of one env's actuator (delay line and lag state), in units of ``i_max`` [-].

    Call :meth:`reset` at every env reset and :meth:`apply` once per control step with the clipped command.
    """

    def __init__(self, dynamics: ActuatorDynamics) -> None:
        self.dynamics = dynamics
        self._slots = dynamics.delay + 1
        self.reset()

    def reset(self) -> None:
        """Zero current and no command in flight."""
        self._line: list[tuple[float, float]] = [(0.0, 0.0)] * self._slots
        self._k = 0
        self._x1 = self._x2 = 0.0

    def apply(self, c1: float, c2: float) -> tuple[float, float]:
        """The applied current of this control step [-] (fraction of ``i_max``) for the clipped command ``c``."""
        line, k, slots = self._line, self._k, self._slots
        line[k % slots] = (c1, c2)
        u1, u2 = line[(k + 1) % slots]  # the command of step k - delay (zero before the first one arrives)
        self._k = k + 1
        dyn = self.dynamics
        if dyn.bandwidth is None:
            return u1, u2
        x1, x2 = self._x1, self._x2
        w, a = dyn.mean_weight, dyn.decay
        i1, i2 = u1 + (x1 - u1) * w, u2 + (x2 - u2) * w
        self._x1, self._x2 = u1 + (x1 - u1) * a, u2 + (x2 - u2) * a
        return i1, i2


class BatchActuator:
    """The actuators of ``n`` arms stepping in lockstep (the vector env's), each with its own dynamics.

    The same operations as :class:`Actuator`, on rows: ``apply(rows, k, c)`` for the arms ``rows`` at their step
    counts ``k`` (steps since each arm's reset).
    """

    def __init__(self, dynamics: list[ActuatorDynamics]) -> None:
        self.dynamics = list(dynamics)
        n = len(self.dynamics)
        self.slots = np.array([d.delay + 1 for d in self.dynamics], dtype=np.int64)  # (n,)
        self.delayed = bool((self.slots > 1).any())
        self.lagged_mask = np.array([d.bandwidth is not None for d in self.dynamics], dtype=bool)
        self.lagged = bool(self.lagged_mask.any())
        self.decay = np.array([d.decay for d in self.dynamics], dtype=np.float64)[:, None]  # (n, 1)
        self.mean_weight = np.array([d.mean_weight for d in self.dynamics], dtype=np.float64)[:, None]
        self.active = self.delayed or self.lagged
        self._line = np.zeros((n, int(self.slots.max(initial=1)), 2))
        self._x = np.zeros((n, 2))

    def reset(self, i: int) -> None:
        """Arm ``i``: zero current and no command in flight."""
        self._line[i] = 0.0
        self._x[i] = 0.0

    def apply(self, rows: NDArray[np.intp], k: NDArray[np.int64], c: NDArray[np.float64]) -> NDArray[np.float64]:
        """The applied currents [-] (shape ``(len(rows), 2)``) of the arms ``rows`` at steps ``k`` for the clipped
        commands ``c``; arms without a delay or a lag get ``c`` itself."""
        u = c
        if self.delayed:
            slots = self.slots[rows]
            self._line[rows, k % slots] = c
            u = self._line[rows, (k + 1) % slots]
        if not self.lagged:
            return u
        out = u.copy()
        m = self.lagged_mask[rows]
        sub = rows[m]
        uu, x = u[m], self._x[sub]
        out[m] = uu + (x - uu) * self.mean_weight[sub]
        self._x[sub] = uu + (x - uu) * self.decay[sub]
        return out

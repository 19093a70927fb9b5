"""The ``RFAC-Arm2-v0`` environment: a current-controlled two-link horizontal arm simulated with pymunk."""

from __future__ import annotations

import functools
import math
import threading
import weakref
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from .actuator import Actuator, ActuatorDynamics
from .model import ArmModel, ArmParams
from .render import available_render_modes, check_human_rendering
from .sim import ArmSimulation
from .trajectories import (
    CircleTrajectory,
    SumTrajectory,
    TimeScaled,
    check_pair,
    check_real,
    check_sign,
    circle_option_conflicts,
    evaluate_trajectory,
    is_real,
    make_trajectory,
    shortest_period,
    table_key,
)

__all__ = ["RFACArm2Env", "OBSERVATION_LAYOUT", "OBSERVATION_BOUNDS", "ResetNeededError", "make_disturbance"]

#: Observation layout: name -> slice into the observation vector.
OBSERVATION_LAYOUT: dict[str, slice] = {
    "q": slice(0, 2),
    "qd": slice(2, 4),
    "q_d": slice(4, 6),
    "qd_d": slice(6, 8),
    "qdd_d": slice(8, 10),
    "t": slice(10, 11),
    "phase": slice(11, 13),
}
_OBS_DIM = 13

#: Fixed bounds of the observation (the joint-velocity bound is ``max_speed``, the time bound ``duration + 1``):
#: a measured or desired angle within +-1e3 rad, a desired speed within +-1e4 rad/s, a desired acceleration
#: within +-1e5 rad/s^2. The env rejects references outside them and truncates an episode whose arm winds past
#: the angle bound, so every observation lies in ``observation_space``.
OBSERVATION_BOUNDS: dict[str, float] = {"q": 1e3, "q_d": 1e3, "qd_d": 1e4, "qdd_d": 1e5}
_Q_MAX = OBSERVATION_BOUNDS["q"]

#: Keyword limits (see the class docstring).
DT_RANGE = (1e-6, 0.05)
MAX_SUBSTEPS = 1000
MAX_EPISODE_STEPS = 10_000_000
MAX_WEIGHT = 1e12
MIN_ENCODER_RESOLUTION = 1e-12
_F32_MAX = float(np.finfo(np.float32).max)
_NOT_NUMBERS = (str, bytes, bool, np.bool_)

_CIRCLE_DEFAULTS = {"omega": 4.0, "center": (0.24, 0.24), "radius": 0.15, "elbow": 1}
_CIRCLE_KEYWORD = {"omega": "omega", "center": "circle_center", "radius": "circle_radius", "elbow": "elbow"}

DisturbanceSpec = None | Sequence[float] | Mapping[str, Any] | Callable[[float], Sequence[float]]

#: The allowed forms of the ``disturbance`` keyword, quoted by every error about it.
DISTURBANCE_FORMS = (
    "None, [tau_a1, tau_a2] (two finite torques [N m]), a dict with keys among "
    "['amplitude', 'constant', 'frequency', 'phase'] ('constant', 'amplitude': one number or two [N m]; "
    "'frequency' [Hz], 'phase' [rad]: one number each), or a callable t -> (tau_a1, tau_a2)"
)


def _torque_pair(key: str, value: Any) -> tuple[float, float]:
    """A disturbance ``constant``/``amplitude``: one finite number (both joints) or two."""
    if is_real(value):
        v = check_real(f"disturbance[{key!r}]", value, unit="N m")
        return v, v
    try:
        return check_pair(f"disturbance[{key!r}]", value, "N m")
    except ValueError:
        raise ValueError(f"disturbance[{key!r}] must be one or two finite torques [N m], got {value!r}") from None


def make_disturbance(spec: DisturbanceSpec) -> Callable[[float], tuple[float, float]] | None:
    """Disturbance torque ``tau_a(t)`` [N m] of eq. 19 from a spec.

    * ``None``: no disturbance.
    * ``[c1, c2]``: constant torque.
    * ``{"constant": [..], "amplitude": [..], "frequency": f_Hz, "phase": rad}``:
      ``tau_a = constant + amplitude * sin(2 pi f t + phase)``; ``constant`` and ``amplitude`` are one number
      (both joints) or two, every key is optional (default 0).
    * a callable ``t -> (tau_a1, tau_a2)`` (checked at every step: two finite torques).

    Raises:
        ValueError: naming ``disturbance`` (and the key) and listing the allowed forms.
    """
    if spec is None:
        return None
    if callable(spec):

        def fn(t: float) -> tuple[float, float]:
            out = spec(t)
            try:
                v = np.asarray(out, dtype=np.float64)
            except (TypeError, ValueError):
                v = np.full(0, np.nan)
            if v.shape != (2,) or not np.all(np.isfinite(v)):
                raise ValueError(f"the disturbance callable must return 2 finite torques [N m], got {out!r}")
            return float(v[0]), float(v[1])

        return fn
    if isinstance(spec, Mapping):
        valid = {"constant", "amplitude", "frequency", "phase"}
        unknown = sorted((k for k in spec if k not in valid), key=repr)
        if unknown:
            raise ValueError(f"unknown disturbance key(s) {unknown}; valid: {sorted(valid)}")
        c1, c2 = _torque_pair("constant", spec.get("constant", 0.0))
        a1, a2 = _torque_pair("amplitude", spec.get("amplitude", 0.0))
        if not (math.isfinite(abs(c1) + abs(a1)) and math.isfinite(abs(c2) + abs(a2))):
            raise ValueError(f"disturbance: |constant| + |amplitude| must be finite [N m], got {dict(spec)!r}")
        f = check_real("disturbance['frequency']", spec.get("frequency", 0.0), unit="Hz")
        ph = check_real("disturbance['phase']", spec.get("phase", 0.0), unit="rad")
        w = 2 * math.pi * f
        return lambda t: (c1 + a1 * math.sin(w * t + ph), c2 + a2 * math.sin(w * t + ph))
    if isinstance(spec, (str, bytes)) or not isinstance(spec, (Sequence, np.ndarray)):
        raise ValueError(f"disturbance must be {DISTURBANCE_FORMS}; got {spec!r} ({type(spec).__name__})")
    try:
        c1, c2 = check_pair("disturbance", spec, "N m")
    except ValueError:
        raise ValueError(f"disturbance must be {DISTURBANCE_FORMS}; got {spec!r}") from None
    return lambda t: (c1, c2)


class _ReferenceTables:
    """An env's per-step reference tables, read-only: ``ref`` (q_d, qd_d, qdd_d; shape (n_steps + 1, 6)), ``ee_d``
    (the desired end effector [m], (n_steps + 1, 2)) and ``phase`` (sin, cos of 2 pi t / period, (n_steps + 1, 2)).

    One object is shared by the envs whose reference is keyed equal (see :func:`_shared_tables`)."""

    def __init__(self, ref: NDArray[np.float64], ee_d: NDArray[np.float64], phase: NDArray[np.float64]) -> None:
        for a in (ref, ee_d, phase):
            a.setflags(write=False)
        self.ref, self.ee_d, self.phase = ref, ee_d, phase
        self.nbytes = ref.nbytes + ee_d.nbytes + phase.nbytes


# The cache of reference tables (computing them is most of an env's construction: ~10 ms for 10,000 steps of the
# circle). Keyed by everything that determines them (rfac_gym.trajectories.table_key of a trajectory the env built
# itself from its spec, the arm's link lengths, dt, n_steps, the period), so a hit returns the very values the
# computation would. Every table some live env holds is found (weak references: a batch of arms that differ
# only in gains or weights computes its reference once, whatever the order of the arms); the few last used small
# ones are also kept after their envs are gone (for the next batch of a sweep).
_TABLES_LOCK = threading.Lock()
_LIVE_TABLES: weakref.WeakValueDictionary[Any, _ReferenceTables] = weakref.WeakValueDictionary()
_RECENT_TABLES: OrderedDict[Any, _ReferenceTables] = OrderedDict()
#: at most this many tables kept after their envs are gone, together at most _RECENT_TABLES_BYTES bytes
_RECENT_TABLES_SIZE = 4
_RECENT_TABLES_BYTES = 64 * 2**20


def _shared_tables(key: Any) -> _ReferenceTables | None:
    """The cached tables of ``key`` (None if none are cached)."""
    with _TABLES_LOCK:
        tables = _RECENT_TABLES.get(key)
        if tables is None:
            tables = _LIVE_TABLES.get(key)
            if tables is None:
                return None
        _remember(key, tables)
        return tables


def _keep_tables(key: Any, tables: _ReferenceTables) -> None:
    """Cache ``tables`` under ``key``."""
    with _TABLES_LOCK:
        _LIVE_TABLES[key] = tables
        _remember(key, tables)


def _remember(key: Any, tables: _ReferenceTables) -> None:
    """Make ``tables`` the most recently used of the kept ones, if small enough (call with the lock held)."""
    if tables.nbytes > _RECENT_TABLES_BYTES:
        return
    _RECENT_TABLES[key] = tables
    _RECENT_TABLES.move_to_end(key)
    while len(_RECENT_TABLES) > _RECENT_TABLES_SIZE or sum(t.nbytes for t in _RECENT_TABLES.values()) > (
        _RECENT_TABLES_BYTES
    ):
        _RECENT_TABLES.popitem(last=False)


class ResetNeededError(gym.error.ResetNeeded, RuntimeError):
    """``step()`` called before the first ``reset()`` or after the episode ended (a ``RuntimeError`` too)."""


class RFACArm2Env(gym.Env[NDArray[np.float32], NDArray[np.float32]]):
    """
    ## Description

    A two-link planar arm moving in the horizontal plane (no gravity), driven by two current-controlled
    motors, simulated with pymunk. The task is to track a reference trajectory; by default the paper's
    circle (centre (0.24, 0.24) m, radius 0.15 m, 4 rad/s) starting at rest from (0.5, 0) m, as in
    "Model Identification for Robot Manipulators using Regressor-Free Adaptive Control" (Fig. 9).
    The plant is ``M(q) qdd + N(q, qd) + F qd + tau_c + tau_a = tau`` (eq. 1, 19) with ``tau = n_r k_t i``
    (eq. 5). The true analytic model is ``env.unwrapped.model`` (for oracle baselines and scoring only).

    ## Action Space

    ``Box(-1, 1, (2,), float32)``: armature current command of each motor as a fraction of its limit
    ``i_max``. The joint torque is ``action * tau_max`` with ``tau_max = n_r k_t i_max`` [N m]. Actions outside
    ``[-1, 1]`` are clipped (hard current limit) and flagged in ``info["saturated"]``; a non-finite action, or
    anything but 2 real numbers (shape ``(2,)``), raises ``ValueError`` before the physics is touched.
    By default the clipped command is the applied current; ``action_delay`` and ``current_bandwidth`` insert an
    input delay and a current-loop lag between them (:mod:`rfac_gym.actuator`): ``info["saturated"]`` then
    flags the command given to this step, ``info["current"]`` and ``info["tau"]`` are the applied values.

    ## Observation Space

    ``Box(float32, shape (13,))``, layout in ``env.unwrapped.observation_layout``:

    | slice | name    | meaning                                       | unit    |
    |-------|---------|-----------------------------------------------|---------|
    | 0:2   | q       | measured joint angles (noise, quantisation)   | rad     |
    | 2:4   | qd      | measured joint velocities (noise)             | rad/s   |
    | 4:6   | q_d     | desired joint angles                          | rad     |
    | 6:8   | qd_d    | desired joint velocities                      | rad/s   |
    | 8:10  | qdd_d   | desired joint accelerations                   | rad/s^2 |
    | 10    | t       | time since reset                              | s       |
    | 11:13 | phase   | sin, cos of 2 pi t / period of the reference  | -       |

    ## Rewards

    ``r = -(w_ee |x - x_d|^2 + w_q |q - q_d|^2 + w_current |action|^2)`` per step with the end-effector error
    in m and the joint error in rad, from the true (noise-free) state. Each term is in ``info``
    (``reward_ee``, ``reward_q``, ``reward_current``).

    ## Starting State

    At rest at the Cartesian point ``start_xy`` (default (0.5, 0) m, i.e. ``q = (0, 0)``), or at
    ``initial_q`` / ``initial_qd``, or on the reference (``initial_q="reference"``). ``initial_noise`` [rad]
    adds a uniform perturbation drawn from ``self.np_random``.

    ## Episode End

    Truncated after ``duration`` seconds. Truncated early, with ``info["diverged"] = True``, if the simulated
    state becomes non-finite, a joint speed exceeds ``max_speed``, a joint angle leaves the observation bound
    +-1e3 rad, or a pivot separates by more than ``max_joint_separation``. The task never terminates. ``step``
    after the end (or before the first ``reset``) raises :class:`ResetNeededError` (a
    ``gymnasium.error.ResetNeeded`` and a ``RuntimeError``): call ``reset()``.

    ## Arguments

    ``gymnasium.make("RFAC-Arm2-v0", **kwargs)`` with:

    * ``arm``: :class:`~rfac_gym.model.ArmParams` or a dict of its fields (default: the paper-like arm).
    * ``trajectory``: ``"circle"`` (default), ``"fourier"``, ``"circle+fourier"``, a dict spec or any
      callable ``t -> (q_d, qd_d, qdd_d)`` (see :func:`rfac_gym.trajectories.make_trajectory`).
    * ``trajectory_speed`` [-] = 1, in (0, 1e6]: the reference is played at this pace, ``q_d(t) = q_ref(speed t)``
      (:class:`~rfac_gym.trajectories.TimeScaled`: the same path, its period divided by the speed; 0.25 is four
      times slower).
    * ``omega`` [rad/s] = 4 (non-zero), ``circle_center`` [m] = (0.24, 0.24), ``circle_radius`` [m] = 0.15
      (> 0), ``elbow`` = +1 (+1 or -1): circle options. They apply only to a circle (``"circle"``,
      ``"circle+fourier"`` or their dict specs): a non-default value with another trajectory, or one the dict spec
      also sets, raises (``elbow`` also picks the inverse-kinematics branch of ``start_xy``).
    * ``dt`` [s] = 0.001, in [1e-6, 0.05]: control step; ``substeps`` = 2, an integer in [1, 1000]: physics
      substeps per control step.
    * ``duration`` [s] = 10: episode length, at least one ``dt`` and at most 1e7 steps.
    * ``start_xy`` [m] = (0.5, 0) (reachable), ``initial_q`` [rad] = None (or ``"reference"``, or two angles
      within +-1e3), ``initial_qd`` [rad/s] = (0, 0) (within +-``max_speed``), ``initial_noise`` [rad] = 0
      (``|q0| + initial_noise <= 1e3``). ``start_xy`` applies only when ``initial_q`` is None, and ``initial_qd``
      not with ``initial_q="reference"`` (which starts at the reference's velocity): a non-default value there
      raises.
    * ``q_noise_std`` [rad] = 0, ``qd_noise_std`` [rad/s] = 0 (>= 0): Gaussian sensor noise;
      ``encoder_resolution`` [rad] = 0: angle quantisation step (0 = off, else >= 1e-12). Measurements saturate
      at the observation bounds.
    * ``disturbance``: ``tau_a`` of eq. 19, see :func:`make_disturbance` (default None); a sinusoid's
      ``frequency`` must not exceed the Nyquist frequency ``1 / (2 dt)``.
    * ``w_ee`` [1/m^2] = 1e4, ``w_q`` [1/rad^2] = 0.1, ``w_current`` = 1e-3: reward weights, in [0, 1e12].
    * ``max_speed`` [rad/s] = 200 (> 0, finite in float32), ``max_joint_separation`` [m] = 1e-3 (> 0):
      divergence limits.
    * ``action_delay`` [control steps] = 0, an integer in [0, 10000]: the command given to ``step()`` is applied
      that many steps later (the first steps after a reset apply zero current).
    * ``current_bandwidth`` [Hz] = None (off), else a finite number > 0: the applied current follows the
      (delayed) command through a first-order lag of time constant ``1 / (2 pi f)``, discretised exactly
      (:mod:`rfac_gym.actuator`). With both at their defaults the env is exactly the paper's plant.
    * ``render_mode``: None, ``"rgb_array"`` (numpy only, works headless) or ``"human"`` (a matplotlib window:
      without a display, or with a non-interactive matplotlib backend, construction raises ``ValueError``
      pointing to ``"rgb_array"``). ``env.metadata["render_modes"]`` lists only the modes this process can serve.

    Every numeric keyword takes a real number (``int``, ``float``, numpy scalars such as ``np.float32(0.001)``);
    ``bool``, strings, NaN and infinities are rejected. Every invalid value raises ``ValueError`` at
    construction (all but the reference's own checks before the reference table is computed), with a message
    naming the keyword and what is allowed.
    The reference must be samplable (its fastest period >= 2 ``dt``, i.e. ``|omega| <= pi / dt`` for the circle)
    and fit the observation bounds (``|q_d| <= 1e3`` rad, ``|qd_d| <= 1e4`` rad/s, ``|qdd_d| <= 1e5`` rad/s^2,
    :data:`OBSERVATION_BOUNDS`; about ``|omega| <= 220`` rad/s for the default circle), so every observation
    lies in ``observation_space``.

    ## Version History

    * v0: initial version.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 50}

    def __init__(
        self,
        arm: ArmParams | Mapping[str, Any] | None = None,
        trajectory: Any = "circle",
        omega: float = 4.0,
        circle_center: Sequence[float] = (0.24, 0.24),
        circle_radius: float = 0.15,
        elbow: int = 1,
        dt: float = 0.001,
        substeps: int = 2,
        duration: float = 10.0,
        start_xy: Sequence[float] = (0.5, 0.0),
        initial_q: Sequence[float] | str | None = None,
        initial_qd: Sequence[float] = (0.0, 0.0),
        initial_noise: float = 0.0,
        q_noise_std: float = 0.0,
        qd_noise_std: float = 0.0,
        encoder_resolution: float = 0.0,
        disturbance: DisturbanceSpec = None,
        w_ee: float = 1e4,
        w_q: float = 0.1,
        w_current: float = 1e-3,
        max_speed: float = 200.0,
        max_joint_separation: float = 1e-3,
        trajectory_speed: float = 1.0,
        action_delay: int = 0,
        current_bandwidth: float | None = None,
        render_mode: str | None = None,
    ) -> None:
        # -- scalars: real numbers only (numpy scalars fine, bool/str not), finite, in range -----------------
        if render_mode is not None and render_mode not in type(self).metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be one of {type(self).metadata['render_modes']} or None, got {render_mode!r}"
            )
        if render_mode == "human":
            check_human_rendering()  # fails now, naming the missing display, rather than showing nothing
        if arm is not None and not isinstance(arm, (ArmParams, Mapping)):
            raise ValueError(f"arm must be an ArmParams, a dict of its fields or None, got {arm!r}")
        try:
            self.arm = arm if isinstance(arm, ArmParams) else ArmParams.from_dict(arm or {})
        except (TypeError, ValueError) as exc:
            raise ValueError(f"arm: {exc}") from None
        try:
            self.model = ArmModel(self.arm)
            derived = [*self.arm.link1_rigid_body(), *self.arm.link2_rigid_body(), *self.arm.tau_max]
            derived += self.model.coefficients().tolist()
        except ArithmeticError as exc:  # OverflowError of extreme (individually valid) fields
            raise ValueError(f"arm: the parameters overflow the arm's derived quantities ({exc})") from None
        if not all(math.isfinite(v) for v in derived):
            raise ValueError(f"arm: the parameters overflow the arm's derived inertias or torque limits ({self.arm})")
        dt_v = check_real("dt", dt, low=DT_RANGE[0], high=DT_RANGE[1], unit="s")
        if isinstance(substeps, (bool, np.bool_)) or not isinstance(substeps, (int, np.integer)):
            raise ValueError(f"substeps must be an integer in [1, {MAX_SUBSTEPS}], got {substeps!r}")
        if not 1 <= substeps <= MAX_SUBSTEPS:
            raise ValueError(f"substeps must be an integer in [1, {MAX_SUBSTEPS}], got {substeps!r}")
        duration_v = check_real("duration", duration, low=0.0, low_open=True, unit="s")
        if duration_v < dt_v * (1.0 - 1e-9):
            raise ValueError(
                f"duration ({duration_v!r} s) must be at least one control step dt ({dt_v!r} s): "
                "an episode has round(duration / dt) >= 1 steps"
            )
        if not duration_v / dt_v <= MAX_EPISODE_STEPS + 0.5:
            raise ValueError(
                f"duration / dt = {duration_v!r} / {dt_v!r} = {duration_v / dt_v:.4g} steps; at most "
                f"{MAX_EPISODE_STEPS:,} steps per episode are allowed (the reference is precomputed per step)"
            )
        max_speed_v = check_real("max_speed", max_speed, low=0.0, high=_F32_MAX, low_open=True, unit="rad/s")
        speed_v = check_real("trajectory_speed", trajectory_speed, low=0.0, high=1e6, low_open=True, unit="-")
        check_real("max_joint_separation", max_joint_separation, low=0.0, low_open=True, unit="m")
        for name, val, unit in (("initial_noise", initial_noise, "rad"), ("q_noise_std", q_noise_std, "rad")):
            check_real(name, val, low=0.0, unit=unit)
        check_real("qd_noise_std", qd_noise_std, low=0.0, unit="rad/s")
        res = check_real("encoder_resolution", encoder_resolution, low=0.0, unit="rad")
        if 0.0 < res < MIN_ENCODER_RESOLUTION:
            raise ValueError(
                f"encoder_resolution must be 0 (off) or >= {MIN_ENCODER_RESOLUTION:g} rad (finer steps are below "
                f"the float64 resolution of the angle), got {encoder_resolution!r}"
            )
        for name, val in (("w_ee", w_ee), ("w_q", w_q), ("w_current", w_current)):
            check_real(name, val, low=0.0, high=MAX_WEIGHT)
        #: the input delay and current-loop lag (fixed at construction; ``action_delay``, ``current_bandwidth``)
        self.actuator_dynamics = ActuatorDynamics.from_keywords(action_delay, current_bandwidth, dt_v)
        # the delay line and lag state (None at the defaults: the step is then the paper's plant, unchanged)
        self._actuator = Actuator(self.actuator_dynamics) if self.actuator_dynamics.active else None
        self._disturbance = make_disturbance(disturbance)
        self.disturbance_spec = disturbance
        if isinstance(disturbance, Mapping) and abs(float(disturbance.get("frequency", 0.0))) > 0.5 / dt_v:
            raise ValueError(
                f"disturbance['frequency'] = {disturbance['frequency']!r} Hz is above the Nyquist frequency "
                f"1 / (2 dt) = {0.5 / dt_v:g} Hz: the disturbance is held over each control step, so the env "
                "cannot apply it (it would alias to a slower one)"
            )
        self.render_mode = render_mode
        # "human" is listed only where a window can open, so Gymnasium's check_env passes headless
        self.metadata = {**type(self).metadata, "render_modes": available_render_modes()}
        self.dt, self.substeps, self.duration = dt_v, int(substeps), duration_v
        self.n_steps = int(round(duration_v / dt_v))
        self.q_noise_std, self.qd_noise_std = float(q_noise_std), float(qd_noise_std)
        self.encoder_resolution, self.initial_noise = res, float(initial_noise)
        self.w_ee, self.w_q, self.w_current = float(w_ee), float(w_q), float(w_current)
        self.max_speed, self.max_joint_separation = max_speed_v, float(max_joint_separation)
        self.observation_layout = dict(OBSERVATION_LAYOUT)
        self.tau_max = self.arm.tau_max
        self.i_max = self.arm.i_max
        self.torque_per_amp = self.arm.torque_per_amp

        # -- the starting state (checked before the reference is computed): every keyword given is used --------
        elbow_v = check_sign("elbow", elbow)
        start = check_pair("start_xy", start_xy, "m")
        qd0 = check_pair("initial_qd", initial_qd, "rad/s")
        if initial_q is not None and start != (0.5, 0.0):
            raise ValueError(
                f"start_xy={start_xy!r} would be ignored: initial_q={initial_q!r} sets the start. Give one."
            )
        q0: NDArray[np.float64] | None = None  # None: initial_q="reference", set once the reference is known
        if initial_q is None:
            try:
                with np.errstate(over="ignore", invalid="ignore"):
                    q0 = self.model.inverse_kinematics(start[0], start[1], elbow=elbow_v)
            except ValueError as exc:
                raise ValueError(f"start_xy={start_xy!r} is not reachable by the arm: {exc}") from None
        elif isinstance(initial_q, str) and initial_q == "reference":
            if qd0 != (0.0, 0.0):
                raise ValueError(
                    f"initial_qd={initial_qd!r} would be ignored: initial_q='reference' starts at the reference's "
                    "velocity. Give one."
                )
        else:
            try:
                q0 = np.array(check_pair("initial_q", initial_q, "rad"), dtype=np.float64)
            except ValueError:
                raise ValueError(
                    f"initial_q must be None, 'reference' or two finite angles [rad], got {initial_q!r}"
                ) from None
            if float(np.max(np.abs(q0))) > _Q_MAX:
                raise ValueError(
                    f"initial_q must lie within +-{_Q_MAX:g} rad (the observation bound), got {initial_q!r}"
                )
        if max(abs(qd0[0]), abs(qd0[1])) > max_speed_v:
            raise ValueError(f"initial_qd must lie within +-max_speed = {max_speed_v!r} rad/s, got {initial_qd!r}")
        if q0 is not None:
            self._check_initial_noise(q0, initial_noise)

        # -- the reference: circle keywords only where a circle uses them ---------------------------------
        values: dict[str, Any] = {
            "omega": check_real("omega", omega, nonzero=True, unit="rad/s"),
            "center": check_pair("circle_center", circle_center, "m"),
            "radius": check_real("circle_radius", circle_radius, low=0.0, low_open=True, unit="m"),
            "elbow": elbow_v,
        }
        given = {k: v for k, v in values.items() if v != _CIRCLE_DEFAULTS[k]}
        ignored, duplicated = circle_option_conflicts(trajectory, given)
        for key in ignored + duplicated:
            if key == "elbow" and initial_q is None:
                del given[key]  # still used: it picks the inverse-kinematics branch of start_xy
                continue
            kw = _CIRCLE_KEYWORD[key]
            if key in ignored:
                why = f"it only applies to circle trajectories ('circle', 'circle+fourier'); trajectory={trajectory!r}"
                if key == "elbow":
                    why += " has no circle and initial_q is set, so start_xy's inverse kinematics does not use it"
                raise ValueError(f"{kw}={given[key]!r} would be ignored: {why}. Remove it.")
            raise ValueError(
                f"{kw}={given[key]!r} would be ignored: trajectory={trajectory!r} sets {key!r} itself. "
                "Give it only once."
            )
        context = ", ".join([f"trajectory={trajectory!r}"] + [f"{_CIRCLE_KEYWORD[k]}={v!r}" for k, v in given.items()])
        if arm is not None:
            context += f", arm with l1={self.arm.l1:g} m, l2={self.arm.l2:g} m"
        try:
            self.trajectory = make_trajectory(trajectory, self.model, **given)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"invalid reference ({context}): {exc}") from None
        self.trajectory_speed = speed_v
        if speed_v != 1.0:
            self.trajectory = TimeScaled(self.trajectory, speed_v)
            context += f", trajectory_speed={speed_v:g}"
        period = getattr(self.trajectory, "period", None)
        if period is not None and not (is_real(period) and 0.0 < float(period) < math.inf):
            raise ValueError(f"trajectory.period must be None or a finite period > 0 [s], got {period!r} ({context})")
        self.period: float | None = float(period) if period else None
        fastest = shortest_period(self.trajectory)
        if fastest is not None and fastest < 2.0 * self.dt:
            raise ValueError(
                f"the reference ({context}) repeats every {fastest:.4g} s, faster than the env can sample it: "
                f"its period must be >= 2 dt = {2.0 * self.dt:g} s (circle: |omega| <= pi / dt = "
                f"{math.pi / self.dt:.6g} rad/s; Fourier series: omega_f * harmonics <= pi / dt)"
            )
        # the per-step tables (read-only): cached, shared by the envs with the same reference (_shared_tables),
        # for a trajectory built here from its spec (a user's callable or object is always evaluated)
        tables_key: tuple[Any, ...] | None = None
        if isinstance(trajectory, (str, dict)) and type(self.arm) is ArmParams:
            traj_key = table_key(self.trajectory)
            if traj_key is not None:
                bits = [float(v).hex() for v in (self.arm.l1, self.arm.l2, self.dt, self.period or 0.0)]
                tables_key = (traj_key, *bits, self.n_steps)
        tables = None if tables_key is None else _shared_tables(tables_key)
        if tables is None:
            tables = self._reference_tables(context)
            if tables_key is not None:
                _keep_tables(tables_key, tables)
        self._tables = tables
        self._ref = tables.ref  # (n+1, 6): q_d, qd_d, qdd_d
        self._ee_d_table = tables.ee_d  # (n+1, 2) [m]
        self._phase_table = tables.phase  # (n+1, 2)

        if q0 is None:  # initial_q="reference": on the reference, at its velocity
            q0 = self._ref[0, 0:2].copy()
            qd0 = (float(self._ref[0, 2]), float(self._ref[0, 3]))
            if max(abs(qd0[0]), abs(qd0[1])) > max_speed_v:
                raise ValueError(
                    f"initial_q='reference' starts at the reference velocity {qd0} rad/s, beyond max_speed = "
                    f"{max_speed_v!r} rad/s (the episode would diverge at once); raise max_speed"
                )
            self._check_initial_noise(q0, initial_noise)
        self._q0 = q0
        self._qd0 = np.array(qd0, dtype=np.float64)

        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        # Finite bounds (Gymnasium warns on infinite ones): angles may wind, so +-1e3 rad; speeds up to the
        # divergence limit; reference speeds +-1e4 rad/s and accelerations +-1e5 rad/s^2 (OBSERVATION_BOUNDS).
        high = np.array(
            [_Q_MAX, _Q_MAX, max_speed_v, max_speed_v, 1e3, 1e3, 1e4, 1e4, 1e5, 1e5, 0, 1, 1], dtype=np.float32
        )
        low = -high
        low[OBSERVATION_LAYOUT["t"]], high[OBSERVATION_LAYOUT["t"]] = 0.0, np.float32(self.duration + 1.0)
        low[OBSERVATION_LAYOUT["phase"]], high[OBSERVATION_LAYOUT["phase"]] = -1.0, 1.0
        self.observation_space = spaces.Box(low, high, dtype=np.float32)

        self._k = 0
        self._state = (0.0, 0.0, 0.0, 0.0)
        self._last_tau = (0.0, 0.0)
        self._renderer: Any = None
        self._needs_reset = True

    def _reference_tables(self, context: str) -> _ReferenceTables:
        """Sample the reference on the grid ``k dt`` (k = 0 .. n_steps), check it, and build the per-step tables."""
        t_grid = np.asarray(np.arange(self.n_steps + 1) * self.dt, dtype=np.float64)
        try:
            q_d, qd_d, qdd_d = evaluate_trajectory(self.trajectory, t_grid)
        except ValueError as exc:
            raise ValueError(f"invalid reference ({context}): {exc}") from None
        self._check_reference_bounds(context, q_d, qd_d, qdd_d)
        ref = np.concatenate([q_d, qd_d, qdd_d], axis=1)
        ee_d = self.model.forward_kinematics(q_d)
        w = 2 * math.pi / self.period if self.period else 0.0
        phase = np.stack([np.sin(w * t_grid), np.cos(w * t_grid)], axis=1)
        return _ReferenceTables(ref, ee_d, phase)

    @functools.cached_property
    def sim(self) -> ArmSimulation:
        """The arm's pymunk simulation (:class:`~rfac_gym.sim.ArmSimulation`), built on first use (normally the first
        ``reset``; a new one holds the arm at rest at ``q = (0, 0)``). The vector env sets it to a view of the arm in
        its batch instead, so it never builds one."""
        return ArmSimulation(self.arm)

    def _built_sim(self) -> ArmSimulation | None:
        """``sim`` if it has been built or set, else None (without building it)."""
        sim: ArmSimulation | None = self.__dict__.get("sim")
        return sim

    def _check_initial_noise(self, q0: NDArray[np.float64], initial_noise: Any) -> None:
        if float(np.max(np.abs(q0))) + self.initial_noise > _Q_MAX:
            raise ValueError(
                f"initial_noise = {initial_noise!r} rad can move the start {q0.tolist()} rad beyond the "
                f"observation bound +-{_Q_MAX:g} rad; |q0| + initial_noise must be <= {_Q_MAX:g}"
            )

    def _check_reference_bounds(
        self, context: str, q_d: NDArray[np.float64], qd_d: NDArray[np.float64], qdd_d: NDArray[np.float64]
    ) -> None:
        """The sampled reference must fit the observation bounds (:data:`OBSERVATION_BOUNDS`)."""
        for name, arr, unit in (("q_d", q_d, "rad"), ("qd_d", qd_d, "rad/s"), ("qdd_d", qdd_d, "rad/s^2")):
            bound = OBSERVATION_BOUNDS[name]
            peak = float(np.max(np.abs(arr))) if arr.size else 0.0
            if peak <= bound:
                continue
            hint = ""
            circle = self.trajectory if isinstance(self.trajectory, CircleTrajectory) else None
            if isinstance(self.trajectory, SumTrajectory):
                hint = "; lower omega (the circle) or the Fourier series' frequency and amplitudes"
            elif circle is not None:
                unit_circle = CircleTrajectory(
                    self.model,
                    tuple(circle.center.tolist()),
                    circle.radius,
                    omega=1.0,
                    phase=circle.phase,
                    elbow=circle.elbow,
                )
                _, v1, a1 = unit_circle(np.linspace(0.0, 2 * math.pi, 2001))
                limit = min(
                    OBSERVATION_BOUNDS["qd_d"] / float(np.max(np.abs(v1))),
                    math.sqrt(OBSERVATION_BOUNDS["qdd_d"] / float(np.max(np.abs(a1)))),
                )
                hint = f"; for this circle |omega| must stay below about {limit:.4g} rad/s"
            raise ValueError(
                f"the reference ({context}) reaches |{name}| = {peak:.4g} {unit}, beyond the observation bound "
                f"{bound:g} {unit} (observation_space cannot hold it){hint}"
            )

    @property
    def action_delay(self) -> int:
        """The input delay [control steps] (``action_delay``; fixed at construction)."""
        return self.actuator_dynamics.delay

    @property
    def current_bandwidth(self) -> float | None:
        """The current loop's bandwidth [Hz], None without a lag (``current_bandwidth``; fixed at construction)."""
        return self.actuator_dynamics.bandwidth

    # -- helpers ---------------------------------------------------------------------------------------
    def _observe(self) -> NDArray[np.float32]:
        q1, q2, w1, w2 = self._state
        if self.q_noise_std > 0.0 or self.qd_noise_std > 0.0:
            n = self.np_random.normal(size=4)
            q1 += self.q_noise_std * n[0]
            q2 += self.q_noise_std * n[1]
            w1 += self.qd_noise_std * n[2]
            w2 += self.qd_noise_std * n[3]
        res = self.encoder_resolution
        if res > 0.0:
            x1, x2 = q1 / res + 0.5, q2 / res + 0.5
            # (an overflowed reading, only possible with absurd noise, stays as it is and saturates below)
            q1 = res * math.floor(x1) if math.isfinite(x1) else q1
            q2 = res * math.floor(x2) if math.isfinite(x2) else q2
        # measurements saturate at the observation bounds (noise or quantisation could push them past them;
        # values inside are returned unchanged)
        qm, wm = _Q_MAX, self.max_speed
        q1 = qm if q1 > qm else (-qm if q1 < -qm else q1)
        q2 = qm if q2 > qm else (-qm if q2 < -qm else q2)
        w1 = wm if w1 > wm else (-wm if w1 < -wm else w1)
        w2 = wm if w2 > wm else (-wm if w2 < -wm else w2)
        k = self._k
        if k:
            r, ph = self._ref_rows[k], self._phase[k]
        else:  # at reset (the vector env resets its arms through here and never needs the lists)
            r, ph = self._ref[0].tolist(), self._phase_table[0].tolist()
        return np.array(
            [q1, q2, w1, w2, r[0], r[1], r[2], r[3], r[4], r[5], k * self.dt, ph[0], ph[1]], dtype=np.float32
        )

    def _ee(self) -> tuple[float, float]:
        q1, q2 = self._state[0], self._state[1]
        l1, l2 = self.arm.l1, self.arm.l2
        return (l1 * math.cos(q1) + l2 * math.cos(q1 + q2), l1 * math.sin(q1) + l2 * math.sin(q1 + q2))

    def _state_info(self) -> dict[str, Any]:
        q1, q2, w1, w2 = self._state
        ex, ey = self._ee()
        return {
            "t": self._k * self.dt,
            "q": np.array([q1, q2]),
            "qd": np.array([w1, w2]),
            "ee": np.array([ex, ey]),
            "ee_d": self._ee_d_table[self._k].copy(),
        }

    # Python lists of the per-step tables for the scalar step (list indexing is faster than numpy's for one row),
    # built on first use only: RFACArm2VectorEnv reads the arrays and never steps the single env.
    @functools.cached_property
    def _ref_rows(self) -> list[list[float]]:
        return self._ref.tolist()

    @functools.cached_property
    def _ee_d(self) -> list[list[float]]:
        return self._ee_d_table.tolist()

    @functools.cached_property
    def _phase(self) -> list[list[float]]:
        return self._phase_table.tolist()

    # -- Gymnasium API -------------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """Start a new episode (the pymunk space is rebuilt, so nothing carries over).

        ``options`` must be None or empty: this env has no reset options (anything else raises ``ValueError``).
        """
        if options:
            raise ValueError(f"reset() takes no options (got {options!r}); configure the env with keywords instead")
        super().reset(seed=seed)
        q0 = self._q0.copy()
        if self.initial_noise > 0.0:
            q0 = q0 + self.np_random.uniform(-self.initial_noise, self.initial_noise, size=2)
        self.sim.reset(q0, self._qd0)
        if self._actuator is not None:
            self._actuator.reset()
        self._k = 0
        self._state = self.sim.joint_state()
        self._last_tau = (0.0, 0.0)
        self._needs_reset = False
        if self.render_mode == "human":
            self.render()
        return self._observe(), self._state_info()

    def step(self, action: Any) -> tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        """Advance one control step ``dt``; raises :class:`ResetNeededError` before ``reset()`` or after the end.

        ``action``: 2 finite real numbers (shape ``(2,)``), clipped to ``[-1, 1]``; anything else raises
        ``ValueError`` before the physics is touched.
        """
        if self._needs_reset:
            if self._k == 0:
                raise ResetNeededError("cannot call step() before reset(): call env.reset() first")
            raise ResetNeededError(
                f"the episode has ended (truncated at t = {self._k * self.dt:.6g} s); call env.reset() before step()"
            )
        if isinstance(action, np.ndarray):
            if action.shape != (2,) or action.dtype.kind not in "fiu":
                raise ValueError(
                    f"action must be 2 real numbers in [-1, 1] (shape (2,)), got an array of shape {action.shape} "
                    f"and dtype {action.dtype}"
                )
            a1, a2 = float(action[0]), float(action[1])
        else:
            try:
                x1, x2 = action[0], action[1]
                if isinstance(x1, _NOT_NUMBERS) or isinstance(x2, _NOT_NUMBERS) or np.shape(action) != (2,):
                    raise TypeError
                a1, a2 = float(x1), float(x2)
            except (TypeError, IndexError, ValueError, KeyError, OverflowError) as exc:
                raise ValueError(f"action must be 2 real numbers in [-1, 1] (shape (2,)), got {action!r}") from exc
        if not (math.isfinite(a1) and math.isfinite(a2)):
            raise ValueError(f"action must be finite, got {action!r}")
        s1, s2 = a1 >= 1.0 or a1 <= -1.0, a2 >= 1.0 or a2 <= -1.0
        a1 = 1.0 if a1 > 1.0 else (-1.0 if a1 < -1.0 else a1)
        a2 = 1.0 if a2 > 1.0 else (-1.0 if a2 < -1.0 else a2)
        # the applied current [fraction of i_max]: the clipped command itself, or after the delay and the lag
        u1, u2 = (a1, a2) if self._actuator is None else self._actuator.apply(a1, a2)
        tm = self.tau_max
        tau1, tau2 = u1 * float(tm[0]), u2 * float(tm[1])
        t = self._k * self.dt
        d1, d2 = self._disturbance(t) if self._disturbance is not None else (0.0, 0.0)
        _, _, w1_old, w2_old = self._state
        self.sim.step(tau1, tau2, self.dt, self.substeps, d1, d2)
        self._k += 1
        state = self.sim.joint_state()
        q1, q2, w1, w2 = state
        ms = self.max_speed
        diverged = (
            (not math.isfinite(q1 + q2 + w1 + w2))
            or abs(w1) > ms
            or abs(w2) > ms
            or abs(q1) > _Q_MAX
            or abs(q2) > _Q_MAX
        )
        if not diverged and self._k % 50 == 0:
            diverged = self.sim.joint_separation() > self.max_joint_separation
        if diverged:
            state = self._state  # keep the last good state; never return garbage
            q1, q2, w1, w2 = state
        self._state = state
        inv_dt = 1.0 / self.dt
        phi1 = tau1 - (w1 - w1_old) * inv_dt
        phi2 = tau2 - (w2 - w2_old) * inv_dt
        r = self._ref_rows[self._k]
        eq1, eq2 = q1 - r[0], q2 - r[1]
        ex, ey = self._ee()
        xd = self._ee_d[self._k]
        dx, dy = ex - xd[0], ey - xd[1]
        ee_err2 = dx * dx + dy * dy
        r_ee = -self.w_ee * ee_err2
        r_q = -self.w_q * (eq1 * eq1 + eq2 * eq2)
        r_i = -self.w_current * (a1 * a1 + a2 * a2)
        reward = float(r_ee + r_q + r_i)
        truncated = bool(diverged or self._k >= self.n_steps)
        self._needs_reset = truncated
        ia1, ia2 = float(self.i_max[0]), float(self.i_max[1])
        info = {
            "t": self._k * self.dt,
            "q": np.array([q1, q2]),
            "qd": np.array([w1, w2]),
            "tau": np.array([tau1, tau2]),
            "current": np.array([u1 * ia1, u2 * ia2]),
            "saturated": np.array([s1, s2]),
            "ee": np.array([ex, ey]),
            "ee_d": np.array(xd),
            "ee_error": math.sqrt(ee_err2),
            "q_error": np.array([eq1, eq2]),
            "phi": np.array([phi1, phi2]),
            "tau_disturbance": np.array([d1, d2]),
            "reward_ee": r_ee,
            "reward_q": r_q,
            "reward_current": r_i,
            "diverged": bool(diverged),
        }
        self._last_tau = (tau1, tau2)
        if self.render_mode == "human":
            self.render()
        return self._observe(), reward, False, truncated, info

    # -- rendering -----------------------------------------------------------------------------------
    def render(self) -> NDArray[np.uint8] | None:
        """``rgb_array``: a 400x400x3 image (pure numpy, no display). ``human``: a matplotlib window."""
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' or 'human'")
            return None
        from .render import draw_arm  # lazy: only needed when rendering

        img = draw_arm(
            self.model,
            np.array(self._state[:2]),
            np.array(self._ee_d[self._k]),
            getattr(self.trajectory, "cartesian", None),
            self.period,
        )
        if self.render_mode == "rgb_array":
            return img
        import matplotlib.pyplot as plt  # lazy optional import

        if self._renderer is None:
            plt.ion()
            fig, ax = plt.subplots(figsize=(4, 4))
            ax.set_axis_off()
            self._renderer = (fig, ax.imshow(img))
        fig, handle = self._renderer
        handle.set_data(img)
        fig.canvas.draw_idle()
        plt.pause(1.0 / self.metadata["render_fps"])
        return None

    def close(self) -> None:
        if self._renderer is not None:
            import matplotlib.pyplot as plt

            plt.close(self._renderer[0])
            self._renderer = None

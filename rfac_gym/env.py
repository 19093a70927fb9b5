"""The ``RFAC-Arm2-v0`` environment: a current-controlled two-link horizontal arm simulated with pymunk."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from .model import ArmModel, ArmParams
from .sim import ArmSimulation
from .trajectories import evaluate_trajectory, make_trajectory

__all__ = ["RFACArm2Env", "OBSERVATION_LAYOUT", "make_disturbance"]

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

DisturbanceSpec = None | Sequence[float] | Mapping[str, Any] | Callable[[float], Sequence[float]]


def make_disturbance(spec: DisturbanceSpec) -> Callable[[float], tuple[float, float]] | None:
    """Disturbance torque ``tau_a(t)`` [N m] of eq. 19 from a spec.

    * ``None``: no disturbance.
    * ``[c1, c2]``: constant torque.
    * ``{"constant": [..], "amplitude": [..], "frequency": f_Hz, "phase": rad}``:
      ``tau_a = constant + amplitude * sin(2 pi f t + phase)``.
    * a callable ``t -> (tau_a1, tau_a2)``.
    """
    if spec is None:
        return None
    if callable(spec):

        def fn(t: float) -> tuple[float, float]:
            v = np.asarray(spec(t), dtype=np.float64)
            if v.shape != (2,) or not np.all(np.isfinite(v)):
                raise ValueError(f"disturbance callable must return 2 finite torques [N m], got {v!r}")
            return float(v[0]), float(v[1])

        return fn
    if isinstance(spec, Mapping):
        valid = {"constant", "amplitude", "frequency", "phase"}
        unknown = sorted(set(spec) - valid)
        if unknown:
            raise ValueError(f"unknown disturbance key(s) {unknown}; valid: {sorted(valid)}")
        c = np.broadcast_to(np.asarray(spec.get("constant", 0.0), dtype=np.float64), (2,)).copy()
        a = np.broadcast_to(np.asarray(spec.get("amplitude", 0.0), dtype=np.float64), (2,)).copy()
        f = float(spec.get("frequency", 0.0))
        ph = float(spec.get("phase", 0.0))
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(a)) and math.isfinite(f) and math.isfinite(ph)):
            raise ValueError(f"disturbance values must be finite, got {dict(spec)!r}")
        w = 2 * math.pi * f
        c1, c2, a1, a2 = float(c[0]), float(c[1]), float(a[0]), float(a[1])
        return lambda t: (c1 + a1 * math.sin(w * t + ph), c2 + a2 * math.sin(w * t + ph))
    v = np.asarray(spec, dtype=np.float64)
    if v.shape != (2,) or not np.all(np.isfinite(v)):
        raise ValueError(f"a constant disturbance must be two finite torques [N m], got {spec!r}")
    c1, c2 = float(v[0]), float(v[1])
    return lambda t: (c1, c2)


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
    ``[-1, 1]`` are clipped (hard current limit) and flagged in ``info["saturated"]``; a non-finite action
    raises ``ValueError`` before the physics is touched.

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
    state becomes non-finite, a joint speed exceeds ``max_speed``, or a pivot separates by more than
    ``max_joint_separation``. The task never terminates.

    ## Arguments

    ``gymnasium.make("RFAC-Arm2-v0", **kwargs)`` with:

    * ``arm``: :class:`~rfac_gym.model.ArmParams` or a dict of its fields (default: the paper-like arm).
    * ``trajectory``: ``"circle"`` (default), ``"fourier"``, ``"circle+fourier"``, a dict spec or any
      callable ``t -> (q_d, qd_d, qdd_d)`` (see :func:`rfac_gym.trajectories.make_trajectory`).
    * ``omega`` [rad/s] = 4, ``circle_center`` [m] = (0.24, 0.24), ``circle_radius`` [m] = 0.15,
      ``elbow`` = +1: circle options.
    * ``dt`` [s] = 0.001: control step; ``substeps`` = 2: physics substeps per control step.
    * ``duration`` [s] = 10: episode length.
    * ``start_xy`` [m] = (0.5, 0), ``initial_q`` [rad] = None, ``initial_qd`` [rad/s] = (0, 0),
      ``initial_noise`` [rad] = 0.
    * ``q_noise_std`` [rad] = 0, ``qd_noise_std`` [rad/s] = 0: Gaussian sensor noise;
      ``encoder_resolution`` [rad] = 0: angle quantisation step (0 = off).
    * ``disturbance``: ``tau_a`` of eq. 19, see :func:`make_disturbance` (default None).
    * ``w_ee`` [1/m^2] = 1e4, ``w_q`` [1/rad^2] = 0.1, ``w_current`` = 1e-3: reward weights.
    * ``max_speed`` [rad/s] = 200, ``max_joint_separation`` [m] = 1e-3: divergence limits.
    * ``render_mode``: None, ``"rgb_array"`` or ``"human"``.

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
        render_mode: str | None = None,
    ) -> None:
        self.arm = arm if isinstance(arm, ArmParams) else ArmParams.from_dict(arm or {})
        self.model = ArmModel(self.arm)
        for name, val, lo in (
            ("dt", dt, 0.0),
            ("duration", duration, 0.0),
            ("max_speed", max_speed, 0.0),
            ("max_joint_separation", max_joint_separation, 0.0),
        ):
            if not (isinstance(val, (int, float)) and math.isfinite(val) and val > lo):
                raise ValueError(f"{name} must be a finite number > {lo}, got {val!r}")
        for name, val in (
            ("initial_noise", initial_noise),
            ("q_noise_std", q_noise_std),
            ("qd_noise_std", qd_noise_std),
            ("encoder_resolution", encoder_resolution),
            ("w_ee", w_ee),
            ("w_q", w_q),
            ("w_current", w_current),
        ):
            if not (isinstance(val, (int, float)) and math.isfinite(val) and val >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {val!r}")
        if not (isinstance(substeps, int) and substeps >= 1):
            raise ValueError(f"substeps must be an integer >= 1, got {substeps!r}")
        if dt > 0.05:
            raise ValueError(f"dt must be <= 0.05 s for this arm, got {dt!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        self.render_mode = render_mode
        self.dt, self.substeps, self.duration = float(dt), int(substeps), float(duration)
        self.n_steps = int(round(duration / dt))
        self.q_noise_std, self.qd_noise_std = float(q_noise_std), float(qd_noise_std)
        self.encoder_resolution, self.initial_noise = float(encoder_resolution), float(initial_noise)
        self.w_ee, self.w_q, self.w_current = float(w_ee), float(w_q), float(w_current)
        self.max_speed, self.max_joint_separation = float(max_speed), float(max_joint_separation)
        self.observation_layout = dict(OBSERVATION_LAYOUT)
        self.tau_max = self.arm.tau_max
        self.i_max = self.arm.i_max
        self.torque_per_amp = self.arm.torque_per_amp
        self._disturbance = make_disturbance(disturbance)
        self.disturbance_spec = disturbance

        self.trajectory = make_trajectory(
            trajectory, self.model, omega=omega, center=circle_center, radius=circle_radius, elbow=elbow
        )
        period = getattr(self.trajectory, "period", None)
        self.period: float | None = float(period) if period else None
        t_grid = np.asarray(np.arange(self.n_steps + 1) * self.dt, dtype=np.float64)
        q_d, qd_d, qdd_d = evaluate_trajectory(self.trajectory, t_grid)
        self._ref = np.concatenate([q_d, qd_d, qdd_d], axis=1)  # (n+1, 6)
        self._ref_rows = self._ref.tolist()
        self._ee_d = self.model.forward_kinematics(q_d).tolist()
        w = 2 * math.pi / self.period if self.period else 0.0
        self._phase = np.stack([np.sin(w * t_grid), np.cos(w * t_grid)], axis=1).tolist()
        x, y = float(start_xy[0]), float(start_xy[1])
        if initial_q is None:
            self._q0 = self.model.inverse_kinematics(x, y, elbow=elbow)
        elif isinstance(initial_q, str):
            if initial_q != "reference":
                raise ValueError(f"initial_q must be None, 'reference' or two angles [rad], got {initial_q!r}")
            self._q0 = q_d[0].copy()
            initial_qd = qd_d[0]
        else:
            self._q0 = np.asarray(initial_q, dtype=np.float64)
        self._qd0 = np.asarray(initial_qd, dtype=np.float64)
        for name, v in (("initial_q", self._q0), ("initial_qd", self._qd0)):
            if v.shape != (2,) or not np.all(np.isfinite(v)):
                raise ValueError(f"{name} must be two finite numbers, got {v!r}")

        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        # Finite bounds (Gymnasium warns on infinite ones): angles may wind, so +-1e3 rad; speeds up to the
        # divergence limit; reference accelerations +-1e5 rad/s^2.
        high = np.array([1e3, 1e3, max_speed, max_speed, 1e3, 1e3, 1e4, 1e4, 1e5, 1e5, 0, 1, 1], dtype=np.float32)
        low = -high
        low[OBSERVATION_LAYOUT["t"]], high[OBSERVATION_LAYOUT["t"]] = 0.0, np.float32(self.duration + 1.0)
        low[OBSERVATION_LAYOUT["phase"]], high[OBSERVATION_LAYOUT["phase"]] = -1.0, 1.0
        self.observation_space = spaces.Box(low, high, dtype=np.float32)

        self.sim = ArmSimulation(self.arm)
        self._k = 0
        self._state = (0.0, 0.0, 0.0, 0.0)
        self._last_tau = (0.0, 0.0)
        self._renderer: Any = None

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
            q1 = res * math.floor(q1 / res + 0.5)
            q2 = res * math.floor(q2 / res + 0.5)
        k = self._k
        r = self._ref_rows[k]
        ph = self._phase[k]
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
            "ee_d": np.array(self._ee_d[self._k]),
        }

    # -- Gymnasium API -------------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """Start a new episode (the pymunk space is rebuilt, so nothing carries over)."""
        super().reset(seed=seed)
        q0 = self._q0.copy()
        if self.initial_noise > 0.0:
            q0 = q0 + self.np_random.uniform(-self.initial_noise, self.initial_noise, size=2)
        self.sim.reset(q0, self._qd0)
        self._k = 0
        self._state = self.sim.joint_state()
        self._last_tau = (0.0, 0.0)
        if self.render_mode == "human":
            self.render()
        return self._observe(), self._state_info()

    def step(self, action: Any) -> tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        try:
            a1, a2 = float(action[0]), float(action[1])
        except (TypeError, IndexError, ValueError) as exc:
            raise ValueError(f"action must be a sequence of 2 numbers in [-1, 1], got {action!r}") from exc
        if np.size(action) != 2:
            raise ValueError(f"action must have 2 entries, got shape {np.shape(action)}")
        if not (math.isfinite(a1) and math.isfinite(a2)):
            raise ValueError(f"action must be finite, got {action!r}")
        s1, s2 = a1 >= 1.0 or a1 <= -1.0, a2 >= 1.0 or a2 <= -1.0
        a1 = 1.0 if a1 > 1.0 else (-1.0 if a1 < -1.0 else a1)
        a2 = 1.0 if a2 > 1.0 else (-1.0 if a2 < -1.0 else a2)
        tm = self.tau_max
        tau1, tau2 = a1 * float(tm[0]), a2 * float(tm[1])
        t = self._k * self.dt
        d1, d2 = self._disturbance(t) if self._disturbance is not None else (0.0, 0.0)
        _, _, w1_old, w2_old = self._state
        self.sim.step(tau1, tau2, self.dt, self.substeps, d1, d2)
        self._k += 1
        state = self.sim.joint_state()
        q1, q2, w1, w2 = state
        diverged = (not math.isfinite(q1 + q2 + w1 + w2)) or abs(w1) > self.max_speed or abs(w2) > self.max_speed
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
        ia1, ia2 = float(self.i_max[0]), float(self.i_max[1])
        info = {
            "t": self._k * self.dt,
            "q": np.array([q1, q2]),
            "qd": np.array([w1, w2]),
            "tau": np.array([tau1, tau2]),
            "current": np.array([a1 * ia1, a2 * ia2]),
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

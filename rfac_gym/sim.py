"""pymunk simulation of the two-link horizontal arm.

The bodies are built from :class:`~rfac_gym.model.ArmParams` exactly as :class:`~rfac_gym.model.ArmModel`
describes them (link 1 carries the joint-1 hub inertia, link 2 carries the elbow hub inertia and the payload),
so the analytic model and the simulation describe the same arm.

Accuracy settings (checked, see ``tests/test_sim.py``): both pivot joints have ``error_bias = 0`` (pymunk's
default error correction injects energy and drifts far from the Euler-Lagrange solution), the solver runs
``iterations = 10`` and the physics step is ``dt / substeps``. Joint torques are applied as equal and opposite
pairs (``link1.torque = tau1 - tau2``, ``link2.torque = tau2``) and must be set before every substep because
pymunk clears ``Body.torque`` after each ``Space.step``. Friction (viscous and smoothed Coulomb) and the
disturbance torque are evaluated from the velocities at the start of each substep.

:func:`build_arm` is the one construction of an arm's bodies and joints; :class:`ArmSimulation` puts one arm in
its own space, :class:`rfac_gym.batch_sim.BatchArmSimulation` many arms in one space (the vector env's physics).
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np
import pymunk
from numpy.typing import ArrayLike, NDArray

from .model import COULOMB_SMOOTHING, ArmModel, ArmParams

__all__ = [
    "ArmSimulation",
    "ArmBodies",
    "build_arm",
    "joint_separation",
    "new_space",
    "simulate_open_loop",
    "integrate_analytic",
]

try:  # Fast path: pymunk's cffi bindings, skipping per-call Python bookkeeping we do not use (no shapes,
    # no callbacks). Falls back to the public API if a future pymunk changes these internals.
    from pymunk._chipmunk_cffi import lib as _lib

    _FAST = all(
        hasattr(_lib, n) for n in ("cpSpaceStep", "cpBodySetTorque", "cpBodyGetAngularVelocity", "cpBodyGetAngle")
    )
except ImportError:  # pragma: no cover
    _lib, _FAST = None, False


def _release(space: pymunk.Space) -> None:
    """Take the joints and bodies out of a space that is about to be dropped.

    pymunk frees a space by iterating over its contents with Python callbacks while Chipmunk holds the space
    locked; a garbage collection that starts inside such a callback can finalise a joint of that same space
    (pymunk bodies and joints form reference cycles), and Chipmunk then aborts the whole process ("Failed
    condition: !space->locked"). An emptied space has nothing to iterate over.
    """
    space.remove(*space.constraints)
    space.remove(*space.bodies)


def new_space(iterations: int) -> pymunk.Space:
    """An empty space with the arm's solver settings: no gravity, no damping, ``iterations`` solver iterations."""
    space = pymunk.Space()
    space.gravity = (0.0, 0.0)
    space.iterations = iterations
    space.damping = 1.0
    return space


class ArmBodies(NamedTuple):
    """The pymunk objects of one arm (built by :func:`build_arm`, not yet in a space)."""

    link1: pymunk.Body
    link2: pymunk.Body
    #: pivot of link 1 on the base, pivot of link 2 on link 1 (``error_bias = 0``, ``collide_bodies = False``)
    joint1: pymunk.PivotJoint
    joint2: pymunk.PivotJoint
    #: distances [m] from each joint to its link's centre of mass (the bodies' local frames sit there)
    c1: float
    c2: float


def build_arm(params: ArmParams, q: ArrayLike, qd: ArrayLike, base: pymunk.Body) -> ArmBodies:
    """The two link bodies of ``params`` at joint angles ``q`` [rad] and velocities ``qd`` [rad/s], pinned to
    the static ``base`` body at the origin and to each other: the one construction of an arm, used by
    :class:`ArmSimulation` and :class:`~rfac_gym.batch_sim.BatchArmSimulation`.

    The caller adds them to a space as ``space.add(link1, link2, joint1, joint2)`` (the joints in this order:
    the solver visits constraints in the order they were added).
    """
    p = params
    q1, q2 = (float(v) for v in np.asarray(q, dtype=np.float64))
    w1, w2 = (float(v) for v in np.asarray(qd, dtype=np.float64))
    m1, c1, i1 = p.link1_rigid_body()
    m2, c2, i2 = p.link2_rigid_body()
    b1 = pymunk.Body(m1, i1)
    b2 = pymunk.Body(m2, i2)
    a1, a12 = q1, q1 + q2
    ex, ey = p.l1 * math.cos(a1), p.l1 * math.sin(a1)
    b1.position = (c1 * math.cos(a1), c1 * math.sin(a1))
    b1.angle = a1
    b1.angular_velocity = w1
    b1.velocity = (-c1 * math.sin(a1) * w1, c1 * math.cos(a1) * w1)
    b2.position = (ex + c2 * math.cos(a12), ey + c2 * math.sin(a12))
    b2.angle = a12
    w12 = w1 + w2
    vex, vey = -ey * w1, ex * w1
    b2.velocity = (vex - c2 * math.sin(a12) * w12, vey + c2 * math.cos(a12) * w12)
    b2.angular_velocity = w12
    j1 = pymunk.PivotJoint(base, b1, (0.0, 0.0), (-c1, 0.0))
    j2 = pymunk.PivotJoint(b1, b2, (p.l1 - c1, 0.0), (-c2, 0.0))
    for j in (j1, j2):
        j.error_bias = 0.0
        j.collide_bodies = False
    return ArmBodies(b1, b2, j1, j2, c1, c2)


def joint_separation(link1: pymunk.Body, link2: pymunk.Body, l1: float, c1: float, c2: float) -> float:
    """Largest distance [m] between the two anchor points of a pivot of one arm (0 for exact rigid joints):
    link 1's base anchor from the origin, and link 1's elbow anchor from link 2's (``l1`` [m] link-1 length,
    ``c1``, ``c2`` [m] as :class:`ArmBodies`)."""
    base = link1.local_to_world((-c1, 0.0))
    e1 = link1.local_to_world((l1 - c1, 0.0))
    e2 = link2.local_to_world((-c2, 0.0))
    return max(math.hypot(base.x, base.y), math.hypot(e1.x - e2.x, e1.y - e2.y))


class ArmSimulation:
    """Two pymunk bodies pinned to a static base and to each other, in the horizontal plane.

    Args:
        params: the physical arm.
        iterations: pymunk solver iterations (at least 5; default 10).

    The state is read as joint angles ``q = (theta1, theta2 - theta1)`` [rad] and velocities [rad/s] from the
    bodies' absolute angles and angular velocities.
    """

    def __init__(self, params: ArmParams | None = None, iterations: int = 10) -> None:
        if iterations < 5:
            raise ValueError(f"iterations must be >= 5 for accurate joint dynamics, got {iterations}")
        self.params = params if params is not None else ArmParams()
        self.model = ArmModel(self.params)
        self.iterations = int(iterations)
        self._f = (self.params.viscous1, self.params.viscous2)
        self._fc = (self.params.coulomb1, self.params.coulomb2)
        self.reset()

    def reset(self, q: ArrayLike = (0.0, 0.0), qd: ArrayLike = (0.0, 0.0)) -> None:
        """Rebuild the space (no solver state carries over) with the arm at ``q`` [rad], ``qd`` [rad/s]."""
        release = getattr(self, "_release", None)
        if release is not None:
            release()  # empties the previous space now (see _release)
        space = new_space(self.iterations)
        arm = build_arm(self.params, q, qd, space.static_body)
        self._c1, self._c2 = arm.c1, arm.c2
        space.add(arm.link1, arm.link2, arm.joint1, arm.joint2)
        space.step(0.0)  # lets pymunk validate the bodies once
        self.space, self.link1, self.link2 = space, arm.link1, arm.link2
        self._release = weakref.finalize(self, _release, space)
        self._release.atexit = False
        self._fast = _FAST and hasattr(space, "_space") and hasattr(arm.link1, "_body")
        if self._fast:
            self._cspace, self._cb1, self._cb2 = space._space, arm.link1._body, arm.link2._body
        self.time = 0.0

    # -- state ---------------------------------------------------------------------------------------
    def joint_state(self) -> tuple[float, float, float, float]:
        """``(q1, q2, qd1, qd2)`` as Python floats [rad, rad/s]."""
        if self._fast:
            b1, b2 = self._cb1, self._cb2
            a1, a2 = _lib.cpBodyGetAngle(b1), _lib.cpBodyGetAngle(b2)
            w1, w2 = _lib.cpBodyGetAngularVelocity(b1), _lib.cpBodyGetAngularVelocity(b2)
            return a1, a2 - a1, w1, w2 - w1
        a1, a2 = self.link1.angle, self.link2.angle
        w1, w2 = self.link1.angular_velocity, self.link2.angular_velocity
        return a1, a2 - a1, w1, w2 - w1

    @property
    def q(self) -> NDArray[np.float64]:
        return np.array(self.joint_state()[:2])

    @property
    def qd(self) -> NDArray[np.float64]:
        return np.array(self.joint_state()[2:])

    def joint_separation(self) -> float:
        """Largest distance [m] between the two anchor points of a pivot (0 for an exact rigid joint)."""
        return joint_separation(self.link1, self.link2, self.params.l1, self._c1, self._c2)

    # -- dynamics ------------------------------------------------------------------------------------
    def step(
        self, tau1: float, tau2: float, dt: float, substeps: int = 1, dist1: float = 0.0, dist2: float = 0.0
    ) -> None:
        """Advance by ``dt`` [s] holding motor torques ``tau`` [N m] and disturbance ``tau_a`` [N m] constant.

        The plant is ``M qdd + N + F qd + tau_c + tau_a = tau`` (paper eq. 1 and 19).
        """
        h = dt / substeps
        b1, b2, space = self.link1, self.link2, self.space
        f1, f2 = self._f
        c1, c2 = self._fc
        coulomb = c1 != 0.0 or c2 != 0.0
        if self._fast:
            cb1, cb2, cs = self._cb1, self._cb2, self._cspace
            get_w, set_t, step = _lib.cpBodyGetAngularVelocity, _lib.cpBodySetTorque, _lib.cpSpaceStep
            for _ in range(substeps):
                w1 = get_w(cb1)
                w2 = get_w(cb2) - w1
                t1 = tau1 - dist1 - f1 * w1
                t2 = tau2 - dist2 - f2 * w2
                if coulomb:
                    t1 -= c1 * math.tanh(w1 / COULOMB_SMOOTHING)
                    t2 -= c2 * math.tanh(w2 / COULOMB_SMOOTHING)
                set_t(cb1, t1 - t2)
                set_t(cb2, t2)
                step(cs, h)
            self.time += dt
            return
        for _ in range(substeps):
            w1 = b1.angular_velocity
            w2 = b2.angular_velocity - w1
            t1 = tau1 - dist1 - f1 * w1
            t2 = tau2 - dist2 - f2 * w2
            if coulomb:
                t1 -= c1 * math.tanh(w1 / COULOMB_SMOOTHING)
                t2 -= c2 * math.tanh(w2 / COULOMB_SMOOTHING)
            b1.torque = t1 - t2
            b2.torque = t2
            space.step(h)
        self.time += dt


def simulate_open_loop(
    params: ArmParams,
    tau: Callable[[float], Sequence[float]] | ArrayLike,
    dt: float,
    steps: int,
    q0: ArrayLike = (0.0, 0.0),
    qd0: ArrayLike = (0.0, 0.0),
    substeps: int = 1,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Integrate an open-loop torque profile with pymunk.

    Args:
        tau: either a callable ``t -> (tau1, tau2)`` [N m] evaluated at the start of each step, or an array of
            shape ``(steps, 2)``.
        dt: step [s]; ``steps``: number of steps; ``substeps``: physics substeps per step.

    Returns:
        ``(q, qd)`` of shape ``(steps + 1, 2)`` including the initial state.
    """
    sim = ArmSimulation(params)
    sim.reset(q0, qd0)
    table = None if callable(tau) else np.asarray(tau, dtype=np.float64)
    out = np.empty((steps + 1, 4))
    out[0] = sim.joint_state()
    u: NDArray[np.float64] | Sequence[float]
    for k in range(steps):
        if table is not None:
            u = table[k]
        elif callable(tau):
            u = tau(k * dt)
        else:  # unreachable: table is None only for a callable tau
            raise TypeError(f"tau must be a callable or an array of torques, got {type(tau).__name__}")
        sim.step(float(u[0]), float(u[1]), dt, substeps)
        out[k + 1] = sim.joint_state()
    return out[:, :2], out[:, 2:]


def integrate_analytic(
    params: ArmParams,
    tau: ArrayLike,
    dt: float,
    q0: ArrayLike = (0.0, 0.0),
    qd0: ArrayLike = (0.0, 0.0),
    rtol: float = 1e-10,
    atol: float = 1e-12,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Reference solution of the analytic model for a piecewise-constant torque table (scipy DOP853).

    ``qdd = M^-1 (tau - N - F qd - tau_c)`` is integrated interval by interval (the torque is smooth inside
    each step, so the integrator is not forced to resolve the jumps). ``tau`` has shape ``(steps, 2)`` [N m].

    Returns:
        ``(q, qd)`` of shape ``(steps + 1, 2)``, the same sampling as :func:`simulate_open_loop`.
    """
    from scipy.integrate import solve_ivp

    model = ArmModel(params)
    table = np.asarray(tau, dtype=np.float64)
    x = np.concatenate([np.asarray(q0, float), np.asarray(qd0, float)])
    out = np.empty((len(table) + 1, 4))
    out[0] = x
    for k, u in enumerate(table):

        def rhs(t: float, s: NDArray[np.float64], u: NDArray[np.float64] = u) -> NDArray[np.float64]:
            return np.concatenate([s[2:], model.forward_dynamics(s[:2], s[2:], u)])

        sol = solve_ivp(rhs, (0.0, dt), x, rtol=rtol, atol=atol, method="DOP853")
        if not sol.success:
            raise RuntimeError(f"reference integration failed at step {k}: {sol.message}")
        x = sol.y[:, -1]
        out[k + 1] = x
    return out[:, :2], out[:, 2:]

"""N two-link arms in ONE pymunk Space, stepped together: the physics of :class:`~rfac_gym.vector.RFACArm2VectorEnv`.

:class:`BatchArmSimulation` holds every arm's two link bodies and two pivot joints in one ``pymunk.Space`` (no
shapes: the arms never collide and never interact). Each arm is built by
:func:`rfac_gym.sim.build_arm`, the construction :class:`~rfac_gym.sim.ArmSimulation` uses, in a space with the
same settings (:func:`rfac_gym.sim.new_space`: no gravity, ``damping = 1``, ``iterations``), so arm ``i`` of a
batch follows the trajectory of an ``ArmSimulation`` of the same parameters bitwise (``tests/test_batch_sim.py``).

Per substep ``h = dt / substeps`` [s] the batch reads every body's angular velocity with one
``pymunk.batch.get_space_bodies`` call, computes the viscous and smoothed Coulomb friction and the equal and
opposite joint torques of every arm with numpy (the same float operations, in the same order, as
``ArmSimulation.step``), writes every torque with one ``pymunk.batch.set_space_bodies`` call and makes one
``cpSpaceStep``. After the last substep one more call reads every angle and angular velocity (the state returned
by :meth:`~BatchArmSimulation.joint_states`, and the velocities of the next step's first substep). The only
per-element Python call is ``math.tanh`` for the arms with Coulomb friction (numpy's SIMD ``tanh`` differs from
libm's, which ``ArmSimulation`` uses, in the last bits; arms without Coulomb friction skip it, as
``ArmSimulation`` does).

Why the batch equals separate spaces bitwise (pymunk 7 / Munk2D): ``cpSpaceStep`` integrates each body on its own
and runs every constraint's solver on its own two bodies, so arms that share no body do not affect each other's
numbers. Each arm therefore has its own static base body (with the space's single static body a non-finite impulse
of one diverged arm, multiplied by the base's zero inverse mass, would make the base's velocity NaN for every arm).
The bases are not added to the space: Chipmunk integrates only dynamic bodies and lets a constraint hold a body
outside the space, and the batch buffers then hold exactly the ``2 n`` link bodies (a third fewer records to read
and write per substep). Within an arm the solver visits joint 1 before joint 2, as in an ``ArmSimulation``: the
space's constraint array keeps each arm's two joints as an adjacent pair in that order (a removal takes an arm's
joint 2 first, then its joint 1, so Chipmunk's swap-with-last deletion moves the last pair as a whole). A pivot
joint keeps its accumulated impulse (``jAcc``, warm starting: ``cpSpaceStep`` applies ``jAcc * dt / prev_dt``
first), so :meth:`~BatchArmSimulation.reset_arm` replaces the arm's bodies and joints by new ones (``jAcc = 0``:
the cached impulse is zero whatever the space's previous step, exactly as in a fresh space) and leaves every other
arm untouched. Removing and adding bodies reorders the space's body array, so the batch maps bodies to buffer
records by ``Body.id`` (re-read after every reset) rather than assuming an order; after resets of at least half the
arms (a whole batch's reset) it takes every arm out and puts them back in arm order (the same objects: nothing a
step computes changes), so that reads and writes are slices rather than gathers.

Substeps and solver iterations are per space: arms with different ``substeps`` go into separate batches (the
vector env groups them, one ``BatchArmSimulation`` per ``(substeps, iterations)``).
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
import pymunk
import pymunk.batch as pmb
from numpy.typing import ArrayLike, NDArray

from .model import COULOMB_SMOOTHING, ArmModel, ArmParams
from .sim import _FAST, ArmBodies, ArmSimulation, _lib, _release, build_arm, joint_separation, new_space

__all__ = ["BatchArmSimulation", "BatchArm"]

_F = pmb.BodyFields
_W = _F.ANGULAR_VELOCITY
_STATE = _F.ANGLE | _F.ANGULAR_VELOCITY
_POSE = _F.ANGLE | _F.POSITION


def _columns(fields: pmb.BodyFields) -> tuple[int, dict[Any, int]]:
    """Float stride and each field's first column in the records of ``get_space_bodies(fields)``."""
    layout = pmb.get_body_layout(fields)
    return layout.float_stride, {f: offset for f, (offset, _) in layout.fields.items()}


_W_STRIDE, _ = _columns(_W)
_STATE_STRIDE, _STATE_COL = _columns(_STATE)
_POSE_STRIDE, _POSE_COL = _columns(_POSE)
#: Relative margin of the numpy joint-separation test: a separation within ``1e-12 (limit + arm size)`` [m] of its
#: limit is recomputed exactly with ``rfac_gym.sim.joint_separation`` (numpy's hypot, and possibly its cos/sin,
#: round differently from the scalar path in the last bits; this keeps the divergence decision the scalar one).
_SEPARATION_MARGIN = 1e-12


class _Arm(NamedTuple):
    """One arm's pymunk objects: its own static base body (outside the space) and :class:`ArmBodies`."""

    base: pymunk.Body
    bodies: ArmBodies


class BatchArmSimulation:
    """``len(params)`` two-link arms in one pymunk Space, all advanced by one ``cpSpaceStep`` per substep.

    Args:
        params: the physical arm of each arm (one :class:`~rfac_gym.model.ArmParams` per arm).
        substeps: physics substeps per control step (common to the batch).
        iterations: pymunk solver iterations (at least 5; default 10, as ``ArmSimulation``).
        warm_dt: if > 0 [s], the empty space is stepped once with it before the arms are added, so the first
            step scales the joints' cached impulses by ``h / warm_dt`` as a simulation whose previous step was
            ``warm_dt`` does (used when arms move into a new batch mid-episode, see :meth:`adopt`).

    Every arm starts at rest at ``q = (0, 0)``. State: joint angles ``q = (theta1, theta2 - theta1)`` [rad] and
    velocities [rad/s] from the bodies' absolute angles and angular velocities, as ``ArmSimulation``. The state
    read after each step is kept (it gives the next step's first friction torques): change the arms only
    through :meth:`reset_arm`, :meth:`reset` and :meth:`adopt`, not by setting their bodies.
    """

    def __init__(
        self, params: Sequence[ArmParams], substeps: int = 1, iterations: int = 10, warm_dt: float = 0.0
    ) -> None:
        if iterations < 5:
            raise ValueError(f"iterations must be >= 5 for accurate joint dynamics, got {iterations}")
        if int(substeps) != substeps or substeps < 1:
            raise ValueError(f"substeps must be an integer >= 1, got {substeps!r}")
        self.params: tuple[ArmParams, ...] = tuple(params)
        n = len(self.params)
        if n == 0:
            raise ValueError("a batch needs at least one arm")
        self.n = n
        self.substeps = int(substeps)
        self.iterations = int(iterations)
        self._f = np.array([[p.viscous1, p.viscous2] for p in self.params], dtype=np.float64)
        fc = np.array([[p.coulomb1, p.coulomb2] for p in self.params], dtype=np.float64)
        #: arms with Coulomb friction (ArmSimulation's ``coulomb = c1 != 0.0 or c2 != 0.0``) and their levels [N m]
        self._coulomb = np.flatnonzero((fc != 0.0).any(axis=1))
        self._fc = fc[self._coulomb]
        self._l1 = np.array([p.l1 for p in self.params], dtype=np.float64)
        self._c = np.zeros((n, 2))  # c1, c2 [m] of every arm (set as the arms are built)
        #: time [s] since each arm's reset
        self.time: NDArray[np.float64] = np.zeros(n)
        self.space = new_space(self.iterations)
        if warm_dt > 0.0:
            self.space.step(float(warm_dt))  # nothing in it moves; only the space's previous step is set
        self._release = weakref.finalize(self, _release, self.space)
        self._release.atexit = False
        self._arms: list[_Arm | None] = [None] * n
        self._ids = np.zeros((n, 2), dtype=np.uintp)  # Body.id of link 1 and link 2 of every arm
        self._views: dict[int, BatchArm] = {}
        self._read_buf = pmb.Buffer()
        self._torque = np.zeros(2 * n)  # one record per body in the space's iteration order
        self._torque_buf = pmb.Buffer()
        self._torque_buf.set_float_buf(self._torque)
        self._cspace: Any = self.space._space if _FAST else None
        self._stale = True  # the body order (and so the record of each arm) must be re-read
        self._moved = 0  # arms put into the space since the body order was last read
        self._cache: NDArray[np.float64] | None = None  # (n, 4) joint states q1, q2, qd1, qd2 after the last step
        for i in range(n):
            self._put(i, self._build(i, (0.0, 0.0), (0.0, 0.0)))
        self.space.step(0.0)  # lets pymunk validate the bodies once

    # -- construction ----------------------------------------------------------------------------------
    def _build(self, i: int, q: ArrayLike, qd: ArrayLike) -> _Arm:
        base = pymunk.Body(body_type=pymunk.Body.STATIC)
        return _Arm(base, build_arm(self.params[i], q, qd, base))

    def _put(self, i: int, arm: _Arm) -> None:
        """Add ``arm`` to the space as arm ``i`` (bodies, then joint 1 and joint 2, in this order)."""
        b = arm.bodies
        self.space.add(b.link1, b.link2, b.joint1, b.joint2)  # (the base stays out of the space, see above)
        self._arms[i] = arm
        self._ids[i] = (b.link1.id, b.link2.id)
        self._c[i] = (b.c1, b.c2)
        self._stale = True
        self._moved += 1
        self._cache = None
        view = self._views.get(i)
        if view is not None:
            view._refresh()

    def _take(self, i: int) -> _Arm | None:
        """Remove arm ``i``'s objects from the space (joint 2 before joint 1: see the module docstring)."""
        arm = self._arms[i]
        if arm is not None:
            b = arm.bodies
            self.space.remove(b.joint2, b.joint1)
            self.space.remove(b.link2, b.link1)
            self._arms[i] = None
            self._stale = True
            self._cache = None
        return arm

    def reset_arm(self, i: int, q: ArrayLike = (0.0, 0.0), qd: ArrayLike = (0.0, 0.0)) -> None:
        """Put arm ``i`` at ``q`` [rad], ``qd`` [rad/s] with new bodies and joints (no solver state carries over),
        as ``ArmSimulation.reset`` does; the other arms are not touched."""
        self._take(i)
        self._put(i, self._build(i, q, qd))
        self.space.step(0.0)  # validates the new bodies (a zero step moves nothing)
        self.time[i] = 0.0

    def reset(self, q: ArrayLike = (0.0, 0.0), qd: ArrayLike = (0.0, 0.0)) -> None:
        """Reset every arm: ``q``, ``qd`` one pair for all arms or one row per arm (shape (n, 2))."""
        qs = np.broadcast_to(np.asarray(q, dtype=np.float64), (self.n, 2))
        qds = np.broadcast_to(np.asarray(qd, dtype=np.float64), (self.n, 2))
        for i in range(self.n):
            self.reset_arm(i, qs[i], qds[i])

    def adopt(self, i: int, other: BatchArmSimulation, j: int) -> None:
        """Move arm ``j`` of ``other`` (its bodies and joints, so its exact state and solver state) into slot ``i``
        of this batch; ``other`` loses that arm. Both slots must have the same parameters."""
        if other.params[j] != self.params[i]:
            raise ValueError(f"arm {j} of the other batch has different parameters than arm {i} of this one")
        arm = other._take(j)
        if arm is None:
            raise ValueError(f"arm {j} of the other batch has already been moved")
        self._take(i)
        self._put(i, arm)
        self.time[i] = other.time[j]

    # -- buffers ----------------------------------------------------------------------------------------
    def _remap(self) -> None:
        """Find each arm's two link bodies in the space's body order (read as ``Body.id``)."""
        if any(a is None for a in self._arms):
            raise RuntimeError("an arm of this batch has been moved to another batch (adopt); rebuild the batch")
        if 2 * self._moved >= self.n:
            self._reorder()
        self._moved = 0
        buf = self._read_buf
        buf.clear()
        pmb.get_space_bodies(self.space, _F.BODY_ID, buf)
        ids = np.frombuffer(buf.int_buf(), dtype=np.uintp).copy()
        if ids.size != self._torque.size:
            raise RuntimeError(f"the batch space holds {ids.size} bodies, expected {self._torque.size}")
        order = np.argsort(ids, kind="stable")
        found = np.searchsorted(ids[order], self._ids)
        pos = order[np.minimum(found, ids.size - 1)]
        if not np.array_equal(ids[pos], self._ids):
            raise RuntimeError("a body of the batch is missing from its space")
        self._pos = pos  # (n, 2): record of link 1 and link 2 of every arm
        self._canonical = bool(np.array_equal(pos.ravel(), np.arange(2 * self.n)))
        self._stale = False

    def _reorder(self) -> None:
        """Take every arm out of the space and put them back in arm order, so that the space's body order is
        canonical (arm ``i``'s links are records ``2 i``, ``2 i + 1``: every read and write is then a slice, not a
        gather). Done when at least half the arms were put in since the order was last read (a reset of the whole
        batch: about as many space operations as those resets made); after a few resets the records are gathered.
        The objects are the same (states, cached impulses, the space's previous step): nothing a step computes
        changes, and each arm's joint 1 still precedes its joint 2."""
        arms = [a for a in self._arms if a is not None]
        for arm in arms:
            b = arm.bodies
            self.space.remove(b.joint2, b.joint1)
            self.space.remove(b.link2, b.link1)
        for arm in arms:
            b = arm.bodies
            self.space.add(b.link1, b.link2, b.joint1, b.joint2)

    def _read(self, fields: pmb.BodyFields, stride: int, copy: bool = True) -> NDArray[np.float64]:
        """``get_space_bodies(fields)``, one row per link (shape (n, 2, stride)): a copy, or with ``copy=False``
        possibly a view of pymunk's buffer (valid until the next read)."""
        if self._stale:
            self._remap()
        buf = self._read_buf
        buf.clear()
        pmb.get_space_bodies(self.space, fields, buf)
        rec = np.frombuffer(buf.float_buf(), dtype=np.float64).reshape(-1, stride)
        if self._canonical:
            view = rec[: 2 * self.n].reshape(self.n, 2, stride)
            return view.copy() if copy else view
        return rec[self._pos]

    def _read_state(self) -> NDArray[np.float64]:
        """The joint states ``(q1, q2, qd1, qd2)`` [rad, rad/s] of every arm from the bodies' angles and angular
        velocities (``(a1, a2 - a1, w1, w2 - w1)``, as ``ArmSimulation.joint_state``), shape (n, 4) (cached)."""
        rec = self._read(_STATE, _STATE_STRIDE, copy=False)  # (n, link, field), used before the next read
        ca, cw = _STATE_COL[_F.ANGLE], _STATE_COL[_F.ANGULAR_VELOCITY]
        out = np.empty((self.n, 4))
        out[:, 0] = rec[:, 0, ca]
        np.subtract(rec[:, 1, ca], rec[:, 0, ca], out=out[:, 1])
        out[:, 2] = rec[:, 0, cw]
        np.subtract(rec[:, 1, cw], rec[:, 0, cw], out=out[:, 3])
        self._cache = out
        return out

    # -- dynamics ---------------------------------------------------------------------------------------
    def step(self, tau: ArrayLike, dt: float, dist: ArrayLike | None = None) -> None:
        """Advance every arm by ``dt`` [s] holding motor torques ``tau`` [N m] and disturbances ``dist`` [N m]
        (shape (n, 2) each; ``dist`` None: none) constant, as ``ArmSimulation.step`` does per arm."""
        tau = np.asarray(tau, dtype=np.float64)
        base = tau if dist is None else tau - np.asarray(dist, dtype=np.float64)  # tau1 - dist1, as the scalar
        if base.shape != (self.n, 2):
            raise ValueError(f"tau and dist must have shape ({self.n}, 2), got {base.shape}")
        substeps = self.substeps
        h = dt / substeps
        f, rows, fc = self._f, self._coulomb, self._fc
        torque, buf, space, cspace = self._torque, self._torque_buf, self.space, self._cspace
        with np.errstate(over="ignore", invalid="ignore"):  # a diverging arm may overflow, as floats do silently
            for s in range(substeps):
                cache = self._cache if s == 0 else None
                if cache is not None:  # the joint velocities read after the last step
                    w = cache[:, 2:4].copy()
                else:
                    w = self._read(_W, _W_STRIDE)[:, :, 0]
                    w[:, 1] -= w[:, 0]  # joint velocities: w1, w2 - w1
                t = base - f * w
                if rows.size:
                    x = (w[rows] / COULOMB_SMOOTHING).ravel().tolist()
                    t[rows] -= fc * np.fromiter(map(math.tanh, x), np.float64, len(x)).reshape(-1, 2)
                if self._canonical:
                    pair = torque[: 2 * self.n].reshape(self.n, 2)
                    np.subtract(t[:, 0], t[:, 1], out=pair[:, 0])
                    pair[:, 1] = t[:, 1]
                else:
                    torque[self._pos[:, 0]] = t[:, 0] - t[:, 1]
                    torque[self._pos[:, 1]] = t[:, 1]
                pmb.set_space_bodies(space, _F.TORQUE, buf)
                if cspace is not None:
                    _lib.cpSpaceStep(cspace, h)
                else:  # pragma: no cover - pymunk without the cffi fast path
                    space.step(h)
                self._cache = None
        self._read_state()
        self.time += dt

    # -- state ------------------------------------------------------------------------------------------
    def joint_states(self) -> NDArray[np.float64]:
        """``(q1, q2, qd1, qd2)`` of every arm [rad, rad/s], shape (n, 4) (a new array)."""
        return (self._cache if self._cache is not None else self._read_state()).copy()

    def bodies(self, i: int) -> ArmBodies:
        """Arm ``i``'s pymunk objects (its link bodies and joints; they change at every :meth:`reset_arm`)."""
        arm = self._arms[i]
        if arm is None:
            raise RuntimeError(f"arm {i} of this batch has been moved to another batch")
        return arm.bodies

    def joint_state(self, i: int) -> tuple[float, float, float, float]:
        """``(q1, q2, qd1, qd2)`` of arm ``i`` as Python floats [rad, rad/s], read from its bodies."""
        b = self.bodies(i)
        if _FAST:
            b1, b2 = b.link1._body, b.link2._body
            a1, a2 = _lib.cpBodyGetAngle(b1), _lib.cpBodyGetAngle(b2)
            w1, w2 = _lib.cpBodyGetAngularVelocity(b1), _lib.cpBodyGetAngularVelocity(b2)
        else:  # pragma: no cover - pymunk without the cffi fast path
            a1, a2 = b.link1.angle, b.link2.angle
            w1, w2 = b.link1.angular_velocity, b.link2.angular_velocity
        return a1, a2 - a1, w1, w2 - w1

    def joint_separation(self, i: int) -> float:
        """Largest pivot separation [m] of arm ``i`` (``ArmSimulation.joint_separation``, exactly)."""
        b = self.bodies(i)
        return joint_separation(b.link1, b.link2, self.params[i].l1, b.c1, b.c2)

    def joint_separations(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Every arm's largest pivot separation [m] computed with numpy from one read of the bodies' positions and
        angles, and a scale [m] of its rounding (the largest anchor coordinate): shapes (n,), (n,)."""
        rec = self._read(_POSE, _POSE_STRIDE)
        ca, cp = _POSE_COL[_F.ANGLE], _POSE_COL[_F.POSITION]
        ang = rec[:, :, ca]
        cos, sin = np.cos(ang), np.sin(ang)
        px, py = rec[:, :, cp], rec[:, :, cp + 1]
        c1, c2 = self._c[:, 0], self._c[:, 1]
        # the anchors' world points, as cpBodyLocalToWorld: p + R(angle) (x_local, 0)
        r1, r1e, r2 = -c1, self._l1 - c1, -c2
        bx, by = cos[:, 0] * r1 + px[:, 0], sin[:, 0] * r1 + py[:, 0]
        e1x, e1y = cos[:, 0] * r1e + px[:, 0], sin[:, 0] * r1e + py[:, 0]
        e2x, e2y = cos[:, 1] * r2 + px[:, 1], sin[:, 1] * r2 + py[:, 1]
        sep = np.maximum(np.hypot(bx, by), np.hypot(e1x - e2x, e1y - e2y))
        scale = np.max(np.abs(np.stack([bx, by, e1x, e1y, e2x, e2y])), axis=0)
        return sep, scale

    def separation_exceeds(self, arms: NDArray[np.intp], limit: NDArray[np.float64]) -> NDArray[np.bool_]:
        """``joint_separation(i) > limit`` [m] for the arms ``arms``, decided as the scalar test decides it: numpy
        for all, the exact scalar separation for those within a rounding margin of their limit (or non-finite)."""
        with np.errstate(over="ignore", invalid="ignore"):
            sep, scale = self.joint_separations()
            sep, scale = sep[arms], scale[arms]
            out = sep > limit
            near = ~(np.abs(sep - limit) > _SEPARATION_MARGIN * (limit + scale + self._l1[arms]))
        for j in np.flatnonzero(near).tolist():
            out[j] = self.joint_separation(int(arms[j])) > limit[j]
        return out

    def arm(self, i: int, model: ArmModel | None = None) -> BatchArm:
        """Arm ``i`` seen as an :class:`~rfac_gym.sim.ArmSimulation` (:class:`BatchArm`; one object per arm)."""
        view = self._views.get(i)
        if view is None:
            view = self._views[i] = BatchArm(self, i, model)
        return view

    def close(self) -> None:
        """Empty the space now (it is emptied anyway when the batch is garbage collected)."""
        self._release()


class BatchArm(ArmSimulation):
    """Arm ``index`` of a :class:`BatchArmSimulation` with the :class:`~rfac_gym.sim.ArmSimulation` interface.

    ``reset`` rebuilds that arm in the batch (:meth:`BatchArmSimulation.reset_arm`); ``joint_state``, ``q``,
    ``qd``, ``joint_separation`` and ``time`` read the batch, ``link1``, ``link2`` are the arm's current bodies
    and ``space`` the batch's space. ``step`` raises: the
    arm moves only with the whole batch (:meth:`BatchArmSimulation.step`).
    """

    def __init__(self, batch: BatchArmSimulation, index: int, model: ArmModel | None = None) -> None:
        # (ArmSimulation.__init__ is not called: the arm's bodies live in the batch's space)
        self.batch, self.index = batch, int(index)
        self.params = batch.params[self.index]
        self.model = model if model is not None else ArmModel(self.params)
        self.iterations = batch.iterations
        self._f = (self.params.viscous1, self.params.viscous2)
        self._fc = (self.params.coulomb1, self.params.coulomb2)
        self._fast = False
        self._refresh()

    def reset(self, q: ArrayLike = (0.0, 0.0), qd: ArrayLike = (0.0, 0.0)) -> None:
        """Rebuild this arm in the batch at ``q`` [rad], ``qd`` [rad/s] (no solver state carries over)."""
        self.batch.reset_arm(self.index, q, qd)

    def joint_state(self) -> tuple[float, float, float, float]:
        return self.batch.joint_state(self.index)

    def joint_separation(self) -> float:
        return self.batch.joint_separation(self.index)

    def step(
        self, tau1: float, tau2: float, dt: float, substeps: int = 1, dist1: float = 0.0, dist2: float = 0.0
    ) -> None:
        raise RuntimeError(
            f"arm {self.index} lives in a BatchArmSimulation (one space for all arms): step the batch, or the "
            "vector env that owns it"
        )

    def _refresh(self) -> None:
        """Re-read the arm's objects (the batch calls it whenever it replaces them)."""
        b = self.batch.bodies(self.index)
        self.space, self.link1, self.link2 = self.batch.space, b.link1, b.link2
        self._c1, self._c2 = b.c1, b.c2

    @property
    def time(self) -> float:
        """Time [s] since the arm's reset (the batch's ``time[index]``)."""
        return float(self.batch.time[self.index])

    @time.setter
    def time(self, value: float) -> None:
        self.batch.time[self.index] = value

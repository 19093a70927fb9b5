"""BatchArmSimulation (rfac_gym.batch_sim): N arms in one pymunk Space equal N separate ArmSimulations bitwise."""

import math

import numpy as np
import pymunk
import pytest
from pymunk._chipmunk_cffi import ffi, lib
from pymunk.batch import BodyFields, get_body_layout

from rfac_gym import ArmParams
from rfac_gym.batch_sim import BatchArm, BatchArmSimulation
from rfac_gym.sim import ArmSimulation

DT = 0.001
#: different masses, geometry, viscous friction, Coulomb friction on one joint, on the other, on both
PARAMS = [
    ArmParams(),
    ArmParams(m2=0.5, payload=0.1, coulomb1=0.05),
    ArmParams(viscous1=0.1, viscous2=0.02, coulomb2=0.3),
    ArmParams(l1=0.3, l2=0.2, m1=1.0, m2=0.7, c1=0.15, c2=0.1, I1=0.01, I2=0.003, coulomb1=0.2, coulomb2=0.1),
    ArmParams(m1=2.0, rotor_inertia1=0.01),
]


def states(sims):
    return np.array([s.joint_state() for s in sims])


def constraint_order(space):
    """The space's constraints in the order Chipmunk's solver visits them (its constraint array)."""
    out = []

    @ffi.callback("void(cpConstraint *, void *)")
    def visit(c, data):
        out.append(c)

    lib.cpSpaceEachConstraint(space._space, visit, ffi.NULL)
    return out


def assert_joint_pairs_in_order(batch):
    """Every arm's two joints are adjacent in the solver's order, joint 1 (base) before joint 2 (elbow)."""
    order = constraint_order(batch.space)
    assert len(order) == 2 * batch.n
    where = {c: k for k, c in enumerate(order)}
    for i in range(batch.n):
        b = batch.bodies(i)
        k1, k2 = where[b.joint1._constraint], where[b.joint2._constraint]
        assert k2 == k1 + 1 and k1 % 2 == 0, (i, k1, k2)


@pytest.mark.parametrize("substeps", [1, 3])
def test_batch_equals_separate_simulations_bitwise(substeps):
    """Random torques and disturbances, staggered resets of single arms (which reorder the space's arrays)."""
    rng = np.random.default_rng(substeps)
    n = len(PARAMS)
    sims = [ArmSimulation(p) for p in PARAMS]
    batch = BatchArmSimulation(PARAMS, substeps=substeps)
    assert len(batch.space.bodies) == 2 * n and len(batch.space.constraints) == 2 * n
    for i in range(n):
        q, qd = rng.uniform(-1, 1, 2), rng.uniform(-3, 3, 2)
        sims[i].reset(q, qd)
        batch.reset_arm(i, q, qd)
    assert np.array_equal(batch.joint_states(), states(sims))
    reordered = False
    for k in range(1500):
        tau = rng.uniform(-1.5, 1.5, (n, 2))
        dist = rng.uniform(-0.2, 0.2, (n, 2)) if k % 2 else None
        for i, s in enumerate(sims):
            d = (0.0, 0.0) if dist is None else dist[i]
            s.step(tau[i, 0], tau[i, 1], DT, substeps, d[0], d[1])
        batch.step(tau, DT, dist)
        if k % 97 == 13:  # an arm's episode ends while the others continue
            i = int(rng.integers(n))
            q, qd = rng.uniform(-2, 2, 2), rng.uniform(-1, 1, 2)
            sims[i].reset(q, qd)
            batch.reset_arm(i, q, qd)
        assert np.array_equal(batch.joint_states(), states(sims)), k
        reordered |= not batch._canonical
    assert reordered  # the resets did move bodies in the space's arrays
    assert_joint_pairs_in_order(batch)
    # the divergence measure: the scalar one exactly, the numpy one to rounding
    exact = np.array([s.joint_separation() for s in sims])
    assert [batch.joint_separation(i) for i in range(n)] == exact.tolist()
    sep, _ = batch.joint_separations()
    np.testing.assert_allclose(sep, exact, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(batch.time, [s.time for s in sims], rtol=1e-12)


def test_resetting_most_arms_restores_the_canonical_body_order_bitwise():
    """Resets of at least half the arms (a vector env's reset) put the bodies back in arm order, so the records are
    slices; fewer resets keep the gathered records. Either way every arm follows its separate simulation bitwise
    (arms that were not reset keep their cached impulses through the reordering)."""
    rng = np.random.default_rng(7)
    params = PARAMS * 2
    n = len(params)
    sims = [ArmSimulation(p) for p in params]
    batch = BatchArmSimulation(params, substeps=2)
    for k in range(600):
        if k in (100, 300):  # most arms, in a shuffled order, while the others keep running
            for i in rng.permutation(n)[: n // 2 + 1].tolist():
                q, qd = rng.uniform(-1, 1, 2), rng.uniform(-2, 2, 2)
                sims[i].reset(q, qd)
                batch.reset_arm(i, q, qd)
        if k == 200:  # one arm
            sims[3].reset((0.2, 0.1), (0.0, 1.0))
            batch.reset_arm(3, (0.2, 0.1), (0.0, 1.0))
        tau = rng.uniform(-1.0, 1.0, (n, 2))
        for i, s in enumerate(sims):
            s.step(tau[i, 0], tau[i, 1], DT, 2)
        batch.step(tau, DT)
        assert np.array_equal(batch.joint_states(), states(sims)), k
        if k in (100, 300):
            assert batch._canonical, k
        if k == 200:
            assert not batch._canonical
    assert_joint_pairs_in_order(batch)


def test_reset_needs_new_joints_warm_starting_would_carry_over():
    """Why reset_arm replaces the joints: a pivot joint keeps its accumulated impulse across steps (warm start),
    so an arm put back at its reset state with its old joints does not follow a fresh simulation."""
    p = ArmParams()
    fresh = ArmSimulation(p)
    fresh.reset((0.3, 0.4), (1.0, -1.0))
    batch = BatchArmSimulation([p, p], substeps=2)
    for _ in range(200):
        batch.step(np.full((2, 2), 0.5), DT)
    batch.reset_arm(0, (0.3, 0.4), (1.0, -1.0))
    # arm 1: same bodies state as after a reset, but the old joints (their impulses) kept
    old = batch.bodies(1)
    ref = ArmSimulation(p)
    ref.reset((0.3, 0.4), (1.0, -1.0))
    for src, dst in ((ref.link1, old.link1), (ref.link2, old.link2)):
        dst.angle = src.angle
        dst.position = src.position
        dst.velocity = src.velocity
        dst.angular_velocity = src.angular_velocity
    batch._cache = None
    for _ in range(20):
        fresh.step(0.2, -0.1, DT, 2)
        batch.step(np.array([[0.2, -0.1], [0.2, -0.1]]), DT)
    st = batch.joint_states()
    assert st[0].tolist() == list(fresh.joint_state())  # replaced joints: bitwise the fresh simulation
    assert st[1].tolist() != list(fresh.joint_state())  # kept joints: the old impulses were applied


def test_a_diverging_arm_does_not_disturb_the_others():
    """One arm driven to non-finite values (each arm has its own static base body, so NaN impulses stay in it)."""
    n = 3
    sims = [ArmSimulation(PARAMS[i]) for i in range(n)]
    batch = BatchArmSimulation(PARAMS[:n], substeps=2)
    for i in range(n):
        sims[i].reset((0.1 * i, 0.2), (0.0, 0.0))
        batch.reset_arm(i, (0.1 * i, 0.2), (0.0, 0.0))
    tau = np.array([[0.3, 0.1], [1e308, -1e308], [-0.2, 0.4]])
    for k in range(100):
        if k == 10:
            tau[1] = (np.nan, np.inf)
        for i in (0, 2):
            sims[i].step(tau[i, 0], tau[i, 1], DT, 2)
        batch.step(tau, DT)
    st = batch.joint_states()
    assert not np.isfinite(st[1]).all()
    assert np.array_equal(st[[0, 2]], states([sims[0], sims[2]]))
    # and the arm comes back with a reset
    sims[1].reset((0.5, 0.5), (0.0, 0.0))
    batch.reset_arm(1, (0.5, 0.5), (0.0, 0.0))
    tau[1] = (0.1, 0.1)
    for _ in range(50):
        for i, s in enumerate(sims):
            s.step(tau[i, 0], tau[i, 1], DT, 2)
        batch.step(tau, DT)
    assert np.array_equal(batch.joint_states(), states(sims))


def test_adopt_moves_the_exact_state_into_another_batch():
    """An arm moved mid-run keeps its bodies and joints; with warm_dt = the old physics step the warm start
    continues, so the arm still equals an ArmSimulation that simply changes its substeps."""
    p = PARAMS[3]
    single = ArmSimulation(p)
    single.reset((0.2, 0.9), (0.5, 0.0))
    old = BatchArmSimulation([PARAMS[0], p], substeps=2)
    old.reset_arm(1, (0.2, 0.9), (0.5, 0.0))
    for k in range(120):
        u = (math.sin(0.05 * k), 0.3)
        single.step(*u, DT, 2)
        old.step(np.array([[0.0, 0.0], u]), DT)
    new = BatchArmSimulation([p], substeps=3, warm_dt=old.space.current_time_step)
    new.adopt(0, old, 1)
    with pytest.raises(RuntimeError, match="moved"):
        old.step(np.zeros((2, 2)), DT)
    with pytest.raises(ValueError, match="different parameters"):
        BatchArmSimulation([PARAMS[0]]).adopt(0, new, 0)
    for k in range(120):
        u = (0.4, math.cos(0.05 * k))
        single.step(*u, DT, 3)
        new.step(np.array([u]), DT)
        assert new.joint_states()[0].tolist() == list(single.joint_state())


def test_batch_arm_is_an_arm_simulation_view():
    batch = BatchArmSimulation(PARAMS[:2], substeps=2)
    view = batch.arm(1)
    assert isinstance(view, BatchArm) and isinstance(view, ArmSimulation) and batch.arm(1) is view
    view.reset((0.4, -0.8), (1.5, 2.5))
    assert np.allclose(view.q, [0.4, -0.8]) and np.allclose(view.qd, [1.5, 2.5])
    assert view.joint_separation() < 1e-12 and view.space is batch.space and view.params == PARAMS[1]
    single = ArmSimulation(PARAMS[1])
    single.reset((0.4, -0.8), (1.5, 2.5))
    assert view.joint_state() == single.joint_state()
    bodies = view.link1, view.link2
    batch.step(np.ones((2, 2)), DT)
    single.step(1.0, 1.0, DT, 2)
    assert view.joint_state() == single.joint_state() and view.time == DT
    view.reset()
    assert (view.link1, view.link2) != bodies and view.time == 0.0  # new bodies at every reset
    assert view.joint_state() == (0.0, 0.0, 0.0, 0.0)
    with pytest.raises(RuntimeError, match="step the batch"):
        view.step(0.0, 0.0, DT, 2)


def test_separation_test_decides_as_the_scalar_one():
    """Near its limit a separation is recomputed exactly, so the numpy test never flips a scalar decision."""
    batch = BatchArmSimulation(PARAMS, substeps=2)
    rng = np.random.default_rng(3)
    for i in range(batch.n):
        batch.reset_arm(i, rng.uniform(-1, 1, 2), rng.uniform(-5, 5, 2))
    for _ in range(300):
        batch.step(rng.uniform(-1, 1, (batch.n, 2)), DT)
    arms = np.arange(batch.n)
    exact = np.array([batch.joint_separation(i) for i in arms])
    assert (exact > 0).all()
    for limit, expected in (
        (exact, np.zeros(batch.n, bool)),  # exactly at the limit: not beyond it
        (np.nextafter(exact, 0.0), np.ones(batch.n, bool)),  # one ulp below: beyond it
        (exact * 0.5, np.ones(batch.n, bool)),
        (exact * 2.0, np.zeros(batch.n, bool)),
    ):
        assert np.array_equal(batch.separation_exceeds(arms, limit), expected)
    assert batch.separation_exceeds(np.array([2, 0]), exact[[2, 0]] * [0.5, 2.0]).tolist() == [True, False]


def test_batch_reads_follow_pymunk_batch_layout():
    """pymunk.batch is experimental: the records the batch reads must be the bodies' own values."""
    batch = BatchArmSimulation(PARAMS[:3], substeps=2)
    for i in range(3):
        batch.reset_arm(i, (0.3 * i + 0.1, -0.2), (1.0 + i, 2.0))
    batch.step(np.ones((3, 2)), DT)
    batch._remap()
    st = batch._read(BodyFields.ANGLE | BodyFields.ANGULAR_VELOCITY | BodyFields.POSITION, 4)
    col = {
        f: off
        for f, (off, _) in get_body_layout(
            BodyFields.ANGLE | BodyFields.ANGULAR_VELOCITY | BodyFields.POSITION
        ).fields.items()
    }
    for i in range(3):
        for link, b in enumerate((batch.bodies(i).link1, batch.bodies(i).link2)):
            row = st[i, link]
            assert row[col[BodyFields.ANGLE]] == b.angle and row[col[BodyFields.ANGULAR_VELOCITY]] == b.angular_velocity
            assert tuple(row[col[BodyFields.POSITION] : col[BodyFields.POSITION] + 2]) == tuple(b.position)
        a1, a2, w1, w2 = (
            batch.bodies(i).link1.angle,
            batch.bodies(i).link2.angle,
            batch.bodies(i).link1.angular_velocity,
            batch.bodies(i).link2.angular_velocity,
        )
        assert batch.joint_states()[i].tolist() == [a1, a2 - a1, w1, w2 - w1]
    assert isinstance(batch.bodies(0).link1, pymunk.Body)


def test_arguments_and_release():
    with pytest.raises(ValueError, match="iterations"):
        BatchArmSimulation([ArmParams()], iterations=2)
    with pytest.raises(ValueError, match="substeps"):
        BatchArmSimulation([ArmParams()], substeps=0)
    with pytest.raises(ValueError, match="at least one arm"):
        BatchArmSimulation([])
    batch = BatchArmSimulation([ArmParams()] * 2)
    with pytest.raises(ValueError, match="shape"):
        batch.step(np.zeros((3, 2)), DT)
    space = batch.space
    batch.close()
    assert not space.bodies and not space.constraints

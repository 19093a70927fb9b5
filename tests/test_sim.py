"""pymunk simulation against the analytic model (rfac_gym.sim).

Tolerances: pymunk integrates with semi-implicit (symplectic) Euler and velocity-level pivot constraints,
a first-order method. The error is therefore O(h) in the physics step h = dt / substeps: the tests check the
absolute agreement at the default setting (1 ms control step, 2 substeps) and that halving h halves the error,
which is what justifies the tolerance (it is the method's truncation error, not a modelling difference).
"""

import numpy as np
import pytest

from rfac_gym import ArmModel, ArmParams, CircleTrajectory
from rfac_gym.sim import ArmSimulation, integrate_analytic, simulate_open_loop

DT = 0.001


def circle_feedforward(params, n):
    """Exact inverse-dynamics torques of the paper's circle, sampled at step midpoints [N m]."""
    traj = CircleTrajectory(params)
    t = np.arange(n) * DT + DT / 2
    return traj, ArmModel(params).inverse_dynamics(*traj(t))


def analytic_reference(params, table, n, q0, qd0):
    return integrate_analytic(params, table, DT, q0, qd0)


@pytest.mark.parametrize(
    "params",
    [
        ArmParams(),
        ArmParams(l1=0.3, l2=0.2, m1=1.0, m2=0.7, c1=0.15, c2=0.1, I1=0.01, I2=0.003, viscous1=0.05, viscous2=0.02),
    ],
)
def test_open_loop_agrees_with_scipy_and_converges_first_order(params):
    n = 1000
    traj, table = circle_feedforward(params, n)
    q0, qd0, _ = traj(0.0)
    qa, qda = analytic_reference(params, table, n, q0, qd0)
    errs = []
    for sub in (2, 4):
        q, qd = simulate_open_loop(params, table, DT, n, q0, qd0, substeps=sub)
        errs.append((np.abs(q - qa).max(), np.abs(qd - qda).max()))
    # default setting: within 2 mrad and 10 mrad/s after 1 s of the circle
    assert errs[0][0] < 2e-3 and errs[0][1] < 1e-2
    # first order: halving the physics step roughly halves the error
    assert 0.35 < errs[1][0] / errs[0][0] < 0.65


def test_inverse_dynamics_residual_is_small_relative_to_torque():
    params = ArmParams(viscous1=0.02, viscous2=0.01)
    n = 1500
    traj, table = circle_feedforward(params, n)
    q0, qd0, _ = traj(0.0)
    q, qd = simulate_open_loop(params, table, DT, n, q0, qd0, substeps=2)
    qdd = np.diff(qd, axis=0) / DT
    m = ArmModel(params)
    res = m.inverse_dynamics((q[:-1] + q[1:]) / 2, (qd[:-1] + qd[1:]) / 2, qdd) - table
    rms_res = np.sqrt(np.mean(res**2, axis=0))
    rms_tau = np.sqrt(np.mean(table**2, axis=0))
    assert np.all(rms_res < 1e-3 * rms_tau), (rms_res, rms_tau)


def test_kinetic_energy_conserved_without_torque_or_friction():
    params = ArmParams(viscous1=0.0, viscous2=0.0)
    sim = ArmSimulation(params)
    sim.reset((0.3, 1.0), (5.0, -3.0))
    m = ArmModel(params)
    e0 = float(m.kinetic_energy(sim.q, sim.qd))
    for _ in range(10000):  # 10 s
        sim.step(0.0, 0.0, DT, 2)
    e1 = float(m.kinetic_energy(sim.q, sim.qd))
    assert abs(e1 - e0) / e0 < 1e-3
    assert sim.joint_separation() < 1e-5


def test_friction_and_disturbance_act_like_the_model():
    params = ArmParams(viscous1=0.05, viscous2=0.04, coulomb1=0.3, coulomb2=0.2)
    m = ArmModel(params)
    sim = ArmSimulation(params)
    q0, qd0 = np.array([0.2, 1.0]), np.array([2.0, -1.5])
    tau, dist = np.array([1.0, -0.5]), np.array([0.4, 0.3])
    h = 1e-5
    sim.reset(q0, qd0)
    sim.step(*tau, h, 1, *dist)
    qdd_with = (sim.qd - qd0) / h
    free = ArmSimulation(params.replace(viscous1=0, viscous2=0, coulomb1=0, coulomb2=0))
    free.reset(q0, qd0)
    free.step(*tau, h, 1)
    qdd_free = (free.qd - qd0) / h
    # the difference isolates the friction and disturbance torques: M^-1 (-F qd - tau_c - tau_a)
    expected = np.linalg.solve(m.mass_matrix(q0), -m.friction(qd0) - dist)
    assert np.allclose(qdd_with - qdd_free, expected, rtol=1e-4, atol=1e-6)


def test_reset_is_deterministic_and_rebuilds_space():
    sim = ArmSimulation()
    runs = []
    for _ in range(2):
        sim.reset((0.1, 0.5), (0.0, 1.0))
        for k in range(200):
            sim.step(np.sin(k * 0.01), 0.5, DT, 2)
        runs.append(sim.joint_state())
    assert runs[0] == runs[1]


def test_state_initialisation_is_consistent():
    sim = ArmSimulation()
    sim.reset((0.4, -0.8), (1.5, 2.5))
    assert np.allclose(sim.q, [0.4, -0.8]) and np.allclose(sim.qd, [1.5, 2.5])
    assert sim.joint_separation() < 1e-12
    with pytest.raises(ValueError, match="iterations"):
        ArmSimulation(iterations=2)


def test_reset_and_garbage_collection_empty_the_previous_space():
    """pymunk frees a space by iterating over it with Python callbacks while Chipmunk holds it locked; a garbage
    collection inside one could finalise a joint of that space and Chipmunk aborted the process ("Failed
    condition: !space->locked", seen in long Hypothesis runs). The simulation therefore empties every space it
    drops, so there is nothing left to iterate over."""
    import gc

    sim = ArmSimulation()
    old = sim.space
    assert old.bodies and old.constraints
    sim.reset((0.1, 0.2), (0.0, 0.0))
    assert not old.bodies and not old.constraints
    assert len(sim.space.bodies) == 2 and len(sim.space.constraints) == 2
    last = sim.space
    del sim
    gc.collect()
    assert not last.bodies and not last.constraints
    # the numbers do not depend on it
    runs = []
    for _ in range(2):
        s = ArmSimulation()
        s.reset((0.1, 0.5), (0.0, 1.0))
        for _ in range(50):
            s.step(0.3, -0.2, DT, 2)
        runs.append(s.joint_state())
    assert runs[0] == runs[1]


def test_build_arm_places_bodies_consistently_with_their_pivots():
    """The one construction of an arm (ArmSimulation and BatchArmSimulation use it): anchors coincide and move
    together at any q, qd, and the joint state reads back q, qd."""
    import pymunk

    from rfac_gym.sim import build_arm, joint_separation

    p = ArmParams(l1=0.3, l2=0.2, c1=0.12, c2=0.09)
    base = pymunk.Body(body_type=pymunk.Body.STATIC)
    arm = build_arm(p, (0.7, -1.1), (2.0, -3.0), base)
    assert joint_separation(arm.link1, arm.link2, p.l1, arm.c1, arm.c2) < 1e-15
    elbow = arm.link1.local_to_world((p.l1 - arm.c1, 0.0))
    v1, v2 = arm.link1.velocity_at_world_point(elbow), arm.link2.velocity_at_world_point(elbow)
    assert abs(v1.x - v2.x) < 1e-12 and abs(v1.y - v2.y) < 1e-12
    assert abs(arm.link1.velocity_at_world_point((0.0, 0.0)).length) < 1e-12
    assert arm.link1.angle == 0.7 and np.isclose(arm.link2.angle - arm.link1.angle, -1.1)
    assert arm.link1.angular_velocity == 2.0 and arm.link2.angular_velocity == -1.0
    assert arm.joint1.a is base and arm.joint2.b is arm.link2
    assert arm.joint1.error_bias == arm.joint2.error_bias == 0.0

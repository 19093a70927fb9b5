"""Tests of rfac_gym.model: parameters, dynamics, kinematics, lumped and base regressors."""

import dataclasses
import math

import numpy as np
import pytest

from rfac_gym import COEFFICIENTS, ArmModel, ArmParams
from rfac_gym.model import BASE_PARAMETERS

OTHER_ARMS = [
    ArmParams(),
    ArmParams(
        l1=0.3,
        l2=0.2,
        m1=1.2,
        m2=0.8,
        c1=0.1,
        c2=0.08,
        I1=0.01,
        I2=0.004,
        payload=0.2,
        viscous1=0.05,
        viscous2=0.03,
        rotor_inertia1=1e-5,
        rotor_inertia2=2e-5,
    ),
    ArmParams(l1=0.4, l2=0.35, m1=2.0, m2=1.5, c1=0.2, c2=0.15, I1=0.03, I2=0.02, gear_ratio2=20.0),
]


def test_default_arm_matches_table_one_where_physically_possible():
    c = dict(zip(COEFFICIENTS, ArmModel().coefficients()))
    assert c["m11"] == pytest.approx(0.442, abs=0.001)
    assert c["m22"] == pytest.approx(0.222, abs=0.001)
    assert c["m11p"] == pytest.approx(0.028, abs=0.0005)
    assert c["m12p"] == pytest.approx(0.014, abs=0.0005)
    assert c["n11"] == pytest.approx(0.014, abs=0.0005)
    assert c["n12"] == pytest.approx(0.028, abs=0.0005)
    assert c["f11"] == c["f22"] == 0.001
    # mechanism: the elbow hub rides on link 2, so m12 = m21 = m22 (differs from Table I, see README)
    assert c["m12"] == c["m21"] == c["m22"]
    p = ArmParams()
    assert (p.l1, p.l2) == (0.25, 0.25)


@pytest.mark.parametrize(
    "field", ["l1", "l2", "m1", "m2", "I1", "I2", "k_t1", "k_t2", "i_max1", "i_max2", "gear_ratio1"]
)
def test_non_positive_fields_raise_naming_the_field(field):
    for bad in (0.0, -1.0):
        with pytest.raises(ValueError, match=field):
            ArmParams(**{field: bad})


@pytest.mark.parametrize("field", [f.name for f in dataclasses.fields(ArmParams)])
def test_non_finite_fields_raise_naming_the_field(field):
    for bad in (math.nan, math.inf):
        with pytest.raises(ValueError, match=field):
            ArmParams(**{field: bad})


def test_negative_friction_payload_and_bad_com_raise():
    for field in ("viscous1", "coulomb2", "payload", "rotor_inertia1"):
        with pytest.raises(ValueError, match=field):
            ArmParams(**{field: -0.1})
    with pytest.raises(ValueError, match="c2"):
        ArmParams(c2=0.3)
    with pytest.raises(ValueError, match="valid fields"):
        ArmParams.from_dict({"l3": 1.0})
    with pytest.raises(ValueError, match="m1"):
        ArmParams(m1="heavy")  # type: ignore[arg-type]


def test_dict_round_trip_and_replace():
    p = ArmParams(payload=0.1)
    assert ArmParams.from_dict(p.to_dict()) == p
    assert p.replace(m2=1.0).m2 == 1.0
    assert np.allclose(p.tau_max, [50 * 0.1 * p.i_max1, 50 * 0.1 * p.i_max2])


@pytest.mark.parametrize("params", OTHER_ARMS)
def test_regressor_times_coefficients_equals_inverse_dynamics(params):
    rng = np.random.default_rng(0)
    m = ArmModel(params)
    q, qd, qdd = rng.normal(size=(3, 50, 2))
    qd, qdd = qd * 3, qdd * 20
    tau = m.inverse_dynamics(q, qd, qdd, include_coulomb=False)
    assert np.allclose(m.regressor(q, qd, qdd) @ m.coefficients(), tau, atol=1e-12)
    # base parameters reproduce the same torques and map to the lumped set
    P = ArmModel.base_to_coefficients_matrix()
    assert np.allclose(P @ m.base_parameters(), m.coefficients())
    assert np.allclose(m.base_regressor(q, qd, qdd) @ m.base_parameters(), tau, atol=1e-12)
    assert np.allclose(ArmModel.coefficients_to_base(m.coefficients()), m.base_parameters())
    assert len(BASE_PARAMETERS) == P.shape[1] == np.linalg.matrix_rank(P)


def test_regressor_rows_use_separate_columns():
    Y = ArmModel.regressor(np.ones(2), np.ones(2), np.ones(2))
    assert np.all(Y[0, 7:] == 0) and np.all(Y[1, :7] == 0)


def test_inverse_and_forward_dynamics_are_inverse_batched():
    rng = np.random.default_rng(1)
    m = ArmModel(OTHER_ARMS[1].replace(coulomb1=0.2, coulomb2=0.1))
    q, qd, qdd = rng.normal(size=(3, 7, 4, 2))
    tau = m.inverse_dynamics(q, qd, qdd)
    assert tau.shape == (7, 4, 2)
    assert np.allclose(m.forward_dynamics(q, qd, tau), qdd)
    d = np.array([0.3, -0.2])
    assert np.allclose(m.forward_dynamics(q, qd, tau + d, disturbance=d), qdd)


def test_mass_matrix_symmetric_positive_definite_and_equals_energy_hessian():
    m = ArmModel()
    q = np.stack([np.zeros(30), np.linspace(-np.pi, np.pi, 30)], axis=-1)
    M = m.mass_matrix(q)
    assert np.allclose(M, np.swapaxes(M, -1, -2))
    assert np.all(np.linalg.eigvalsh(M) > 0.05)
    # kinetic energy from link velocities equals qd^T M qd / 2 (independent check of M)
    p = m.params
    qd = np.array([1.3, -0.7])
    for qq in q[:5]:
        a1, a12 = qq[0], qq.sum()
        v1 = p.c1 * qd[0]
        ve = np.array([-p.l1 * np.sin(a1), p.l1 * np.cos(a1)]) * qd[0]
        v2 = ve + p.c2 * np.array([-np.sin(a12), np.cos(a12)]) * qd.sum()
        T = 0.5 * (
            p.m1 * v1**2
            + (p.I1 + p.hub_inertia[0]) * qd[0] ** 2
            + p.m2 * v2 @ v2
            + (p.I2 + p.hub_inertia[1]) * qd.sum() ** 2
        )
        assert m.kinetic_energy(qq, qd) == pytest.approx(T, rel=1e-12)


def test_coriolis_is_consistent_with_christoffel_symbols():
    # N = C(q, qd) qd with C from the Christoffel symbols of M (finite-difference dM/dq2)
    m = ArmModel(OTHER_ARMS[2])
    q, qd = np.array([0.2, 0.9]), np.array([1.1, -2.0])
    eps = 1e-6
    dM = (m.mass_matrix(q + [0, eps]) - m.mass_matrix(q - [0, eps])) / (2 * eps)
    dMdq = np.stack([np.zeros((2, 2)), dM], axis=-1)  # dM_ij/dq_k
    N = np.array(
        [
            sum((dMdq[i, j, k] - 0.5 * dMdq[j, k, i]) * qd[j] * qd[k] for j in range(2) for k in range(2))
            for i in range(2)
        ]
    )
    assert np.allclose(m.nonlinear(q, qd), N, atol=1e-8)


def test_kinematics_round_trip_and_jacobian():
    m = ArmModel(OTHER_ARMS[1])
    rng = np.random.default_rng(2)
    q = np.stack([rng.uniform(-3, 3, 20), rng.uniform(0.2, 2.8, 20)], axis=-1)
    x = m.forward_kinematics(q)

    def wrapped(a):
        return np.angle(np.exp(1j * a))

    assert np.allclose(wrapped(m.inverse_kinematics(x[:, 0], x[:, 1], elbow=1) - q), 0)
    qn = q * [1, -1]
    xn = m.forward_kinematics(qn)
    assert np.allclose(wrapped(m.inverse_kinematics(xn[:, 0], xn[:, 1], elbow=-1) - qn), 0)
    eps = 1e-7
    J = m.jacobian(q[0])
    Jfd = np.stack(
        [(m.forward_kinematics(q[0] + e) - m.forward_kinematics(q[0] - e)) / (2 * eps) for e in np.eye(2) * eps],
        axis=-1,
    )
    assert np.allclose(J, Jfd, atol=1e-7)
    qd = np.array([0.5, -1.5])
    Jdot = (m.jacobian(q[0] + qd * eps) - m.jacobian(q[0] - qd * eps)) / (2 * eps)
    assert np.allclose(m.jacobian_dot_qd(q[0], qd), Jdot @ qd, atol=1e-6)


def test_inverse_kinematics_rejects_unreachable_and_bad_elbow():
    m = ArmModel()
    with pytest.raises(ValueError, match="unreachable"):
        m.inverse_kinematics(0.6, 0.0)
    with pytest.raises(ValueError, match="elbow"):
        m.inverse_kinematics(0.3, 0.1, elbow=0)
    assert np.allclose(m.inverse_kinematics(0.5, 0.0), [0.0, 0.0])


def test_payload_changes_coefficients_like_a_point_mass():
    p0, p1 = ArmParams(), ArmParams(payload=0.3)
    c0, c1 = ArmModel(p0).coefficients(), ArmModel(p1).coefficients()
    d = dict(zip(COEFFICIENTS, c1 - c0))
    assert d["m22"] == pytest.approx(0.3 * 0.25**2)
    assert d["m11p"] == pytest.approx(2 * 0.3 * 0.25 * 0.25)
    assert d["m11"] == pytest.approx(0.3 * (0.25**2 + 0.25**2))


def test_params_whose_derived_inertias_overflow_are_rejected():
    with pytest.raises(ValueError, match="overflow"):
        ArmParams(l2=1e155, c2=0.1)
    with pytest.raises(ValueError, match="overflow"):
        ArmParams(rotor_inertia1=1e300, gear_ratio1=1e10)

"""The lumped model (paper Section V): one formula, batched over states and over coefficient sets."""

from __future__ import annotations

import numpy as np
import pytest

from rfac_gym import ArmModel, ArmParams
from rfac_gym.lumped import (
    COEFFICIENT_ROW,
    COEFFICIENTS,
    LumpedModel,
    apply_packed,
    base_to_coefficients_matrix,
    packed_regressor,
    unpack_regressor,
)

RNG = np.random.default_rng(7)


def _states(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return RNG.uniform(-3, 3, (n, 2)), RNG.uniform(-5, 5, (n, 2)), RNG.uniform(-50, 50, (n, 2))


def test_regressor_times_coefficients_is_the_textbook_dynamics():
    """Y p equals M qdd + N + F qd written out from the paper's Section V equations (not through the code)."""
    q, qd, qdd = _states(50)
    p = RNG.uniform(0.01, 1.0, 12)  # an inconsistent set: m12 != m21, n12 != 2 n11, ...
    m11, m11p, m12, m12p, n11, n12, f11, m21, m21p, m22, n21, f22 = p
    c, s = np.cos(q[:, 1]), np.sin(q[:, 1])
    tau1 = (
        (m11 + m11p * c) * qdd[:, 0]
        + (m12 + m12p * c) * qdd[:, 1]
        - n11 * s * qd[:, 1] ** 2
        - n12 * s * qd[:, 0] * qd[:, 1]
        + f11 * qd[:, 0]
    )
    tau2 = (m21 + m21p * c) * qdd[:, 0] + m22 * qdd[:, 1] + n21 * s * qd[:, 0] ** 2 + f22 * qd[:, 1]
    expected = np.stack([tau1, tau2], -1)
    lm = LumpedModel(p)
    np.testing.assert_allclose(LumpedModel.regressor(q, qd, qdd) @ p, expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(lm.torque(q, qd, qdd), expected, rtol=1e-12, atol=1e-12)
    M = lm.mass_matrix(q)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", M, qdd) + lm.bias(q, qd), expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(lm.nonlinear(q, qd) + lm.viscous(qd), lm.bias(q, qd), rtol=1e-12, atol=1e-12)
    assert not np.allclose(M, np.swapaxes(M, -1, -2))  # inconsistent coefficients stay allowed


def test_rows_use_their_own_coefficients():
    q, qd, qdd = _states(20)
    Y = LumpedModel.regressor(q, qd, qdd)
    assert np.all(Y[:, 0, COEFFICIENT_ROW == 1] == 0) and np.all(Y[:, 1, COEFFICIENT_ROW == 0] == 0)
    assert len(COEFFICIENTS) == 12


def test_batched_over_coefficient_sets_equals_one_set_at_a_time():
    q, qd, qdd = _states(8)
    P = RNG.uniform(0.01, 1.0, (8, 12))
    batched = LumpedModel(P)
    for k in range(8):
        one = LumpedModel(P[k])
        for name in ("torque",):
            np.testing.assert_allclose(
                getattr(batched, name)(q, qd, qdd)[k], getattr(one, name)(q[k], qd[k], qdd[k]), rtol=1e-13
            )
        np.testing.assert_allclose(batched.bias(q, qd)[k], one.bias(q[k], qd[k]), rtol=1e-13)
        np.testing.assert_allclose(batched.mass_matrix(q)[k], one.mass_matrix(q[k]), rtol=1e-13)
        np.testing.assert_allclose(
            batched.forward_dynamics(q, qd, qdd)[k], one.forward_dynamics(q[k], qd[k], qdd[k]), rtol=1e-10
        )
    # one coefficient set against a batch of states broadcasts
    assert LumpedModel(P[0]).torque(q, qd, qdd).shape == (8, 2)


def test_estimates_held_by_reference_are_evaluated_in_place():
    P = np.zeros((3, 12))
    lm = LumpedModel(P, copy=False)
    q, qd, qdd = _states(3)
    assert np.all(lm.torque(q, qd, qdd) == 0)
    P += ArmModel().coefficients()
    np.testing.assert_allclose(lm.torque(q, qd, qdd), ArmModel().inverse_dynamics(q, qd, qdd), rtol=1e-12)
    assert not np.shares_memory(LumpedModel(P).coefficients, P)


def test_christoffel_form_makes_mdot_minus_2c_skew_symmetric():
    """The Slotine-Li regressor's C(q, qd) (packed_regressor with v) satisfies x^T (Mdot - 2C) x = 0 for a
    physically consistent arm, which is what eq. 16's Lyapunov argument needs."""
    lm = ArmModel(ArmParams(payload=0.2)).lumped
    q, qd, _ = _states(30)
    c, s = np.cos(q[:, 1]), np.sin(q[:, 1])
    eye = np.eye(2)
    C = np.stack(
        [
            apply_packed(
                packed_regressor(c, s, qd, np.broadcast_to(eye[j], qd.shape), np.zeros_like(qd)), lm.coefficients
            )
            - lm.viscous(np.broadcast_to(eye[j], qd.shape))
            for j in range(2)
        ],
        -1,
    )
    h = 1e-6
    Mdot = (lm.mass_matrix(q + h * qd) - lm.mass_matrix(q - h * qd)) / (2 * h)
    S = Mdot - 2 * C
    np.testing.assert_allclose(S + np.swapaxes(S, -1, -2), 0.0, atol=1e-7)
    # and with v = qd the packed regressor is eq. 8's regressor
    np.testing.assert_allclose(
        unpack_regressor(packed_regressor(c, s, qd, qd, qd)), LumpedModel.regressor(q, qd, qd), atol=1e-14
    )


def test_arm_model_is_its_lumped_model():
    arm = ArmParams(coulomb1=0.05, coulomb2=0.02, payload=0.1)
    model = ArmModel(arm)
    q, qd, qdd = _states(10)
    np.testing.assert_array_equal(model.lumped.coefficients, model.coefficients())
    np.testing.assert_allclose(model.lumped.torque(q, qd, qdd), model.inverse_dynamics(q, qd, qdd), rtol=1e-13)
    np.testing.assert_allclose(
        base_to_coefficients_matrix() @ model.base_parameters(), model.coefficients(), rtol=1e-15
    )
    np.testing.assert_allclose(
        LumpedModel.base_regressor(q, qd, qdd) @ model.base_parameters(),
        model.inverse_dynamics(q, qd, qdd, include_coulomb=False),
        rtol=1e-12,
    )


@pytest.mark.parametrize("bad", [np.ones(11), np.ones((2, 3, 12)), [1.0] * 11 + [np.nan], "abc"])
def test_bad_coefficients_are_named(bad):
    with pytest.raises(ValueError, match="coefficients"):
        LumpedModel(bad)


@pytest.mark.parametrize("bad", [(-1.0, 0.0), (0.0,), (np.inf, 0.0), "x"])
def test_bad_coulomb_levels_are_named(bad):
    with pytest.raises(ValueError, match="coulomb"):
        LumpedModel(np.ones(12), coulomb=bad)

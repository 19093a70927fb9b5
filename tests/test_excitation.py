"""Tests of eval.identification.excitation: the condition-number criterion, limits and Swevers-style optimisation."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from eval.identification.excitation import (
    CRITERIA,
    SCALINGS,
    ExcitationLimits,
    design_excitation,
    limit_usage,
    regressor_condition,
)
from rfac_gym.model import ArmModel, ArmParams
from rfac_gym.trajectories import FourierTrajectory, evaluate_trajectory, make_trajectory

FAST = dict(n_starts=1, maxiter=25, n_grid=150)


def test_condition_number_criteria() -> None:
    rich = FourierTrajectory.random(np.random.default_rng(0), harmonics=5, omega_f=1.0, amplitude=0.8, q0=(0.0, 1.2))
    t = np.linspace(0, 2 * math.pi, 300, endpoint=False)
    for c in CRITERIA:
        for s in SCALINGS:
            v = regressor_condition(rich, t, c, s)
            assert 1.0 <= v < 1e6
    # scaling by the nominal coefficients (0.001 friction vs 0.44 inertia) makes the number larger
    assert regressor_condition(rich, t, "lumped", "nominal") > regressor_condition(rich, t, "lumped", "none")
    # joint 2 fixed: its acceleration/velocity columns vanish -> (numerically) singular
    frozen = FourierTrajectory([[0.5, 0.2], [0.0, 0.0]], [[0.1, 0.0], [0.0, 0.0]], 1.0, (0.0, 1.0))
    assert regressor_condition(frozen, t, "lumped", "none") > 1e12
    with pytest.raises(ValueError, match="criterion"):
        regressor_condition(rich, t, "max")
    with pytest.raises(ValueError, match="scaling"):
        regressor_condition(rich, t, "lumped", "unit")
    with pytest.raises(ValueError, match="time grid"):
        regressor_condition(rich, t[:5])


def test_limit_usage_matches_hand_computation() -> None:
    traj = FourierTrajectory([[0.5], [0.25]], [[0.0], [0.0]], 2.0, (0.0, 1.0))
    t = np.linspace(0, math.pi, 2001)
    lim = ExcitationLimits(q_min=(-1.0, 0.0), q_max=(1.0, 2.0), qd_max=(2.0, 2.0), current_fraction=0.5)
    u = limit_usage(traj, t, lim)
    assert u["q"] == pytest.approx([0.5, 0.25], rel=1e-4)  # |q - centre| / half-range
    assert u["qd"] == pytest.approx([0.5, 0.25], rel=1e-4)  # 0.5*2 / 2 and 0.25*2 / 2
    model = ArmModel()
    q, qd, qdd = evaluate_trajectory(traj, t)
    cur = np.abs(model.inverse_dynamics(q, qd, qdd)) / model.params.torque_per_amp
    assert u["current"] == pytest.approx((cur.max(axis=0) / (0.5 * model.params.i_max)).tolist())


@pytest.mark.parametrize("kind", ["circle+fourier", "fourier"])
def test_design_respects_limits_and_improves_the_condition_number(kind: str) -> None:
    d = design_excitation(kind=kind, seed=3, **FAST)
    assert d.within_limits()
    assert d.optimized
    assert d.condition_number <= d.initial_condition_number
    assert d.condition_number < 0.8 * d.initial_condition_number  # the optimiser does something
    # the reported number is the criterion of the returned trajectory
    t = np.linspace(0, d.horizon, 150, endpoint=False)
    assert regressor_condition(d.trajectory, t, d.criterion, d.scaling) == pytest.approx(d.condition_number)
    assert "condition number" in d.summary()


def test_design_is_deterministic_and_serialisable() -> None:
    a = design_excitation(seed=5, **FAST)
    b = design_excitation(seed=5, **FAST)
    assert a.condition_number == b.condition_number
    np.testing.assert_array_equal(a.fourier.a, b.fourier.a)
    spec = json.loads(json.dumps(a.to_dict()))["trajectory"]
    rebuilt = make_trajectory(spec, ArmModel())
    t = np.linspace(0, 3, 50)
    for x, y in zip(evaluate_trajectory(rebuilt, t), evaluate_trajectory(a.trajectory, t)):
        np.testing.assert_allclose(x, y, atol=1e-12)


def test_design_without_optimisation_and_other_arms() -> None:
    arm = ArmParams(
        l1=0.3,
        l2=0.3,
        m1=2.0,
        m2=1.2,
        c1=0.15,
        c2=0.16,
        I1=0.02,
        I2=0.01,
        gear_ratio1=80,
        gear_ratio2=60,
        i_max1=6.0,
        i_max2=5.0,
    )
    d = design_excitation(nominal=arm, optimize_coefficients=False, **FAST)
    assert not d.optimized and d.condition_number == d.initial_condition_number
    assert d.within_limits()
    # the current limit binds: scaled to just inside it (or another limit)
    assert max(max(v) for v in d.usage.values()) > 0.9
    base = design_excitation(criterion="base", scaling="none", **FAST)
    assert base.within_limits() and base.criterion == "base"
    circle = design_excitation(kind="circle")
    assert circle.fourier is None and circle.trajectory_spec()["type"] == "circle"


def test_infeasible_limits_and_bad_arguments() -> None:
    with pytest.raises(ValueError, match="no excitation within the limits"):
        design_excitation(limits=ExcitationLimits(current_fraction=0.2), **FAST)  # the circle alone is too much
    with pytest.raises(ValueError, match="kind"):
        design_excitation(kind="square")
    with pytest.raises(ValueError, match="harmonics"):
        design_excitation(harmonics=0)
    with pytest.raises(ValueError, match="omega_f"):
        design_excitation(omega_f=-1.0)
    with pytest.raises(ValueError, match="initial"):
        design_excitation(initial=(np.zeros((2, 3)), np.zeros((2, 3))), harmonics=5, **FAST)
    with pytest.raises(ValueError, match="q_min"):
        ExcitationLimits(q_min=(1.0, 0.0), q_max=(0.0, 1.0))
    with pytest.raises(ValueError, match="current_fraction"):
        ExcitationLimits(current_fraction=1.5)
    with pytest.raises(ValueError, match="qd_max"):
        ExcitationLimits(qd_max=(0.0, 1.0))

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
    default_omega_f,
    design_excitation,
    excitation_period,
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


# ---------------------------------------------------------------------------------------------------------
# the whole horizon: periodic by default, otherwise checked over the run
# ---------------------------------------------------------------------------------------------------------
def test_excitation_period() -> None:
    assert excitation_period("circle+fourier", 4.0 / 3.0, 4.0) == pytest.approx(1.5 * math.pi)
    assert excitation_period("circle+fourier", default_omega_f(4.0), 4.0) == pytest.approx(1.5 * math.pi)
    assert excitation_period("circle+fourier", 0.8, 4.0) == pytest.approx(2 * math.pi / 0.8)  # ratio 5
    assert excitation_period("circle+fourier", 1.5, 4.0) == pytest.approx(3 * 2 * math.pi / 1.5)  # ratio 8/3
    assert excitation_period("circle+fourier", 2 * math.pi * 0.2, 4.0) is None  # ratio 10/pi: never repeats
    assert excitation_period("fourier", 2 * math.pi * 0.2, 4.0) == pytest.approx(5.0)
    assert excitation_period("circle", 1.0, -4.0) == pytest.approx(math.pi / 2)
    with pytest.raises(ValueError, match="kind"):
        excitation_period("square", 1.0)


def _run_current_use(d, duration: float, dt: float = 1e-3) -> np.ndarray:
    """max |feed-forward current| / (current_fraction i_max) per joint on the samples of a run, recomputed."""
    t = np.arange(int(round(duration / dt)) + 1) * dt
    model = ArmModel(d.nominal)
    q, qd, qdd = evaluate_trajectory(d.trajectory, t)
    cur = np.abs(model.inverse_dynamics(q, qd, qdd)) / model.params.torque_per_amp
    return cur.max(axis=0) / (d.limits.current_fraction * model.params.i_max)


def test_default_design_is_periodic_and_holds_its_limits_for_any_run_length() -> None:
    d = design_excitation(**FAST)
    assert d.period == pytest.approx(1.5 * math.pi) and d.checked_s == pytest.approx(d.period)
    assert d.covers(12.0) and d.covers(1000.0)
    assert d.within_limits()
    # the trajectory really repeats, so one period stands for every run length
    t = np.linspace(0.0, d.period, 400)
    for x, y in zip(evaluate_trajectory(d.trajectory, t), evaluate_trajectory(d.trajectory, t + 7 * d.period)):
        np.testing.assert_allclose(x, y, atol=1e-9)
    for duration in (12.0, 60.0):
        use = _run_current_use(d, duration)
        assert np.all(use <= 1.0 + 1e-3), use
        assert d.usage_over(duration)["current"] == pytest.approx(use.tolist())
        assert max(max(v) for v in d.usage_over(duration).values()) <= 1.0 + 1e-3


def test_non_commensurate_omega_f_is_checked_over_the_whole_run() -> None:
    omega_f = 2 * math.pi * 0.2  # the old default: the circle + Fourier sum never repeats
    with pytest.raises(ValueError, match="not commensurate"):
        design_excitation(omega_f=omega_f, **FAST)
    d = design_excitation(omega_f=omega_f, duration=12.0, **FAST)
    assert d.period is None and d.checked_s == pytest.approx(12.0) and d.horizon == pytest.approx(12.0)
    assert d.covers(12.0) and not d.covers(13.0)
    assert np.all(_run_current_use(d, 12.0) <= 1.0 + 1e-3)
    # the old behaviour, a 5 s design window: the limits do not hold over the 12 s run (the bug this guards)
    short = design_excitation(omega_f=omega_f, horizon=5.0, **FAST)
    assert short.within_limits() and not short.covers(12.0)
    assert max(max(v) for v in short.usage_over(12.0).values()) > 1.0


def test_analytic_gradients_match_finite_differences() -> None:
    from eval.identification import excitation as ex
    from rfac_gym.lumped import LumpedModel
    from rfac_gym.trajectories import CircleTrajectory

    model = ArmModel(ArmParams(coulomb1=0.01, coulomb2=0.02))
    t = np.linspace(0.0, 1.5 * math.pi, 200, endpoint=False)
    base = evaluate_trajectory(CircleTrajectory(model), t)
    x = np.random.default_rng(1).normal(size=20) * 0.05
    for criterion in CRITERIA:
        scale = ex._scale_vector(criterion, "nominal", model)
        problem = ex._Problem(t, base, 5, 4.0 / 3.0, criterion, scale, ExcitationLimits(), model)
        q, qd, qdd = problem.signals(x)
        F, _ = ex._packed_and_derivatives(q, qd, qdd)
        Y = LumpedModel.regressor(q, qd, qdd)
        np.testing.assert_allclose(F[:, :7], Y[:, 0, :7], atol=1e-13)
        np.testing.assert_allclose(F[:, 7:], Y[:, 1, 7:], atol=1e-13)
        lc, gc, use, gu = problem.evaluate(x)
        assert 10 ** np.max(lc) == pytest.approx(ex._condition_from_regressor(Y, criterion, scale), rel=1e-10)
        exact = limit_usage(lambda tt: (q, qd, qdd), t, ExcitationLimits(), model)
        smooth_vs_exact = use - np.array(exact["q"] + exact["qd"] + exact["current"])
        assert np.all(smooth_vs_exact >= -1e-12) and np.all(smooth_vs_exact < 0.02)  # conservative, close
        h = 1e-6
        num_c, num_u = np.zeros_like(gc), np.zeros_like(gu)
        for j in range(x.size):
            e = np.zeros(x.size)
            e[j] = h
            lp, _, up, _ = problem.evaluate(x + e)
            lm, _, um, _ = problem.evaluate(x - e)
            num_c[:, j], num_u[:, j] = (lp - lm) / (2 * h), (up - um) / (2 * h)
        np.testing.assert_allclose(gc, num_c, atol=1e-6 * np.max(np.abs(gc)))
        np.testing.assert_allclose(gu, num_u, atol=1e-6 * np.max(np.abs(gu)))


def test_optimiser_converges_and_is_insensitive_to_rounding_of_its_start() -> None:
    rng = np.random.default_rng(7)
    f = FourierTrajectory.random(rng, harmonics=5, omega_f=default_omega_f(), amplitude=0.5)
    kw = dict(n_starts=1, n_grid=150, initial=(f.a, f.b))
    d = design_excitation(**kw)
    assert d.success and d.starts[0]["iterations"] < 1000, d.starts
    assert d.condition_number < 0.2 * d.initial_condition_number
    # a start perturbed by 1e-12 (relative): the optimum found moves by far less than the old finite-difference
    # SLSQP moved (1874 -> 1832, 2 %, for a change of the regressor's rounding alone)
    pert = np.random.default_rng(8)
    a = f.a * (1 + 1e-12 * pert.standard_normal(f.a.shape))
    b = f.b * (1 + 1e-12 * pert.standard_normal(f.b.shape))
    d2 = design_excitation(**{**kw, "initial": (a, b)})
    assert d2.condition_number == pytest.approx(d.condition_number, rel=5e-3)


def test_ties_between_starts_go_to_the_earlier_start() -> None:
    d = design_excitation(n_starts=3, n_grid=150, maxiter=60)
    finals = [r["final"] for r in d.starts]
    best = min(finals)
    first_within = next(v for v in finals if v <= best * (1 + 1e-2))
    assert d.condition_number == first_within
    assert [r["start"] for r in d.starts] == [0, 1, 2]
    assert json.loads(json.dumps(d.to_dict()))["period_s"] == pytest.approx(1.5 * math.pi)

"""Reference trajectories (rfac_gym.trajectories): analytic derivatives, reachability, user callables."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rfac_gym import ArmModel, ArmParams, CircleTrajectory, FourierTrajectory, SumTrajectory
from rfac_gym.trajectories import (
    DEFAULT_FOURIER,
    check_pair,
    check_real,
    evaluate_trajectory,
    make_trajectory,
    shortest_period,
)


def numeric_derivative(f, t, eps=1e-6):
    return (f(t + eps) - f(t - eps)) / (2 * eps)


@pytest.mark.parametrize(
    "traj",
    [
        CircleTrajectory(),
        CircleTrajectory(ArmParams(l1=0.3, l2=0.25), omega=-6.0, phase=1.0, elbow=-1),
        FourierTrajectory(**DEFAULT_FOURIER),
        make_trajectory("circle+fourier"),
    ],
)
def test_derivatives_are_consistent(traj):
    t = np.linspace(0.0, 3.0, 37)
    q, qd, qdd = traj(t)
    assert q.shape == qd.shape == qdd.shape == (37, 2)
    assert np.allclose(numeric_derivative(lambda s: traj(s)[0], t), qd, atol=1e-6)
    assert np.allclose(numeric_derivative(lambda s: traj(s)[1], t), qdd, atol=1e-5)


def test_circle_is_the_papers_circle_in_cartesian_space():
    traj = CircleTrajectory()
    assert traj.period == pytest.approx(2 * np.pi / 4.0)
    t = np.linspace(0, traj.period, 50)
    x = ArmModel().forward_kinematics(traj(t)[0])
    assert np.allclose(np.hypot(x[:, 0] - 0.24, x[:, 1] - 0.24), 0.15)
    assert np.allclose(x, traj.cartesian(t)[0])
    # the end-effector velocity has the circle's speed r * omega
    v = np.einsum("tij,tj->ti", ArmModel().jacobian(traj(t)[0]), traj(t)[1])
    assert np.allclose(np.linalg.norm(v, axis=1), 0.15 * 4.0)


def test_unreachable_circle_is_rejected_with_the_workspace():
    with pytest.raises(ValueError, match="workspace"):
        CircleTrajectory(center=(0.4, 0.0), radius=0.15)
    with pytest.raises(ValueError, match="radius"):
        CircleTrajectory(radius=-0.1)
    with pytest.raises(ValueError, match="omega"):
        CircleTrajectory(omega=0.0)


def test_fourier_is_periodic_and_validates():
    f = FourierTrajectory(**DEFAULT_FOURIER)
    for a, b in zip(f(0.3), f(0.3 + f.period)):
        assert np.allclose(a, b)
    assert np.allclose(f(0.0)[0], np.array(DEFAULT_FOURIER["q0"]) + np.sum(DEFAULT_FOURIER["b"], axis=1))
    with pytest.raises(ValueError, match="shape"):
        FourierTrajectory(np.zeros((2, 3)), np.zeros((2, 4)), 1.0)
    with pytest.raises(ValueError, match="omega_f"):
        FourierTrajectory(np.zeros((2, 3)), np.zeros((2, 3)), -1.0)
    rnd = FourierTrajectory.random(np.random.default_rng(0), amplitude=0.4)
    q = rnd(np.linspace(0, rnd.period, 500))[0]
    assert np.all(np.abs(q - rnd.q0) <= 0.4 + 1e-12)
    again = FourierTrajectory.random(np.random.default_rng(0), amplitude=0.4)
    assert np.array_equal(rnd.a, again.a)


def test_user_callables_scalar_only_and_bad_outputs():
    def scalar_only(t):
        t = float(t)
        return np.array([np.sin(t), 0.0]), np.array([np.cos(t), 0.0]), np.array([-np.sin(t), 0.0])

    q, qd, qdd = evaluate_trajectory(scalar_only, np.linspace(0, 1, 5))
    assert q.shape == (5, 2) and np.allclose(qd[:, 0], np.cos(np.linspace(0, 1, 5)))
    with pytest.raises(ValueError, match="shape"):
        evaluate_trajectory(lambda t: (np.zeros(3), np.zeros(3), np.zeros(3)), np.linspace(0, 1, 3))
    with pytest.raises(ValueError, match="non-finite"):
        evaluate_trajectory(lambda t: (np.full(2, np.nan),) * 3, np.linspace(0, 1, 3))
    assert make_trajectory(scalar_only) is scalar_only


def test_sum_and_make_trajectory_specs():
    c = CircleTrajectory()
    f = FourierTrajectory(**DEFAULT_FOURIER)
    s = SumTrajectory(c, f)
    t = np.linspace(0, 1, 4)
    assert np.allclose(s(t)[2], c(t)[2] + f(t)[2])
    assert isinstance(make_trajectory({"type": "circle", "omega": 8.0}), CircleTrajectory)
    with pytest.raises(ValueError, match="valid"):
        make_trajectory("square")
    with pytest.raises(ValueError, match="speed.*valid"):
        make_trajectory({"type": "circle", "speed": 1.0})


# -- argument validation -------------------------------------------------------------------------------------


def test_circle_and_fourier_arguments_are_checked_by_name():
    for kw, bad in (
        ("radius", "0.1"),
        ("radius", True),
        ("omega", "4"),
        ("omega", np.nan),
        ("phase", [0.0]),
        ("margin", -0.01),
        ("margin", 0.0),
        ("center", "ab"),
        ("center", (0.24, 0.24, 0.0)),
        ("center", ("0.2", "0.2")),
        ("elbow", True),
        ("elbow", 0),
    ):
        with pytest.raises(ValueError, match=kw):
            CircleTrajectory(**{kw: bad})
    c = CircleTrajectory(center=np.array([0.24, 0.24], dtype=np.float32), radius=np.float32(0.15), omega=np.int64(4))
    assert c.omega == 4.0 and c.radius == float(np.float32(0.15))
    for kw, bad in (
        ("a", "x"),
        ("a", [[0.1], ["y"]]),
        ("q0", [0.0]),
        ("q0", "ab"),
        ("omega_f", "1"),
        ("omega_f", True),
    ):
        args = {"a": np.zeros((2, 2)), "b": np.zeros((2, 2)), "omega_f": 1.0, **{kw: bad}}
        with pytest.raises(ValueError, match=kw):
            FourierTrajectory(**args)


def test_make_trajectory_never_ignores_circle_options():
    with pytest.raises(ValueError, match=r"\['omega'\] only apply to circle"):
        make_trajectory("fourier", omega=5.0)
    with pytest.raises(ValueError, match="only apply to circle"):
        make_trajectory(lambda t: (np.zeros(2),) * 3, radius=0.1)
    with pytest.raises(ValueError, match=r"\['omega'\] are given both"):
        make_trajectory({"type": "circle", "omega": 8.0}, omega=6.0)
    with pytest.raises(ValueError, match=r"\['radius'\] are given both"):
        make_trajectory({"type": "circle+fourier", "circle": {"radius": 0.1}}, radius=0.12)
    assert make_trajectory("circle+fourier", omega=5.0).parts[0].omega == 5.0
    with pytest.raises(ValueError, match=r"speed.*valid"):
        make_trajectory({"type": "circle+fourier", "circle": {"speed": 1.0}})
    with pytest.raises(ValueError, match="'fourier' must be a dict"):
        make_trajectory({"type": "circle+fourier", "fourier": 5})
    with pytest.raises(ValueError, match="trajectory must be"):
        make_trajectory(3.0)


def test_shortest_period_is_what_the_env_must_sample():
    assert shortest_period(CircleTrajectory(omega=-8.0)) == pytest.approx(2 * np.pi / 8)
    f = FourierTrajectory(**DEFAULT_FOURIER)
    assert shortest_period(f) == pytest.approx(f.period / 5)
    assert shortest_period(make_trajectory("circle+fourier")) == pytest.approx(1.0)
    assert shortest_period(lambda t: t) is None


def test_scalar_checks():
    assert check_real("x", np.float32(0.5)) == 0.5 and check_real("x", np.int64(3), low=3) == 3.0
    for bad in (True, np.bool_(False), "1", None, [1.0], complex(1, 0), 10**400, np.nan):
        with pytest.raises(ValueError, match="x must be a finite"):
            check_real("x", bad)
    with pytest.raises(ValueError, match=r"x must be a finite real number in \(0, 1\]"):
        check_real("x", 0.0, low=0.0, high=1.0, low_open=True)
    assert check_pair("p", np.array([1, 2])) == (1.0, 2.0)
    for bad in ("ab", b"ab", {"a": 1, "b": 2}, [1.0], [1.0, None], np.zeros((2, 1)), [True, 1.0], 5):
        with pytest.raises(ValueError, match="p must be two finite"):
            check_pair("p", bad)


_value = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(-5, 5),
    st.booleans(),
    st.text(max_size=3),
    st.none(),
    st.lists(st.floats(-1, 1), max_size=3),
    st.floats(-0.5, 0.5),
)


@settings(max_examples=100, deadline=None)
@given(st.dictionaries(st.sampled_from(["center", "radius", "omega", "phase", "elbow", "margin"]), _value, min_size=1))
def test_circle_arguments_work_or_raise_naming_one(kwargs):
    try:
        traj = CircleTrajectory(**kwargs)
    except ValueError as exc:
        assert any(k in str(exc) for k in kwargs), (kwargs, str(exc))
        return
    q, qd, qdd = traj(np.linspace(0.0, 1.0, 5))
    assert np.all(np.isfinite(q)) and np.all(np.isfinite(qd)) and np.all(np.isfinite(qdd))


def test_time_scaled_plays_the_same_path_slower():
    from rfac_gym.trajectories import CircleTrajectory, TimeScaled, evaluate_trajectory, shortest_period

    base = CircleTrajectory(ArmModel(), omega=4.0)
    slow = TimeScaled(base, 0.25)
    t = np.linspace(0.0, 2.0, 41)
    q, qd, qdd = evaluate_trajectory(slow, 4.0 * t)
    q0, qd0, qdd0 = evaluate_trajectory(base, t)
    np.testing.assert_allclose(q, q0, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(qd, 0.25 * qd0, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(qdd, 0.0625 * qdd0, rtol=1e-12, atol=1e-12)
    assert slow.period == pytest.approx(4.0 * base.period)
    assert shortest_period(slow) == pytest.approx(4.0 * base.period)
    assert np.shape(slow(0.5)[0]) == (2,)
    for bad in (0.0, -1.0, float("nan"), True, "2"):
        with pytest.raises(ValueError, match="speed"):
            TimeScaled(base, bad)  # type: ignore[arg-type]


def test_table_key_keys_exactly_what_determines_the_values():
    from rfac_gym.trajectories import TimeScaled, table_key

    model = ArmModel()
    key = table_key(CircleTrajectory(model, omega=4.0))
    assert key is not None and key == table_key(CircleTrajectory(ArmModel(), omega=4.0, margin=0.01))
    assert hash(key) == hash(table_key(CircleTrajectory(model, omega=4.0)))
    others = [
        CircleTrajectory(model, omega=4.5),
        CircleTrajectory(model, omega=-4.0),
        CircleTrajectory(model, radius=0.14),
        CircleTrajectory(model, center=(0.23, 0.24)),
        CircleTrajectory(model, phase=0.1),
        CircleTrajectory(model, phase=-0.0),  # the bits: -0.0 may round differently from 0.0
        CircleTrajectory(model, elbow=-1),
        CircleTrajectory(ArmModel(ArmParams(l1=0.26)), omega=4.0),
        CircleTrajectory(ArmModel(ArmParams(l2=0.26)), omega=4.0),
        TimeScaled(CircleTrajectory(model, omega=4.0), 0.5),
        SumTrajectory(CircleTrajectory(model, omega=4.0)),
    ]
    keys = [table_key(t) for t in others]
    assert all(k is not None and k != key for k in keys) and len(set(keys)) == len(keys)
    # the same values for equal keys
    t = np.linspace(0.0, 3.0, 301)
    for a, b in [
        (CircleTrajectory(model, omega=4.0), CircleTrajectory(ArmModel(), omega=4.0, margin=0.01)),
        (make_trajectory("circle+fourier", model), make_trajectory("circle+fourier", ArmModel())),
    ]:
        assert table_key(a) == table_key(b)
        for x, y in zip(evaluate_trajectory(a, t), evaluate_trajectory(b, t)):
            assert x.tobytes() == y.tobytes()
    f = FourierTrajectory(**DEFAULT_FOURIER)
    assert table_key(f) == table_key(make_trajectory("fourier"))
    assert table_key(f) != table_key(FourierTrajectory(**{**DEFAULT_FOURIER, "omega_f": 1.0}))
    assert table_key(f) != table_key(FourierTrajectory(**{**DEFAULT_FOURIER, "q0": [0.0, 1.1]}))

    # anything else cannot be keyed: callables, subclasses, trajectories of a model subclass, sums holding one
    class Circle(CircleTrajectory):
        pass

    class Model(ArmModel):
        pass

    for t in (
        lambda t: (t, t, t),
        Circle(model),
        CircleTrajectory(Model()),
        SumTrajectory(CircleTrajectory(model), lambda t: (t, t, t)),
        TimeScaled(lambda t: (t, t, t), 2.0),
    ):
        assert table_key(t) is None

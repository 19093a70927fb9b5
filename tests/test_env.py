"""The RFAC-Arm2-v0 environment (rfac_gym.env)."""

import math
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import rfac_gym
from rfac_gym import ArmParams, RFACArm2Env
from rfac_gym.env import OBSERVATION_BOUNDS, ResetNeededError

PERTURBED = dict(
    arm={"payload": 0.1, "coulomb1": 0.05, "m2": 0.5},
    q_noise_std=1e-4,
    qd_noise_std=1e-3,
    encoder_resolution=1e-4,
    disturbance={"constant": [0.1, -0.1], "amplitude": [0.2, 0.1], "frequency": 1.0},
    omega=6.0,
    duration=0.5,
)


def test_make_after_import_and_with_module_prefix_in_a_fresh_interpreter():
    env = gym.make("RFAC-Arm2-v0")
    assert isinstance(env.unwrapped, RFACArm2Env)
    code = (
        "import gymnasium as gym; e = gym.make('rfac_gym:RFAC-Arm2-v0', duration=0.1); "
        "o, _ = e.reset(seed=0); print(o.shape)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "(13,)"


@pytest.mark.parametrize("kwargs", [dict(duration=0.5), PERTURBED])
def test_gymnasium_and_sb3_env_checkers_pass_without_warnings(kwargs):
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    for mode in (None, "rgb_array"):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            check_env(gym.make("RFAC-Arm2-v0", render_mode=mode, **kwargs).unwrapped, skip_render_check=False)
            sb3_check_env(RFACArm2Env(**kwargs), warn=True)


def rollout(env, seed, steps=300):
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(123)
    out = [obs]
    infos = []
    for _ in range(steps):
        obs, r, term, trunc, info = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
        out.append(obs)
        infos.append(info)
        if trunc:
            break
    return np.array(out), infos


def test_same_seed_same_run_bitwise_with_noise():
    env = gym.make("RFAC-Arm2-v0", **PERTURBED)
    a, _ = rollout(env, 7)
    b, _ = rollout(env, 7)
    c, _ = rollout(env, 8)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_observation_layout_and_info_contents():
    env = gym.make("RFAC-Arm2-v0", duration=0.2)
    u = env.unwrapped
    lay = u.observation_layout
    for key in ("q", "qd", "q_d", "qd_d", "qdd_d", "t"):
        assert key in lay
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs.shape == env.observation_space.shape
    assert np.allclose(obs[lay["q"]], [0.0, 0.0])  # starts at rest at (0.5, 0) m
    assert np.allclose(info["ee"], [0.5, 0.0])
    q_d, qd_d, qdd_d = u.trajectory(0.0)
    assert np.allclose(obs[lay["q_d"]], q_d, atol=1e-6) and np.allclose(obs[lay["qdd_d"]], qdd_d, atol=1e-4)
    obs2, r, term, trunc, info = env.step(np.array([0.5, -0.25], dtype=np.float32))
    for key in ("tau", "current", "saturated", "ee_error", "q_error", "phi"):
        assert key in info
    assert np.allclose(info["tau"], [0.5 * u.tau_max[0], -0.25 * u.tau_max[1]])
    assert np.allclose(info["current"], [0.5 * u.arm.i_max1, -0.25 * u.arm.i_max2])
    assert np.allclose(info["tau"], info["current"] * u.torque_per_amp)
    assert not info["saturated"].any()
    assert r == pytest.approx(info["reward_ee"] + info["reward_q"] + info["reward_current"])
    assert obs2[lay["t"]][0] == pytest.approx(u.dt)
    # fresh arrays every call
    _, _, _, _, info2 = env.step(np.zeros(2, dtype=np.float32))
    assert info2["tau"] is not info["tau"] and not np.shares_memory(info2["phi"], info["phi"])


def test_phi_is_tau_minus_true_acceleration():
    env = RFACArm2Env(duration=0.2, disturbance=[0.3, -0.2], arm={"coulomb1": 0.1})
    env.reset(seed=0)
    for _ in range(20):
        env.step(np.array([0.3, 0.2], dtype=np.float32))
    q, qd = env.sim.q, env.sim.qd
    _, _, _, _, info = env.step(np.array([0.3, 0.2], dtype=np.float32))
    qdd = env.model.forward_dynamics(q, qd, info["tau"], disturbance=info["tau_disturbance"])
    # phi = tau - qdd (eq. 19 with the plant M qdd + N + F qd + tau_a = tau); qdd is the step mean
    assert np.allclose(info["phi"], info["tau"] - qdd, atol=0.05)


def test_bad_actions():
    env = gym.make("RFAC-Arm2-v0", duration=0.1)
    env.reset(seed=0)
    for bad in ([np.nan, 0.0], [0.0, np.inf]):
        with pytest.raises(ValueError, match="finite"):
            env.step(np.array(bad, dtype=np.float32))
    with pytest.raises(ValueError, match="2"):
        env.unwrapped.step(np.zeros(3))
    _, _, _, _, info = env.unwrapped.step(np.array([3.0, -0.5]))
    assert info["saturated"].tolist() == [True, False]
    assert info["current"][0] == pytest.approx(env.unwrapped.arm.i_max1)


def test_bad_construction_arguments_raise_with_names():
    with pytest.raises(ValueError, match="workspace"):
        RFACArm2Env(circle_center=(0.45, 0.0))
    with pytest.raises(ValueError, match="dt"):
        RFACArm2Env(dt=0.0)
    with pytest.raises(ValueError, match="q_noise_std"):
        RFACArm2Env(q_noise_std=-1.0)
    with pytest.raises(ValueError, match="valid fields"):
        RFACArm2Env(arm={"mass": 1.0})
    with pytest.raises(ValueError, match="disturbance"):
        RFACArm2Env(disturbance={"offset": 1.0})
    with pytest.raises(ValueError, match="render_mode"):
        RFACArm2Env(render_mode="ascii")
    with pytest.raises(ValueError, match="initial_q"):
        RFACArm2Env(initial_q="home")


def test_divergence_truncates_with_flag_and_finite_observation():
    env = RFACArm2Env(max_speed=1.0, duration=1.0)
    env.reset(seed=0)
    for k in range(1000):
        obs, _, term, trunc, info = env.step(np.array([1.0, 1.0], dtype=np.float32))
        if trunc:
            break
    assert trunc and info["diverged"] and k < 999
    assert np.all(np.isfinite(obs))


def test_episode_length_and_initial_state_options():
    env = RFACArm2Env(duration=0.05, dt=0.002, initial_q="reference")
    obs, _ = env.reset(seed=0)
    lay = env.observation_layout
    assert np.allclose(obs[lay["q"]], obs[lay["q_d"]], atol=1e-6)
    assert np.allclose(obs[lay["qd"]], obs[lay["qd_d"]], atol=1e-5)
    n = 0
    while True:
        n += 1
        if env.step(np.zeros(2, dtype=np.float32))[3]:
            break
    assert n == 25
    noisy = RFACArm2Env(initial_noise=0.1)
    a = noisy.reset(seed=1)[0]
    b = noisy.reset(seed=1)[0]
    c = noisy.reset(seed=2)[0]
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_fourier_and_callable_trajectories():
    env = RFACArm2Env(trajectory="fourier", duration=0.1, initial_q="reference")
    obs, _ = env.reset(seed=0)
    assert env.period == pytest.approx(5.0)

    def traj(t):
        return np.array([0.1 * t, 1.0]), np.array([0.1, 0.0]), np.zeros(2)

    env = RFACArm2Env(trajectory=traj, duration=0.1)
    obs, _ = env.reset(seed=0)
    assert np.allclose(obs[env.observation_layout["qd_d"]], [0.1, 0.0])


def test_rgb_array_render_and_record_video(tmp_path):
    env = gym.make("RFAC-Arm2-v0", render_mode="rgb_array", duration=0.02)
    env.reset(seed=0)
    img = env.render()
    assert img.shape == (400, 400, 3) and img.dtype == np.uint8
    assert (img[..., 0] > 200).any() and (img.std() > 1)  # something is drawn (red target, links)
    pytest.importorskip("moviepy")
    from gymnasium.wrappers import RecordVideo

    rec = RecordVideo(env, str(tmp_path / "videos"), episode_trigger=lambda e: True, disable_logger=True)
    rec.reset(seed=0)
    done = False
    while not done:
        done = rec.step(np.zeros(2, dtype=np.float32))[3]
    rec.close()
    assert list((tmp_path / "videos").glob("*.mp4"))


def test_true_model_and_motor_constants_are_exposed():
    env = RFACArm2Env(arm=ArmParams(payload=0.2))
    assert env.model.params.payload == 0.2
    assert np.allclose(env.tau_max, env.arm.torque_per_amp * env.arm.i_max)
    assert rfac_gym.ENV_ID == "RFAC-Arm2-v0"


def test_every_keyword_is_documented_and_unknown_keywords_raise():
    import inspect

    doc = RFACArm2Env.__doc__
    for name in inspect.signature(RFACArm2Env.__init__).parameters:
        if name != "self":
            assert f"``{name}``" in doc, f"keyword {name!r} is not documented in RFACArm2Env's docstring"
    with pytest.raises(TypeError, match="omgea"):
        gym.make("RFAC-Arm2-v0", omgea=4.0)


# -- input validation (every bad input fails at construction, naming the keyword) -------------------------
SHORT = dict(duration=0.02)


def assert_valid_step(env, obs, reward=0.0, info=None):
    assert env.observation_space.contains(obs), (obs, env.observation_space)
    assert math.isfinite(reward)
    for key, value in (info or {}).items():
        assert np.all(np.isfinite(np.asarray(value, dtype=np.float64))), (key, value)


def test_duration_shorter_than_dt_is_rejected_at_construction():
    with pytest.raises(ValueError, match=r"duration.*dt"):
        RFACArm2Env(duration=0.0004)
    with pytest.raises(ValueError, match=r"duration.*dt"):
        RFACArm2Env(duration=0.01, dt=0.02)
    env = RFACArm2Env(duration=0.001)  # exactly one step is fine
    env.reset(seed=0)
    assert env.n_steps == 1 and env.step(np.zeros(2, dtype=np.float32))[3]
    with pytest.raises(ValueError, match="steps per episode"):  # caught before allocating the reference
        RFACArm2Env(duration=1e9)


def test_step_after_the_end_or_before_reset_raises_reset_needed():
    env = RFACArm2Env(duration=0.002)
    with pytest.raises(ResetNeededError, match=r"reset\(\)"):
        env.step(np.zeros(2, dtype=np.float32))
    env.reset(seed=0)
    assert not env.step(np.zeros(2, dtype=np.float32))[3]
    assert env.step(np.zeros(2, dtype=np.float32))[3]
    with pytest.raises(ResetNeededError, match=r"ended.*reset\(\)") as exc:
        env.step(np.zeros(2, dtype=np.float32))
    assert isinstance(exc.value, gym.error.ResetNeeded) and isinstance(exc.value, RuntimeError)
    env.reset(seed=0)  # reset makes it usable again
    env.step(np.zeros(2, dtype=np.float32))
    # an episode truncated by divergence has ended too
    fast = RFACArm2Env(max_speed=1.0, duration=1.0)
    fast.reset(seed=0)
    while not fast.step(np.ones(2, dtype=np.float32))[3]:
        pass
    with pytest.raises(ResetNeededError):
        fast.step(np.ones(2, dtype=np.float32))
    wrapped = gym.make("RFAC-Arm2-v0", duration=0.001)
    wrapped.reset(seed=0)
    wrapped.step(np.zeros(2, dtype=np.float32))
    with pytest.raises(gym.error.ResetNeeded):
        wrapped.step(np.zeros(2, dtype=np.float32))


def test_reset_options_are_not_silently_ignored():
    env = RFACArm2Env(**SHORT)
    env.reset(seed=0, options={})  # Gymnasium's checker passes an empty dict
    env.reset(seed=0, options=None)
    with pytest.raises(ValueError, match="options"):
        env.reset(seed=0, options={"initial_q": [0.0, 1.0]})


REAL_KEYWORDS = {  # keyword -> a valid non-default value
    "omega": 5.0,
    "circle_radius": 0.1,
    "dt": 0.002,
    "duration": 0.05,
    "initial_noise": 0.01,
    "q_noise_std": 1e-4,
    "qd_noise_std": 1e-3,
    "encoder_resolution": 1e-4,
    "w_ee": 2.0,
    "w_q": 0.5,
    "w_current": 0.01,
    "max_speed": 150.0,
    "max_joint_separation": 2e-3,
    "trajectory_speed": 0.5,
}


@pytest.mark.parametrize("name", sorted(REAL_KEYWORDS))
def test_numeric_keywords_accept_numpy_scalars_and_reject_bool_and_strings(name):
    value = REAL_KEYWORDS[name]
    kwargs = {**SHORT, name: value}
    plain = RFACArm2Env(**kwargs)
    as_f32 = RFACArm2Env(**{**kwargs, name: np.float32(value)})
    assert getattr(as_f32, name if name not in ("omega", "circle_radius") else "dt") is not None
    if name in ("omega", "circle_radius"):
        attr = "omega" if name == "omega" else "radius"
        assert getattr(as_f32.trajectory, attr) == float(np.float32(value))
        assert getattr(plain.trajectory, attr) == value
    else:
        assert getattr(as_f32, name) == float(np.float32(value)) and getattr(plain, name) == value
    for bad in (True, False, np.bool_(True), str(value), None, [value], np.array([value, value]), complex(value)):
        with pytest.raises(ValueError, match=name) as exc:
            RFACArm2Env(**{**kwargs, name: bad})
        assert "real number" in str(exc.value)
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(ValueError, match=name):
            RFACArm2Env(**{**kwargs, name: bad})


def test_integer_keywords_take_numpy_integers():
    env = RFACArm2Env(substeps=np.int64(3), elbow=np.int32(-1), start_xy=(0.3, 0.2), **SHORT)
    assert env.substeps == 3 and env.trajectory.elbow == -1
    env = RFACArm2Env(dt=np.float32(0.001), omega=np.int64(6), **SHORT)
    assert env.dt == float(np.float32(0.001)) and env.trajectory.omega == 6.0
    for kw, bad in (("substeps", True), ("substeps", 2.0), ("substeps", 0), ("substeps", 10**6), ("elbow", True)):
        with pytest.raises(ValueError, match=kw):
            RFACArm2Env(**{kw: bad}, **SHORT)
    for bad in (0, 2, True, "1", 0.5):
        with pytest.raises(ValueError, match="elbow"):
            RFACArm2Env(elbow=bad, **SHORT)


def test_circle_keywords_with_a_trajectory_that_ignores_them_raise():
    def traj(t):
        return np.array([0.1, 1.0]), np.zeros(2), np.zeros(2)

    for trajectory in ("fourier", {"type": "fourier", "omega_f": 1.0}, traj):
        for kw, value in (("omega", 7.0), ("circle_center", (0.2, 0.2)), ("circle_radius", 0.1)):
            with pytest.raises(ValueError, match=rf"{kw}.*only applies to circle"):
                RFACArm2Env(trajectory=trajectory, **{kw: value}, **SHORT)
        # the default values (e.g. from a resolved scenario listing every keyword) are fine
        RFACArm2Env(trajectory=trajectory, omega=4.0, circle_center=[0.24, 0.24], circle_radius=0.15, **SHORT)
    # elbow also picks the inverse-kinematics branch of start_xy, so it is ignored only with initial_q set
    env = RFACArm2Env(trajectory="fourier", elbow=-1, start_xy=(0.3, 0.2), **SHORT)
    assert env._q0[1] < 0
    with pytest.raises(ValueError, match="elbow.*initial_q"):
        RFACArm2Env(trajectory="fourier", elbow=-1, initial_q=[0.0, 1.0], **SHORT)
    # the circle options apply to the circle of circle+fourier
    assert RFACArm2Env(trajectory="circle+fourier", omega=5.0, **SHORT).trajectory.parts[0].omega == 5.0
    # given twice: the trajectory spec would silently win
    with pytest.raises(ValueError, match="omega.*sets 'omega' itself"):
        RFACArm2Env(trajectory={"type": "circle", "omega": 8.0}, omega=6.0, **SHORT)
    with pytest.raises(ValueError, match="circle_radius.*sets 'radius'"):
        RFACArm2Env(trajectory={"type": "circle+fourier", "circle": {"radius": 0.1}}, circle_radius=0.12, **SHORT)
    assert RFACArm2Env(trajectory={"type": "circle", "omega": 8.0}, **SHORT).trajectory.omega == 8.0


def test_start_keywords_that_would_be_ignored_raise():
    with pytest.raises(ValueError, match="start_xy.*initial_q"):
        RFACArm2Env(start_xy=(0.3, 0.2), initial_q=[0.0, 1.0], **SHORT)
    with pytest.raises(ValueError, match="initial_qd.*reference"):
        RFACArm2Env(initial_q="reference", initial_qd=[1.0, 0.0], **SHORT)
    with pytest.raises(ValueError, match="start_xy.*reachable"):
        RFACArm2Env(start_xy=(0.9, 0.0), **SHORT)
    with pytest.raises(ValueError, match="initial_qd.*max_speed"):
        RFACArm2Env(initial_qd=[0.0, 50.0], max_speed=10.0, **SHORT)
    with pytest.raises(ValueError, match="initial_noise"):
        RFACArm2Env(initial_noise=2e3, **SHORT)
    for kw in ("start_xy", "initial_q", "initial_qd", "circle_center"):
        for bad in ("ab", [1.0], [1.0, 2.0, 3.0], [[1.0, 2.0]], ["0.1", "0.2"], [True, False], [np.nan, 0.0], 3.0):
            with pytest.raises(ValueError, match=kw):
                RFACArm2Env(**{kw: bad}, **SHORT)
    # numpy pairs work
    env = RFACArm2Env(initial_q=np.array([0.1, 1.0], dtype=np.float32), initial_qd=(np.float64(0.5), 0), **SHORT)
    assert np.allclose(env.reset(seed=0)[0][:4], [0.1, 1.0, 0.5, 0.0], atol=1e-6)


def test_references_the_env_cannot_sample_or_observe_are_rejected_with_the_bound():
    with pytest.raises(ValueError, match=r"omega.*2 dt") as exc:
        RFACArm2Env(omega=1e6, **SHORT)
    assert "pi / dt" in str(exc.value)
    with pytest.raises(ValueError, match=r"omega=1000.*qdd_d.*observation bound.*below about 22\d"):
        RFACArm2Env(omega=1000.0, **SHORT)
    with pytest.raises(ValueError, match=r"trajectory.*2 dt"):
        RFACArm2Env(trajectory={"type": "fourier", "omega_f": 1e4}, **SHORT)
    with pytest.raises(ValueError, match=r"trajectory.*q_d"):
        RFACArm2Env(trajectory=lambda t: (np.full(2, 2e3), np.zeros(2), np.zeros(2)), **SHORT)

    class BadPeriod:
        period = -1.0

        def __call__(self, t):
            return np.zeros(2), np.zeros(2), np.zeros(2)

    with pytest.raises(ValueError, match="trajectory.period"):
        RFACArm2Env(trajectory=BadPeriod(), **SHORT)
    # just below the bound: accepted, and every observation stays in the space
    env = RFACArm2Env(omega=-220.0, duration=0.05)
    obs, _ = env.reset(seed=0)
    assert_valid_step(env, obs)
    done = False
    while not done:
        obs, r, _, done, info = env.step(np.ones(2, dtype=np.float32))
        assert_valid_step(env, obs, r, info)


def test_disturbance_of_the_wrong_form_names_disturbance_and_the_allowed_forms():
    for bad in ([1.0, 2.0, 3.0], "ab", 5.0, [[0.1, 0.2]], np.zeros((2, 2)), [0.1, "x"], [np.nan, 0.0]):
        with pytest.raises(ValueError, match=r"disturbance must be None, \[tau_a1, tau_a2\].*a callable"):
            RFACArm2Env(disturbance=bad, **SHORT)
    for bad, key in (
        ({"constant": [1.0, 2.0, 3.0]}, "constant"),
        ({"amplitude": "big"}, "amplitude"),
        ({"frequency": "1"}, "frequency"),
        ({"frequency": True}, "frequency"),
        ({"phase": [0.0, 1.0]}, "phase"),
        ({"frequency": 600.0}, "frequency.*Nyquist"),
        ({"constant": 1e308, "amplitude": 1e308}, "finite"),
    ):
        with pytest.raises(ValueError, match=rf"disturbance.*{key}"):
            RFACArm2Env(disturbance=bad, **SHORT)
    env = RFACArm2Env(disturbance={"constant": 0.2, "amplitude": np.array([0.1, 0.0]), "frequency": 2}, **SHORT)
    env.reset(seed=0)
    info = env.step(np.zeros(2, dtype=np.float32))[4]
    assert np.allclose(info["tau_disturbance"], [0.2, 0.2])
    bad_callable = RFACArm2Env(disturbance=lambda t: (0.0, 0.0, 0.0), **SHORT)
    bad_callable.reset(seed=0)
    with pytest.raises(ValueError, match="disturbance callable"):
        bad_callable.step(np.zeros(2, dtype=np.float32))


def test_human_render_mode_without_a_display_fails_at_construction(monkeypatch):
    import rfac_gym.render as render

    monkeypatch.setattr(render.sys, "platform", "linux")
    monkeypatch.delenv("MPLBACKEND", raising=False)  # other tests (the CLI) set it for their child processes
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(ValueError, match=r"render_mode='human'.*DISPLAY.*rgb_array"):
        RFACArm2Env(render_mode="human", **SHORT)
    with pytest.raises(ValueError, match="DISPLAY"):
        gym.make("RFAC-Arm2-v0", render_mode="human", **SHORT)
    # this process cannot show a window, so the env does not advertise "human" (check_env then skips it)
    env = RFACArm2Env(render_mode="rgb_array", **SHORT)
    assert env.metadata["render_modes"] == ["rgb_array"]
    assert RFACArm2Env.metadata["render_modes"] == ["human", "rgb_array"]
    env.reset(seed=0)
    assert env.render().shape == (400, 400, 3)
    # a display but a matplotlib backend that cannot open a window
    monkeypatch.setenv("DISPLAY", ":0")
    monkeypatch.setattr(render, "_matplotlib_backend", lambda: "agg")
    assert RFACArm2Env(**SHORT).metadata["render_modes"] == ["human", "rgb_array"]
    with pytest.raises(ValueError, match=r"backend 'agg'.*rgb_array"):
        RFACArm2Env(render_mode="human", **SHORT)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    assert RFACArm2Env(**SHORT).metadata["render_modes"] == ["rgb_array"]
    with pytest.raises(ValueError, match="MPLBACKEND"):
        RFACArm2Env(render_mode="human", **SHORT)


def test_measurements_saturate_at_the_observation_bounds():
    env = RFACArm2Env(q_noise_std=1e6, qd_noise_std=1e6, max_speed=50.0, **SHORT)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert np.abs(obs[:2]).max() == OBSERVATION_BOUNDS["q"] and np.abs(obs[2:4]).max() == 50.0
    env = RFACArm2Env(encoder_resolution=1500.0, initial_q=[999.0, 0.0], **SHORT)
    assert env.observation_space.contains(env.reset(seed=0)[0])
    with pytest.raises(ValueError, match="encoder_resolution"):
        RFACArm2Env(encoder_resolution=1e-310, **SHORT)
    # an arm that winds past the angle bound ends the episode (flagged as diverged) instead
    env = RFACArm2Env(initial_q=[999.9, 0.0], initial_qd=[50.0, 0.0], duration=0.05)
    env.reset(seed=0)
    for _ in range(50):
        obs, _, _, trunc, info = env.step(np.ones(2, dtype=np.float32))
        assert env.observation_space.contains(obs)
        if trunc:
            break
    assert trunc and info["diverged"]


def test_bad_action_types_and_shapes_name_the_action():
    env = RFACArm2Env(**SHORT)
    env.reset(seed=0)
    for bad in (
        np.zeros((2, 1)),
        np.zeros((1, 2)),
        np.array(["0.1", "0.2"]),
        np.array([True, False]),
        ["0.1", "0.2"],
        [True, False],
        "ab",
        0.5,
        None,
        {0: 0.1, 1: 0.2},
        [0.1, [0.2]],
    ):
        with pytest.raises(ValueError, match="action"):
            env.step(bad)
    _, r, _, _, info = env.step([np.float64(0.1), 0.2])  # a list of numbers is fine
    assert info["tau"][0] == pytest.approx(0.1 * env.tau_max[0])


# -- property-based: any keyword value either works (observation in the space, finite step) or raises a
# ValueError/TypeError naming the keyword; never an IndexError, a numpy message or a silently ignored value.
def _numpy_scalars(xs):
    return xs.flatmap(
        lambda x: (
            st.sampled_from([np.float32, np.float64]).map(lambda t: t(x))
            if isinstance(x, float)
            else st.sampled_from([np.int64, np.int32, int]).map(lambda t: t(x))
        )
    )


_floats = st.floats(allow_nan=True, allow_infinity=True)
_junk = st.one_of(
    st.booleans(),
    st.just(np.bool_(True)),
    st.text(max_size=4),
    st.just("4"),
    st.none(),
    st.just(complex(1, 1)),
    hnp.arrays(np.float64, hnp.array_shapes(max_dims=2, max_side=3)),
    st.lists(_floats, max_size=3),
)
_small = st.floats(-1e3, 1e3) | st.integers(-1000, 1000) | st.sampled_from([0, 0.0, -0.0, 1e-300, 1e300, -1e-9])
_real = st.one_of(_floats, _small, _numpy_scalars(st.floats(-1e6, 1e6, width=32) | st.integers(-1000, 1000)))
_pair = st.one_of(
    st.lists(st.one_of(_floats, st.floats(-1.0, 1.0), st.integers(-2, 2)), min_size=2, max_size=2),
    st.tuples(st.floats(-0.6, 0.6), st.floats(-0.6, 0.6)),
    hnp.arrays(st.sampled_from([np.float32, np.float64, np.int64]), st.sampled_from([(2,), (3,), (1, 2), ()])),
)
KEYWORD_VALUES = {
    "omega": st.one_of(_real, st.floats(-400.0, 400.0), st.sampled_from([1e6, 3000.0, 222.0])),
    "circle_center": st.one_of(_pair, st.tuples(st.floats(0.1, 0.3), st.floats(0.1, 0.3))),
    "circle_radius": st.one_of(_real, st.floats(0.0, 0.3)),
    "elbow": st.one_of(_real, st.sampled_from([1, -1, np.int64(-1), 1.0, 2])),
    "dt": st.one_of(_real, st.floats(1e-7, 0.1), st.sampled_from([1e-6, 0.05, np.float32(0.001)])),
    "substeps": st.one_of(_real, st.integers(-2, 1002), st.just(np.int64(4))),
    "duration": st.one_of(
        _real.filter(lambda v: not (isinstance(v, (int, float)) and 0.05 < v < 1e8)), st.floats(0, 0.05)
    ),
    "start_xy": st.one_of(_pair, st.tuples(st.floats(-0.5, 0.5), st.floats(-0.5, 0.5))),
    "initial_q": st.one_of(
        _pair, st.just("reference"), st.just("home"), st.none(), st.sampled_from([[1e3, 0.0], [1001.0, 0]])
    ),
    "initial_qd": st.one_of(_pair, st.tuples(st.floats(-300, 300), st.floats(-300, 300))),
    "initial_noise": _real,
    "q_noise_std": _real,
    "qd_noise_std": _real,
    "encoder_resolution": st.one_of(_real, st.sampled_from([1e-13, 1e-12, 9.6e-5, 2e3])),
    "disturbance": st.one_of(
        _pair,
        st.none(),
        st.fixed_dictionaries(
            {},
            optional={
                "constant": st.one_of(_real, _pair),
                "amplitude": st.one_of(_real, _pair),
                "frequency": st.one_of(_real, st.floats(0, 600)),
                "phase": _real,
            },
        ),
        st.dictionaries(st.text(max_size=3), _real, max_size=2),
    ),
    "w_ee": st.one_of(_real, st.sampled_from([1e12, 1.1e12])),
    "w_q": _real,
    "w_current": _real,
    "max_speed": st.one_of(_real, st.floats(1e-3, 1e3), st.sampled_from([3.4e38, 3.5e38])),
    "max_joint_separation": _real,
    "trajectory_speed": st.one_of(_real, st.floats(1e-3, 10.0), st.sampled_from([1e6, 1.1e6])),
    "trajectory": st.one_of(
        st.sampled_from(["circle", "fourier", "circle+fourier", "square", "Circle"]),
        st.fixed_dictionaries(
            {"type": st.sampled_from(["circle", "fourier"])}, optional={"omega": _real, "omega_f": _real}
        ),
        st.integers(),
        st.none(),
    ),
    "render_mode": st.sampled_from([None, "rgb_array", "human", "ansi", 3, ["rgb_array"]]),
    "action_delay": st.one_of(_real, st.integers(-2, 10_002), st.sampled_from([np.int64(3), 2.0, True, None])),
    "current_bandwidth": st.one_of(_real, st.none(), st.floats(1e-3, 1e6), st.just(np.float32(50.0))),
    "arm": st.one_of(
        st.none(),
        st.just("abc"),
        st.integers(),
        st.fixed_dictionaries({}, optional={"m1": _real, "l2": _real, "payload": _real, "mass": _real}),
    ),
}


def test_property_strategies_cover_every_keyword():
    import inspect

    assert set(KEYWORD_VALUES) == set(inspect.signature(RFACArm2Env.__init__).parameters) - {"self"}


def _drive(env, actions):
    obs, info = env.reset(seed=0)
    assert_valid_step(env, obs, 0.0, info)
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        assert not term
        assert_valid_step(env, obs, r, info)
        if trunc:
            break


_actions = st.lists(hnp.arrays(np.float32, 2, elements=st.floats(-2.0, 2.0, width=32)), min_size=1, max_size=4)


_keyword_sets = st.lists(st.sampled_from(sorted(KEYWORD_VALUES)), min_size=1, max_size=3, unique=True).flatmap(
    lambda names: st.fixed_dictionaries({n: KEYWORD_VALUES[n] for n in names})
)


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(kwargs=_keyword_sets, actions=_actions)
def test_any_keyword_value_works_or_raises_naming_the_keyword(kwargs, actions):
    try:
        env = RFACArm2Env(**{"duration": 0.02, **kwargs})
    except (ValueError, TypeError) as exc:
        msg = str(exc)
        event(f"rejected: {sorted(n for n in kwargs if n in msg)}")
        assert any(name in msg for name in kwargs), f"{kwargs!r}: the message names none of them: {msg}"
        for numpy_text in ("broadcast", "could not convert", "setting an array element", "index"):
            assert numpy_text not in msg, msg
        return
    event("accepted")
    _drive(env, actions)


@settings(max_examples=100, deadline=None)
@given(
    action=st.one_of(
        hnp.arrays(np.float32, 2, elements=st.floats(width=32, allow_nan=True, allow_infinity=True)),
        hnp.arrays(np.float32, hnp.array_shapes(min_dims=0, max_dims=2, max_side=3)),
        hnp.arrays(np.float64, 2),
    )
)
def test_any_float_action_works_or_raises_naming_the_action(action):
    env = RFACArm2Env(duration=0.005)
    env.reset(seed=0)
    try:
        obs, r, _, _, info = env.step(action)
    except ValueError as exc:
        assert "action" in str(exc)
        assert action.shape != (2,) or not np.all(np.isfinite(action))
        return
    assert action.shape == (2,) and np.all(np.isfinite(action))
    assert_valid_step(env, obs, r, info)
    assert info["saturated"].tolist() == [bool(abs(a) >= 1.0) for a in action.astype(np.float64)]


def test_trajectory_speed_slows_the_reference_and_is_checked():
    fast = gym.make("RFAC-Arm2-v0", duration=2.0).unwrapped
    slow = gym.make("RFAC-Arm2-v0", duration=2.0, trajectory_speed=0.5).unwrapped
    assert slow.period == pytest.approx(2.0 * fast.period)
    np.testing.assert_allclose(slow._ref[1000, :2], fast._ref[500, :2], rtol=1e-12)
    np.testing.assert_allclose(slow._ref[1000, 2:4], 0.5 * fast._ref[500, 2:4], rtol=1e-12)
    for bad in (0.0, -1.0, float("inf"), True):
        with pytest.raises(ValueError, match="trajectory_speed"):
            gym.make("RFAC-Arm2-v0", trajectory_speed=bad)


def _tables(env):
    return env._ref, env._ee_d_table, env._phase_table


def test_reference_tables_are_cached_shared_and_equal_to_computing_them():
    """Envs with the same reference (spec, link lengths, dt, episode length) share one read-only set of tables, bitwise
    what evaluating the reference gives; anything that changes the reference gives other tables."""
    from rfac_gym.trajectories import CircleTrajectory, SumTrajectory, TimeScaled, make_trajectory

    base = dict(duration=0.3, omega=5.0)
    a = RFACArm2Env(**base)
    b = RFACArm2Env(**base, w_ee=10.0, q_noise_std=1e-3, arm={"payload": 0.2, "coulomb1": 0.05})  # same kinematics
    assert all(x is y for x, y in zip(_tables(a), _tables(b)))
    for arr in _tables(a):
        assert not arr.flags.writeable
        with pytest.raises(ValueError, match="read-only"):
            arr[0, 0] = 1.0
    # a user's trajectory object is never cached: it is evaluated, and gives the same bits as the cached tables
    for spec, kw in [
        ("circle", base),
        ("circle+fourier", dict(duration=0.3, trajectory_speed=0.5)),
        ("fourier", dict(duration=0.3, arm={"l1": 0.3})),
    ]:
        cached = RFACArm2Env(trajectory=spec, **kw)
        again = RFACArm2Env(trajectory=spec, **kw)
        assert all(x is y for x, y in zip(_tables(cached), _tables(again)))
        speed = kw.get("trajectory_speed", 1.0)
        circle_kw = {"omega": kw["omega"]} if "omega" in kw else {}
        traj = make_trajectory(spec, cached.model, **circle_kw)
        assert isinstance(traj, (CircleTrajectory, SumTrajectory)) or spec == "fourier"
        user_kw = {k: v for k, v in kw.items() if k not in ("omega", "trajectory_speed")}
        user = RFACArm2Env(trajectory=TimeScaled(traj, speed) if speed != 1.0 else traj, **user_kw)
        user2 = RFACArm2Env(trajectory=TimeScaled(traj, speed) if speed != 1.0 else traj, **user_kw)
        assert user.period == cached.period
        assert not any(x is y for x, y in zip(_tables(user), _tables(user2)))
        for x, y in zip(_tables(cached), _tables(user)):
            assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes()
    # what determines the tables: each change gives other (and different) tables
    for other in (
        dict(base, omega=5.5),
        dict(base, arm={"l1": 0.26}),
        dict(base, arm={"l2": 0.26}),
        dict(base, duration=0.4),
        dict(base, dt=0.002),
        dict(base, circle_radius=0.14),
        dict(base, circle_center=(0.23, 0.24)),
        dict(base, elbow=-1),
        dict(base, trajectory_speed=0.5),
        dict(base, trajectory={"type": "circle", "omega": 5.0, "phase": 0.5}),
    ):
        c = RFACArm2Env(**{k: v for k, v in other.items() if not (k == "omega" and "trajectory" in other)})
        assert not any(x is y for x, y in zip(_tables(a), _tables(c)))
        assert c._ref.shape != a._ref.shape or not np.array_equal(c._ref, a._ref)
    # the circle's margin only validates it: the same tables
    c = RFACArm2Env(duration=0.3, trajectory={"type": "circle", "omega": 5.0, "margin": 0.01})
    assert all(x is y for x, y in zip(_tables(a), _tables(c)))


def test_reference_cache_is_bounded_and_keeps_only_what_is_used():
    import gc
    import weakref

    from rfac_gym import env as env_module

    envs = [RFACArm2Env(duration=0.05, omega=1.0 + 0.1 * i) for i in range(10)]
    kept = env_module._RECENT_TABLES
    assert len(kept) <= env_module._RECENT_TABLES_SIZE
    assert sum(t.nbytes for t in kept.values()) <= env_module._RECENT_TABLES_BYTES
    # the tables of every live env are found (not only the last few): the first env's still is
    assert RFACArm2Env(duration=0.05, omega=1.0)._ref is envs[0]._ref
    # once no env holds them, tables beyond the few recent ones are freed
    old = weakref.ref(envs[1]._tables)
    del envs
    gc.collect()
    assert old() is None


def test_sim_is_built_on_first_use():
    """The env builds its ArmSimulation on first use (the vector env never needs one); it behaves as before."""
    from rfac_gym.sim import ArmSimulation

    env = RFACArm2Env(duration=0.05)
    assert env._built_sim() is None and "sim" not in vars(env)
    sim = env.sim
    assert isinstance(sim, ArmSimulation) and env.sim is sim and env._built_sim() is sim
    assert sim.joint_state() == (0.0, 0.0, 0.0, 0.0) and sim.time == 0.0
    other = ArmSimulation(env.arm)
    env.sim = other
    assert env.sim is other and env._built_sim() is other
    env.reset(seed=0)
    assert env.sim is other

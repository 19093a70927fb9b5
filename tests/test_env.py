"""The RFAC-Arm2-v0 environment (rfac_gym.env)."""

import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest

import rfac_gym
from rfac_gym import ArmParams, RFACArm2Env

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

"""RFACArm2VectorEnv (rfac_gym.vector): N arms in lockstep equal N single-env runs."""

import inspect
import math
import warnings
from functools import partial

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode, SyncVectorEnv

import policies
import rfac_gym
from rfac_gym import RFACArm2Env
from rfac_gym.batch_sim import BatchArm
from rfac_gym.env import ResetNeededError
from rfac_gym.vector import RFACArm2VectorEnv, to_sb3

TOL = 1e-12
_X = np.random.default_rng(0).uniform(-20.0, 20.0, 20000)
#: numpy's cos/sin agree bitwise with libm's (math.cos/sin, used by the single env) on this platform: then the
#: batch must equal the single envs bitwise, else to TOL (a SIMD numpy may round some values differently).
EXACT = np.array_equal(np.cos(_X), [math.cos(v) for v in _X]) and np.array_equal(np.sin(_X), [math.sin(v) for v in _X])


def traj(t):
    """A callable reference t -> (q_d, qd_d, qdd_d) [rad, rad/s, rad/s^2]."""
    t = np.asarray(t, dtype=float)
    zero = 0.0 * t
    return (
        np.stack([0.1 * np.sin(3 * t), 0.5 + 0.2 * t], -1),
        np.stack([0.3 * np.cos(3 * t), 0.2 + zero], -1),
        np.stack([-0.9 * np.sin(3 * t), zero], -1),
    )


def dist(t):
    """A callable disturbance t -> tau_a [N m]."""
    return 0.05 * np.cos(7 * t), -0.02


#: One scenario per arm: every kind of per-env keyword, episodes of different lengths (so autoresets fall on
#: different steps), and three ways to diverge (pivot separation, overspeed, the angle bound). Arms 0-2 have
#: actuator dynamics (delay and lag, a delay alone, a lag alone), the others none.
SCENARIOS = [
    dict(
        omega=6.0,
        q_noise_std=1e-4,
        qd_noise_std=1e-3,
        encoder_resolution=1e-4,
        disturbance={"constant": [0.1, -0.1], "amplitude": [0.2, 0.1], "frequency": 1.0},
        action_delay=3,
        current_bandwidth=40.0,
        duration=0.2,
    ),
    dict(
        trajectory="fourier",
        arm={"payload": 0.1, "coulomb1": 0.05},
        initial_q="reference",
        disturbance=[0.1, -0.2],
        substeps=3,
        action_delay=7,
        duration=0.15,
    ),
    dict(
        trajectory=traj,
        disturbance=dist,
        initial_q=(0.1, 0.5),
        initial_qd=(0.5, -0.2),
        initial_noise=0.05,
        qd_noise_std=1e-2,
        current_bandwidth=np.float32(150.0),
        duration=0.1,
    ),
    dict(circle_center=(0.2, 0.3), circle_radius=0.1, max_speed=3.0, w_ee=2e4, w_q=1.0, w_current=0.1, duration=0.2),
    dict(trajectory="circle+fourier", max_joint_separation=1e-13, duration=0.12),
    dict(initial_q=(999.98, 0.2), q_noise_std=0.05, arm={"m2": 0.5}, duration=0.2),
]
SATURATED = [3, 5]  # arms driven with a constant out-of-range action (overspeed, angle bound)


def actions_for(n_envs, steps, seed=7):
    rng = np.random.default_rng(seed)
    a = rng.uniform(-1.3, 1.3, size=(steps, n_envs, 2)).astype(np.float32)
    for k in SATURATED:
        if k < n_envs:
            a[:, k] = 1.2
    a[::7, 0, 0] = 1.0  # exactly at the limit: flagged as saturated
    a[::5, -1, 1] = -1.0
    return a


def diff(a, b, path="out"):
    """Max abs difference of two nested results; asserts the same structure, types, shapes and dtypes."""
    assert type(a) is type(b), f"{path}: {type(a).__name__} != {type(b).__name__}"
    if isinstance(a, dict):
        assert a.keys() == b.keys(), f"{path}: keys differ by {sorted(set(a) ^ set(b))}"
        return max([diff(a[k], b[k], f"{path}[{k!r}]") for k in a], default=0.0)
    if isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        return max([diff(x, y, f"{path}[{i}]") for i, (x, y) in enumerate(zip(a, b))], default=0.0)
    if isinstance(a, np.ndarray):
        assert a.shape == b.shape and a.dtype == b.dtype, f"{path}: {a.shape} {a.dtype} != {b.shape} {b.dtype}"
        if a.dtype == object:
            return max([diff(x, y, path) for x, y in zip(a.ravel(), b.ravel())], default=0.0)
        if a.dtype == bool:
            assert np.array_equal(a, b), path
            return 0.0
        return float(np.max(np.abs(a.astype(np.float64) - b.astype(np.float64)), initial=0.0))
    if a is None or isinstance(a, (bool, np.bool_, str)):
        assert a == b, path
        return 0.0
    return abs(float(a) - float(b))


def single_runs(configs, seed, actions):
    """Each arm as its own RFACArm2Env, reset with seed + k, with Gymnasium's next-step autoreset."""
    runs = []
    for k, cfg in enumerate(configs):
        env = RFACArm2Env(**cfg)
        obs, info = env.reset(seed=seed + k)
        steps, done = [(obs, info)], False
        for a in actions[:, k]:
            if done:
                obs, info = env.reset()
                r, term, trunc = 0.0, False, False
            else:
                obs, r, term, trunc, info = env.step(a)
            done = term or trunc
            steps.append((obs, r, term, trunc, info))
        runs.append(steps)
    return runs


def test_lockstep_equals_single_env_runs_bitwise():
    """6 arms with different scenarios and seeds, ~3 episodes each (autoresets, noise, disturbances, divergence)."""
    seed, steps = 100, 420
    acts = actions_for(len(SCENARIOS), steps)
    vec = RFACArm2VectorEnv(per_env=SCENARIOS)
    runs = single_runs(SCENARIOS, seed, acts)
    obs, info = vec.reset(seed=seed)
    worst = max(
        max(diff(obs[k], run[0][0]), *(diff(np.asarray(info[key][k]), np.asarray(v)) for key, v in run[0][1].items()))
        for k, run in enumerate(runs)
    )
    bitwise, resets, diverged = worst == 0.0, np.zeros(len(SCENARIOS), int), set()
    for t in range(steps):
        obs, rew, term, trunc, info = vec.step(acts[t])
        for k, run in enumerate(runs):
            o, r, te, tr, inf = run[t + 1]
            d = max(diff(obs[k], o), diff(float(rew[k]), float(r)))
            assert bool(term[k]) is te and bool(trunc[k]) is tr, (t, k)
            for key, value in inf.items():
                assert info["_" + key][k], (t, k, key)
                v = info[key][k]
                d = max(d, diff(v.item() if isinstance(v, np.generic) else v, value, f"{t}.{k}.{key}"))
                bitwise &= bool(np.array_equal(v, value))
            for key in info:
                if not key.startswith("_") and key not in inf:
                    assert not info["_" + key][k], (t, k, key)
            bitwise &= bool(np.array_equal(obs[k], o)) and rew[k] == r
            worst = max(worst, d)
            resets[k] += "reward_ee" not in inf
            diverged |= {k} if inf.get("diverged") else set()
    print(f"\nlockstep vs single envs: max abs difference {worst:.3g}, bitwise {bitwise}")
    assert worst == 0.0 and bitwise if EXACT else worst <= TOL
    assert np.all(resets >= 2), resets  # every arm went through at least two autoresets
    assert diverged == {3, 4, 5}  # overspeed, pivot separation, angle bound


@pytest.mark.parametrize("mode", list(AutoresetMode))
def test_equals_sync_vector_env_in_every_autoreset_mode(mode):
    """Whole outputs (info masks, final_obs/final_info) against SyncVectorEnv over the single envs."""
    cfgs = SCENARIOS[:5]
    vec = RFACArm2VectorEnv(per_env=cfgs, autoreset_mode=mode)
    sync = SyncVectorEnv([partial(RFACArm2Env, **c) for c in cfgs], autoreset_mode=mode, observation_mode="different")
    assert vec.observation_space == sync.observation_space
    assert vec.metadata["autoreset_mode"] == sync.metadata["autoreset_mode"] == mode
    acts = actions_for(len(cfgs), 330, seed=3)
    worst = diff(vec.reset(seed=5), sync.reset(seed=5))
    finals = 0
    for a in acts:
        out_v, out_s = vec.step(a), sync.step(a)
        worst = max(worst, diff(out_v, out_s))
        finals += "final_obs" in out_v[4]
        if mode == AutoresetMode.DISABLED:
            done = out_v[2] | out_v[3]
            if done.any():
                worst = max(
                    worst, diff(vec.reset(options={"reset_mask": done}), sync.reset(options={"reset_mask": done}))
                )
    print(f"\n{mode}: max abs difference to SyncVectorEnv {worst:.3g}")
    assert worst == 0.0 if EXACT else worst <= TOL
    assert (finals > 0) == (mode == AutoresetMode.SAME_STEP)


def test_all_arms_ending_together_and_max_episode_steps():
    """Identical arms end on the same step (an info with only reset keys) and a TimeLimit-style step limit."""
    vec = gym.make_vec(
        "RFAC-Arm2-v0", num_envs=3, vectorization_mode="vector_entry_point", duration=0.02, max_episode_steps=7
    )
    sync = gym.make_vec("RFAC-Arm2-v0", num_envs=3, vectorization_mode="sync", duration=0.02, max_episode_steps=7)
    assert diff(vec.reset(seed=0), sync.reset(seed=0)) == 0.0
    lengths = []
    for t, a in enumerate(actions_for(3, 30, seed=1)):
        out_v = vec.step(a)
        assert diff(out_v, sync.step(a)) <= TOL
        if out_v[3].all():
            lengths.append(t)
    assert lengths == [6, 14, 22]  # 7 steps, then one reset step
    sync.close()
    vec.close()


def test_make_vec_spaces_metadata_and_registration():
    vec = gym.make_vec(
        "RFAC-Arm2-v0",
        num_envs=2,
        vectorization_mode="vector_entry_point",
        per_env={"omega": [2.0, 5.0]},
        duration=0.1,
    )
    assert isinstance(vec, RFACArm2VectorEnv) and vec.num_envs == 2
    assert gym.spec(rfac_gym.ENV_ID).vector_entry_point == "rfac_gym.vector:RFACArm2VectorEnv"
    single = RFACArm2Env(duration=0.1)
    assert vec.single_observation_space == single.observation_space
    assert vec.single_action_space == single.action_space
    assert vec.observation_space.shape == (2, 13) and vec.action_space.shape == (2, 2)
    assert vec.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert vec.spec is not None and vec.spec.kwargs["per_env"] == {"omega": [2.0, 5.0]}
    assert vec.dt == single.dt and vec.observation_layout == single.observation_layout
    assert vec.tau_max.shape == (2, 2) and vec.get_attr("period") == (np.pi, 2 * np.pi / 5.0)
    assert [m.params for m in vec.model] == [single.model.params] * 2
    # arms with different bounds (duration sets the time bound): a batch of differing boxes
    mixed = RFACArm2VectorEnv(per_env=[{"duration": 0.1}, {"duration": 0.3, "max_speed": 50.0}])
    assert mixed.single_observation_space == single.observation_space
    assert mixed.observation_space.high[1, 10] == np.float32(1.3) and mixed.observation_space.high[1, 2] == 50.0
    assert mixed.reset(seed=0)[0] in mixed.observation_space


def test_per_env_forms_and_argument_errors():
    rows = RFACArm2VectorEnv(per_env=[{"omega": 2.0}, None, {"q_noise_std": 1e-3}], duration=0.1)
    cols = RFACArm2VectorEnv(per_env={"omega": [2.0, 4.0, 4.0], "q_noise_std": [0.0, 0.0, 1e-3]}, duration=0.1)
    assert rows.num_envs == cols.num_envs == 3
    assert diff(rows.reset(seed=1), cols.reset(seed=1)) == 0.0
    assert RFACArm2VectorEnv(num_envs=4).num_envs == 4
    with pytest.raises(ValueError, match="common to all envs"):
        RFACArm2VectorEnv(per_env=[{"dt": 0.002}, {}])
    with pytest.raises(TypeError, match="omgea"):
        RFACArm2VectorEnv(per_env=[{"omgea": 1.0}])
    with pytest.raises(TypeError, match="omgea"):
        gym.make_vec("RFAC-Arm2-v0", num_envs=2, vectorization_mode="vector_entry_point", omgea=1.0)
    with pytest.raises(ValueError, match="num_envs=3"):
        RFACArm2VectorEnv(num_envs=2, per_env=[{}, {}, {}])
    with pytest.raises(ValueError, match="one value per env"):
        RFACArm2VectorEnv(per_env={"omega": [1.0, 2.0], "w_q": [1.0]})
    with pytest.raises(ValueError, match="list with one value per env"):
        RFACArm2VectorEnv(per_env={"trajectory": "fourier"})
    with pytest.raises(ValueError, match="env 1: .*duration"):
        RFACArm2VectorEnv(per_env=[{}, {"duration": -1.0}])
    with pytest.raises(ValueError, match="render_mode"):
        RFACArm2VectorEnv(num_envs=2, render_mode="human")
    with pytest.raises(ValueError, match="autoreset|AutoresetMode|valid"):
        RFACArm2VectorEnv(num_envs=2, autoreset_mode="sometimes")


def test_step_and_reset_errors():
    vec = RFACArm2VectorEnv(num_envs=2, duration=0.01, autoreset_mode="Disabled")
    with pytest.raises(ResetNeededError):
        vec.step(np.zeros((2, 2), np.float32))
    vec.reset(seed=0)
    for bad in (np.zeros((2, 3)), np.zeros(2), [[True, False], [False, True]], np.array([[0.0, np.nan], [0, 0]])):
        with pytest.raises(ValueError):
            vec.step(bad)
    for _ in range(10):
        out = vec.step(np.zeros((2, 2), np.float32))
    assert out[3].all()
    with pytest.raises(ResetNeededError, match="reset_mask"):
        vec.step(np.zeros((2, 2), np.float32))
    with pytest.raises(ValueError, match="reset_mask"):
        vec.reset(options={"reset_mask": np.array([1, 0])})
    with pytest.raises(ValueError, match="no options"):
        vec.reset(options={"foo": 1})
    with pytest.raises(ValueError, match="lockstep"):
        vec.call("step", np.zeros(2))


def test_reset_seeds_and_reset_mask():
    cfgs = SCENARIOS[:3]
    vec = RFACArm2VectorEnv(per_env=cfgs)
    obs, _ = vec.reset(seed=[11, None, 13])
    assert np.array_equal(obs[0], RFACArm2Env(**cfgs[0]).reset(seed=11)[0])
    assert np.array_equal(obs[2], RFACArm2Env(**cfgs[2]).reset(seed=13)[0])
    obs, _ = vec.reset(seed=20)
    for k, c in enumerate(cfgs):
        assert np.array_equal(obs[k], RFACArm2Env(**c).reset(seed=20 + k)[0])
    stepped = vec.step(np.zeros((3, 2), np.float32))[0]
    mask = np.array([False, True, False])
    obs, info = vec.reset(seed=40, options={"reset_mask": mask})
    assert np.array_equal(obs[[0, 2]], stepped[[0, 2]])
    assert np.array_equal(obs[1], RFACArm2Env(**cfgs[1]).reset(seed=41)[0])
    assert info["_q"].tolist() == [False, True, False]


def test_gymnasium_checks():
    """Gymnasium 1.4 ships no vector-env checker: its env_checker functions that accept a vector env, and the
    single-env checks that do not (step determinism, returned data not reused, step types) redone per batch."""
    from gymnasium.utils import env_checker as ec
    from gymnasium.utils.passive_env_checker import data_shares_objects, env_reset_passive_checker
    from gymnasium.utils.performance import benchmark_vector_step
    from gymnasium.wrappers.vector import DictInfoToList, RecordEpisodeStatistics

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        vec = gym.make_vec(
            "RFAC-Arm2-v0", num_envs=3, vectorization_mode="vector_entry_point", duration=0.05, q_noise_std=1e-3
        )
        for space, kind in ((vec.single_action_space, "action"), (vec.single_observation_space, "observation")):
            (ec.check_action_space if kind == "action" else ec.check_observation_space)(space)
            ec.check_space_limit(space, kind)
        ec.check_seed_deprecation(vec)
        ec.check_reset_return_info_deprecation(vec)
        ec.check_reset_return_type(vec)
        ec.check_reset_seed_determinism(vec)
        ec.check_reset_options(vec)
        env_reset_passive_checker(vec)
        # step: types and shapes, determinism, no shared data between calls
        vec.action_space.seed(0)
        a = vec.action_space.sample()
        calls = [vec.reset(seed=3)]
        first = vec.step(a)
        calls.append((first[0], first[4]))
        obs, rew, term, trunc, info = first
        assert obs.dtype == np.float32 and obs.shape == (3, 13) and obs in vec.observation_space
        assert rew.dtype == np.float64 and rew.shape == (3,)
        assert term.dtype == trunc.dtype == np.bool_ and term.shape == trunc.shape == (3,)
        assert isinstance(info, dict) and all(isinstance(v, np.ndarray) and len(v) == 3 for v in info.values())
        second = vec.step(a)
        calls.append((second[0], second[4]))
        calls.append(vec.reset(seed=3))
        again = vec.step(a)
        assert ec.data_equivalence(first, again, exact=True)
        for i, (o1, i1) in enumerate(calls):
            for o2, i2 in calls[i + 1 :]:
                assert not data_shares_objects(o1, o2) and not data_shares_objects(i1, i2)
        # Gymnasium's vector wrappers and tools
        listed = DictInfoToList(vec)
        _, infos = listed.reset(seed=0)
        assert len(infos) == 3 and set(infos[0]) == set(RFACArm2Env().reset(seed=0)[1])
        stats = RecordEpisodeStatistics(vec)
        stats.reset(seed=0)
        ends = []
        for _ in range(60):
            ends.append(stats.step(np.zeros((3, 2), np.float32))[4].get("episode"))
        assert any(e is not None for e in ends)
        assert benchmark_vector_step(vec, target_duration=0, seed=0) > 0
        vec.close()
        vec.close()  # closing twice is allowed


def test_controllers_read_the_vector_env_and_drive_it_like_single_envs():
    from stable_baselines3.common.vec_env import DummyVecEnv

    cfgs = [dict(duration=0.1), dict(duration=0.1, arm={"i_max1": 1.0}, omega=3.0), dict(duration=0.08)]
    for name in ("rfac", "pd"):
        vec = RFACArm2VectorEnv(per_env=cfgs)
        sync = SyncVectorEnv([partial(RFACArm2Env, **c) for c in cfgs], observation_mode="different")
        # the reference controller reads an SB3 DummyVecEnv of the same arms; a SyncVectorEnv reads the same
        cv, cs = policies.make(name, vec), policies.make(name, DummyVecEnv([partial(RFACArm2Env, **c) for c in cfgs]))
        assert np.array_equal(policies.make(name, sync).spec.tau_max, cs.spec.tau_max)
        assert cv.spec.tau_max.shape == (3, 2) and np.array_equal(cv.spec.tau_max, cs.spec.tau_max)
        assert cv.spec.num_envs == 3 and cv.dt == sync.get_attr("dt")[0]
        ov, _ = vec.reset(seed=0)
        os_, _ = sync.reset(seed=0)
        start = np.ones(3, bool)
        for _ in range(250):
            av, _ = cv.predict(ov, episode_start=start)
            as_, _ = cs.predict(os_, episode_start=start)
            assert np.array_equal(av, as_)
            ov, rv, tv, trv, _ = vec.step(av)
            os_, rs, ts, trs, _ = sync.step(as_)
            assert np.array_equal(ov, os_) and np.array_equal(rv, rs)
            start = tv | trv
    # an oracle reads the true model of every arm (model="true" needs one shared arm)
    ctc = policies.make("ctc", RFACArm2VectorEnv(num_envs=2, duration=0.1), model="true")
    assert ctc.predict(np.zeros((2, 13), np.float32))[0].shape == (2, 2)


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_sb3_adapter_equals_dummy_vec_env_and_evaluate_policy(mode):
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

    cfgs = SCENARIOS[:4]
    adapter = to_sb3(RFACArm2VectorEnv(per_env=cfgs, autoreset_mode=mode))
    dummy = DummyVecEnv([partial(RFACArm2Env, **c) for c in cfgs])
    assert isinstance(adapter, VecEnv) and adapter.num_envs == 4
    assert adapter.observation_space == dummy.observation_space and adapter.action_space == dummy.action_space
    adapter.seed(9)
    dummy.seed(9)
    worst = diff(adapter.reset(), dummy.reset())
    worst = max(worst, diff(adapter.reset_infos, dummy.reset_infos))
    ends = 0
    for a in actions_for(4, 230, seed=2):
        out_a, out_d = adapter.step(a), dummy.step(a)
        worst = max(worst, diff(out_a, out_d), diff(adapter.reset_infos, dummy.reset_infos))
        ends += int(out_a[2].sum())
    assert (worst == 0.0 if EXACT else worst <= TOL) and ends >= 4
    assert adapter.get_attr("dt") == dummy.get_attr("dt") and adapter.env_is_wrapped(gym.Wrapper) == [False] * 4
    adapter.set_attr("w_q", 2.0, indices=[1])
    assert adapter.get_attr("w_q") == [0.1, 2.0, 0.1, 1.0]
    # evaluate_policy with a controller built for the adapter: N episodes, one per env
    n = 3
    kw = dict(duration=0.1, omega=5.0)
    results = []
    for env in (
        to_sb3(RFACArm2VectorEnv(num_envs=n, autoreset_mode=mode, **kw)),
        DummyVecEnv([partial(RFACArm2Env, **kw)] * n),
    ):
        env.seed(0)
        results.append(
            evaluate_policy(policies.make("pd", env), env, n_eval_episodes=n, return_episode_rewards=True, warn=False)
        )
    assert results[0] == results[1] and results[0][1] == [100] * n
    mean, _ = evaluate_policy(policies.make("pd", adapter), adapter, n_eval_episodes=4, warn=False)
    assert np.isfinite(mean)


def test_get_set_attr_call_and_render_see_the_batch_state():
    vec = RFACArm2VectorEnv(num_envs=2, duration=0.1, render_mode="rgb_array")
    single = RFACArm2Env(duration=0.1, render_mode="rgb_array", w_ee=5.0)
    vec.set_attr("w_ee", [1e4, 5.0])  # re-read by the batch
    vec.reset(seed=0)
    single.reset(seed=1)
    a = actions_for(2, 20)
    for t in range(20):
        out = vec.step(a[t])
        ref = single.step(a[t, 1])
    assert out[1][1] == ref[1] and out[1][0] != ref[1]
    frames = vec.render()
    assert len(frames) == 2 and np.array_equal(frames[1], single.render())
    assert vec.get_attr("w_ee") == (1e4, 5.0)
    assert vec.call("render")[1].shape == (400, 400, 3)
    assert vec.envs[1]._k == 20


def test_docstring_documents_every_keyword():
    doc = RFACArm2VectorEnv.__doc__
    for name in inspect.signature(RFACArm2VectorEnv.__init__).parameters:
        if name not in ("self", "kwargs"):
            assert f"``{name}``" in doc, name
    for name in inspect.signature(RFACArm2Env.__init__).parameters:
        if name != "self":
            assert f"``{name}``" in doc, name
    for section in ("## Description", "## Observation Space", "## Episode End and Autoreset", "## Info"):
        assert section in doc


# -- the batched physics (rfac_gym.batch_sim) and the prefetched noise -------------------------------------


def lockstep_vs_singles(configs, seed, actions, **vec_kwargs):
    """Max abs difference and bitwise flag of a vector env against single-env runs (next-step autoreset), with
    the number of autoresets per arm."""
    vec = RFACArm2VectorEnv(per_env=configs, **vec_kwargs)
    runs = single_runs(configs, seed, actions)
    obs, _ = vec.reset(seed=seed)
    worst = max(diff(obs[k], run[0][0]) for k, run in enumerate(runs))
    bitwise = worst == 0.0
    resets = np.zeros(len(configs), int)
    for t in range(len(actions)):
        obs, rew, term, trunc, info = vec.step(actions[t])
        for k, run in enumerate(runs):
            o, r, te, tr, inf = run[t + 1]
            assert bool(trunc[k]) is tr, (t, k)
            worst = max(worst, diff(obs[k], o), diff(float(rew[k]), float(r)))
            bitwise &= bool(np.array_equal(obs[k], o)) and rew[k] == r
            for key, value in inf.items():
                v = info[key][k]
                worst = max(worst, diff(v.item() if isinstance(v, np.generic) else v, value, f"{t}.{k}.{key}"))
                bitwise &= bool(np.array_equal(v, value))
            resets[k] += "reward_ee" not in inf
    return vec, worst, bitwise, resets


#: two substeps groups of several arms each: different masses and geometry, Coulomb friction on some arms,
#: constant / sinusoidal / callable disturbances, noise, episodes of different lengths and one divergence.
MIXED = [
    dict(arm={"m2": 0.5, "coulomb1": 0.05}, duration=0.07),
    dict(arm={"l1": 0.3, "l2": 0.2, "c1": 0.15, "c2": 0.1, "m1": 1.0, "coulomb2": 0.2}, substeps=3, duration=0.11),
    dict(disturbance={"constant": [0.1, -0.05], "amplitude": 0.2, "frequency": 3.0}, q_noise_std=1e-3, duration=0.09),
    dict(arm={"payload": 0.2, "coulomb1": 0.1, "coulomb2": 0.1}, disturbance=dist, substeps=3, duration=0.13),
    dict(arm={"viscous1": 0.05}, qd_noise_std=1e-2, initial_noise=0.02, duration=0.05),
    dict(max_speed=3.0, arm={"m1": 2.0}, substeps=3, duration=0.1),
    dict(trajectory="fourier", substeps=1, disturbance=[0.05, 0.05], duration=0.06),
]


def test_mixed_arms_in_batched_spaces_equal_single_envs_bitwise():
    """Arms grouped into one pymunk space per substeps value, staggered autoresets, disturbances, noise."""
    acts = actions_for(len(MIXED), 300, seed=11)
    acts[:, 5] = 1.2  # overspeed: diverges
    vec, worst, bitwise, resets = lockstep_vs_singles(MIXED, 21, acts)
    print(f"\nmixed batch vs single envs: max abs difference {worst:.3g}, bitwise {bitwise}")
    assert worst == 0.0 and bitwise if EXACT else worst <= TOL
    assert np.all(resets >= 2), resets
    groups = [(g.sim.substeps, g.arms.tolist()) for g in vec._groups]
    assert groups == [(2, [0, 2, 4]), (3, [1, 3, 5]), (1, [6])]
    for g in vec._groups:
        assert len(g.sim.space.bodies) == len(g.sim.space.constraints) == 2 * len(g.arms)


def test_each_arm_env_reads_its_arm_in_the_batch():
    vec = RFACArm2VectorEnv(num_envs=4, duration=0.05)
    assert len(vec._groups) == 1 and vec._groups[0].sim.n == 4
    vec.reset(seed=0)
    for a in actions_for(4, 30):
        vec.step(a)
    envs = vec.envs
    for i, e in enumerate(envs):
        assert isinstance(e.sim, BatchArm) and e.sim.batch is vec._groups[0].sim and e.sim.index == i
        assert np.array_equal(e.sim.joint_state(), vec._state[i]) and e._state == tuple(vec._state[i])
        assert e.sim.joint_separation() == vec._groups[0].sim.joint_separation(i)
    with pytest.raises(RuntimeError, match="step the batch"):
        envs[0].step(np.zeros(2, np.float32))


def test_normal_blocks_equal_successive_draws():
    """The prefetch relies on it: normal(size=(B, 4)) gives the numbers (and the generator state) of B
    successive normal(size=4) calls, and restoring the state and redrawing k rows leaves it after k calls."""
    for seed in range(5):
        block, calls, partial_ = (np.random.default_rng(seed) for _ in range(3))
        drawn = block.normal(size=(37, 4))
        assert np.array_equal(drawn, np.array([calls.normal(size=4) for _ in range(37)]))
        assert block.bit_generator.state == calls.bit_generator.state
        state = partial_.bit_generator.state
        partial_.normal(size=(37, 4))
        partial_.bit_generator.state = state
        partial_.normal(size=(5, 4))
        again = np.random.default_rng(seed)
        for _ in range(5):
            again.normal(size=4)
        assert partial_.bit_generator.state == again.bit_generator.state


def test_prefetched_noise_keeps_every_generator_in_sync():
    """The arms' generators equal the single envs' whenever they are read (envs, get_attr, resets: an episode
    ending early, by divergence or by a reset_mask, leaves prefetched draws unused), and a draw made from an
    arm's generator between steps shows in its next observations as in the single env."""
    cfgs = [
        dict(q_noise_std=1e-3, qd_noise_std=1e-2, duration=0.3),
        dict(duration=0.3),
        dict(qd_noise_std=1e-3, initial_noise=0.01, duration=0.07),
        dict(q_noise_std=1e-4, initial_noise=0.01, max_speed=3.0, duration=0.3),  # diverges early, every episode
    ]
    vec = RFACArm2VectorEnv(per_env=cfgs)
    singles = [RFACArm2Env(**c) for c in cfgs]
    obs, _ = vec.reset(seed=4)
    for k, s in enumerate(singles):
        assert np.array_equal(obs[k], s.reset(seed=4 + k)[0])
    done = np.zeros(4, bool)
    acts = actions_for(4, 260, seed=5)
    acts[:, 3] = 1.2
    diverged = 0
    for t, a in enumerate(acts):
        obs, _, _, trunc, info = vec.step(a)
        for k, s in enumerate(singles):
            o = s.reset()[0] if done[k] else s.step(a[k])[0]
            assert np.array_equal(obs[k], o), (t, k)
        done = trunc.copy()
        diverged += bool(info["diverged"][3])
        if t == 150 and not done[0]:  # arm 0 reset mid-episode (seed None: its generator continues)
            obs, _ = vec.reset(options={"reset_mask": np.array([True, False, False, False])})
            assert np.array_equal(obs[0], singles[0].reset()[0])
        if t in (3, 90, 200):
            states = [g.bit_generator.state for g in vec.get_attr("np_random")]
            assert states == [s.np_random.bit_generator.state for s in singles], t
        if t == 120:  # a user draw from arm 0's and arm 2's generators, in both
            for gens in (vec.get_attr("np_random"), [s.np_random for s in singles]):
                gens[0].normal(size=3)
                gens[2].uniform()
    assert diverged >= 2


def test_set_attr_substeps_rebuilds_the_batch_and_continues_bitwise():
    """The arms move into new batches with their exact state and warm start; then they follow single envs whose
    substeps changed mid-episode."""
    cfgs = [dict(duration=0.2), dict(duration=0.2, arm={"coulomb2": 0.1}), dict(duration=0.2, substeps=4)]
    vec = RFACArm2VectorEnv(per_env=cfgs)
    singles = [RFACArm2Env(**c) for c in cfgs]
    vec.reset(seed=1)
    for k, s in enumerate(singles):
        s.reset(seed=1 + k)
    acts = actions_for(3, 150, seed=8)
    before = vec._groups
    for t, a in enumerate(acts):
        if t == 40:
            vec.set_attr("substeps", [3, 2, 4])
            singles[0].substeps = 3
            assert [(g.sim.substeps, g.arms.tolist()) for g in vec._groups] == [(3, [0]), (2, [1]), (4, [2])]
            assert all(g.sim is not b.sim for g, b in zip(vec._groups, before))
        if t == 60:
            kept = vec._groups
            vec.set_attr("w_q", 0.2)  # no change to the physics: the batches are kept
            assert vec._groups is kept
            for s in singles:
                s.w_q = 0.2
        obs, rew, _, _, _ = vec.step(a)
        for k, s in enumerate(singles):
            o, r, _, _, _ = s.step(a[k])
            assert np.array_equal(obs[k], o) and rew[k] == r, (t, k)


def test_arms_sharing_a_reference_share_one_table_and_equal_single_envs_bitwise():
    """Arms that differ only in weights, noise or dynamics share their reference tables (cached by RFACArm2Env)
    and one slab of the per-step table; arms with other references, lengths or callables get their own; the arms'
    envs never build a throwaway ArmSimulation."""
    cfgs = [
        dict(duration=0.08, w_ee=1e3),
        dict(duration=0.08, q_noise_std=1e-3, arm={"payload": 0.2}),
        dict(duration=0.05, omega=6.0),
        dict(duration=0.08, w_q=2.0, arm={"coulomb1": 0.05}, substeps=3),
        dict(duration=0.05),
        dict(duration=0.08, trajectory=traj),
        dict(duration=0.08, trajectory=traj),
        dict(duration=0.08, omega=6.0, disturbance=dist),
    ]
    vec = RFACArm2VectorEnv(per_env=cfgs)
    envs = vec._envs
    assert all(isinstance(e.sim, BatchArm) for e in envs)
    assert envs[0]._ref is envs[1]._ref is envs[3]._ref and envs[2]._ref is not envs[7]._ref
    assert vec._slab.tolist() == [0, 0, 1, 0, 2, 3, 4, 5] and vec._n_refs == 6
    assert vec._table.shape == (81, 6, 15) and np.isnan(vec._table[51:, [1, 2]]).all()
    acts = actions_for(len(cfgs), 200, seed=4)
    vec, worst, bitwise, resets = lockstep_vs_singles(cfgs, 7, acts)
    assert worst == 0.0 and bitwise if EXACT else worst <= TOL
    assert np.all(resets >= 2), resets
    # all arms on one reference: one slab (the arms' rows are gathered from it)
    vec, worst, bitwise, _ = lockstep_vs_singles(
        [dict(duration=0.04, w_ee=1e3 * (1 + i)) for i in range(3)], 2, acts[:, :3]
    )
    assert vec._n_refs == 1 and vec._table.shape == (41, 1, 15)
    assert worst == 0.0 and bitwise if EXACT else worst <= TOL

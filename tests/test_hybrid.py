"""Tests of policies.hybrid: HybridAgent, zero initialisation, safe save/load."""

from __future__ import annotations

import json
import os
import pickle
import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch

import policies
import rfac_gym  # noqa: F401
from policies.hybrid import (
    AGENT_CONFIG_NAME,
    HybridAgent,
    agent_config,
    build_model,
    load_agent,
    read_agent_config,
    save_agent,
    zero_init_residual,
)
from policies.residual import ResidualEnv

torch.set_num_threads(1)
KW = {"duration": 0.2}
SMALL = {
    "sac": {"learning_starts": 20, "batch_size": 32, "buffer_size": 1000},
    "td3": {"learning_starts": 20, "batch_size": 32, "buffer_size": 1000},
    "ppo": {"n_steps": 32, "batch_size": 16, "n_epochs": 1},
}


def raw_env(**kw):
    return gym.make("RFAC-Arm2-v0", disable_env_checker=True, **{**KW, **kw})


def residual_env(base="rfac", **kw):
    return ResidualEnv(raw_env(), base, rate=100.0, **kw)


def trained(algo, base="rfac", steps=60, **kw):
    renv = residual_env(base, **kw)
    model = build_model(algo, renv, seed=0, policy_kwargs={"net_arch": [16, 16]}, **SMALL[algo])
    model.learn(steps)
    return model, renv


def agent_for(model, renv, env):
    settings = renv.settings()
    base = settings.pop("base")
    return HybridAgent(model, env, None if base == "none" else base, **settings)


def rollout(policy, env, steps, seed=0):
    obs, _ = env.reset(seed=seed)
    acts = []
    for k in range(steps):
        a, _ = policy.predict(obs, episode_start=np.array([k == 0]), deterministic=True)
        acts.append(np.array(a))
        obs, *_ = env.step(a)
    return np.array(acts)


@pytest.mark.parametrize("algo", ["sac", "td3", "ppo"])
def test_untrained_zero_init_hybrid_equals_base(algo):
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

    model, renv = trained(algo, steps=40)  # trained a little: the output layer is not zero any more
    env = raw_env()
    base = policies.make("rfac", env)
    assert not np.array_equal(rollout(agent_for(model, renv, env), env, 100), rollout(base, env, 100))
    zero_init_residual(model)
    agent = agent_for(model, renv, env)
    np.testing.assert_array_equal(rollout(agent, env, 200), rollout(base, env, 200))
    # and through evaluate_policy on a VecEnv (batched observations)
    venv = VecMonitor(DummyVecEnv([raw_env]))
    r_agent, _ = evaluate_policy(agent_for(model, renv, venv), venv, n_eval_episodes=1)
    r_base, _ = evaluate_policy(policies.make("rfac", venv), venv, n_eval_episodes=1)
    assert r_agent == r_base
    if algo == "td3":  # the target actor follows the zeroed actor
        for p, q in zip(model.policy.actor.parameters(), model.policy.actor_target.parameters()):
            assert torch.equal(p, q)


@pytest.mark.parametrize("base", ["rfac", "none"])
def test_hybrid_reproduces_the_training_wrapper(base):
    """The agent on the raw env takes exactly the actions the wrapper + model took in training."""
    kw = {} if base == "rfac" else {"units": "current", "scale": 1.0}
    model, renv = trained("sac", base=base, **kw)
    obs, _ = renv.reset(seed=5)
    wrapper_q = []
    truncated = False
    while not truncated:
        a, _ = model.predict(obs, deterministic=True)
        obs, _, _, truncated, info = renv.step(a)
        wrapper_q.append(info["q"])
    env = raw_env()
    agent = agent_for(model, renv, env)
    obs, _ = env.reset(seed=5)
    agent_q = []
    for k in range(200):
        a, _ = agent.predict(obs, episode_start=np.array([k == 0]))
        obs, *_, info = env.step(a)
        agent_q.append(info["q"])
    np.testing.assert_array_equal(np.array(wrapper_q), np.array(agent_q)[9::10])
    assert agent.phi_hat.shape == (2,)
    if base == "none":
        assert np.all(np.isnan(agent.phi_hat))
    else:
        assert np.all(np.isfinite(agent.phi_hat))


def test_evaluate_policy_batched_and_episode_start():
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

    model, renv = trained("sac")
    venv = VecMonitor(DummyVecEnv([raw_env, raw_env]))
    agent = agent_for(model, renv, venv)
    rewards, lengths = evaluate_policy(agent, venv, n_eval_episodes=4, return_episode_rewards=True)
    assert len(rewards) == 4 and all(n == 200 for n in lengths)
    # identical envs, identical seeds: the two batch rows behave identically
    assert rewards[0] == pytest.approx(rewards[1])
    # batched predict == single predict env by env
    env = raw_env()
    single = rollout(agent_for(model, renv, env), env, 30)
    obs0, _ = env.reset(seed=0)
    batch_agent = agent_for(model, renv, env)
    e1, e2 = raw_env(), raw_env()
    o = np.stack([e1.reset(seed=0)[0], e2.reset(seed=0)[0]])
    for k in range(30):
        a, _ = batch_agent.predict(o, episode_start=np.array([k == 0, k == 0]))
        np.testing.assert_array_equal(a[0], single[k])
        np.testing.assert_array_equal(a[1], single[k])
        o = np.stack([e1.step(a[0])[0], e2.step(a[1])[0]])


@pytest.mark.parametrize("algo", ["sac", "td3", "ppo"])
def test_save_load_round_trip(tmp_path, algo):
    model, renv = trained(algo)
    env = raw_env()
    agent = agent_for(model, renv, env)
    path = agent.save(tmp_path / "agent.zip", env_kwargs=KW)
    loaded = load_agent(path, raw_env())
    assert loaded.name == "agent" and loaded.settings() == agent.settings()
    np.testing.assert_array_equal(rollout(loaded, raw_env(), 150), rollout(agent, env, 150))
    # without an env: rebuilt from the saved env keywords
    again = load_agent(path)
    np.testing.assert_array_equal(rollout(again, raw_env(), 50), rollout(agent, env, 50))
    assert read_agent_config(path)["algo"] == algo


def test_load_through_the_harness(tmp_path):
    from eval import harness, lockstep

    model, renv = trained("sac")
    path = str(
        save_agent(
            model,
            tmp_path / "a.zip",
            agent_config(model, {**renv.settings(), "base_kwargs": {}}, renv.composer.feature_dim),
        )
    )
    scen = {"name": "short", "env": {"duration": 0.2}, "metrics": {"transient": 0.1}}
    ep = lockstep.run_episode(lambda env: load_agent(path, env), scen, seed=0, label="agent")
    assert ep.steps == 200 and np.isfinite(ep.metrics["ee_rms_mm"])
    assert np.all(np.isfinite(ep.trace.data["phi_hat"]))  # the base's estimate is recorded
    old = dict(harness._AGENT_LOADERS)
    try:
        harness.register_agent_loader(".zip", load_agent)
        ep2 = lockstep.run_episode(path, scen, seed=0)
    finally:
        harness._AGENT_LOADERS.clear()
        harness._AGENT_LOADERS.update(old)
    assert ep2.metrics["ee_rms_mm"] == ep.metrics["ee_rms_mm"]


def _rewrite(src, dst, replace):
    """Copy a zip, replacing members: replace = {name: bytes or None (drop)}."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            if item.filename in replace:
                if replace[item.filename] is not None:
                    zout.writestr(item.filename, replace[item.filename])
            else:
                zout.writestr(item, zin.read(item.filename))
        for name, data in replace.items():
            if name not in zin.namelist() and data is not None:
                zout.writestr(name, data)


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):  # unpickling creates the marker folder (and leaves no file handle open)
        return (os.mkdir, (self.marker,))


def test_bad_files_give_clear_errors(tmp_path):
    model, renv = trained("sac")
    good = save_agent(
        model,
        tmp_path / "good.zip",
        agent_config(model, {**renv.settings(), "base_kwargs": {}}, renv.composer.feature_dim, env_kwargs=KW),
    )
    env = raw_env()
    with pytest.raises(ValueError, match="does not exist"):
        load_agent(tmp_path / "missing.zip", env)
    junk = tmp_path / "junk.zip"
    junk.write_bytes(os.urandom(2000))
    with pytest.raises(ValueError, match="not a valid agent file"):
        load_agent(junk, env)
    truncated = tmp_path / "truncated.zip"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(ValueError, match="not a valid agent file|corrupt"):
        load_agent(truncated, env)
    plain = tmp_path / "plain.zip"
    model.save(plain)  # a plain SB3 zip: refused (its data member would be unpickled)
    with pytest.raises(ValueError, match="not an agent saved by rfac-gym"):
        load_agent(plain, env)
    badjson = tmp_path / "badjson.zip"
    _rewrite(good, badjson, {AGENT_CONFIG_NAME: b"{not json"})
    with pytest.raises(ValueError, match="not valid JSON"):
        load_agent(badjson, env)
    # mismatched: the JSON says [32, 32] but the tensors are [16, 16]
    cfg = json.loads(zipfile.ZipFile(good).read(AGENT_CONFIG_NAME))
    cfg["policy_kwargs"]["net_arch"] = [32, 32]
    mismatched = tmp_path / "mismatched.zip"
    _rewrite(good, mismatched, {AGENT_CONFIG_NAME: json.dumps(cfg).encode()})
    with pytest.raises(ValueError, match="do not match"):
        load_agent(mismatched, env)
    # mismatched observation: features changed
    cfg = json.loads(zipfile.ZipFile(good).read(AGENT_CONFIG_NAME))
    cfg["residual"]["features"] = ["error", "phase"]
    wrongobs = tmp_path / "wrongobs.zip"
    _rewrite(good, wrongobs, {AGENT_CONFIG_NAME: json.dumps(cfg).encode()})
    with pytest.raises(ValueError, match="features|observes"):
        load_agent(wrongobs, env)
    cfg = json.loads(zipfile.ZipFile(good).read(AGENT_CONFIG_NAME))
    cfg["algo"] = "dqn"
    wrongalgo = tmp_path / "wrongalgo.zip"
    _rewrite(good, wrongalgo, {AGENT_CONFIG_NAME: json.dumps(cfg).encode()})
    with pytest.raises(ValueError, match="unknown algorithm"):
        load_agent(wrongalgo, env)
    with pytest.raises(ValueError, match=r"\.zip"):
        save_agent(model, tmp_path / "agent.bin", cfg)


def test_loading_never_unpickles(tmp_path):
    model, renv = trained("sac")
    good = save_agent(
        model,
        tmp_path / "good.zip",
        agent_config(model, {**renv.settings(), "base_kwargs": {}}, renv.composer.feature_dim, env_kwargs=KW),
    )
    env = raw_env()
    # a pickle payload in SB3's data member is never read: loading works and runs no code
    marker1 = tmp_path / "pwned-data"
    payload = json.dumps(
        {"observation_space": {":type:": "<class 'x'>", ":serialized:": pickle.dumps(_Evil(str(marker1))).hex()}}
    )
    evil_data = tmp_path / "evil_data.zip"
    _rewrite(good, evil_data, {"data": payload.encode()})
    agent = load_agent(evil_data, env)
    assert not marker1.exists()
    np.testing.assert_array_equal(rollout(agent, raw_env(), 20), rollout(load_agent(good, env), raw_env(), 20))
    # a pickle payload instead of the policy tensors is refused (torch weights_only) and runs no code
    marker2 = tmp_path / "pwned-pth"
    evil_pth = tmp_path / "evil_pth.zip"
    _rewrite(good, evil_pth, {"policy.pth": pickle.dumps(_Evil(str(marker2)), protocol=2)})
    with pytest.raises(ValueError, match="corrupt or do not match"):
        load_agent(evil_pth, env)
    assert not marker2.exists()


def test_bad_arguments():
    model, renv = trained("sac")
    env = raw_env()
    with pytest.raises(TypeError, match="predict"):
        HybridAgent(object(), env)
    with pytest.raises(ValueError, match="features"):
        HybridAgent(model, env, "rfac", features=["error"])
    agent = agent_for(model, renv, env)
    with pytest.raises(ValueError, match="non-finite"):
        agent.predict(np.full(13, np.nan))
    with pytest.raises(ValueError, match="episode_start"):
        agent.predict(np.zeros((2, 13)), episode_start=np.array([True, False, True]))
    with pytest.raises(ValueError, match="unknown sac hyperparameter"):
        build_model("sac", renv, bogus=1)
    with pytest.raises(ValueError, match="unknown algorithm"):
        build_model("dqn", renv)


def test_compare_cli_accepts_an_agent_path(tmp_path, monkeypatch):
    """`rfac-bench compare --policies rfac,path/to/agent.zip`: the harness sends *.zip paths to
    policies.load_agent (set here in case the package does not export it yet)."""
    from eval.cli import main

    model, renv = trained("sac")
    path = save_agent(
        model,
        tmp_path / "agent.zip",
        agent_config(model, {**renv.settings(), "base_kwargs": {}}, renv.composer.feature_dim),
    )
    monkeypatch.setattr(policies, "load_agent", load_agent, raising=False)
    out = tmp_path / "cmp"
    code = main(
        [
            "compare",
            "--policies",
            f"rfac,{path}",
            "--scenario",
            "unmodeled",
            "--set",
            "env.duration=0.3",
            "--set",
            "metrics.transient=0.1",
            "--out",
            str(out),
            "--no-plots",
            "--quiet",
        ]
    )
    assert code == 0
    results = json.loads((out / "results.json").read_text())
    text = json.dumps(results)
    assert "rfac" in text and str(path) in text


# -- plain SB3 zips: ALGO:PATH, tensors only ------------------------------------------------------------------
PLAIN = {
    "sac": {"buffer_size": 10, "policy_kwargs": {"net_arch": [16, 8], "activation_fn": torch.nn.Tanh}},
    "td3": {"buffer_size": 10, "policy_kwargs": {"net_arch": {"pi": [8], "qf": [16]}}},
    "ddpg": {"buffer_size": 10, "policy_kwargs": {"net_arch": [8]}},
    "ppo": {"n_steps": 8, "batch_size": 8, "policy_kwargs": {"net_arch": [8], "activation_fn": torch.nn.ReLU}},
    "a2c": {"n_steps": 8, "use_sde": True, "policy_kwargs": {"net_arch": {"pi": [8], "vf": [4]}}},
}


def plain_zip(tmp_path, algo, learn=0, **kw):
    from policies.hybrid import _sb3_class

    model = _sb3_class(algo)("MlpPolicy", raw_env(), seed=0, device="cpu", **{**PLAIN[algo], **kw})
    if learn:
        model.learn(learn)
    path = tmp_path / f"{algo}-plain.zip"
    model.save(path)  # exactly what an RL Zoo / plain SB3 script writes
    return model, path


def _without(src, dst, names):
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            if item.filename not in names:
                zout.writestr(item, zin.read(item.filename))
    return dst


def _same_actions(a, b, n=20):
    env = raw_env()
    obs, _ = env.reset(seed=3)
    for k in range(n):
        x, _ = a.predict(obs, deterministic=True)
        y, _ = b.predict(obs, deterministic=True)
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        obs, *_ = env.step(x)


@pytest.mark.parametrize("algo", ["sac", "td3", "ddpg", "ppo", "a2c"])
def test_plain_sb3_zip_loads_its_tensors_as_a_policy(tmp_path, algo):
    from eval import harness

    model, path = plain_zip(tmp_path, algo, learn=16 if algo in ("sac", "ppo") else 0)
    env = raw_env()
    agent = harness.resolve_policy(f"{algo}:{path}", env)
    assert agent.name == f"{algo}:{path}" and not hasattr(agent, "phi_hat")
    _same_actions(agent, model)
    # without SB3's data member the architecture comes from the tensors (the activation from the keyword)
    bare = _without(path, tmp_path / "bare.zip", {"data"})
    default = torch.nn.ReLU if algo in ("sac", "td3", "ddpg") else torch.nn.Tanh
    act = PLAIN[algo]["policy_kwargs"].get("activation_fn", default).__name__
    kw = f":activation_fn={act}" if act != default.__name__ else ""  # SB3's default needs no keyword
    _same_actions(harness.resolve_policy(f"{algo}:{bare}{kw}", env), model)


def test_plain_sb3_zip_errors_are_clear(tmp_path):
    from eval import harness
    from policies.hybrid import load_sb3_agent

    model, path = plain_zip(tmp_path, "sac")
    env = raw_env()
    bare = _without(path, tmp_path / "bare.zip", {"data"})
    with pytest.raises(
        ValueError, match=r"do not fit a sac MlpPolicy with net_arch=\[64,64\].*tensors suggest net_arch=\[16,8\]"
    ):
        load_sb3_agent(bare, env, "sac", net_arch=[64, 64])
    with pytest.raises(ValueError, match=r"net_arch=\[64, 64\] is given, but the file says .*\[16, 8\]"):
        load_sb3_agent(path, env, "sac", net_arch=[64, 64])
    with pytest.raises(ValueError, match=r"activation_fn='ReLU' is given, but the file says .*Tanh"):
        load_sb3_agent(path, env, "sac", activation_fn="ReLU")
    with pytest.raises(ValueError, match=r"tensors are those of a sac policy, not ppo"):
        load_sb3_agent(path, env, "ppo")
    with pytest.raises(ValueError, match=r"unknown keyword\(s\) \['gamma'\]"):
        load_sb3_agent(path, env, "sac", gamma=0.9)
    with pytest.raises(ValueError, match="net_arch must be a list"):
        load_sb3_agent(path, env, "sac", net_arch="big")
    junk = tmp_path / "junk.zip"
    junk.write_bytes(os.urandom(500))
    with pytest.raises(ValueError, match="not a valid SB3 model file"):
        load_sb3_agent(junk, env, "sac")
    with pytest.raises(ValueError, match="no policy.pth"):
        load_sb3_agent(_without(path, tmp_path / "nopolicy.zip", {"policy.pth"}), env, "sac")
    from stable_baselines3 import SAC

    SAC("MlpPolicy", gym.make("Pendulum-v1"), buffer_size=10).save(tmp_path / "pendulum.zip")
    with pytest.raises(ValueError, match="observes 3 values but this env gives 13"):
        load_sb3_agent(tmp_path / "pendulum.zip", env, "sac")
    with pytest.raises(ValueError, match="needs the path"):
        harness.parse_agent_spec("sac:")
    # the rfac-gym loader points a plain zip to the way in
    with pytest.raises(ValueError, match=r"not an agent saved by rfac-gym.*sac:"):
        load_agent(path, env)


def test_plain_sb3_zip_is_never_unpickled_unless_asked(tmp_path):
    import base64

    from policies.hybrid import load_sb3_agent

    model, path = plain_zip(tmp_path, "sac")
    marker = tmp_path / "pwned"
    data = json.loads(zipfile.ZipFile(path).read("data"))
    evil = base64.b64encode(pickle.dumps(_Evil(str(marker)))).decode()
    data["policy_kwargs"][":serialized:"] = evil
    data["observation_space"][":serialized:"] = evil
    evil_zip = tmp_path / "evil.zip"
    _rewrite(path, evil_zip, {"data": json.dumps(data).encode()})
    agent = load_sb3_agent(evil_zip, raw_env(), "sac")  # tensors only: nothing in data is unpickled
    assert not marker.exists()
    _same_actions(agent, model)
    with pytest.warns(UserWarning, match="can run arbitrary code"), pytest.raises(ValueError):
        load_sb3_agent(evil_zip, raw_env(), "sac", unsafe_pickle=True)
    assert marker.exists()  # what --unsafe-pickle risks, and why it is never the default
    with pytest.warns(UserWarning, match="unsafe_pickle"):
        _same_actions(load_sb3_agent(path, raw_env(), "sac", unsafe_pickle=True), model)


def test_compare_cli_with_plain_sb3_agents(tmp_path, capsys):
    from eval.cli import main

    _, sac_path = plain_zip(tmp_path, "sac")
    _, ppo_path = plain_zip(tmp_path, "ppo")
    bare = _without(sac_path, tmp_path / "bare.zip", {"data"})
    out = tmp_path / "cmp"
    scen = ["--scenario", "paper", "--set", "env.duration=0.2", "--set", "metrics.transient=0.1"]
    code = main(
        ["compare", "--policies", f"pd,sac:{bare}:net_arch=[16,8]:activation_fn=Tanh,ppo:{ppo_path}", *scen]
        + ["--out", str(out), "--no-plots", "--quiet"]
    )
    err = capsys.readouterr().err
    assert code == 0, err
    labels = [r["policy"] for r in json.loads((out / "results.json").read_text())["results"]]
    assert labels == ["pd", f"sac:{bare}:net_arch=[16,8]:activation_fn=Tanh", f"ppo:{ppo_path}"]
    # a bad one is refused before the run, with every problem listed
    code = main(
        ["compare", "--policies", f"sac:{bare}:net_arch=[4]", f"td3:{sac_path}", *scen, "--out", str(tmp_path / "x")]
    )
    err = capsys.readouterr().err
    assert code == 2 and "2 bad policies" in err and "tensors suggest" in err and "not td3" in err
    assert not (tmp_path / "x").exists()
    code = main(
        ["compare", "--policies", f"sac:{sac_path}", *scen, "--out", str(tmp_path / "u"), "--unsafe-pickle", "--quiet"]
    )
    err = capsys.readouterr().err
    assert code == 0 and "WARNING: --unsafe-pickle" in err


# -- guards and the residual-at-bound metric -------------------------------------------------------------------
class _Constant:
    """A stand-in for an SB3 model: the same residual action for every env, every decision."""

    def __init__(self, action):
        self.action = np.asarray(action, dtype=np.float32)

    def predict(self, features, deterministic=True):
        return np.tile(self.action, (len(features), 1)), None


def test_guards_off_by_default_and_passed_through():
    env = raw_env()
    agent = HybridAgent(_Constant([0.5, -0.5]), env, "rfac")
    assert agent.composer.saturation_guard is False and agent.composer.error_guard is None
    s = agent.settings()
    assert s["saturation_guard"] is False and s["error_guard"] is None
    guarded = HybridAgent(_Constant([0.5, -0.5]), env, "rfac", saturation_guard=True, error_guard=0.05)
    assert guarded.settings()["saturation_guard"] is True and guarded.settings()["error_guard"] == 0.05
    # from rest the motors saturate: the guarded agent commands something else than the unguarded one
    assert not np.array_equal(rollout(guarded, env, 100), rollout(agent, env, 100))
    with pytest.raises(ValueError, match="error_guard"):
        HybridAgent(_Constant([0.0, 0.0]), env, "rfac", error_guard=-1.0)


@pytest.mark.parametrize("base", ["rfac", "none"])
def test_hybrid_with_guards_reproduces_the_training_wrapper(base):
    """Guards on: the agent still takes exactly the wrapper's actions (same composer, same settings)."""
    kw: dict = {"saturation_guard": True, "error_guard": 0.05}
    if base == "none":  # no saturation guard without a base (it would zero the whole command)
        kw = {"error_guard": 0.05, "units": "current", "scale": 1.0}
    model = _Constant([0.7, -0.4])
    renv = residual_env(base if base == "rfac" else None, **kw)
    obs, _ = renv.reset(seed=5)
    wrapper_q = []
    truncated = False
    while not truncated:
        a, _ = model.predict(obs[None])
        obs, _, _, truncated, info = renv.step(a[0])
        wrapper_q.append(info["q"])
    ep = info["residual_episode"]
    env = raw_env()
    agent = agent_for(model, renv, env)
    obs, _ = env.reset(seed=5)
    agent_q = []
    for k in range(200):
        a, _ = agent.predict(obs, episode_start=np.array([k == 0]))
        obs, *_, info = env.step(a)
        agent_q.append(info["q"])
    np.testing.assert_array_equal(np.array(wrapper_q), np.array(agent_q)[9::10])
    assert ep["guarded_fraction"] > 0  # the guards acted
    assert agent.guarded_fraction == ep["guarded_fraction"]
    assert agent.residual_bound_fraction == ep["residual_bound_fraction"] == 0.0


def test_agent_fractions_restart_at_the_episode_start():

    env = raw_env()
    at_bound = HybridAgent(_Constant([1.0, 0.3]), env, "rfac", saturation_guard=True)
    rollout(at_bound, env, 50)
    assert isinstance(at_bound.residual_bound_fraction, float) and at_bound.residual_bound_fraction == 1.0
    assert 0.0 < at_bound.guarded_fraction < 1.0  # from rest: saturated after the first step
    inside = HybridAgent(_Constant([0.5, 0.3]), env, "rfac")
    rollout(inside, env, 50)
    assert inside.residual_bound_fraction == 0.0 and inside.guarded_fraction == 0.0
    # counted since the episode start: two episodes through the harness (reset(), then episode_start=True)
    from eval import lockstep

    scen = {"name": "short", "env": {"duration": 0.05}, "metrics": {"transient": 0.01}}
    agent = HybridAgent(_Constant([0.5, -0.5]), env, "rfac", saturation_guard=True)
    lockstep.run_episode(lambda e: agent, scen, seed=0, label="a")
    first = agent.guarded_fraction
    assert agent.composer.control_steps.tolist() == [50] and agent.composer.guarded_steps[0] > 0
    lockstep.run_episode(lambda e: agent, scen, seed=0, label="a")
    assert agent.composer.control_steps.tolist() == [50] and agent.guarded_fraction == first
    # episode_start alone (no reset) restarts the counters too
    obs, _ = env.reset(seed=0)
    agent.predict(obs, episode_start=np.array([True]))
    assert agent.composer.control_steps.tolist() == [1] and agent.guarded_fraction == 0.0


def test_agent_fractions_per_env():
    env = raw_env()
    agent = HybridAgent(_Constant([-1.0, 0.0]), env, "rfac")
    e1, e2 = raw_env(), raw_env()
    o = np.stack([e1.reset(seed=0)[0], e2.reset(seed=1)[0]])
    for k in range(20):
        a, _ = agent.predict(o, episode_start=np.array([k == 0, k == 0]))
        o = np.stack([e1.step(a[0])[0], e2.step(a[1])[0]])
    frac = agent.residual_bound_fraction
    assert isinstance(frac, np.ndarray) and frac.shape == (2,)
    np.testing.assert_array_equal(frac, [1.0, 1.0])
    np.testing.assert_array_equal(agent.guarded_fraction, [0.0, 0.0])
    # the second env starts a new episode: only its counters restart
    a, _ = agent.predict(o, episode_start=np.array([False, True]))
    np.testing.assert_array_equal(agent.composer.control_steps, [21, 1])


def test_save_load_round_trip_with_guards(tmp_path):
    model, renv = trained("sac", saturation_guard=True, error_guard=0.05)
    env = raw_env()
    agent = agent_for(model, renv, env)
    path = agent.save(tmp_path / "guarded.zip", env_kwargs=KW)
    res = read_agent_config(path)["residual"]
    assert res["saturation_guard"] is True and res["error_guard"] == 0.05
    loaded = load_agent(path, raw_env())
    assert loaded.settings() == agent.settings() == renv.settings()
    assert loaded.composer.saturation_guard is True and loaded.composer.error_guard == 0.05
    np.testing.assert_array_equal(rollout(loaded, raw_env(), 150), rollout(agent, env, 150))
    # the guards matter here (from rest the motors saturate): the same model without them acts differently
    settings = {k: v for k, v in renv.settings().items() if k != "base"}
    off = HybridAgent(model, env, "rfac", **{**settings, "saturation_guard": False, "error_guard": None})
    assert not np.array_equal(rollout(off, env, 150), rollout(agent, env, 150))
    # a file written before the guards existed (no such keys): loads with the guards off
    cfg = json.loads(zipfile.ZipFile(path).read(AGENT_CONFIG_NAME))
    for key in ("saturation_guard", "error_guard"):
        del cfg["residual"][key]
    old = tmp_path / "old.zip"
    _rewrite(path, old, {AGENT_CONFIG_NAME: json.dumps(cfg).encode()})
    legacy = load_agent(old, raw_env())
    assert legacy.composer.saturation_guard is False and legacy.composer.error_guard is None
    np.testing.assert_array_equal(rollout(legacy, raw_env(), 150), rollout(off, env, 150))
    # bad values in the file: a ValueError naming the key
    for key, value in (("error_guard", -0.1), ("error_guard", "big"), ("saturation_guard", "yes")):
        cfg = json.loads(zipfile.ZipFile(path).read(AGENT_CONFIG_NAME))
        cfg["residual"][key] = value
        bad = tmp_path / "bad.zip"
        _rewrite(path, bad, {AGENT_CONFIG_NAME: json.dumps(cfg).encode()})
        with pytest.raises(ValueError, match=key):
            load_agent(bad, raw_env())

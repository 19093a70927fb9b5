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
    from stable_baselines3.common.vec_env import DummyVecEnv

    model, renv = trained(algo, steps=40)  # trained a little: the output layer is not zero any more
    env = raw_env()
    base = policies.make("rfac", env)
    assert not np.array_equal(rollout(agent_for(model, renv, env), env, 100), rollout(base, env, 100))
    zero_init_residual(model)
    agent = agent_for(model, renv, env)
    np.testing.assert_array_equal(rollout(agent, env, 200), rollout(base, env, 200))
    # and through evaluate_policy on a VecEnv (batched observations)
    venv = DummyVecEnv([raw_env])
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
    from stable_baselines3.common.vec_env import DummyVecEnv

    model, renv = trained("sac")
    venv = DummyVecEnv([raw_env, raw_env])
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
    from eval import harness

    model, renv = trained("sac")
    path = str(
        save_agent(
            model,
            tmp_path / "a.zip",
            agent_config(model, {**renv.settings(), "base_kwargs": {}}, renv.composer.feature_dim),
        )
    )
    scen = {"name": "short", "env": {"duration": 0.2}, "metrics": {"transient": 0.1}}
    ep = harness.run_episode(lambda env: load_agent(path, env), scen, seed=0, label="agent")
    assert ep.steps == 200 and np.isfinite(ep.metrics["ee_rms_mm"])
    assert np.all(np.isfinite(ep.trace.data["phi_hat"]))  # the base's estimate is recorded
    old = dict(harness._AGENT_LOADERS)
    try:
        harness.register_agent_loader(".zip", load_agent)
        ep2 = harness.run_episode(path, scen, seed=0)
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

    def __reduce__(self):
        return (open, (self.marker, "w"))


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
    _rewrite(good, evil_pth, {"policy.pth": pickle.dumps(_Evil(str(marker2)))})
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

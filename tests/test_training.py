"""Tests of eval.training: the train() function and `rfac-bench train` (tiny budgets)."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch
from stable_baselines3.common.callbacks import BaseCallback

from eval.training import ALGOS, load_hyperparams, train
from eval.training import runner as training  # where train() calls _callbacks
from policies.hybrid import build_model, load_agent

# a short scenario: 0.3 s episodes (30 residual steps at 100 Hz), metrics after 0.1 s
SCEN = {"name": "short", "base": "unmodeled", "env": {"duration": 0.3}, "metrics": {"transient": 0.1}}
FAST = {"learning_starts": 30, "batch_size": 32, "buffer_size": 2000, "policy_kwargs.net_arch": [16, 16]}
FAST_PPO = {"n_steps": 64, "batch_size": 32, "n_epochs": 1, "policy_kwargs.net_arch": [16, 16]}


def _fast(algo):
    return FAST_PPO if algo == "ppo" else FAST


class StopAt(BaseCallback):
    """Simulates Ctrl-C at a given step."""

    def __init__(self, step):
        super().__init__()
        self.step = step

    def _on_step(self):
        if self.num_timesteps >= self.step:
            raise KeyboardInterrupt
        return True


class ParamsAtStart(BaseCallback):
    def _on_training_start(self):
        self.params = [p.detach().clone() for p in self.model.policy.parameters()]
        self.log_ent_coef = float(self.model.log_ent_coef.detach()) if hasattr(self.model, "log_ent_coef") else None

    def _on_step(self):
        return True


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_smoke_training_run_writes_everything(tmp_path):
    out = tmp_path / "run"
    res = train("sac", "rfac", SCEN, 300, 0, out, hyperparams=FAST, eval_freq=100)
    assert res.num_timesteps == 300 and not res.interrupted
    for name in ("config.json", "last.zip", "best.zip", "evaluations.csv", "trainer_state.json", "last.replay.npz"):
        assert (out / name).is_file(), name
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["status"] == "finished" and cfg["algo"] == "sac" and cfg["base"] == "rfac" and cfg["seed"] == 0
    assert cfg["hyperparams"]["model"]["learning_rate"] == 3e-4  # from sac.toml, resolved
    assert cfg["hyperparams"]["model"]["batch_size"] == 32  # the override
    assert cfg["residual"]["injection"] == "reference" and cfg["scenario"]["env"]["duration"] == 0.3
    assert cfg["scenario"]["env"]["arm"]["coulomb1"] == 0.3  # the full resolved scenario
    evals = _rows(out / "evaluations.csv")
    assert [int(r["timesteps"]) for r in evals] == [0, 100, 200, 300]
    assert [r["timesteps"] for r in res.evaluations] == [0, 100, 200, 300]
    assert res.best["ee_rms_mm"] == min(r["ee_rms_mm"] for r in res.evaluations)
    progress = _rows(out / "logs" / "run1" / "progress.csv")
    keys = set(progress[0])
    for k in (
        "episode/ee_rms_mm",
        "episode/phi_tilde_rms_1",
        "episode/phi_tilde_rms_2",
        "episode/saturation_fraction",
        "eval/ee_rms_mm",
        "train/actor_loss",
    ):
        assert k in keys, k
    assert any(p.name.startswith("events.out.tfevents") for p in (out / "logs" / "run1").iterdir())
    # the first evaluation is the base controller alone (zero-initialised residual)
    from eval.harness import run_episode

    base = run_episode("rfac", training.load_scenario(SCEN), seed=1000, keep_trace=False)
    assert res.evaluations[0]["ee_rms_mm"] == pytest.approx(base.metrics["ee_rms_mm"], rel=1e-12)
    # checkpoints load safely and evaluate like the training evaluation did
    agent = load_agent(out / "last.zip")
    ep = run_episode(
        lambda env: load_agent(out / "last.zip", env), training.load_scenario(SCEN), seed=1000, keep_trace=False
    )
    assert ep.metrics["ee_rms_mm"] == pytest.approx(res.evaluations[-1]["ee_rms_mm"], rel=1e-12)
    assert agent.config["num_timesteps"] == 300


def test_interrupt_saves_and_resume_continues(tmp_path):
    out = tmp_path / "run"
    res = train("sac", "rfac", SCEN, 300, 1, out, hyperparams=FAST, eval_freq=0, callbacks=[StopAt(120)])
    assert res.interrupted and res.num_timesteps == 120
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["status"] == "interrupted" and cfg["num_timesteps"] == 120
    saved = load_agent(out / "last.zip")
    with np.load(out / "last.replay.npz") as data:
        # (the transition of the step interrupted in its callback is not stored)
        assert data["actions"].shape[0] == int(data["pos"]) in (119, 120)
    from stable_baselines3.common.save_util import load_from_zip_file

    _, _, variables = load_from_zip_file(str(out / "last.zip"), load_data=False)
    saved_ent = float(variables["log_ent_coef"].detach())  # set_parameters alone does not restore it
    probe = ParamsAtStart()
    res2 = train(out=out, timesteps=300, resume=True, callbacks=[probe])
    assert res2.num_timesteps == 300 and not res2.interrupted
    # training restarted from the checkpoint's weights and entropy coefficient
    for p, q in zip(probe.params, saved.model.policy.parameters()):
        assert torch.equal(p, q)
    assert saved_ent != 0.0 and probe.log_ent_coef == pytest.approx(saved_ent)
    assert (out / "logs" / "run2" / "progress.csv").is_file()
    with np.load(out / "last.replay.npz") as data:  # the buffer continued from the restored one
        assert data["actions"].shape[0] in (299, 300)
    assert json.loads((out / "config.json").read_text())["status"] == "finished"
    # evaluations: before training (step 0), then the final one; nothing duplicated
    assert [r["timesteps"] for r in res2.evaluations] == [0, 300]


def test_resume_and_out_folder_rules(tmp_path):
    out = tmp_path / "run"
    with pytest.raises(ValueError, match="no checkpoint"):
        train(out=out, resume=True)
    train("sac", "rfac", SCEN, 40, 0, out, hyperparams=FAST, eval_freq=0)
    with pytest.raises(ValueError, match="already holds a training run"):
        train("sac", "rfac", SCEN, 40, 0, out)
    with pytest.raises(ValueError, match="only --timesteps may change"):
        train("td3", out=out, resume=True)
    with pytest.raises(ValueError, match="only --timesteps may change"):
        train(out=out, resume=True, hyperparams={"learning_rate": 1e-3})


@pytest.mark.parametrize("algo, base", [("td3", "pd"), ("ppo", "ctc"), ("sac", "none")])
def test_other_algorithms_and_bases(tmp_path, algo, base):
    res = train(algo, base, SCEN, 70, 0, tmp_path / "run", hyperparams=_fast(algo), eval_freq=0)
    assert res.num_timesteps >= 70
    agent = load_agent(res.last_path)
    assert agent.base_name == base
    if base == "none":
        assert res.config["residual"]["units"] == "current" and agent.composer.injection == "output"
    if base == "ctc":  # model-based: the scenario's nominal model was handed to the base
        assert res.config["base_kwargs"]["model"]["m1"] == pytest.approx(0.6 * 1.2)
    a, _ = agent.predict(np.zeros(13, np.float32))
    assert a.shape == (2,)


def test_cli_train(tmp_path, capsys):
    from eval.cli import main

    out = tmp_path / "cli"
    args = [
        "train",
        "--algo",
        "sac",
        "--base",
        "rfac",
        "--scenario",
        "unmodeled",
        "--set",
        "env.duration=0.3",
        "--set",
        "metrics.transient=0.1",
        "--timesteps",
        "60",
        "--seed",
        "2",
        "--out",
        str(out),
        "--no-progress",
        "--eval-freq",
        "30",
        "--scale",
        "1.5",
        "--rate",
        "50",
        "--hp",
        "learning_starts=20",
        "--hp",
        "batch_size=16",
        "--hp",
        "policy_kwargs.net_arch=[8,8]",
    ]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "before training (base alone)" in text and "best" in text
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["residual"]["scale"] == 1.5 and cfg["residual"]["rate"] == 50.0 and cfg["seed"] == 2
    assert cfg["hyperparams"]["model"]["policy_kwargs"]["net_arch"] == [8, 8]
    assert main(["train", "--out", str(out), "--resume", "--timesteps", "80", "--no-progress"]) == 0
    assert json.loads((out / "config.json").read_text())["num_timesteps"] == 80
    # bad usage: exit code 2 with a message
    assert main(["train", "--out", str(tmp_path / "x"), "--base", "nope", "--timesteps", "10"]) == 2
    assert main(["train", "--out", str(tmp_path / "y"), "--hp", "learning_rat=1", "--timesteps", "10"]) == 2
    assert "unknown sac hyperparameter" in capsys.readouterr().err


def test_cli_interrupt_returns_130(tmp_path, monkeypatch, capsys):
    from eval.cli import main

    real = training._callbacks
    monkeypatch.setattr(training, "_callbacks", lambda trainer, freq: real(trainer, freq) + [StopAt(25)])
    out = tmp_path / "int"
    code = main(
        [
            "train",
            "--scenario",
            "unmodeled",
            "--set",
            "env.duration=0.3",
            "--timesteps",
            "100",
            "--out",
            str(out),
            "--no-progress",
            "--eval-freq",
            "0",
            "--hp",
            "learning_starts=10",
            "--hp",
            "policy_kwargs.net_arch=[8,8]",
            "--hp",
            "batch_size=8",
        ]
    )
    assert code == 130 and "--resume" in capsys.readouterr().err
    assert load_agent(out / "last.zip").config["num_timesteps"] == 25


@pytest.mark.parametrize("algo", ALGOS)
def test_shipped_hyperparameters_build(algo):
    from eval.scenarios import load_scenario
    from policies.residual import ResidualEnv

    scen = load_scenario(SCEN)
    for base, section in (("rfac", "residual"), (None, "scratch")):
        hp = load_hyperparams(algo, "unmodeled")
        env = ResidualEnv(scen.make_env(), base, **hp[section])
        kw = dict(hp["model"])
        kw.pop("policy")
        if "action_noise" in kw:
            kw["action_noise"] = training._action_noise(kw["action_noise"])
        kw.pop("buffer_size", None)
        model = build_model(algo, env, buffer_size=100, **kw) if algo != "ppo" else build_model(algo, env, **kw)
        assert model.observation_space.shape == env.observation_space.shape


def test_hyperparameter_errors(tmp_path):
    with pytest.raises(ValueError, match="unknown sac hyperparameter"):
        load_hyperparams("sac", overrides={"learning_rat": 1.0})
    with pytest.raises(ValueError, match="unknown residual setting"):
        load_hyperparams("sac", overrides=["residual.bogus=1"])
    with pytest.raises(ValueError, match="unknown init setting"):
        load_hyperparams("td3", overrides=["init.bogus=1"])
    with pytest.raises(ValueError, match="unknown algorithm"):
        load_hyperparams("a2c")
    bad = tmp_path / "bad.toml"
    bad.write_text("[defaults]\nx = 1\n")
    with pytest.raises(ValueError, match="unknown table"):
        load_hyperparams("sac", file=bad)
    bad.write_text("[default\n")
    with pytest.raises(ValueError, match="not valid TOML"):
        load_hyperparams("sac", file=bad)
    hp = load_hyperparams("sac", overrides=["policy_kwargs.net_arch=[8, 8]", "gamma=0.9"])
    assert hp["model"]["policy_kwargs"]["net_arch"] == [8, 8] and hp["model"]["gamma"] == 0.9
    with pytest.raises(ValueError, match="timesteps"):
        train(out=tmp_path / "t", timesteps=0)
    with pytest.raises(ValueError, match="unknown base controller"):
        train(base="nope", out=tmp_path / "t2", timesteps=10)

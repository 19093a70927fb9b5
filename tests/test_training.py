"""Tests of eval.training: the train() function and `rfac-bench train` (tiny budgets)."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from stable_baselines3.common.callbacks import BaseCallback

from eval.runs import RunFolderError, lock_output_dir
from eval.training import ALGOS, load_hyperparams, train
from eval.training import runner as training  # where train() calls _callbacks
from policies.hybrid import build_model, load_agent

# a short scenario: 0.3 s episodes (30 residual steps at 100 Hz), metrics after 0.1 s
SCEN = {"name": "short", "base": "unmodeled", "env": {"duration": 0.3}, "metrics": {"transient": 0.1}}
FAST = {"learning_starts": 30, "batch_size": 32, "buffer_size": 2000, "policy_kwargs.net_arch": [16, 16]}
# (n_steps divides the 70 steps of test_other_algorithms_and_bases: PPO trains whole rollouts only)
FAST_PPO = {"n_steps": 35, "batch_size": 35, "n_epochs": 1, "policy_kwargs.net_arch": [16, 16]}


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
    from eval.lockstep import run_episode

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
            "--set",
            "metrics.transient=0.1",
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


# -- the step budget -----------------------------------------------------------------------------------
class FakeBar:
    """Stands in for SB3's tqdm progress bar: records its total and the steps it was advanced by."""

    bars: list[FakeBar] = []

    def __init__(self, total):
        self.total, self.n = total, 0
        FakeBar.bars.append(self)

    def update(self, k):
        self.n += k

    def refresh(self):
        pass

    def close(self):
        pass


def test_ppo_budget_must_be_whole_rollouts(tmp_path, capsys):
    from eval.cli import main
    from eval.training.hyperparams import check_budget

    out = tmp_path / "ppo"
    with pytest.raises(ValueError, match=r"--timesteps 600 is not a whole number of PPO rollouts") as err:
        train("ppo", "rfac", SCEN, 600, 0, out, hyperparams={"n_steps": 2048, "batch_size": 64})
    msg = str(err.value)
    assert "n_steps * n_envs = 2048 * 1 = 2048" in msg and "would train 2048 steps" in msg
    assert "--timesteps 2048" in msg and "--hp n_steps=600 --hp batch_size=60" in msg
    assert not out.exists()  # refused before anything was written
    args = ["train", "--algo", "ppo", "--timesteps", "600", "--out", str(out), "--no-progress"]
    assert main([*args, "--hp", "n_steps=2048", "--hp", "batch_size=64"]) == 2
    err_text = capsys.readouterr().err
    assert "--timesteps 600" in err_text and "2048" in err_text and "--hp n_steps=" in err_text
    assert not out.exists()
    # the shipped ppo.toml fits the default budget of `rfac-bench train` (--timesteps 100000)
    assert check_budget("ppo", load_hyperparams("ppo")["model"], 100_000) == []


def test_ppo_trains_exactly_the_budget_and_the_progress_bar_says_so(tmp_path, monkeypatch):
    import stable_baselines3.common.callbacks as sb3_callbacks

    monkeypatch.setattr(sb3_callbacks, "tqdm", FakeBar)
    FakeBar.bars.clear()
    hp = {"n_steps": 64, "batch_size": 32, "n_epochs": 1, "policy_kwargs.net_arch": [8, 8]}
    out = tmp_path / "ppo"
    res = train("ppo", "rfac", SCEN, 128, 0, out, hyperparams=hp, eval_freq=0, progress_bar=True)
    assert res.num_timesteps == 128 and FakeBar.bars[-1].total == 128 and FakeBar.bars[-1].n == 128
    # interrupted within a rollout, a resume must still end on a whole rollout
    out2 = tmp_path / "ppo2"
    res = train("ppo", "rfac", SCEN, 128, 0, out2, hyperparams=hp, eval_freq=0, callbacks=[StopAt(100)])
    assert res.interrupted and res.num_timesteps == 100
    with pytest.raises(ValueError, match="leaves 156 steps to train after the 100 already trained") as err:
        train(out=out2, timesteps=256, resume=True)
    assert "use --timesteps 228 or 292" in str(err.value) and "--hp" not in str(err.value)  # resume takes no --hp
    res = train(out=out2, timesteps=228, resume=True, progress_bar=True)
    assert res.num_timesteps == 228 and FakeBar.bars[-1].total == 128 and FakeBar.bars[-1].n == 128


def test_off_policy_budget_rules(tmp_path, monkeypatch):
    import stable_baselines3.common.callbacks as sb3_callbacks

    out = tmp_path / "sac"
    with pytest.raises(ValueError, match=r"--timesteps 50 is not a whole number of SAC collection rounds") as err:
        train("sac", "rfac", SCEN, 50, 0, out, hyperparams={**FAST, "train_freq": 4})
    assert "train_freq = 4" in str(err.value) and "--timesteps 48 or 52" in str(err.value)
    assert not out.exists()
    # learning_starts >= the budget: SB3 would never take a gradient step; warned before training
    monkeypatch.setattr(sb3_callbacks, "tqdm", FakeBar)
    with pytest.warns(UserWarning, match=r"learning_starts = 40 >= --timesteps 40: .* never learns"):
        res = train(
            "sac", "rfac", SCEN, 40, 0, out, hyperparams={**FAST, "learning_starts": 40}, eval_freq=0, progress_bar=True
        )
    assert res.num_timesteps == 40 and FakeBar.bars[-1].total == 40 and FakeBar.bars[-1].n == 40
    assert json.loads((out / "trainer_state.json").read_text())["n_updates"] == 0
    with pytest.warns(UserWarning, match="whole episodes"):
        train(
            "td3",
            "rfac",
            SCEN,
            40,
            0,
            tmp_path / "td3",
            hyperparams={**FAST, "train_freq": [1, "episode"]},
            eval_freq=0,
        )


@pytest.mark.parametrize(
    "algo, key, value, match",
    [
        ("sac", "learning_rate", "abc", r"learning_rate = 'abc' \(str\): sac expects a number"),
        ("sac", "batch_size", 32.5, r"batch_size = 32.5 \(float\): sac expects an integer"),
        ("ppo", "n_steps", "64", r"n_steps = '64' \(str\): ppo expects an integer"),
        ("sac", "gamma", 1.5, r"gamma = 1.5: must be in \[0, 1\]"),
        ("sac", "learning_starts", -1, r"learning_starts = -1: must be >= 0"),
        ("td3", "train_freq", [1, "epoch"], r"train_freq = \[1, 'epoch'\]: unit must be"),
        ("ppo", "batch_size", 1, r"batch_size = 1: must be >= 2"),
        ("sac", "ent_coef", "automatic", r"ent_coef = 'automatic'"),
        ("sac", "policy_kwargs.net_arch", "big", r"policy_kwargs.net_arch = 'big'"),
        ("sac", "policy_kwargs.activation_fn", "Swish", r"policy_kwargs.activation_fn must be one of"),
        ("sac", "policy_kwargs.bogus", 1, r"cannot build the sac model .*bogus"),
        ("td3", "action_noise.sigma", -0.1, r"action_noise: .*sigma must be > 0"),
        ("td3", "init.log_std_bias", -1.0, r"init.log_std_bias applies to SAC only"),
        ("sac", "init.zero_init", "yes", r"init.zero_init = 'yes'"),
        ("sac", "residual.rate", "fast", r"\[residual\].*rate must be a number"),
        ("sac", "residual.scale", -1.0, r"\[residual\].*scale must be a positive number"),
    ],
)
def test_bad_hyperparameter_values_fail_before_training(tmp_path, algo, key, value, match):
    out = tmp_path / "run"
    with pytest.raises(ValueError, match=match):
        train(
            algo,
            "rfac",
            SCEN,
            64,
            0,
            out,
            hyperparams={**_fast(algo), "n_steps": 32, key: value} if algo == "ppo" else {**_fast(algo), key: value},
        )
    assert not out.exists()  # nothing written: no folder, no config.json, no checkpoint


def test_cli_bad_hyperparameter_value_exits_2_naming_the_key(tmp_path, capsys):
    from eval.cli import main

    out = tmp_path / "cli"
    assert main(["train", "--out", str(out), "--timesteps", "10", "--hp", "learning_rate=abc"]) == 2
    assert "learning_rate = 'abc'" in capsys.readouterr().err and not out.exists()
    assert main(["train", "--out", str(out), "--timesteps", "10", "--hp", "policy_kwargs.net_arch=[0]"]) == 2
    assert "policy_kwargs.net_arch" in capsys.readouterr().err


def test_empty_after_transient_window_is_warned_before_training(tmp_path):
    scen = {"name": "short", "base": "unmodeled", "env": {"duration": 0.3}}  # transient: one period, 1.57 s
    with pytest.warns(RuntimeWarning, match="after-transient window is empty") as record:
        res = train("sac", "rfac", scen, 40, 0, tmp_path / "run", hyperparams=FAST, eval_freq=0)
    # once by train() before training, saying what it means for the run; then by the harness's evaluations
    assert "no best.zip will be written" in str(record[0].message) and record[0].filename == __file__
    assert res.best_path is None and not (tmp_path / "run" / "best.zip").exists()


# -- the run folder ------------------------------------------------------------------------------------
class TryToShare(BaseCallback):
    """While training, a second train() on the same folder, as a second process would."""

    def __init__(self, out):
        super().__init__()
        self.out, self.errors = out, {}

    def _on_step(self):
        if self.num_timesteps == 20 and not self.errors:
            for name, kwargs in (
                ("resume", {"out": self.out, "timesteps": 60, "resume": True}),
                ("new", {"algo": "sac", "scenario": SCEN, "timesteps": 60, "out": self.out, "hyperparams": FAST}),
            ):
                try:
                    train(**kwargs)
                except ValueError as exc:
                    self.errors[name] = exc
        return True


def test_run_folder_refused_and_locked_while_training(tmp_path):
    out = tmp_path / "run"
    probe = TryToShare(out)
    res = train("sac", "rfac", SCEN, 40, 0, out, hyperparams=FAST, eval_freq=0, callbacks=[probe])
    assert isinstance(probe.errors["resume"], RunFolderError) and "in use by another" in str(probe.errors["resume"])
    assert "already holds a training run" in str(probe.errors["new"])
    assert res.num_timesteps == 40 and json.loads((out / "config.json").read_text())["status"] == "finished"
    # the refusal names the folder and says how to resume
    with pytest.raises(ValueError, match="already holds a training run") as err:
        train("sac", "rfac", SCEN, 40, 0, out)
    assert repr(str(out)) in str(err.value) and f"rfac-bench train --out {out} --resume" in str(err.value)


def test_run_folder_locked_by_another_process(tmp_path, capsys):
    from eval.cli import main

    out = tmp_path / "run"
    out.mkdir()
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys\nfrom eval.runs import lock_output_dir\nwith lock_output_dir(sys.argv[1]):"
            "\n    print('locked', flush=True)\n    sys.stdin.read()",
            str(out),
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        cwd=Path(__file__).resolve().parent.parent,
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(RunFolderError, match="in use by another rfac-bench process"):
            train("sac", "rfac", SCEN, 40, 0, out, hyperparams=FAST, eval_freq=0)
        assert main(["train", "--out", str(out), "--timesteps", "40", "--hp", "learning_starts=10"]) == 2
        assert "in use by another" in capsys.readouterr().err
        assert not (out / "config.json").exists()
    finally:
        holder.stdin.close()
        holder.wait(timeout=60)
        holder.stdout.close()
    with lock_output_dir(out):  # released when the holder exits
        pass


def _seed_kwargs():
    return dict(algo="sac", base="rfac", scenario=SCEN, timesteps=60, hyperparams=FAST, eval_freq=30, tensorboard=False)


def test_training_seeds_aggregate_and_resume(tmp_path):
    from eval.training.seeds import train_seeds

    info = train_seeds([0, 1], tmp_path / "seeds", engine="serial", **_seed_kwargs())
    assert [r["seed"] for r in info["rows"]] == [0, 1] and not any(r["error"] for r in info["rows"])
    for s in (0, 1):
        assert (tmp_path / "seeds" / f"seed-{s}" / "config.json").is_file()
    last = [r["last.ee_rms_mm"] for r in info["rows"]]
    agg = info["aggregate"]["last.ee_rms_mm"]
    assert agg["n"] == 2 and agg["mean"] == pytest.approx(sum(last) / 2)
    # two seeds are too few for an interval (eval.stats.MIN_N): their range, and seeds.md says so
    assert math.isnan(agg["low"]) and agg["min"] == min(last) and agg["max"] == max(last)
    assert "2 seeds are too few for an interval" in (tmp_path / "seeds" / "seeds.md").read_text()
    again = train_seeds([0, 1], tmp_path / "seeds", engine="serial", **_seed_kwargs())  # resumes: nothing to train
    assert [r["last.ee_rms_mm"] for r in again["rows"]] == last
    with pytest.raises(ValueError, match="distinct integers"):
        train_seeds([0, 0], tmp_path / "x", engine="serial", **_seed_kwargs())
    with pytest.raises(ValueError, match="sets \\['seed'\\] itself"):
        train_seeds([0], tmp_path / "x", engine="serial", seed=3, **_seed_kwargs())


def test_training_seeds_on_ray_equal_serial(tmp_path):
    pytest.importorskip("ray")
    from eval.training.seeds import train_seeds

    serial = train_seeds([3, 4], tmp_path / "serial", engine="serial", **_seed_kwargs())
    on_ray = train_seeds([3, 4], tmp_path / "ray", engine="ray", jobs=2, **_seed_kwargs())
    assert on_ray["engine"] == "ray"
    for a, b in zip(serial["rows"], on_ray["rows"]):
        assert a["last.ee_rms_mm"] == pytest.approx(b["last.ee_rms_mm"], rel=1e-9)


def test_cli_train_seeds(tmp_path, capsys):
    from eval.cli import main

    base = [
        "train",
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
        "--eval-freq",
        "30",
        "--no-tensorboard",
        "--hp",
        "learning_starts=30",
        "--hp",
        "batch_size=32",
        "--hp",
        "buffer_size=2000",
    ]
    code = main([*base, "--seeds", "0", "1", "--engine", "serial", "--out", str(tmp_path / "c")])
    out = capsys.readouterr()
    assert code == 0, out.err
    assert "Training seeds 0, 1" in out.out and "| last |" in out.out
    # the same options again: the finished seeds are reused; other options on that folder are refused, named
    assert main([*base, "--seeds", "0", "1", "--engine", "serial", "--out", str(tmp_path / "c")]) == 0
    capsys.readouterr()
    other = [*base, "--seeds", "0", "1", "--engine", "serial", "--out", str(tmp_path / "c"), "--algo", "td3"]
    assert main(other) == 2
    err = capsys.readouterr().err
    assert "another configuration" in err and "algo: None there, 'td3' now" in err, err
    assert main([*base, "--seeds", "0", "--seed", "1", "--out", str(tmp_path / "d")]) == 2
    assert "not both" in capsys.readouterr().err
    assert main([*base, "--jobs", "2", "--out", str(tmp_path / "e")]) == 2
    assert "apply to --seeds" in capsys.readouterr().err


# -- training on a suite: domain randomisation, a validation split, a held-out test suite ----------------------
def _suite(name, seed, members):
    return {
        "name": name,
        "seed": seed,
        "base": "paper",
        "duration": 0.3,
        "transient": 0.1,
        "members": [{"name": n, "overrides": o} for n, o in members],
    }


TRAIN_SUITE = _suite(
    "tiny-train",
    0,
    [
        ("paper", {}),
        ("slow", {"env.omega": 3.0}),
        ("payload", {"env.arm.payload": 0.2}),
        ("noisy", {"env.qd_noise_std": 0.01}),
    ],
)
TEST_SUITE = _suite(
    "tiny-test",
    1,
    [
        ("small", {"env.omega": 2.0, "env.circle_radius": 0.08, "env.circle_center": [0.3, 0.05]}),
        ("large", {"env.omega": 1.5, "env.circle_radius": 0.17, "env.circle_center": [0.15, 0.22]}),
    ],
)


def test_split_suite_is_seeded_disjoint_and_checked():
    from eval.suites import load_suite
    from eval.training.envs import split_suite

    suite = load_suite(TRAIN_SUITE)
    a, b = split_suite(suite, 2, 0), split_suite(suite, 2, 0)
    assert (a.train, a.validation) == (b.train, b.validation)
    assert len(a.validation) == 2 and set(a.train).isdisjoint(a.validation)
    assert sorted(a.train + a.validation) == sorted(suite.names())
    assert [m.name for m in a.members("validation")] == list(a.validation)
    splits = {split_suite(suite, 1, s).validation for s in range(20)}
    assert len(splits) > 1  # the split seed changes the split
    for bad in (0, 4, 1.5, True):
        with pytest.raises(ValueError, match="validation must be an integer from 1 to 3"):
            split_suite(suite, bad)


def test_suite_env_draws_a_member_per_episode_from_its_seed():
    from eval.suites import load_suite
    from eval.training.envs import SuiteResidualEnv

    scens = [m.scenario for m in load_suite(TRAIN_SUITE).members]
    residual = load_hyperparams("sac")["residual"]

    def draws(seed):
        env = SuiteResidualEnv(scens, "rfac", residual, None)
        names = []
        obs, info = env.reset(seed=seed)
        names.append(info["scenario"])
        for _ in range(11):
            obs, info = env.reset()
            names.append(info["scenario"])
        step = env.step(np.zeros(2, dtype=np.float32))
        assert step[4]["scenario"] == names[-1]
        assert env.observation_space.contains(obs)
        env.close()
        return names

    first = draws(5)
    assert first == draws(5)  # the same seed gives the same episodes
    assert first != draws(6)
    assert set(first) == {s.name for s in scens}  # every member is drawn (12 episodes, 4 members)


@pytest.fixture(scope="module")
def suite_run(tmp_path_factory):
    """One tiny SAC run on TRAIN_SUITE (2 training, 2 validation members) scored on TEST_SUITE."""
    out = tmp_path_factory.mktemp("suite") / "suite-run"
    res = train(
        "sac",
        "rfac",
        None,
        60,
        0,
        out,
        hyperparams=FAST,
        eval_freq=30,
        tensorboard=False,
        suite=TRAIN_SUITE,
        validation=2,
        test_suite=TEST_SUITE,
    )
    return res, out


def test_train_on_a_suite_selects_on_validation_and_scores_on_the_test_suite(suite_run):
    from eval.lockstep import run_episode
    from eval.suites import load_suite

    res, out = suite_run
    cfg = json.loads((out / "config.json").read_text())
    split = cfg["suite"]
    assert split["name"] == "tiny-train" and len(split["validation"]) == 2 and len(split["train"]) == 2
    assert cfg["base_kwargs"] == {} and cfg["status"] == "finished"
    # the evaluations use the validation members only: before training the residual is zero, so the first
    # evaluation is the base alone, averaged over the validation members with their own seeds
    suite = load_suite(TRAIN_SUITE)
    val = [suite.member(n) for n in split["validation"]]
    alone = [run_episode("rfac", m.scenario, seed=m.seed, keep_trace=False).metrics["ee_rms_mm"] for m in val]
    assert res.evaluations[0]["ee_rms_mm"] == pytest.approx(np.mean(alone), rel=1e-12)
    # the test suite: every member, the agent file and the base alone; nothing from the test suite was trained on
    test = json.loads((out / "test.json").read_text())
    assert res.test is not None and test["suite"] == "tiny-test" and test["checkpoint"] == "best.zip"
    pairs = {(r["policy"], r["member"]) for r in test["rows"]}
    assert pairs == {(p, m) for p in ("sac+rfac", "rfac alone") for m in ("small", "large")}
    tests = load_suite(TEST_SUITE)
    for r in test["rows"]:
        if r["policy"] == "rfac alone":
            m = tests.member(r["member"])
            ref = run_episode("rfac", m.scenario, seed=m.seed, keep_trace=False).metrics
            assert r["ee_rms_mm"] == pytest.approx(ref["ee_rms_mm"], rel=1e-12)
        else:
            assert 0.0 <= r["residual_bound_fraction"] <= 1.0
    assert "tiny-test" in (out / "test.md").read_text()
    # a resumed finished run keeps its test result
    again = train(out=out, resume=True, timesteps=60)
    assert again.test == res.test


def test_suite_run_refuses_bad_combinations_before_writing(tmp_path):
    out = tmp_path / "x"
    with pytest.raises(ValueError, match="not both"):
        train("sac", "rfac", "paper", 60, 0, out, suite=TRAIN_SUITE, test_suite=TEST_SUITE)
    overlapping = _suite("near", 2, [("paper-like", {"env.omega": 4.1})])
    with pytest.raises(ValueError, match="overlap"):
        train("sac", "rfac", None, 60, 0, out, suite=TRAIN_SUITE, test_suite=overlapping)
    with pytest.raises(ValueError, match="validation must be an integer"):
        train("sac", "rfac", None, 60, 0, out, suite=TRAIN_SUITE, test_suite=TEST_SUITE, validation=4)
    with pytest.raises(ValueError, match="does not exist"):
        train("sac", str(tmp_path / "missing.toml"), "paper", 60, 0, out)
    assert not out.exists()


def test_tuned_policy_file_as_base(tmp_path):
    from eval.policy_files import write_tuned

    f = write_tuned(tmp_path / "tuned-rfac.toml", "rfac", {"kp": 400.0, "kv": 40.0}, {"suite": "x"})
    out = tmp_path / "run"
    res = train("sac", str(f), SCEN, 60, 0, out, hyperparams=FAST, eval_freq=0, base_kwargs={"a": 50.0})
    cfg = res.config
    assert cfg["base"] == "rfac" and cfg["base_file"] == str(f)
    assert {k: cfg["base_kwargs"][k] for k in ("kp", "kv", "a")} == {"kp": 400.0, "kv": 40.0, "a": 50.0}
    assert np.allclose(np.reshape(load_agent(out / "last.zip").base.kp, -1), 400.0)  # the agent file keeps them


def test_cli_train_on_a_suite(tmp_path, capsys):
    from eval.cli import main

    (tmp_path / "train.json").write_text(json.dumps(TRAIN_SUITE))
    (tmp_path / "test.json").write_text(json.dumps(TEST_SUITE))
    common = ["train", "--timesteps", "60", "--eval-freq", "30", "--no-tensorboard", "--no-progress"]
    hp = ["--hp", "learning_starts=30", "--hp", "batch_size=32", "--hp", "buffer_size=2000"]
    out = tmp_path / "run"
    code = main(
        [*common, *hp, "--suite", str(tmp_path / "train.json"), "--test-suite", str(tmp_path / "test.json")]
        + ["--validation", "1", "--out", str(out)]
    )
    text = capsys.readouterr()
    assert code == 0, text.err
    assert "suite tiny-train (3 members; validation:" in text.out and "Test suite 'tiny-test'" in text.out
    assert (out / "test.md").is_file() and (out / "base.toml").is_file()
    assert main([*common, "--validation", "1", "--out", str(tmp_path / "x")]) == 2
    assert "apply to training on a suite" in capsys.readouterr().err
    bad = [*common, "--suite", str(tmp_path / "train.json"), "--scenario", "paper", "--out", str(tmp_path / "y")]
    assert main(bad) == 2 and "not both" in capsys.readouterr().err


def test_checkpoint_rule_max_error_within_the_base_on_every_validation_member(suite_run, tmp_path):
    from types import SimpleNamespace

    from eval.training.evaluation import _within_base_max

    run = SimpleNamespace(cfg={"eval": {"max_error_tolerance": 0.1}}, base="rfac", base_max_mm=[1.0, 2.0])
    assert _within_base_max(run, [1.1, 2.2])  # exactly 1.1 x on both
    assert not _within_base_max(run, [1.0, 2.21])  # one member above
    assert not _within_base_max(run, [float("nan"), 1.0])
    run.cfg["eval"]["max_error_tolerance"] = None
    assert _within_base_max(run, [5.0, 5.0])  # the rule off
    # in a suite run: the first evaluation is the base alone (zero residual), so its max errors are the reference
    res, out = suite_run
    first = res.evaluations[0]
    assert res.config["eval"]["max_error_tolerance"] == 0.1 and first["safe"] and first["best"]
    assert len(first["member_max_mm"]) == 2
    for row in res.evaluations:
        assert row["best"] <= row["safe"]  # never best without being safe
    assert "safe" in _rows(out / "evaluations.csv")[0]
    with pytest.raises(ValueError, match="max_error_tolerance must be"):
        train(
            "sac", "rfac", None, 60, 0, tmp_path / "x", suite=TRAIN_SUITE, test_suite=TEST_SUITE, max_error_tolerance=-1
        )


def test_suite_run_on_a_model_based_base_scores_its_agent_file(tmp_path):
    out = tmp_path / "ctc"
    res = train(
        "sac",
        "ctc",
        None,
        60,
        0,
        out,
        hyperparams=FAST,
        eval_freq=0,
        tensorboard=False,
        suite=TRAIN_SUITE,
        validation=1,
        test_suite=TEST_SUITE,
    )
    assert "model" not in res.config["base_kwargs"]  # each member gives its own in training
    assert load_agent(out / "best.zip").config["residual"]["base_kwargs"]["model"]  # the file keeps one
    assert {r["policy"] for r in res.test["rows"]} == {"sac+ctc", "ctc alone"}

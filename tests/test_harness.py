"""The harness: recorded traces, metrics from them, policies by name/object/factory/path, parallel runs,
crash isolation, interruption and resume (short horizons)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from eval import runs
from eval.evaluation import evaluate
from eval.harness import EpisodeError, parse_policy_spec, register_agent_loader, resolve_policy
from eval.lockstep import run_episode
from eval.metrics import episode_metrics
from eval.results import Results
from eval.scenarios import load_scenario
from rfac_gym import ArmParams

TAU_MAX = ArmParams().tau_max
SHORT = {"name": "short", "base": "paper", "env": {"duration": 0.3}, "metrics": {"transient": 0.1}}


class JointPD:
    """A tiny model-free policy with SB3's predict (kept here so the harness tests do not depend on
    the controllers)."""

    def __init__(
        self,
        name: str = "joint-pd",
        phi_hat: float | None = None,
        fail_at: int | None = None,
        interrupt_at: int | None = None,
    ):
        self.name = name
        self.calls = 0
        self._phi = phi_hat
        self.fail_at, self.interrupt_at = fail_at, interrupt_at

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        self.calls += 1
        if self.fail_at is not None and self.calls > self.fail_at:
            raise RuntimeError("simulated controller crash")
        if self.interrupt_at is not None and self.calls > self.interrupt_at:
            raise KeyboardInterrupt
        o = np.asarray(obs, dtype=np.float64)
        e, ed = o[0:2] - o[4:6], o[2:4] - o[6:8]
        tau = np.array([0.44, 0.22]) * (o[8:10] - 10.0 * ed - 100.0 * e)
        if self._phi is not None:
            self.phi_hat = np.array([self._phi, -self._phi])  # appears only after the first call
        return np.clip(tau / TAU_MAX, -1, 1).astype(np.float32), state


def test_trace_is_aligned_and_metrics_follow_from_it():
    scen = load_scenario(SHORT)
    ep = run_episode(JointPD(), scen, seed=0)
    tr = ep.trace
    assert ep.steps == len(tr) == 300 and ep.policy == "joint-pd"
    np.testing.assert_allclose(tr.t, 0.001 * np.arange(1, 301))
    # the reference evaluated by the harness is the env's: q_error (from info) == q - q_d
    np.testing.assert_allclose(tr.q_error, tr.q - tr.q_d, atol=1e-12)
    np.testing.assert_allclose(tr.ee_error, np.linalg.norm(tr.ee - tr.ee_d, axis=1), atol=1e-12)
    # the applied current is the clipped action times i_max, and phi = tau - qdd
    np.testing.assert_allclose(tr.current, np.clip(tr.action, -1, 1) * np.asarray(tr.meta["i_max"]), rtol=1e-6)
    qdd = np.diff(np.vstack([[0.0, 0.0], tr.qd]), axis=0) / 0.001
    np.testing.assert_allclose(tr.phi, tr.tau - qdd, atol=1e-9)
    m = episode_metrics(
        tr.t,
        tr.ee_error,
        tr.q_error,
        tr.phi,
        tr.phi_hat,
        tr.current,
        tr.saturated,
        tr.compute_s,
        transient=0.1,
        final_window=scen.period,
        model_term=tr.model_term,
        model_term_ref=tr.model_term_ref,
    )
    for k, v in m.items():
        np.testing.assert_equal(ep.metrics[k], v)
    assert all(math.isnan(v) for v in ep.metrics["phi_tilde_rms"])  # no estimate -> NaN
    assert ep.metrics["compute_us"] > 0 and np.all(tr.compute_s > 0)
    np.testing.assert_allclose(tr.meta["ee0"], [0.5, 0.0], atol=1e-12)


def test_phi_hat_is_read_after_every_predict():
    ep = run_episode(JointPD(phi_hat=0.5), SHORT, seed=0)
    tr = ep.trace
    assert np.all(tr.phi_hat[:, 0] == 0.5)  # also the first step (the attribute appears during predict)
    sel = tr.t > 0.1
    expect = np.sqrt(np.mean((0.5 - tr.phi[sel, 0]) ** 2))
    assert ep.metrics["phi_tilde_rms"][0] == pytest.approx(expect)


def test_seeds_change_noise_and_same_seed_repeats():
    noisy = load_scenario("paper-noisy", overrides=["env.duration=0.2", "metrics.transient=0.05"])
    a = run_episode(JointPD(), noisy, seed=1).metrics["ee_rms_mm"]
    b = run_episode(JointPD(), noisy, seed=1).metrics["ee_rms_mm"]
    c = run_episode(JointPD(), noisy, seed=2).metrics["ee_rms_mm"]
    assert a == b and a != c


def _row_of(folder, label, seed):
    """The table row of one episode in a run folder's store (None: not finished), and its trace file."""
    import pandas as pd

    digest = json.loads((folder / "run.json").read_text())["digest"]
    key = runs.episode_key(label, seed, digest)
    frames = [pd.read_parquet(p) for p in sorted((folder / "chunks").glob("*.parquet"))]
    rows = [r for df in frames for r in df.to_dict("records") if r["key"] == key]
    return (rows[0] if rows else None), runs.trace_path(folder, key)


def test_crash_of_one_episode_loses_nothing(tmp_path):
    def crashing(env):
        return JointPD(name="crasher", fail_at=100)

    crashing.name = "crasher"
    res = evaluate([JointPD(), crashing], SHORT, seeds=2, out=tmp_path, save_traces="all")
    assert res["joint-pd"].failed_seeds == [] and len(res["joint-pd"].episodes) == 2
    assert res["crasher"].failed_seeds == [0, 1] and res["crasher"].episodes == []
    assert "simulated controller crash" in next(iter(res.info["errors"].values()))
    for s in (0, 1):
        row, trace = _row_of(tmp_path, "joint-pd", s)
        assert row is not None and not isinstance(row["error"], str) and trace.is_file()
        row, trace = _row_of(tmp_path, "crasher", s)  # a failed episode keeps its traceback in the table
        assert "simulated controller crash" in row["error"] and not trace.is_file()
    assert isinstance(EpisodeError("x", 0, "tb"), RuntimeError)


def test_interrupt_then_resume_skips_finished_episodes(tmp_path):
    a = JointPD(name="A")
    b = JointPD(name="B", interrupt_at=450)  # seed 0 (300 calls) finishes, seed 1 is interrupted
    with pytest.raises(KeyboardInterrupt):
        evaluate([a, b], SHORT, seeds=2, out=tmp_path, chunk=1)  # one episode per chunk: each saved as it ends
    assert a.calls == 600
    for name, seed in (("A", 0), ("A", 1), ("B", 0)):
        assert _row_of(tmp_path, name, seed)[0] is not None
    assert _row_of(tmp_path, "B", 1)[0] is None
    partial = json.loads((tmp_path / "results.json").read_text())
    assert partial["info"]["interrupted"] is True
    assert {r["policy"]: r["n_episodes"] for r in partial["results"]} == {"A": 2, "B": 1}
    first = sorted((tmp_path / "chunks").glob("*.parquet"))
    stamps = {p.name: p.stat().st_mtime_ns for p in first}

    a2, b2 = JointPD(name="A"), JointPD(name="B")
    res = evaluate([a2, b2], SHORT, seeds=2, out=tmp_path, resume=True, chunk=1)
    assert a2.calls == 0 and b2.calls == 300  # only B seed 1 ran
    assert all(p.stat().st_mtime_ns == stamps[p.name] for p in first)  # finished chunks untouched
    assert [len(p.episodes) for p in res.policies] == [2, 2]
    # resumed episodes carry their traces from disk
    assert res["A"].episodes[0].get_trace() is not None
    fresh = evaluate([JointPD(name="A")], SHORT, seeds=2)
    assert res["A"].metrics["ee_rms_mm"] == pytest.approx(fresh["A"].metrics["ee_rms_mm"])


def test_resume_refuses_a_folder_of_another_scenario(tmp_path):
    evaluate([JointPD()], SHORT, seeds=1, out=tmp_path)
    other = {**SHORT, "env": {"duration": 0.3, "omega": 3.0}}
    with pytest.raises(ValueError, match="different scenario"):
        evaluate([JointPD()], other, seeds=1, out=tmp_path, resume=True)


def test_bad_arguments():
    with pytest.raises(ValueError, match="seeds"):
        evaluate([JointPD()], SHORT, seeds=0)
    with pytest.raises(ValueError, match="distinct"):
        evaluate([JointPD()], SHORT, seeds=[1, 1])
    with pytest.raises(ValueError, match="jobs"):
        evaluate([JointPD()], SHORT, jobs=0)
    with pytest.raises(ValueError, match="resume"):
        evaluate([JointPD()], SHORT, resume=True)
    with pytest.raises(ValueError, match="distinct"):
        evaluate([JointPD(), JointPD()], SHORT)


def test_parse_policy_spec():
    assert parse_policy_spec("rfac") == ("rfac", {})
    assert parse_policy_spec("rfac:order=2:a=60.5") == ("rfac", {"order": 2, "a": 60.5})
    assert parse_policy_spec("ctc:model=true") == ("ctc", {"model": "true"})
    assert parse_policy_spec("ctc:model=runs/id.json") == ("ctc", {"model": "runs/id.json"})
    with pytest.raises(ValueError, match="key=value"):
        parse_policy_spec("rfac:order")
    # module:Class[:key=value] names a class by its import path
    assert parse_policy_spec("mypkg.smc:SMC:lam=30:k=[1,2]") == ("mypkg.smc:SMC", {"lam": 30, "k": [1, 2]})
    assert parse_policy_spec("policies.classic:PD") == ("policies.classic:PD", {})
    with pytest.raises(ValueError):
        parse_policy_spec("  ")


def test_agent_paths_use_the_loader_hook(tmp_path):
    env = load_scenario(SHORT).make_env()
    missing = tmp_path / "agent.zip"
    with pytest.raises(ValueError, match="does not exist"):
        resolve_policy(str(missing), env)
    fake = tmp_path / "agent.fake"
    fake.write_text("weights")
    seen = {}

    def loader(path, env, **kw):
        seen.update(path=path, kw=kw)
        return JointPD(name="loaded")

    register_agent_loader(".fake", loader)
    pol = resolve_policy(f"{fake}:scale=0.5", env)
    assert pol.name == "loaded" and seen == {"path": str(fake), "kw": {"scale": 0.5}}
    with pytest.raises(ValueError, match="suffix"):
        register_agent_loader("fake", loader)
    env.close()


# -- with the controllers of the policies package ------------------------------------------------------
policies = pytest.importorskip("policies")


def test_unknown_policy_name_lists_the_valid_ones():
    env = load_scenario(SHORT).make_env()
    with pytest.raises(ValueError) as exc:
        resolve_policy("rfca", env)
    for name in policies.NAMES:
        assert name in str(exc.value)
    with pytest.raises(ValueError, match="valid controller names"):
        evaluate(["pd", "nope"], SHORT)
    env.close()


def test_model_based_controllers_get_the_scenario_nominal_model():
    scen = load_scenario(SHORT)
    env = scen.make_env()
    from policies.base import NominalModel

    ctc = resolve_policy("ctc", env, scen)
    expect = NominalModel.from_arm_model(__import__("rfac_gym").ArmModel(scen.nominal_model())).coefficients
    np.testing.assert_allclose(ctc.model.coefficients, expect)
    oracle = resolve_policy("ctc:model=true", env, scen)
    np.testing.assert_allclose(oracle.model.coefficients, env.unwrapped.model.coefficients())
    env.close()


def test_controllers_by_name_and_parallel_jobs_agree(tmp_path):
    names = ["pd", "rfac"]
    serial = evaluate(names, SHORT, seeds=1)
    parallel = evaluate(names, SHORT, seeds=1, jobs=2, out=tmp_path)
    for n in names:
        for key, v in serial[n].metrics.items():
            if key != "compute_us":
                np.testing.assert_allclose(parallel[n].metrics[key], v, rtol=1e-12, equal_nan=True)
    assert math.isnan(serial["pd"].metrics["phi_tilde_rms"][0])
    assert math.isfinite(serial["rfac"].metrics["phi_tilde_rms"][0])
    # traces are on disk and load lazily
    assert parallel["rfac"].episodes[0].trace is None
    assert parallel["rfac"].episodes[0].get_trace() is not None
    parallel.save(tmp_path, plots=False)
    loaded = Results.load(tmp_path)
    assert loaded.names == names and loaded["rfac"].episodes[0].get_trace() is not None

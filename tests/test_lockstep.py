"""eval.lockstep: N episodes in one vector env equal N single runs of eval.lockstep.run_episode (to 1e-12:
metrics relative to their value, traces relative to each signal's largest magnitude)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from eval.lockstep import BatchItem, run_batch, run_episode

TIMING = ("compute",)


def _scen(**env: object) -> dict:
    return {"base": "paper", "env": {"duration": 0.6, **env}}


def _assert_equal(single, batched, tol: float = 1e-12) -> None:
    assert single.policy == batched.policy and single.seed == batched.seed
    assert single.steps == batched.steps
    assert set(single.metrics) == set(batched.metrics)
    for k, v in single.metrics.items():
        if any(t in k for t in TIMING):
            continue
        w = batched.metrics[k]
        if isinstance(v, (int, float)) and not isinstance(v, bool) and v is not None:
            if math.isnan(v):
                assert math.isnan(w), k
            else:
                assert abs(w - v) <= tol * max(1.0, abs(v)), (k, v, w)
        elif isinstance(v, (list, tuple)):
            np.testing.assert_allclose(np.array(w, dtype=float), np.array(v, dtype=float), rtol=tol, atol=0, err_msg=k)
        else:
            assert w == v, k


def _check(items: list[BatchItem], keep_trace: bool = False) -> list:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        batched = run_batch(items, keep_trace=keep_trace)
        assert len(batched) == len(items)
        for it, b in zip(items, batched):
            s = run_episode(it.policy, it.scenario, it.seed, label=it.label, keep_trace=keep_trace)
            _assert_equal(s, b)
            if keep_trace:
                assert s.trace is not None and b.trace is not None
                for key, arr in s.trace.data.items():
                    if key == "compute_s":
                        continue
                    # to 1e-12 of the signal's scale (a batched matrix product rounds differently from a single one)
                    scale = float(np.nanmax(np.abs(arr))) if np.isfinite(arr).any() else 0.0
                    np.testing.assert_allclose(
                        b.trace.data[key], arr, rtol=0, atol=1e-12 * max(scale, 1e-3), err_msg=key
                    )
    return batched


def test_same_law_other_scenarios_and_seeds_equal_single_runs():
    items = [
        BatchItem("rfac", _scen(), 0),
        BatchItem("rfac", _scen(omega=3.0), 1),
        BatchItem("rfac", _scen(duration=0.4, qd_noise_std=0.01), 2),
        BatchItem("pd", _scen(), 3),
    ]
    out = _check(items, keep_trace=True)
    assert [r.steps for r in out] == [600, 600, 400, 600]


def test_per_env_gains_and_models_equal_single_runs():
    items = [
        BatchItem("rfac:kp=400:kv=20", _scen(), 0),
        BatchItem("rfac:kp=100:kv=10:a=40", _scen(), 1),
        BatchItem("rfac:kp=900:kv=30:a=60", _scen(omega=2.0), 0),
        BatchItem("pd:kp=900:kv=60", _scen(), 0),
        BatchItem("pd", _scen(), 0),
        BatchItem("slotine-li", _scen(), 0),
        BatchItem("slotine-li:kd=100:model=true", _scen(), 1),
        BatchItem("ctc:model=true", _scen(), 0),
        BatchItem("ctc", {"base": "paper", "env": {"duration": 0.6, "arm": {"payload": 0.2}}}, 0),
        BatchItem("regressor", _scen(), 0),
        BatchItem("fat", _scen(), 0),
        BatchItem("tdc", _scen(), 0),
        BatchItem("adrc", _scen(), 0),
        BatchItem("rfac:order=2", _scen(), 0),
    ]
    _check(items)


def test_identification_metrics_are_recorded_in_lockstep():
    items = [BatchItem("rfac", _scen(duration=2.5), 0), BatchItem("regressor", _scen(duration=2.5), 0)]
    out = _check(items, keep_trace=True)
    assert all(np.isfinite(r.metrics["ident_inertial_rel_err"]) for r in out)
    assert np.isfinite(out[0].trace.data["ident_rel_err"]).any()


def test_an_episode_that_ends_early_keeps_its_own_steps():
    items = [
        BatchItem("pd", _scen(max_speed=2.0), 0),
        BatchItem("pd", _scen(), 0),
        BatchItem("regressor", _scen(max_speed=2.0), 0),
    ]
    out = _check(items)
    assert out[0].steps < 600 and out[0].metrics["diverged"] == 1.0
    assert out[1].steps == 600


def test_results_come_back_in_item_order_whatever_the_grouping():
    scen = {"base": "paper", "env": {"duration": 0.2}, "metrics": {"transient": 0.1}}
    items = [BatchItem(p, scen, s) for s, p in enumerate(["pd", "rfac", "pd", "rfac:kp=400", "ctc"])]
    out = run_batch(items)
    assert [(r.policy, r.seed) for r in out] == [(it.policy, it.seed) for it in items]


def test_bad_policy_keyword_names_the_envs():
    with pytest.raises((ValueError, TypeError), match="kp"):
        run_batch([BatchItem("rfac:kp=-1", _scen(duration=0.1), 0), BatchItem("rfac", _scen(duration=0.1), 0)])


# -- saved agents in the batch ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def agents(tmp_path_factory):
    """A hybrid agent file (SAC residual on rfac, random untrained network), the same with a zero-initialised
    residual, and a plain SB3 zip (``sac:PATH``): tiny, untrained, written as the training code writes them."""
    import gymnasium as gym
    import torch

    import rfac_gym  # noqa: F401
    from policies.hybrid import _sb3_class, agent_config, build_model, save_agent, zero_init_residual
    from policies.residual import ResidualEnv

    torch.set_num_threads(1)
    folder = tmp_path_factory.mktemp("agents")
    renv = ResidualEnv(gym.make("RFAC-Arm2-v0", disable_env_checker=True, duration=0.2), "rfac", rate=100.0)
    model = build_model("sac", renv, seed=0, policy_kwargs={"net_arch": [16, 16]}, buffer_size=10)
    cfg = agent_config(model, {**renv.settings(), "base_kwargs": {}}, renv.composer.feature_dim)
    hybrid = str(save_agent(model, folder / "hybrid.zip", cfg))
    zero_init_residual(model)
    zero = str(save_agent(model, folder / "zero.zip", cfg))
    plain = _sb3_class("sac")("MlpPolicy", gym.make("RFAC-Arm2-v0", duration=0.2), seed=0, buffer_size=10)
    plain.save(folder / "plain.zip")
    return {"hybrid": hybrid, "zero": zero, "plain": f"sac:{folder / 'plain.zip'}"}


@pytest.fixture
def predict_calls(monkeypatch):
    """The observation shape of every predict call of the agents (HybridAgent, SB3Agent), by class."""
    from policies.hybrid import HybridAgent, SB3Agent

    calls: dict[str, list] = {"HybridAgent": [], "SB3Agent": []}
    for cls in (HybridAgent, SB3Agent):
        real = cls.predict

        def counted(self, observation, *a, _real=real, _name=cls.__name__, **kw):
            calls[_name].append(np.shape(observation))
            return _real(self, observation, *a, **kw)

        monkeypatch.setattr(cls, "predict", counted)
    return calls


def test_saved_agents_join_the_batch_and_equal_single_runs(agents, predict_calls):
    """A hybrid agent and a plain SB3 agent run in the batch with controllers (each one item: its group of one
    predicts one observation per step) and give run_episode's metrics and trace to 1e-12."""
    items = [
        BatchItem(agents["hybrid"], _scen(), 0),
        BatchItem("rfac", _scen(), 1),
        BatchItem(agents["plain"], _scen(omega=3.0), 2),
        BatchItem("slotine-li", _scen(), 0),
    ]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run_batch(items[:1])
    for v in predict_calls.values():
        v.clear()
    out = _check(items, keep_trace=True)
    assert all(r.steps == 600 for r in out)
    assert out[0].trace.meta["ident_mode"] == "phi"  # the hybrid identifies through its rfac base
    assert out[2].trace.meta["ident_mode"] is None
    # _check ran the batch (first) and then each item alone: the batch's 600 calls come first
    assert predict_calls["HybridAgent"][:600] == [(1, 13)] * 600
    assert predict_calls["SB3Agent"][:600] == [(1, 13)] * 600


def test_an_agent_of_several_items_predicts_once_per_step(agents, predict_calls):
    """The items of one agent share one loaded predictor: ONE predict call per step for all of them. With a
    zero-initialised residual network the results equal run_episode to 1e-12; with a random one to float32
    rounding (a network evaluated for a batch rounds differently from one for a single observation)."""
    for key, tol in (("zero", 1e-12), ("hybrid", 1e-5)):
        items = [
            BatchItem(agents[key], _scen(), 0),
            BatchItem("rfac", _scen(), 1),
            BatchItem(agents[key], _scen(omega=3.0), 1),
            BatchItem(agents[key], _scen(duration=0.4), 2),
            BatchItem(agents["plain"], _scen(), 3),
            BatchItem(agents["plain"], _scen(), 4),
        ]
        for v in predict_calls.values():
            v.clear()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            batched = run_batch(items)
        # the duration 0.4 item has another composer duration: a group of its own; the other two share one (and
        # the batch steps every group until its longest episode ends)
        assert sorted(predict_calls["HybridAgent"]) == sorted([(2, 13)] * 600 + [(1, 13)] * 600)
        assert predict_calls["SB3Agent"] == [(2, 13)] * 600
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for it, b in zip(items, batched):
                s = run_episode(it.policy, it.scenario, it.seed, label=it.label, keep_trace=False)
                plain = it.policy == agents["plain"]
                _assert_equal(s, b, tol=1e-5 if plain else tol)


def test_the_true_model_term_includes_the_arms_coulomb_friction():
    """The reference of a law's model term is the env's true model, Coulomb friction included: the oracle's own
    mismatch is zero on an arm with Coulomb friction (without it in the reference it was the friction, 0.3 / 0.2 N m),
    in a batch of other arms too."""
    scen = {"base": "paper", "env": {"duration": 0.6, "arm": {"coulomb1": 0.3, "coulomb2": 0.2}}}
    scen["metrics"] = {"transient": 0.1}
    plain = {"base": "paper", "env": {"duration": 0.6}, "metrics": {"transient": 0.1}}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = run_batch([BatchItem("ctc:model=true", scen, 0), BatchItem("ctc:model=true", plain, 0)])
    for r in res:
        assert max(r.metrics["model_tilde_rms"]) < 1e-9, r.metrics["model_tilde_rms"]

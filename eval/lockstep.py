"""Lockstep batches of episodes: N episodes of (policy, scenario, seed) side by side in one vector env.

:func:`run_batch` is the package's one episode loop; :func:`run_episode` is a batch of one. The N episodes run in one
:class:`rfac_gym.vector.RFACArm2VectorEnv` (arm ``i`` built from item ``i``'s scenario, reset with item ``i``'s
seed) under one :class:`policies.batch.PolicyBatch`: item ``i``'s controller configuration (with the scenario's
nominal model as ``model=`` for model-based laws, as ``run_episode`` does), or, for a saved agent (any spec
:func:`eval.harness.resolve_policy` accepts that is not a controller: ``ALGO:PATH`` SB3 zips, agent files, hybrid
agents), one predictor per agent shared by all the items of that agent, loaded once on their view of the vector
env and predicting for all of them in one call per step. Every step is recorded for all arms at once; the online
identification of all the episodes that identify in one mode is one
:class:`~eval.identification.online.BatchIdentification`, fed every 100 steps; each episode's metrics, identification
summary and trace are computed by the same function as a single run (:func:`eval.harness.finish_episode`).

Equality with ``run_episode``: item ``i``'s result equals ``run_episode`` of it alone (tested to 1e-12; only the
timing fields differ: ``compute_s`` is each episode's share of its own group's ``predict``, ``wall_s`` the batch's
time shared equally). One exception: a
neural network (an SB3 agent, a hybrid's residual policy) evaluated for several envs in one batch rounds in float32
slightly differently from one evaluated for a single observation (torch's CPU matrix product for one row is not the
same kernel as for many), so an agent shared by several items matches its single runs to that float32 rounding;
an agent with one item in the batch matches to 1e-12.

What lockstep needs: items of one batch share the control step ``dt`` (items with other steps run as further
batches). Episodes may have different lengths: the batch runs until its longest episode ends and each episode
keeps its own steps (an arm that ends early, for example on divergence, is simply no longer recorded). An agent
shared by several items must predict batches (SB3 models and :class:`policies.hybrid.HybridAgent` do); a hybrid's
composer reads one ``tau_max`` and ``duration``, so its items share a predictor only when their arms agree on them.
A policy given as an object (or a factory) has one state, so each of its items runs in a batch of its own, through
the same loop, its predictor called with the single observation (13,) of its arm as a single env gives it.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .harness import (
    IDENT_RECORD_S,
    METRIC_FIELDS,
    SCALAR_STEP_FIELDS,
    STEP_FIELDS,
    EpisodeResult,
    finish_episode,
    parse_agent_spec,
    parse_policy_spec,
    policy_label,
    resolve_policy,
    takes_model,
)
from .identification.experiment import lag_filter_for
from .identification.online import BatchIdentification, EpisodeIdentification, identification_mode
from .policy_files import is_tuned_file, load_tuned
from .policy_spec import PolicySpec
from .scenarios import Scenario, env_keywords, load_scenario

__all__ = ["BatchItem", "run_batch", "run_episode"]

#: Per-step fields read from the vector env's info (the rest come from the policy, the reward and the clock).
_INFO_FIELDS: tuple[str, ...] = tuple(
    f
    for f in STEP_FIELDS
    if f not in ("action", "phi_hat", "model_term", "model_term_ref", "tau_cmd", "reward", "compute_s")
)
#: Steps recorded between two feeds of the online identification (its blocks: whole blocks are one copy each).
_IDENT_BLOCK = 100


@dataclass(frozen=True)
class BatchItem:
    """One episode of a batch.

    Attributes:
        policy: a controller spec string (``"rfac:kp=400"``), ``(name, keywords)`` for :func:`policies.make`, a
            saved agent's spec (``"sac:agent.zip"``, ``"runs/x/best.zip"``), or an object with ``predict`` or a
            factory ``env -> predictor`` (anything :func:`eval.harness.resolve_policy` accepts; such an item runs
            in a batch of its own, its predictor seeing the one observation of shape (13,) of its arm).
        scenario: a :class:`~eval.scenarios.Scenario` (or anything :func:`~eval.scenarios.load_scenario` accepts).
        seed: the env seed of the episode.
        label: the policy's name in the results (default: the spec string).
        extra: options: ``unsafe_pickle`` (bool) for ``ALGO:PATH`` agents, as :func:`eval.harness.resolve_policy`.
    """

    policy: Any
    scenario: Any = "paper"
    seed: int = 0
    label: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class _Agent:
    """A saved agent's spec (not a controller): the items with the same spec share one loaded predictor."""

    spec: str
    unsafe_pickle: bool = False


@dataclass(frozen=True)
class _Local:
    """A policy given as an in-process object or factory (anything :func:`eval.harness.resolve_policy` accepts): one
    predictor with its own state, so its item runs in a batch of its own."""

    policy: Any


class _OneEnv:
    """A predictor written for one env (observation ``(13,)``, as a single ``RFACArm2Env`` gives it) serving a
    one-env group of the batch: the observation row in, the action as one row out, its recurrent ``state`` carried
    from one step to the next; every other attribute (``phi_hat``, ``model_term``, ``identification``, ...) is the
    predictor's. ``reference_model_term`` is asked with the arm's own true model, as a single-env run asks it."""

    def __init__(self, predictor: Any, true_model: Any) -> None:
        self._predictor = predictor
        self._true_model = true_model
        self._state: Any = None

    def __getattr__(self, name: str) -> Any:
        return getattr(self.__dict__["_predictor"], name)

    def reset(self) -> None:
        from policies.batch import reset_predictor

        self._state = None
        reset_predictor(self._predictor)

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[Any, Any]:
        start = np.array([True]) if episode_start is None else np.asarray(episode_start).reshape(-1)[:1]
        action, self._state = self._predictor.predict(
            np.asarray(observation)[0], state=self._state, episode_start=start, deterministic=True
        )
        return np.reshape(action, -1)[:2].reshape(1, 2), None

    def reference_model_term(self, model: Any) -> Any:
        fn = getattr(self._predictor, "reference_model_term", None)
        return None if fn is None else fn(self._true_model)


_Config = tuple[str, dict[str, Any]] | _Agent | _Local


def _spec_string(policy: Any) -> str:
    """The policy's text: a spec string as given, ``(name, keywords)`` as :class:`eval.policy_spec.PolicySpec`
    writes it, an object by :func:`eval.harness.policy_label`."""
    if isinstance(policy, str):
        return policy.strip()
    if isinstance(policy, tuple):
        return PolicySpec(policy[0], dict(policy[1])).text
    return policy_label(policy)


def _controller_config(item: BatchItem, scen: Scenario) -> _Config:
    """``(name, keywords)`` for :class:`policies.batch.PolicyBatch`, or :class:`_Agent` for a saved agent."""
    from policies.registry import is_class_path, names

    unsafe = bool(item.extra.get("unsafe_pickle", False))
    if not isinstance(item.policy, (str, tuple)):  # an object or a factory: in this process, alone
        return _Local(item.policy)
    if isinstance(item.policy, tuple):
        name, kw = item.policy[0], dict(item.policy[1])
    elif is_tuned_file(item.policy.strip()):
        name, kw = load_tuned(item.policy.strip())
    elif parse_agent_spec(item.policy) is not None:  # ALGO:PATH (before parse_policy_spec: PATH has no "=")
        return _Agent(item.policy.strip(), unsafe)
    else:
        name, kw = parse_policy_spec(item.policy)
    if name not in names() and not is_class_path(name):  # a saved agent (or a bad name: resolve_policy says so)
        return _Agent(_spec_string(item.policy), unsafe)
    if "model" not in kw and takes_model(name):
        kw["model"] = scen.nominal_model()
    return name, kw


def _order_keys(cfgs: Sequence[_Config]) -> list[Any]:
    """A grouping key per configuration (equal keys: one group of the PolicyBatch), to put groups side by side."""
    from policies.batch import group_keys

    keys: list[Any] = [
        ("agent", c.spec, c.unsafe_pickle)
        if isinstance(c, _Agent)
        else (("local", i) if isinstance(c, _Local) else None)
        for i, c in enumerate(cfgs)
    ]
    ctrl = [i for i, c in enumerate(cfgs) if not isinstance(c, (_Agent, _Local))]
    for i, key in zip(ctrl, group_keys([cfgs[i] for i in ctrl])):  # type: ignore[misc]
        keys[i] = key
    return keys


def run_batch(items: Sequence[BatchItem], keep_trace: bool = False) -> list[EpisodeResult]:
    """Run every item's episode in lockstep batches; the results come back in item order.

    Args:
        items: the episodes (see :class:`BatchItem`).
        keep_trace: keep each episode's recorded arrays (``EpisodeResult.trace``).

    Raises:
        ValueError: a bad policy spec or keyword (the message names the envs), a bad scenario, an agent file that
            does not load.
    """
    scens = [it.scenario if isinstance(it.scenario, Scenario) else load_scenario(it.scenario) for it in items]
    results: list[EpisodeResult | None] = [None] * len(items)
    default_dt = env_keywords()["dt"]
    batches: dict[Any, list[int]] = {}
    cfgs: list[_Config] = []
    for i, (it, scen) in enumerate(zip(items, scens)):
        cfgs.append(_controller_config(it, scen))
        if isinstance(cfgs[-1], _Local):  # one predictor object: its episodes run one after the other
            batches[("local", i)] = [i]
        else:
            batches.setdefault(float(scen.env_kwargs().get("dt", default_dt)), []).append(i)
    for members in batches.values():
        keys = _order_keys([cfgs[i] for i in members])
        rank = {k: r for r, k in enumerate(dict.fromkeys(keys))}
        ordered = [m for _, m in sorted(zip((rank[k] for k in keys), members), key=lambda t: t[0])]
        out = _run_lockstep(
            [items[i] for i in ordered], [scens[i] for i in ordered], [cfgs[i] for i in ordered], keep_trace
        )
        for i, res in zip(ordered, out):
            results[i] = res
    return [r for r in results if r is not None]


def run_episode(
    policy: Any,
    scenario: Any = "paper",
    seed: int = 0,
    label: str | None = None,
    keep_trace: bool = True,
    *,
    unsafe_pickle: bool = False,
) -> EpisodeResult:
    """Run one episode of ``policy`` on ``scenario`` with env seed ``seed`` and compute its metrics: a lockstep
    batch of one (``run_batch([BatchItem(...)])``, the one episode loop of the package).

    Args:
        policy: anything :func:`eval.harness.resolve_policy` accepts (a controller spec, ``(name, keywords)``, a
            saved agent's path or ``ALGO:PATH``, an object with ``predict``, a factory ``env -> predictor``; an
            object predicts for one observation of shape (13,), as with a single ``RFACArm2Env``).
        scenario: a :class:`~eval.scenarios.Scenario` or anything :func:`eval.scenarios.load_scenario` accepts.
        seed: the env seed (``reset(seed=seed)``: sensor noise and initial noise are drawn from it).
        label: the policy's name in the results (default: the spec string or the object's name).
        keep_trace: keep the recorded arrays in the result (needed for figures).
        unsafe_pickle: let ``ALGO:PATH`` specs unpickle their file (see :func:`eval.harness.resolve_policy`).
    """
    scen = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    start = time.perf_counter()
    item = BatchItem(
        policy, scen, int(seed), label or policy_label(policy), {"unsafe_pickle": True} if unsafe_pickle else {}
    )
    (result,) = run_batch([item], keep_trace=keep_trace)
    result.wall_s = time.perf_counter() - start
    return result


def _load_agent(spec: str, scen: Scenario, unsafe_pickle: bool, env: Any) -> Any:
    """The predictor of a saved agent for ``env`` (a group's view of the vector env), as ``run_episode`` loads it."""
    return resolve_policy(spec, env, scen, unsafe_pickle=unsafe_pickle)


def _batch_configs(venv: Any, scens: Sequence[Scenario], cfgs: Sequence[_Config]) -> list[Any]:
    """The :class:`policies.batch.PolicyBatch` configurations: controllers as they are; every agent as a
    :class:`policies.batch.Shared` factory, keyed by its spec (and, for agents other than plain SB3 zips, by the
    arm's ``tau_max`` and ``duration``, which a hybrid's composer reads once for all its envs)."""
    from policies.batch import Shared

    tau_max = duration = None
    out: list[Any] = []
    for i, cfg in enumerate(cfgs):
        if isinstance(cfg, _Local):
            arm = venv.envs[i]  # the arm's own RFACArm2Env: what a factory reads (dt, tau_max, model, ...)
            pred = resolve_policy(cfg.policy, arm, scens[i])
            out.append(functools.partial(lambda view, p: p, p=_OneEnv(pred, arm.model)))
            continue
        if not isinstance(cfg, _Agent):
            out.append(cfg)
            continue
        key: tuple[Any, ...] = ("agent", cfg.spec, cfg.unsafe_pickle)
        if parse_agent_spec(cfg.spec) is None:
            if tau_max is None:
                tau_max, duration = venv.get_attr("tau_max"), venv.get_attr("duration")
            assert duration is not None
            key += (tuple(np.asarray(tau_max[i], dtype=np.float64).reshape(-1).tolist()), float(duration[i]))
        out.append(Shared(key, functools.partial(_load_agent, cfg.spec, scens[i], cfg.unsafe_pickle)))
    return out


def _run_lockstep(
    items: Sequence[BatchItem],
    scens: Sequence[Scenario],
    cfgs: Sequence[_Config],
    keep_trace: bool,
) -> list[EpisodeResult]:
    from policies.batch import PolicyBatch
    from rfac_gym.vector import RFACArm2VectorEnv

    start = time.perf_counter()
    n = len(items)
    per_env = []
    for scen in scens:
        kw = scen.env_kwargs()
        dt = kw.pop("dt", None)
        per_env.append(kw)
    common = {} if dt is None else {"dt": dt}
    venv = RFACArm2VectorEnv(num_envs=n, per_env=per_env, **common)
    try:
        pb = PolicyBatch(venv, _batch_configs(venv, scens, cfgs))
        arms = venv.envs
        obs, info0 = venv.reset(seed=[int(it.seed) for it in items])
        pb.reset()
        n_steps = np.asarray(venv.n_steps, dtype=np.int64)
        T = int(n_steps.max())
        B = min(_IDENT_BLOCK, T)
        fields = STEP_FIELDS if keep_trace else METRIC_FIELDS

        def alloc(key: str, lead: tuple[int, int]) -> NDArray[Any]:
            if key in SCALAR_STEP_FIELDS:
                return np.full(lead, np.nan)
            return np.zeros(lead + (2,), dtype=bool) if key == "saturated" else np.full(lead + (2,), np.nan)

        # each step is written into a time-major block of B steps (rows of arms side by side, as the env returns
        # them); every B steps the block feeds the identification and is copied, transposed, into episode-major
        # arrays (one contiguous row per episode: what its metrics read)
        rec = {key: alloc(key, (B, n)) for key in fields}
        # (every step of every episode is copied in, so no prefill; tau, fed to the identification from the blocks,
        # is stored only for a trace)
        store = {
            key: np.empty((n, T) + rec[key].shape[2:], dtype=rec[key].dtype)
            for key in fields
            if keep_trace or key != "tau"
        }
        keep = [key for key in _INFO_FIELDS if key in rec]
        full = keep_trace
        layout = venv.observation_layout
        lq, lqd = layout["q"], layout["qd"]
        obs_q = np.zeros((B, n, 2))
        obs_qd = np.zeros((B, n, 2))
        true_p = np.array([a.model.coefficients() for a in arms])
        true_fc = np.array([a.model.lumped.coulomb for a in arms])  # Coulomb friction [N m]: in the true model term
        dt = float(venv.dt)
        every = max(1, int(round(IDENT_RECORD_S / dt)))
        idents: list[EpisodeIdentification | None] = [None] * n
        ident_batches: list[tuple[BatchIdentification, NDArray[np.intp]]] = []
        params_batch: tuple[BatchIdentification, NDArray[np.intp]] | None = None
        alive = np.ones(n, dtype=bool)
        steps = n_steps.copy()
        diverged = np.zeros(n, dtype=bool)
        first = np.ones(n, dtype=bool)
        later = np.zeros(n, dtype=bool)
        obs0 = np.asarray(obs, dtype=np.float64)
        has_ref = True
        copied = list(store)  # the fields copied from the blocks (model_term_ref leaves when no law has one)
        k0 = 0  # the first step of the current block
        k = 0
        # per step everything is one call for the batch (predict: one per group; step; identification: one block
        # per mode every B steps); no loop over the arms
        for k in range(T):
            j = k - k0
            action, _ = pb.predict(obs, episode_start=first if k == 0 else later)
            phi_hat, model_term, tau_cmd, compute_s = pb.last_outputs()  # (the batch's buffers: copied here)
            rec["compute_s"][j] = compute_s  # each env's share of its own group's predict
            rec["phi_hat"][j] = phi_hat
            rec["model_term"][j] = model_term
            if full:
                rec["tau_cmd"][j] = tau_cmd
                rec["action"][j] = action
            if has_ref:
                ref = pb.reference_model_term(true_p, true_fc)
                rec["model_term_ref"][j] = ref
                if k == 0:
                    has_ref = bool(np.isfinite(ref).any())
                    if not has_ref:  # no law has a reference term: step 0 as computed, the later steps NaN
                        store["model_term_ref"][...] = np.nan
                        store["model_term_ref"][:, :1] = ref[:, None]
                        copied.remove("model_term_ref")
            if k == 0:
                ident_batches = _start_identification(pb, scens, true_p, n_steps, dt, every, rec, obs0, lq, lqd)
                for bi, idx in ident_batches:
                    for jj, i in enumerate(idx.tolist()):  # once: each episode's view for finish_episode
                        idents[i] = bi.episode(jj)
                    if bi.mode == "params":
                        params_batch = (bi, idx)
            if params_batch is not None and (k + 1) % every == 0:
                params_batch[0].record_params(k, pb.param_estimates()[params_batch[1]])
            obs, reward, _, truncated, info = venv.step(action)
            for key in keep:
                rec[key][j] = info[key]
            if full:
                rec["reward"][j] = reward
            obs_q[j] = obs[:, lq]
            obs_qd[j] = obs[:, lqd]
            ended = truncated & alive
            if ended.any():
                idx = np.flatnonzero(ended)
                steps[idx] = k + 1
                diverged[idx] = np.asarray(info.get("diverged", np.zeros(n, dtype=bool)))[idx]
                for bi, members in ident_batches:  # their later rows are ignored from now on
                    local = np.flatnonzero(ended[members])
                    bi.end(local, k + 1)
                    if bi.mode == "params" and local.size:  # the laws' estimates after this step's predict
                        bi.final_params[local] = pb.param_estimates()[members[local]]
                alive &= ~ended
            if j + 1 == B or not alive.any() or k + 1 == T:
                _flush_block(ident_batches, j + 1, rec, obs_q, obs_qd, store, copied, k0)
                k0 = k + 1
            if not alive.any():
                break
        for bi, _ in ident_batches:
            bi.close()
        wall = (time.perf_counter() - start) / n
        out = []
        # per episode once at the end: each episode's own metrics (finish_episode is the single run's code)
        for i, (it, scen) in enumerate(zip(items, scens)):
            s = int(steps[i])
            # an episode's rows: views for the metrics alone, copies for a kept trace (which owns its arrays)
            data = {key: arr[i, :s].copy() if keep_trace else arr[i, :s] for key, arr in store.items()}
            info_i = {key: np.asarray(info0[key][i]) for key in ("q", "ee", "ee_d")}
            label = it.label or _spec_string(it.policy)
            res = finish_episode(
                data, scen, arms[i], info_i, idents[i], bool(diverged[i]), label, int(it.seed), keep_trace
            )
            res.wall_s = wall
            out.append(res)
        return out
    finally:
        venv.close()


def _start_identification(
    pb: Any,
    scens: Sequence[Scenario],
    true_p: NDArray[np.float64],
    n_steps: NDArray[np.int64],
    dt: float,
    every: int,
    rec: dict[str, NDArray[Any]],
    obs0: NDArray[np.float64],
    lq: Any,
    lqd: Any,
) -> list[tuple[BatchIdentification, NDArray[np.intp]]]:
    """After the first predict: the online identification of the batch, one :class:`BatchIdentification` per mode
    with the indices of its envs. The mode is :func:`~eval.identification.online.identification_mode`'s choice
    (as for a single run); this per-env loop runs once per batch (each env's mode and estimator lag are read from
    its group's policy, with its row in that group)."""
    has_ref = np.isfinite(rec["model_term_ref"][0]).any(axis=1)
    chosen: dict[str, list[int]] = {"params": [], "phi": []}
    lags = []
    for g in pb.groups:
        for row, i in enumerate(g.envs.tolist()):
            mode = identification_mode(g.policy, rec["phi_hat"][0, i], bool(has_ref[i]))
            if mode is not None:
                chosen[mode].append(i)
            if mode == "phi":
                lags.append((i, lag_filter_for(g.policy, dt, row)))
    lag_of = dict(lags)
    out = []
    for mode, members in chosen.items():
        if not members:
            continue
        idx = np.array(sorted(members), dtype=np.intp)
        bi = BatchIdentification(
            n_steps[idx],
            dt,
            true_p[idx],
            np.array([scens[i].transient for i in idx.tolist()]),
            mode,
            lags=[lag_of[i] for i in idx.tolist()] if mode == "phi" else None,
            record_every=every,
        )
        bi.start(obs0[idx][:, lq], obs0[idx][:, lqd])
        out.append((bi, idx))
    return out


def _flush_block(
    ident_batches: Sequence[tuple[BatchIdentification, NDArray[np.intp]]],
    m: int,
    rec: dict[str, NDArray[Any]],
    obs_q: NDArray[np.float64],
    obs_qd: NDArray[np.float64],
    store: dict[str, NDArray[Any]],
    copied: Sequence[str],
    k0: int,
) -> None:
    """The block's first ``m`` steps (``k0 .. k0 + m - 1``): pushed into every mode's identification (one block
    each), then copied into the episode-major ``store`` (``store[key][:, k0:k0 + m]``) for the fields
    ``copied``."""
    for bi, idx in ident_batches:
        bi.push_block(obs_q[:m, idx], obs_qd[:m, idx], rec["tau"][:m, idx], rec["phi_hat"][:m, idx])
    for key in copied:
        dst, src = _as_records(store[key]), _as_records(rec[key])
        dst[:, k0 : k0 + m] = src[:m].T


def _as_records(a: NDArray[Any]) -> NDArray[Any]:
    """A 2-D view of a recording array (steps or episodes first, then the other): per-joint pairs as one 16-byte
    complex (float pairs) or 2-byte (bool pairs) item, so a transposed copy moves whole pairs (the same bytes;
    numpy's inner loop then runs over the steps, not over the two joints: about 2x faster for floats, 8x for bools)."""
    if a.ndim == 2:
        return a
    return a.view(np.complex128 if a.dtype == np.float64 else np.uint16)[..., 0]

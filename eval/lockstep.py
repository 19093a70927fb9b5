"""Lockstep batches of episodes: N episodes of (policy, scenario, seed) side by side in one vector env.

:func:`run_batch` is the batched form of :func:`eval.harness.run_episode`. The N episodes run in one
:class:`rfac_gym.vector.RFACArm2VectorEnv` (arm ``i`` built from item ``i``'s scenario, reset with item ``i``'s
seed) under one :class:`policies.batch.PolicyBatch` (item ``i``'s controller configuration, with the scenario's
nominal model as ``model=`` for model-based laws, as ``run_episode`` does). Every step is recorded for all arms at
once and each episode's metrics, identification and trace are computed by the same function as a single run
(:func:`eval.harness.finish_episode`), so item ``i``'s result equals ``run_episode`` of it alone (tested to 1e-12;
only the timing fields ``compute_s`` and ``wall_s`` differ: they are the batch's time shared equally).

What lockstep needs: items of one batch share the control step ``dt`` (items with other steps run as further
batches). Episodes may have different lengths: the batch runs until its longest episode ends and each episode
keeps its own steps (an arm that ends early, for example on divergence, is simply no longer recorded). Policies
that are not controllers (:func:`policies.names`, ``module:Class``; saved agents) run one at a time through ``run_episode``.
"""

from __future__ import annotations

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
    parse_policy_spec,
    run_episode,
    takes_model,
)
from .identification.experiment import lag_filter_for
from .identification.online import EpisodeIdentification
from .policy_files import is_tuned_file, load_tuned
from .scenarios import Scenario, env_keywords, load_scenario

__all__ = ["BatchItem", "run_batch"]

#: Per-step fields read from the vector env's info (the rest come from the policy, the reward and the clock).
_INFO_FIELDS: tuple[str, ...] = tuple(
    f
    for f in STEP_FIELDS
    if f not in ("action", "phi_hat", "model_term", "model_term_ref", "tau_cmd", "reward", "compute_s")
)
#: Steps recorded between two feeds of the online identification (its buffers take any block).
_IDENT_BLOCK = 100


@dataclass(frozen=True)
class BatchItem:
    """One episode of a batch.

    Attributes:
        policy: a controller spec string (``"rfac:kp=400"``), ``(name, keywords)`` for :func:`policies.make`, or
            a saved agent's spec (run alone).
        scenario: a :class:`~eval.scenarios.Scenario` (or anything :func:`~eval.scenarios.load_scenario` accepts).
        seed: the env seed of the episode.
        label: the policy's name in the results (default: the spec string).
    """

    policy: str | tuple[str, dict[str, Any]]
    scenario: Any = "paper"
    seed: int = 0
    label: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def _spec_string(policy: str | tuple[str, dict[str, Any]]) -> str:
    if isinstance(policy, str):
        return policy.strip()
    name, kw = policy
    return ":".join([name, *(f"{k}={v}" for k, v in kw.items())])


def _controller_config(item: BatchItem, scen: Scenario) -> tuple[str, dict[str, Any]] | None:
    """``(name, keywords)`` for :class:`policies.batch.PolicyBatch`, or None for a policy that runs alone."""
    from policies.registry import is_class_path, names

    if isinstance(item.policy, tuple):
        name, kw = item.policy[0], dict(item.policy[1])
    elif is_tuned_file(item.policy.strip()):
        name, kw = load_tuned(item.policy.strip())
    else:
        name, kw = parse_policy_spec(item.policy)
    if name not in names() and not is_class_path(name):  # a saved agent
        return None
    if "model" not in kw and takes_model(name):
        kw["model"] = scen.nominal_model()
    return name, kw


def run_batch(items: Sequence[BatchItem], keep_trace: bool = False) -> list[EpisodeResult]:
    """Run every item's episode in lockstep batches; the results come back in item order.

    Args:
        items: the episodes (see :class:`BatchItem`).
        keep_trace: keep each episode's recorded arrays (``EpisodeResult.trace``).

    Raises:
        ValueError: a bad policy spec or keyword (the message names the envs), a bad scenario.
    """
    scens = [it.scenario if isinstance(it.scenario, Scenario) else load_scenario(it.scenario) for it in items]
    results: list[EpisodeResult | None] = [None] * len(items)
    default_dt = env_keywords()["dt"]
    batches: dict[float, list[int]] = {}
    cfgs: dict[int, tuple[str, dict[str, Any]]] = {}
    for i, (it, scen) in enumerate(zip(items, scens)):
        cfg = _controller_config(it, scen)
        if cfg is None:  # a saved agent: alone
            results[i] = run_episode(_spec_string(it.policy), scen, it.seed, label=it.label, keep_trace=keep_trace)
            continue
        cfgs[i] = cfg
        batches.setdefault(float(scen.env_kwargs().get("dt", default_dt)), []).append(i)
    from policies.batch import group_keys

    for members in batches.values():
        keys = group_keys([cfgs[i] for i in members])
        rank = {k: r for r, k in enumerate(dict.fromkeys(keys))}
        ordered = [m for _, m in sorted(zip((rank[k] for k in keys), members), key=lambda t: t[0])]
        out = _run_lockstep(
            [items[i] for i in ordered], [scens[i] for i in ordered], [cfgs[i] for i in ordered], keep_trace
        )
        for i, res in zip(ordered, out):
            results[i] = res
    return [r for r in results if r is not None]


def _run_lockstep(
    items: Sequence[BatchItem],
    scens: Sequence[Scenario],
    cfgs: Sequence[tuple[str, dict[str, Any]]],
    keep_trace: bool,
) -> list[EpisodeResult]:
    from policies.batch import PolicyBatch, coefficient_law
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
        pb = PolicyBatch(venv, list(cfgs))
        arms = venv.envs
        obs, info0 = venv.reset(seed=[int(it.seed) for it in items])
        pb.reset()
        n_steps = np.asarray(venv.n_steps, dtype=np.int64)
        T = int(n_steps.max())
        rec: dict[str, NDArray[Any]] = {
            k: np.full((T, n), np.nan)
            if k in SCALAR_STEP_FIELDS
            else (np.zeros((T, n, 2), dtype=bool) if k == "saturated" else np.full((T, n, 2), np.nan))
            for k in (STEP_FIELDS if keep_trace else METRIC_FIELDS)
        }
        keep = set(rec)
        full = keep_trace
        layout = venv.observation_layout
        lq, lqd = layout["q"], layout["qd"]
        obs_q = np.empty((T, n, 2))
        obs_qd = np.empty((T, n, 2))
        true_p = np.array([a.model.coefficients() for a in arms])
        dt = float(venv.dt)
        every = max(1, int(round(IDENT_RECORD_S / dt)))
        params_rec: NDArray[np.float64] | None = None
        idents: list[EpisodeIdentification | None] = [None] * n
        final_params: dict[int, NDArray[np.float64]] = {}
        alive = np.ones(n, dtype=bool)
        steps = n_steps.copy()
        diverged = np.zeros(n, dtype=bool)
        fed = np.zeros(n, dtype=np.int64)
        first = np.ones(n, dtype=bool)
        later = np.zeros(n, dtype=bool)
        obs0 = np.asarray(obs, dtype=np.float64)
        has_ref = True
        group_of = np.empty(n, dtype=np.intp)
        for gi, g in enumerate(pb.groups):
            group_of[g.envs] = gi
        param_groups = [g for g in pb.groups if coefficient_law(g.policy) is not None]
        perf = time.perf_counter
        k = 0
        for k in range(T):
            t0 = perf()
            action, _ = pb.predict(obs, episode_start=first if k == 0 else later)
            rec["compute_s"][k] = (perf() - t0) / n
            rec["phi_hat"][k] = pb.phi_hat
            rec["model_term"][k] = pb.model_term
            if full:
                rec["tau_cmd"][k] = pb.tau_cmd
                rec["action"][k] = action
            if has_ref:
                ref = pb.reference_model_term(true_p)
                rec["model_term_ref"][k] = ref
                if k == 0:
                    has_ref = bool(np.isfinite(ref).any())
            if param_groups and (k + 1) % every == 0:
                if params_rec is None:
                    params_rec = np.full((T, n, 12), np.nan)
                params_rec[k] = pb.param_estimates()
            if k == 0:
                no_ref = ~np.isfinite(rec["model_term_ref"][0]).any(axis=1)
                for i in range(n):
                    g = pb.groups[group_of[i]]
                    row = int(np.flatnonzero(g.envs == i)[0])
                    law = coefficient_law(g.policy)
                    scen = scens[i]
                    if law is not None:
                        last = final_params.setdefault(i, np.full(12, np.nan))
                        idents[i] = EpisodeIdentification(
                            int(n_steps[i]),
                            dt,
                            true_p[i],
                            scen.transient,
                            "params",
                            param_fn=_constant(last),
                            record_every=every,
                        )
                    elif no_ref[i] and np.all(np.isfinite(rec["phi_hat"][0, i])):
                        idents[i] = EpisodeIdentification(
                            int(n_steps[i]),
                            dt,
                            true_p[i],
                            scen.transient,
                            "phi",
                            lag=lag_filter_for(g.policy, dt, row),
                            record_every=every,
                        )
                    if idents[i] is not None:
                        idents[i].start(obs0[i, lq], obs0[i, lqd])  # type: ignore[union-attr]
            obs, reward, _, truncated, info = venv.step(action)
            for key in _INFO_FIELDS:
                if key in keep:
                    rec[key][k] = info[key]
            if full:
                rec["reward"][k] = reward
            obs_q[k] = obs[:, lq]
            obs_qd[k] = obs[:, lqd]
            ended = truncated & alive
            if ended.any():
                idx = np.flatnonzero(ended)
                steps[idx] = k + 1
                diverged[idx] = np.asarray(info.get("diverged", np.zeros(n, dtype=bool)))[idx]
                if final_params:  # the laws' estimates after this step's predict (env.step does not touch them)
                    est = pb.param_estimates()
                    for i in idx.tolist():
                        if i in final_params:
                            final_params[i][:] = est[i]
                alive &= ~ended
            if (k + 1) % _IDENT_BLOCK == 0 or ended.any() or not alive.any():
                _feed(idents, fed, steps, k + 1, rec, obs_q, obs_qd, params_rec)
            if not alive.any():
                break
        _feed(idents, fed, steps, k + 1, rec, obs_q, obs_qd, params_rec)
        wall = (time.perf_counter() - start) / n
        out = []
        for i, (it, scen) in enumerate(zip(items, scens)):
            s = int(steps[i])
            data = {key: arr[:s, i].copy() for key, arr in rec.items()}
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


def _constant(value: NDArray[np.float64]) -> Any:
    """``() -> value`` (the law's final estimate, filled in when the episode ends)."""
    return lambda: value


def _feed(
    idents: Sequence[EpisodeIdentification | None],
    fed: NDArray[np.int64],
    steps: NDArray[np.int64],
    upto: int,
    rec: dict[str, NDArray[Any]],
    obs_q: NDArray[np.float64],
    obs_qd: NDArray[np.float64],
    params_rec: NDArray[np.float64] | None,
) -> None:
    """Push each env's recorded steps ``fed[i] .. min(upto, steps[i])`` into its online identification."""
    for i, ident in enumerate(idents):
        if ident is None:
            continue
        lo, hi = int(fed[i]), int(min(upto, steps[i]))
        if hi <= lo:
            continue
        ident.push_block(
            lo,
            obs_q[lo:hi, i],
            obs_qd[lo:hi, i],
            rec["tau"][lo:hi, i],
            rec["phi_hat"][lo:hi, i],
            None if params_rec is None else params_rec[lo:hi, i],
        )
        fed[i] = hi

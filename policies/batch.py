"""Many policy configurations behind one ``predict``: the lockstep form of N separate controllers.

:class:`PolicyBatch` serves the N envs of a vector env, env ``i`` with its own configuration (controller name and
keywords, or a factory for any other predictor). Configurations of the same law that differ only in its
``per_env_keywords`` (gains, poles, nominal model, ...) share one controller with :class:`~policies.base.PerEnv`
values; a different law or a different structural keyword (``order``, ``realisation``, ...) is another group.
Each group's controller sees only its envs (an index view of the vector env), so env ``i`` behaves exactly as
the controller built for it alone (tested to 1e-12). A :class:`Shared` configuration is a factory shared by every
env whose configuration has an equal ``key``: it is called once, with the view of all those envs, and its predictor
answers for all of them in one ``predict`` call per step (saved agents in :func:`eval.lockstep.run_batch`: one
loaded SB3 model or hybrid agent for all the episodes of that agent).

For speed, put the envs of one group next to each other (:func:`group_keys` gives the grouping before the vector
env is built): a contiguous group is served through slices, without copies.

Outputs after every ``predict`` (shape (n_envs, 2), NaN where a group's policy has no such attribute):
``phi_hat``, ``model_term``, ``tau_cmd`` [N m]; :meth:`PolicyBatch.reference_model_term` and
:meth:`PolicyBatch.param_estimates` per env.
"""

from __future__ import annotations

import inspect
import json
import time
from collections.abc import Callable, Hashable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rfac_gym.lumped import COEFFICIENTS, LumpedModel

from .base import Controller, PerEnv

__all__ = ["PolicyBatch", "BatchGroup", "Shared", "group_keys", "reset_predictor"]


@dataclass(frozen=True)
class Shared:
    """A factory ``env -> predictor`` shared by all the envs whose :class:`Shared` configuration has an equal
    ``key`` (hashable): :class:`PolicyBatch` calls the factory of the first of them once, with the view of all of
    them, so the predictor must predict a batch of observations ``(n, obs_dim) -> (n, 2)``."""

    key: Hashable
    factory: Callable[[Any], Any]


#: A configuration: ``(name, keywords)`` for :func:`policies.make`, a factory ``env -> predictor`` (one env), or a
#: :class:`Shared` factory.
Config = tuple[str, Mapping[str, Any]] | Callable[[Any], Any] | Shared


def _canonical(value: Any) -> str:
    """A hashable text of a keyword value (for grouping equal values)."""
    if isinstance(value, np.ndarray):
        value = value.tolist()
    try:
        return json.dumps(value, sort_keys=True, default=repr)
    except (TypeError, ValueError):
        return repr(value)


def _defaults(cls: type[Controller]) -> dict[str, Any]:
    """The keyword defaults of ``cls.__init__`` (read once per class: a batch asks for every configuration; the
    dict is shared, read only)."""
    out = _DEFAULTS.get(cls)
    if out is None:
        sig = inspect.signature(cls.__init__)
        out = _DEFAULTS[cls] = {
            n: p.default for n, p in sig.parameters.items() if p.default is not inspect.Parameter.empty
        }
    return out


_DEFAULTS: dict[type, dict[str, Any]] = {}


def _class(name: str) -> type[Controller]:
    from .registry import get_class

    return get_class(name)


def group_keys(configs: Sequence[Config]) -> list[Any]:
    """The group of each configuration: equal keys share one controller in a :class:`PolicyBatch`.

    A law's configurations share a group when they agree on every keyword outside its ``per_env_keywords``
    (a per-env keyword whose default is None, such as ``rfac``'s derived poles ``a``, must be given in all or
    none of them). Factories are each their own group; :class:`Shared` factories with equal keys are one group.
    """
    keys: list[Any] = []
    for i, cfg in enumerate(configs):
        if isinstance(cfg, Shared):
            keys.append(("shared", cfg.key))
            continue
        if callable(cfg):
            keys.append(("factory", i))
            continue
        name, kw = cfg
        cls = _class(name)
        per = set(cls.per_env_keywords)
        defaults = _defaults(cls)
        fixed = tuple(sorted((k, _canonical(v)) for k, v in kw.items() if k not in per))
        given_none = tuple(sorted(k for k in per if k not in kw and defaults.get(k) is None))
        keys.append((name, fixed, given_none))
    return keys


class _EnvView:
    """The envs ``idx`` of a vector env, as a controller reads them (``get_attr``, ``num_envs``)."""

    is_vector_env = True

    def __init__(self, env: Any, idx: Sequence[int]) -> None:
        self._env = env
        self._idx = list(idx)
        self.num_envs = len(self._idx)
        self.observation_space = getattr(env, "single_observation_space", None)
        self.action_space = getattr(env, "single_action_space", None)

    def get_attr(self, name: str) -> tuple[Any, ...]:
        values = self._env.get_attr(name)
        return tuple(values[i] for i in self._idx)


@dataclass
class BatchGroup:
    """One controller (or predictor) of a :class:`PolicyBatch` and the envs it serves."""

    policy: Any
    envs: NDArray[np.intp]
    rows: slice | NDArray[np.intp]
    labels: list[str] = field(default_factory=list)


def _as_rows(idx: NDArray[np.intp]) -> slice | NDArray[np.intp]:
    if idx.size and np.all(np.diff(idx) == 1):
        return slice(int(idx[0]), int(idx[-1]) + 1)
    return idx


def reset_predictor(predictor: Any) -> None:
    """Call ``predictor.reset()`` where it has one taking no arguments (a controller forgets its state; an SB3 model
    has none, a ``reset`` that needs arguments is not this one)."""
    fn = getattr(predictor, "reset", None)
    if callable(fn):
        try:
            fn()
        except TypeError:
            pass


def _plain_outputs(cls: type) -> bool:
    """Whether ``cls`` is a :class:`~policies.base.Controller` that keeps the base class's ``phi_hat``,
    ``model_term`` and ``tau_cmd`` properties (copies of its ``_phi_hat``, ``_model_term``, ``_tau_cmd`` buffers,
    one row per env), so a batch may read the buffers directly."""
    plain = _PLAIN.get(cls)
    if plain is None:
        plain = _PLAIN[cls] = issubclass(cls, Controller) and all(
            getattr(cls, name) is getattr(Controller, name) for name in ("phi_hat", "model_term", "tau_cmd")
        )
    return plain


_PLAIN: dict[type, bool] = {}


class PolicyBatch:
    """N configurations, one per env of ``env``, behind one SB3-style ``predict``.

    Args:
        env: a vector env with ``get_attr`` and ``num_envs`` (:class:`rfac_gym.vector.RFACArm2VectorEnv`, an SB3
            VecEnv, a Gymnasium ``SyncVectorEnv``).
        configs: one per env: ``(name, keywords)`` (keywords as :func:`policies.make` takes them; ``model="true"``
            is each env's own true arm), a factory ``env -> predictor`` called with a one-env view, or a
            :class:`Shared` factory (called once per key with the view of its envs).

    Raises:
        ValueError: ``len(configs) != env.num_envs``, an unknown name, or a bad keyword value (the message names
            the env); a group's predictor that returns other than one action row per env.
    """

    def __init__(self, env: Any, configs: Sequence[Config]) -> None:
        n = int(env.num_envs)
        if len(configs) != n:
            raise ValueError(f"PolicyBatch needs one configuration per env: {len(configs)} for num_envs = {n}")
        from . import make

        keys = group_keys(configs)
        order: dict[Any, list[int]] = {}
        for i, k in enumerate(keys):
            order.setdefault(k, []).append(i)
        self.num_envs = n
        self.groups: list[BatchGroup] = []
        for key, members in order.items():
            idx = np.array(members, dtype=np.intp)
            view = _EnvView(env, members)
            if key[0] == "factory":
                factory = configs[members[0]]
                assert callable(factory)
                pol = factory(view)
            elif key[0] == "shared":
                shared = configs[members[0]]
                assert isinstance(shared, Shared)
                try:
                    pol = shared.factory(view)
                except (ValueError, TypeError) as exc:
                    raise type(exc)(f"envs {members}: {exc}") from exc
            else:
                name = key[0]
                per = set(_class(name).per_env_keywords)
                kws = [dict(configs[i][1]) for i in members]  # type: ignore[index]
                defaults = _defaults(_class(name))
                merged: dict[str, Any] = {}
                for kname in sorted({k for kw in kws for k in kw}):
                    values = [kw.get(kname, defaults.get(kname)) for kw in kws]
                    if kname in per and len({_canonical(v) for v in values}) > 1:
                        merged[kname] = PerEnv(values)
                    elif kname in per and kname == "model" and values[0] == "true" and len(members) > 1:
                        merged[kname] = PerEnv(values)  # each env's own true arm
                    else:
                        merged[kname] = values[0]
                try:
                    pol = make(name, view, **merged)
                except (ValueError, TypeError) as exc:
                    raise type(exc)(f"envs {members}: {exc}") from exc
            self.groups.append(BatchGroup(pol, idx, _as_rows(idx)))
        self._single_group = len(self.groups) == 1 and isinstance(self.groups[0].rows, slice)
        nan = np.full((n, 2), np.nan)
        self._phi_hat, self._model_term, self._tau_cmd = nan.copy(), nan.copy(), nan.copy()
        self._compute_s = np.zeros(n)
        self._ref_key: tuple[Any, NDArray[np.float64]] | None = None
        self._ref_models: list[LumpedModel] = []

    def __repr__(self) -> str:
        parts = [f"{type(g.policy).__name__} x {len(g.envs)}" for g in self.groups]
        return f"PolicyBatch(num_envs={self.num_envs}, groups=[{', '.join(parts)}])"

    def reset(self) -> None:
        """Forget every group's state (the next predict starts fresh episodes)."""
        for g in self.groups:
            reset_predictor(g.policy)

    def predict(
        self,
        observation: ArrayLike,
        state: Any = None,
        episode_start: ArrayLike | None = None,
        deterministic: bool = True,
    ) -> tuple[NDArray[np.float32], Any]:
        """One step of every env (SB3 signature); ``observation`` is ``(num_envs, obs_dim)``."""
        obs = np.asarray(observation)
        if obs.ndim != 2 or obs.shape[0] != self.num_envs:
            raise ValueError(f"observation must have shape ({self.num_envs}, obs_dim), got {obs.shape}")
        es = None if episode_start is None else np.asarray(episode_start)
        if es is not None and es.shape != (self.num_envs,):
            es = np.broadcast_to(es, (self.num_envs,))
        perf = time.perf_counter
        if self._single_group:
            g = self.groups[0]
            t0 = perf()
            action, _ = g.policy.predict(obs, state=None, episode_start=es, deterministic=True)
            self._compute_s[:] = (perf() - t0) / self.num_envs
            self._collect(g, slice(None))
            return _rows_of(action, g, obs.shape[0]), state
        out = np.empty((self.num_envs, 2), dtype=np.float32)
        for g in self.groups:  # one predict per group (a loop over groups, never over envs)
            t0 = perf()
            a, _ = g.policy.predict(
                obs[g.rows], state=None, episode_start=None if es is None else es[g.rows], deterministic=True
            )
            self._compute_s[g.rows] = (perf() - t0) / len(g.envs)
            out[g.rows] = _rows_of(a, g, len(g.envs))
            self._collect(g, g.rows)
        return out, state

    @property
    def compute_s(self) -> NDArray[np.float64]:
        """Each env's share of the last ``predict`` [s]: its group's wall time divided by the group's envs,
        (num_envs,)."""
        return self._compute_s.copy()

    def _collect(self, g: BatchGroup, rows: slice | NDArray[np.intp]) -> None:
        m = len(g.envs)
        pol = g.policy
        if _plain_outputs(type(pol)):  # a Controller's own buffers, (m, 2) each: read without the property's copy
            ph, mt, tc = pol._phi_hat, pol._model_term, pol._tau_cmd
            if np.shape(ph) == np.shape(mt) == np.shape(tc) == (m, 2):  # (else as below, which names a bad shape)
                self._phi_hat[rows] = ph
                self._model_term[rows] = mt
                self._tau_cmd[rows] = tc
                return
        for attr, buf in (("phi_hat", self._phi_hat), ("model_term", self._model_term), ("tau_cmd", self._tau_cmd)):
            v = getattr(pol, attr, None)
            buf[rows] = np.nan if v is None else np.reshape(v, (m, 2))

    def last_outputs(self) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """``(phi_hat, model_term, tau_cmd, compute_s)`` of the last :meth:`predict` as the batch's own buffers
        (no copies: read them before the next ``predict``; the properties of the same names return copies)."""
        return self._phi_hat, self._model_term, self._tau_cmd, self._compute_s

    @property
    def phi_hat(self) -> NDArray[np.float64]:
        """Each env's ``phi_hat`` of the last step [N m], (num_envs, 2) (NaN: the policy has none)."""
        return self._phi_hat.copy()

    @property
    def model_term(self) -> NDArray[np.float64]:
        """Each env's estimated model term of the last step [N m], (num_envs, 2)."""
        return self._model_term.copy()

    @property
    def tau_cmd(self) -> NDArray[np.float64]:
        """Each env's torque command before saturation [N m], (num_envs, 2)."""
        return self._tau_cmd.copy()

    def reference_model_term(
        self, true_coefficients: ArrayLike, coulomb: ArrayLike | None = None
    ) -> NDArray[np.float64]:
        """Each env's model term re-evaluated with its true arm [N m]: the coefficients ``(num_envs, 12)`` and the
        Coulomb friction levels ``coulomb`` ``(num_envs, 2)`` [N m] (default none; an arm's ``model.lumped.coulomb``,
        as the single env's true model has them). NaN rows for policies without one (see
        :meth:`policies.base.Controller.reference_model_term`)."""
        p = np.asarray(true_coefficients, dtype=np.float64)
        fc = np.zeros((self.num_envs, 2)) if coulomb is None else np.asarray(coulomb, dtype=np.float64)
        if fc.shape != (self.num_envs, 2):
            raise ValueError(f"coulomb must have shape ({self.num_envs}, 2) (one pair per env), got {fc.shape}")
        key = np.concatenate([p.reshape(self.num_envs, -1), fc], axis=1)
        if (
            self._ref_key is None
            or self._ref_key[0] is not true_coefficients
            or not np.array_equal(self._ref_key[1], key)
        ):
            # one model per group, built once per true-arm table (the lockstep harness asks every step)
            self._ref_models = [LumpedModel(p[g.envs], fc[g.envs]) for g in self.groups]
            self._ref_key = (true_coefficients, key)
        out = np.full((self.num_envs, 2), np.nan)
        for g, model in zip(self.groups, self._ref_models):
            fn = getattr(g.policy, "reference_model_term", None)
            if fn is None:
                continue
            v = fn(model)
            if v is not None:
                out[g.rows] = np.reshape(v, (len(g.envs), 2))
        return out

    def param_estimates(self) -> NDArray[np.float64]:
        """Each env's current estimate of the 12 coefficients ``(num_envs, 12)`` for laws that estimate them
        (``"coefficients"`` in its ``identification``: the law's ``param_estimate()``), NaN rows for the others."""
        out = np.full((self.num_envs, 12), np.nan)
        for g in self.groups:
            law = coefficient_law(g.policy)
            if law is None:
                continue
            est = law.param_estimate()
            m = len(g.envs)
            out[g.rows] = np.column_stack([np.reshape(est[c], (m, -1))[:, 0] for c in COEFFICIENTS])
        return out


def _rows_of(action: Any, g: BatchGroup, m: int) -> NDArray[np.float32]:
    """A group's action as ``(m, 2)`` float32; ValueError when it is not one row per env (a predictor that does
    not predict batches would otherwise be broadcast to all its envs)."""
    a = np.asarray(action, dtype=np.float32)
    if a.size != 2 * m:
        raise ValueError(
            f"envs {g.envs.tolist()}: {type(g.policy).__name__}.predict returned an action of shape {a.shape} for "
            f"{m} observations (it must predict a batch: one row of 2 per env)"
        )
    return a.reshape(m, 2)


def coefficient_law(policy: Any) -> Any:
    """The law (the policy or a hybrid's ``base``) that estimates the 12 coefficients itself (it declares
    ``"coefficients"`` in its ``identification``), or None."""
    for obj in (policy, getattr(policy, "base", None)):
        if obj is not None and "coefficients" in getattr(obj, "identification", ()):
            return obj
    return None

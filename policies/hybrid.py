"""Hybrid agents: a base controller plus a trained Stable-Baselines3 residual, as one SB3-style policy.

:class:`HybridAgent` holds a base controller (built for the env it will drive) and an SB3 model trained on
:class:`policies.residual.ResidualEnv`; its ``predict(observation, state, episode_start, deterministic)`` takes the
*environment's* observation (shape (13,) or (n_envs, 13)) and returns the environment's action, running the base
every control step and the residual policy every ``1 / (rate dt)`` steps through the same
:class:`~policies.residual.ResidualComposer` as in training. It therefore works with
``stable_baselines3.common.evaluation.evaluate_policy``, the harness (``eval.evaluation.evaluate``) and
``rfac-bench compare --policies rfac,path/to/agent.zip``.

Agent files
-----------
:func:`save_agent` writes SB3's usual zip (``model.save``) plus one JSON member, ``rfac_agent.json``, with everything
needed to rebuild the agent: the algorithm, the policy architecture (``policy_kwargs``), the residual composition
(base name and keywords, scale, units, injection, rate, features, filter gains, the guards ``saturation_guard`` and
``error_guard``), the observation size and the env keywords it was trained on. Files written before the guards
existed lack those two keys and load with the guards off. Writes are atomic (temporary file, then ``os.replace``).

:func:`load_agent` never unpickles anything from the file: it reads ``rfac_agent.json``, builds a fresh model of the
saved architecture, and calls ``model.set_parameters(path)``, which reads only the ``*.pth`` tensors with
``torch.load(weights_only=True)`` (SB3's ``data`` member, which holds cloudpickled objects, is never read). A file
that is not a zip, lacks the JSON, has a malformed JSON, or whose tensors do not match the saved architecture
raises ``ValueError`` naming the file and the problem.

Plain Stable-Baselines3 agents
------------------------------
:func:`load_sb3_agent` (``rfac-bench compare --policies sac:path/to/agent.zip``; also ``td3``, ``ppo``, ``a2c``,
``ddpg``) loads a zip written by any SB3 script (RL Zoo, ``model.save``) as an :class:`SB3Agent` that acts on the
env's observation directly. It never unpickles the file either: it builds a fresh ``MlpPolicy`` model of the named
algorithm from the env's spaces and calls ``model.set_parameters(path)`` (tensors only, ``weights_only``). The
architecture comes from the spec's keywords (``net_arch``, ``activation_fn``, ``use_sde``, ``n_critics``), else from
the plain-JSON fields of the zip's ``data`` member (``policy_kwargs.net_arch``, the *name* of
``policy_kwargs.activation_fn``, ``use_sde``; its pickled ``:serialized:`` entries are never decoded), else from the
tensors' shapes (the activation then defaults to SB3's: ReLU for SAC/TD3/DDPG, Tanh for PPO/A2C). A mismatch is a
``ValueError`` naming the file, what was tried and what the tensors say. ``unsafe_pickle=True`` uses
``ALGO.load(path)`` instead, which unpickles ``data`` and so can run arbitrary code from the file (opt-in only).

Zero initialisation
-------------------
:func:`zero_init_residual` sets the last layer of the residual network to zero (weights and bias) so that an
untrained hybrid *is* its base controller (deterministic action ``tanh(0) = 0`` / mean 0): SAC ``actor.mu``, TD3
``actor.mu``'s last ``Linear`` (copied to ``actor_target``), PPO ``action_net``.
"""

from __future__ import annotations

import json
import math
import os
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import ArrayLike, NDArray

from rfac_gym.io import to_jsonable

from .residual import ResidualComposer, make_base, rate_to_decimation

__all__ = [
    "HybridAgent",
    "load_agent",
    "save_agent",
    "read_agent_config",
    "zero_init_residual",
    "build_model",
    "policy_kwargs_to_json",
    "policy_kwargs_from_json",
    "ALGOS",
    "SB3_ALGOS",
    "SB3_AGENT_KEYWORDS",
    "SB3Agent",
    "load_sb3_agent",
    "AGENT_CONFIG_NAME",
    "AGENT_FORMAT",
]

#: Supported SB3 algorithms (name -> import path).
ALGOS: dict[str, str] = {"sac": "stable_baselines3:SAC", "td3": "stable_baselines3:TD3", "ppo": "stable_baselines3:PPO"}
#: Name of the JSON member inside an agent zip.
AGENT_CONFIG_NAME = "rfac_agent.json"
AGENT_FORMAT = "rfac-gym-agent"
AGENT_FORMAT_VERSION = 1

_ACTIVATIONS = ("ReLU", "Tanh", "ELU", "LeakyReLU", "GELU", "SiLU", "Sigmoid")
#: Residual settings stored in an agent file (the keywords of ResidualComposer plus base and rate).
_RESIDUAL_KEYS = (
    "base",
    "base_kwargs",
    "scale",
    "units",
    "injection",
    "rate",
    "features",
    "filter_kp",
    "filter_kv",
    "saturation_guard",
    "error_guard",
)


def algo_class(algo: str) -> type:
    """The SB3 class of ``algo`` (``"sac"``, ``"td3"`` or ``"ppo"``)."""
    if algo not in ALGOS:
        raise ValueError(f"unknown algorithm {algo!r}; valid: {', '.join(ALGOS)}")
    import importlib

    module, _, name = ALGOS[algo].partition(":")
    return getattr(importlib.import_module(module), name)


# -- policy_kwargs <-> JSON ------------------------------------------------------------------------
def policy_kwargs_to_json(policy_kwargs: Mapping[str, Any] | None) -> dict[str, Any]:
    """JSON-friendly ``policy_kwargs``: activation functions by name; anything else must be plain data."""
    out: dict[str, Any] = {}
    for k, v in dict(policy_kwargs or {}).items():
        if k == "activation_fn":
            name = v if isinstance(v, str) else getattr(v, "__name__", None)
            if name not in _ACTIVATIONS:
                raise ValueError(f"policy_kwargs.activation_fn must be one of {_ACTIVATIONS}, got {v!r}")
            out[k] = name
        elif isinstance(v, (str, int, float, bool, list, dict, type(None))):
            json.dumps(v)  # raises TypeError on non-JSON content
            out[k] = v
        elif isinstance(v, tuple):
            out[k] = list(v)
        else:
            raise ValueError(
                f"policy_kwargs.{k} = {v!r} cannot be stored as JSON (only plain data and "
                f"activation_fn names are supported)"
            )
    return out


def policy_kwargs_from_json(data: Mapping[str, Any] | None) -> dict[str, Any]:
    """Inverse of :func:`policy_kwargs_to_json` (activation names -> ``torch.nn`` classes)."""
    out = dict(data or {})
    if "activation_fn" in out:
        name = out["activation_fn"]
        if name not in _ACTIVATIONS:
            raise ValueError(f"policy_kwargs.activation_fn must be one of {_ACTIVATIONS}, got {name!r}")
        import torch.nn

        out["activation_fn"] = getattr(torch.nn, name)
    for k in ("features_extractor_class", "optimizer_class", "net_arch_fn"):
        if k in out:
            raise ValueError(f"policy_kwargs.{k} is not supported in agent files")
    return out


# -- models -----------------------------------------------------------------------------------------
class _SpacesEnv(gym.Env):
    """A placeholder env carrying only the spaces, to build a model that will never be trained."""

    def __init__(self, observation_space: gym.Space, action_space: gym.Space) -> None:
        self.observation_space = observation_space
        self.action_space = action_space

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> Any:  # pragma: no cover
        raise RuntimeError("this placeholder env only carries spaces; it cannot be reset")

    def step(self, action: Any) -> Any:  # pragma: no cover
        raise RuntimeError("this placeholder env only carries spaces; it cannot be stepped")


def build_model(
    algo: str,
    env: Any,
    *,
    policy: str = "MlpPolicy",
    policy_kwargs: Mapping[str, Any] | None = None,
    seed: int | None = None,
    device: str = "cpu",
    verbose: int = 0,
    **algo_kwargs: Any,
) -> Any:
    """A fresh SB3 model (``policy_kwargs`` may name activation functions as strings).

    Raises:
        ValueError: unknown algorithm or an unknown keyword for it (the message lists the valid ones).
    """
    cls = algo_class(algo)
    import inspect

    valid = [p for p in inspect.signature(cls).parameters if p not in ("self", "policy", "env")]
    bad = sorted(set(algo_kwargs) - set(valid))
    if bad:
        raise ValueError(f"unknown {algo} hyperparameter(s) {bad}; valid: {', '.join(valid)}")
    return cls(
        policy,
        env,
        policy_kwargs=policy_kwargs_from_json(policy_kwargs),
        seed=seed,
        device=device,
        verbose=verbose,
        **algo_kwargs,
    )


def zero_init_residual(model: Any) -> None:
    """Zero the last layer of the residual network (weights and bias): the untrained policy outputs 0.

    SAC: ``policy.actor.mu``; TD3: the last ``Linear`` of ``policy.actor.mu`` (then ``actor_target`` is re-synced);
    PPO: ``policy.action_net``.
    """
    import torch

    policy = model.policy
    name = type(model).__name__.lower()
    with torch.no_grad():
        if name == "sac":
            layer = policy.actor.mu
            if not isinstance(layer, torch.nn.Linear):  # gSDE with clip_mean wraps it in a Sequential
                layer = [m for m in layer.modules() if isinstance(m, torch.nn.Linear)][-1]
            layer.weight.zero_()
            layer.bias.zero_()
        elif name == "td3":
            layer = [m for m in policy.actor.mu.modules() if isinstance(m, torch.nn.Linear)][-1]
            layer.weight.zero_()
            layer.bias.zero_()
            policy.actor_target.load_state_dict(policy.actor.state_dict())
        elif name == "ppo":
            policy.action_net.weight.zero_()
            policy.action_net.bias.zero_()
        else:
            raise ValueError(f"zero_init_residual supports SAC, TD3 and PPO, got {type(model).__name__}")


# -- the agent ----------------------------------------------------------------------------------------
def _env_attr(env: Any, name: str) -> Any:
    if hasattr(env, "get_attr") and hasattr(env, "num_envs"):
        return env.get_attr(name)[0]
    return getattr(getattr(env, "unwrapped", env), name)


class _EnvView:
    """What :class:`ResidualComposer` reads, taken from a gymnasium Env or the first env of an SB3 VecEnv."""

    def __init__(self, env: Any) -> None:
        for attr in ("dt", "tau_max", "observation_layout"):
            setattr(self, attr, _env_attr(env, attr))
        try:
            self.duration = _env_attr(env, "duration")
        except AttributeError:
            self.duration = 1.0


class HybridAgent:
    """A base controller plus a trained residual policy, with SB3's ``predict``.

    Args:
        model: a trained SB3 model (``model.predict(features, deterministic=...)``) whose observation is the
            residual feature vector of the composition below.
        env: the environment the agent will drive (a gymnasium Env or an SB3 VecEnv); the base controller is
            built for it.
        base: controller name, controller object or None (``"none"``): the residual commands the whole action.
        base_kwargs: keywords for :func:`policies.make`.
        scale, units, injection, features, filter_kp, filter_kv: as :class:`~policies.residual.ResidualComposer`.
        saturation_guard, error_guard: the composer's guards (off by default): no residual on a joint whose previous
            command was at the current limit; fade the residual out from a joint error of ``error_guard`` [rad]
            (none from twice it). See :class:`~policies.residual.ResidualComposer`.
        rate: residual decisions per second [Hz].
        name: label in benchmark tables (default ``"<algo>+<base>"``).
        config: the agent file's configuration (kept for reference, :attr:`config`).

    After each ``predict`` the base controller's ``phi_hat``, ``model_term`` and ``tau_cmd`` are available as
    attributes (NaN without a base), so the harness records them as for any controller; ``residual`` holds the
    residual torque held [N m] (``composer.r_eff`` what was injected after the guards). ``residual_bound_fraction``
    and ``guarded_fraction`` are the fractions of control steps since the episode start with the residual action
    at its bound, resp. reduced by a guard (a float for one env, one per env otherwise).
    """

    def __init__(
        self,
        model: Any,
        env: Any,
        base: Any = "rfac",
        *,
        base_kwargs: Mapping[str, Any] | None = None,
        scale: Any = 1.0,
        units: str = "torque",
        injection: str | None = None,
        rate: float = 100.0,
        features: Sequence[str] | None = None,
        filter_kp: Any = None,
        filter_kv: Any = None,
        saturation_guard: bool = False,
        error_guard: float | None = None,
        name: str | None = None,
        config: Mapping[str, Any] | None = None,
    ) -> None:
        if not hasattr(model, "predict"):
            raise TypeError(f"model must be an SB3 model with predict(), got {type(model).__name__}")
        self.model = model
        controller = make_base(base, env, base_kwargs)
        self.base = controller
        self.base_name = base if isinstance(base, str) or base is None else getattr(base, "name", type(base).__name__)
        if self.base_name is None:
            self.base_name = "none"
        view = _EnvView(env)
        self.composer = ResidualComposer(
            view,
            controller,
            scale=scale,
            units=units,
            injection=injection,
            features=features,
            filter_kp=filter_kp,
            filter_kv=filter_kv,
            saturation_guard=saturation_guard,
            error_guard=error_guard,
        )
        self.rate = float(rate)
        self.decimation = rate_to_decimation(rate, self.composer.dt)
        space = getattr(model, "observation_space", None)
        if space is not None and tuple(space.shape) != (self.composer.feature_dim,):
            raise ValueError(
                f"the model observes {tuple(space.shape)} but this composition produces "
                f"({self.composer.feature_dim},) features {self.composer.features}"
            )
        self.name = name or f"{type(model).__name__.lower()}+{self.base_name}"
        self.config = dict(config or {})
        self._single = False
        self.reset(0)

    def __repr__(self) -> str:
        return (
            f"HybridAgent(name={self.name!r}, base={self.base_name!r}, injection={self.composer.injection!r}, "
            f"rate={self.rate:g} Hz)"
        )

    def settings(self) -> dict[str, Any]:
        """The residual composition as JSON-friendly keywords (without ``base_kwargs``)."""
        return {"base": self.base_name, **self.composer.settings(), "rate": self.rate}

    # -- SB3 policy interface ------------------------------------------------------------------
    def reset(self, n_envs: int | None = None) -> None:
        """Forget all state: the next ``predict`` starts a new episode in every env."""
        n = self.composer.n if n_envs is None else int(n_envs)
        self.composer.reset(n)
        self._counter = np.zeros(n, dtype=np.int64)
        self._fresh = np.ones(n, dtype=bool)
        if self.base is not None and hasattr(self.base, "reset"):
            self.base.reset(n)

    def predict(
        self,
        observation: ArrayLike,
        state: Any = None,
        episode_start: ArrayLike | None = None,
        deterministic: bool = True,
    ) -> tuple[NDArray[np.float32], Any]:
        """One control step: the env action for env observation(s) ``observation`` ((13,) or (n_envs, 13)).

        ``deterministic`` applies to the residual policy (the base is deterministic). ``state`` is passed through.
        """
        obs = np.asarray(observation, dtype=np.float64)
        single = obs.ndim == 1
        if single:
            obs = obs.reshape(1, -1)
        if obs.ndim != 2:
            raise ValueError(f"observation must have shape (obs_dim,) or (n_envs, obs_dim), got {obs.shape}")
        if not np.all(np.isfinite(obs)):
            raise ValueError("observation contains non-finite values")
        n = obs.shape[0]
        if n != self.composer.n:
            self.reset(n)
        mask = self._fresh.copy()
        if episode_start is not None:
            es = np.asarray(episode_start).reshape(-1)
            if es.size == 1 and n > 1:
                es = np.repeat(es, n)
            if es.shape != (n,):
                raise ValueError(f"episode_start must have shape ({n},), got {np.shape(episode_start)}")
            mask |= es.astype(bool)
        if mask.any():
            self.composer.start(mask)
            self._counter[mask] = 0
        due = self._counter % self.decimation == 0
        if due.any():
            feats = self.composer.observe(obs)
            act, _ = self.model.predict(feats, deterministic=deterministic)
            self.composer.set_residual(np.asarray(act, dtype=np.float64).reshape(n, 2), due)
        action = self.composer.control(obs, mask)
        self._counter += 1
        self._fresh[:] = False
        self._single = single
        return (action[0] if single else action), state

    # -- what the harness records ----------------------------------------------------------------
    def _base_attr(self, attr: str) -> NDArray:
        v = getattr(self.base, attr, None) if self.base is not None else None
        arr = np.full((max(self.composer.n, 1), 2), np.nan) if v is None else np.asarray(v, dtype=np.float64)
        arr = arr.reshape(-1, 2)
        return arr[0] if self._single else arr

    @property
    def phi_hat(self) -> NDArray:
        """The base controller's estimate of ``phi = tau - qdd`` [N m] (NaN without one)."""
        return self._base_attr("phi_hat")

    @property
    def model_term(self) -> NDArray:
        """The base controller's model term [N m] (NaN without one)."""
        return self._base_attr("model_term")

    @property
    def tau_cmd(self) -> NDArray:
        """The torque command before saturation [N m]: the base's (it includes a reference-injected residual);
        without a base, the residual injected (after the guards)."""
        if self.base is None:
            r = self.composer.r_eff
            return r[0].copy() if self._single else r.copy()
        return self._base_attr("tau_cmd")

    @property
    def residual(self) -> NDArray:
        """The residual torque held now [N m] (reference acceleration for ``ctc``)."""
        r = self.composer.r
        return r[0].copy() if self._single else r.copy()

    def _per_env(self, values: NDArray[np.float64]) -> float | NDArray[np.float64]:
        return float(values[0]) if values.shape == (1,) else values.copy()

    @property
    def residual_bound_fraction(self) -> float | NDArray[np.float64]:
        """Fraction of the control steps since the episode start with the residual action at its bound
        (``|action_j| >= 0.99`` on a joint): a float for one env, an array (n_envs,) otherwise."""
        return self._per_env(self.composer.bound_fraction)

    @property
    def guarded_fraction(self) -> float | NDArray[np.float64]:
        """Fraction of the control steps since the episode start where a guard reduced the residual on a joint:
        a float for one env, an array (n_envs,) otherwise."""
        return self._per_env(self.composer.guarded_fraction)

    def param_estimate(self) -> Any:
        """The base controller's parameter estimates (or None)."""
        f = getattr(self.base, "param_estimate", None)
        return f() if callable(f) else None

    def save(
        self,
        path: str | os.PathLike[str],
        *,
        base_kwargs: Mapping[str, Any] | None = None,
        env_kwargs: Mapping[str, Any] | None = None,
        extra: Mapping[str, Any] | None = None,
    ) -> Path:
        """Save as an agent file (see :func:`save_agent`)."""
        cfg = agent_config(
            self.model,
            {**self.settings(), "base_kwargs": dict(base_kwargs or {})},
            self.composer.feature_dim,
            env_kwargs=env_kwargs,
            extra={**self.config.get("extra", {}), **dict(extra or {})},
        )
        return save_agent(self.model, path, cfg)


# -- files -------------------------------------------------------------------------------------------
def _jsonable(value: Any) -> Any:
    """Plain JSON for agent files (:func:`rfac_gym.io.to_jsonable`, strict): a callable or object raises."""
    try:
        return to_jsonable(value, strict=True)
    except ValueError as exc:
        raise ValueError(str(exc).replace("as plain JSON", "in an agent file")) from None


def _load_kwargs(model: Any) -> dict[str, Any]:
    """Constructor keywords that change which tensors a model saves (needed for an exact ``set_parameters``)."""
    name = type(model).__name__.lower()
    if name == "sac":
        auto = getattr(model, "ent_coef_optimizer", None) is not None
        return {
            "ent_coef": "auto" if auto else float(getattr(model, "ent_coef", 0.0)),
            "use_sde": bool(getattr(model, "use_sde", False)),
        }
    if name == "ppo":
        return {"use_sde": bool(getattr(model, "use_sde", False))}
    return {}


def agent_config(
    model: Any,
    residual: Mapping[str, Any],
    observation_dim: int,
    *,
    env_kwargs: Mapping[str, Any] | None = None,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The ``rfac_agent.json`` content for ``model`` with the residual composition ``residual``."""
    algo = type(model).__name__.lower()
    if algo not in ALGOS:
        raise ValueError(f"only {', '.join(ALGOS)} agents can be saved, got {type(model).__name__}")
    missing = [k for k in ("base", "scale", "units", "injection", "rate", "features") if k not in residual]
    if missing:
        raise ValueError(f"residual settings lack {missing}")
    import stable_baselines3

    return _jsonable(
        {
            "format": AGENT_FORMAT,
            "version": AGENT_FORMAT_VERSION,
            "algo": algo,
            "policy": "MlpPolicy",
            "policy_kwargs": policy_kwargs_to_json(getattr(model, "policy_kwargs", None)),
            "load_kwargs": _load_kwargs(model),
            "residual": {k: residual.get(k) for k in _RESIDUAL_KEYS if k in residual},
            "observation_dim": int(observation_dim),
            "action_dim": 2,
            "num_timesteps": int(getattr(model, "num_timesteps", 0)),
            "env_kwargs": dict(env_kwargs or {}),
            "sb3_version": stable_baselines3.__version__,
            "extra": dict(extra or {}),
        }
    )


def save_agent(model: Any, path: str | os.PathLike[str], config: Mapping[str, Any]) -> Path:
    """Write ``model`` and its ``config`` (from :func:`agent_config`) to ``path`` (a ``.zip``), atomically."""
    path = Path(path)
    if path.suffix.lower() != ".zip":
        raise ValueError(f"agent files end in .zip, got {str(path)!r}")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}.zip")
    try:
        model.save(tmp)
        with zipfile.ZipFile(tmp, "a", compression=zipfile.ZIP_DEFLATED) as zf:
            zf.writestr(AGENT_CONFIG_NAME, json.dumps(dict(config), indent=2, allow_nan=False) + "\n")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def read_agent_config(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The validated ``rfac_agent.json`` of an agent file (nothing else in the file is read).

    Raises:
        ValueError: missing file, not a zip, no or malformed JSON, unknown format/version/algorithm, bad fields.
    """
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"agent file {str(p)!r} does not exist")
    try:
        with zipfile.ZipFile(p) as zf:
            if AGENT_CONFIG_NAME not in zf.namelist():
                raise ValueError(
                    f"{str(p)!r} has no {AGENT_CONFIG_NAME}: it is not an agent saved by rfac-gym "
                    f"(rfac-bench train / policies.hybrid.save_agent), or it is truncated or corrupt; "
                    f"a plain SB3 zip is not loaded this way (its 'data' member would be unpickled): name its "
                    f"algorithm to load only its tensors, e.g. sac:{p} (also td3, ddpg, ppo, a2c)"
                )
            raw = zf.read(AGENT_CONFIG_NAME).decode("utf-8")
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{str(p)!r} is not a valid agent file (corrupt or not a zip archive): {exc}") from exc
    try:
        cfg = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{str(p)!r}: {AGENT_CONFIG_NAME} is not valid JSON: {exc}") from exc
    if not isinstance(cfg, dict) or cfg.get("format") != AGENT_FORMAT:
        raise ValueError(f"{str(p)!r}: {AGENT_CONFIG_NAME} is not an {AGENT_FORMAT} description")
    if cfg.get("version") != AGENT_FORMAT_VERSION:
        raise ValueError(
            f"{str(p)!r}: agent format version {cfg.get('version')!r} is not supported "
            f"(this version reads {AGENT_FORMAT_VERSION})"
        )
    if cfg.get("algo") not in ALGOS:
        raise ValueError(f"{str(p)!r}: unknown algorithm {cfg.get('algo')!r}; valid: {', '.join(ALGOS)}")
    res = cfg.get("residual")
    if not isinstance(res, dict) or any(k not in res for k in ("base", "scale", "units", "rate", "features")):
        raise ValueError(
            f"{str(p)!r}: {AGENT_CONFIG_NAME} lacks the residual settings (base, scale, units, rate, features)"
        )
    guard = res.get("saturation_guard")
    if guard is not None and not isinstance(guard, bool):
        raise ValueError(f"{str(p)!r}: residual.saturation_guard must be true or false, got {guard!r}")
    limit = res.get("error_guard")
    if limit is not None and (
        isinstance(limit, bool) or not isinstance(limit, (int, float)) or not math.isfinite(limit) or limit <= 0
    ):
        raise ValueError(f"{str(p)!r}: residual.error_guard must be null or a number > 0 [rad], got {limit!r}")
    dim = cfg.get("observation_dim")
    if isinstance(dim, bool) or not isinstance(dim, int) or dim < 1:
        raise ValueError(f"{str(p)!r}: observation_dim must be a positive integer, got {dim!r}")
    for key in ("policy_kwargs", "load_kwargs", "env_kwargs"):
        if not isinstance(cfg.get(key, {}), dict):
            raise ValueError(f"{str(p)!r}: {key} must be a JSON object")
    return cfg


def load_agent(
    path: str | os.PathLike[str], env: Any = None, *, device: str = "cpu", name: str | None = None
) -> HybridAgent:
    """Load an agent file safely (no unpickling) as a :class:`HybridAgent` driving ``env``.

    Args:
        path: an agent ``.zip`` written by :func:`save_agent` (``rfac-bench train``'s ``best.zip`` / ``last.zip``).
        env: the environment to drive (gymnasium Env or SB3 VecEnv). None: build ``RFAC-Arm2-v0`` with the env
            keywords the agent was trained on.
        device: torch device for the network (default ``"cpu"``).
        name: label in benchmark tables (default: the file's stem, e.g. ``best``).

    Raises:
        ValueError: the file is missing, corrupt, not an rfac-gym agent, or its tensors do not match its saved
            architecture; or the env's observation does not fit the agent.
    """
    cfg = read_agent_config(path)
    res = cfg["residual"]
    if env is None:
        import rfac_gym  # noqa: F401  (registers the env id)

        try:
            env = gym.make("RFAC-Arm2-v0", disable_env_checker=True, **cfg.get("env_kwargs", {}))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{str(path)!r}: cannot rebuild the training env from its env_kwargs: {exc}") from exc
    obs_space = gym.spaces.Box(-50.0, 50.0, shape=(cfg["observation_dim"],), dtype=np.float32)
    act_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
    algo = cfg["algo"]
    extra: dict[str, Any] = dict(cfg.get("load_kwargs", {}))
    if algo in ("sac", "td3"):
        extra.update(buffer_size=1, learning_starts=0)
    try:
        model = build_model(
            algo, _SpacesEnv(obs_space, act_space), policy_kwargs=cfg.get("policy_kwargs", {}), device=device, **extra
        )
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{str(path)!r}: cannot build a {algo} model from the saved configuration: {exc}") from exc
    try:
        agent = HybridAgent(
            model,
            env,
            res["base"],
            base_kwargs=res.get("base_kwargs") or None,
            scale=res["scale"],
            units=res["units"],
            injection=res.get("injection"),
            rate=res["rate"],
            features=res["features"],
            filter_kp=res.get("filter_kp"),
            filter_kv=res.get("filter_kv"),
            # absent in files written before the guards existed: off
            saturation_guard=bool(res.get("saturation_guard") or False),
            error_guard=res.get("error_guard"),
            name=name or Path(path).stem,
            config=cfg,
        )
    except (TypeError, ValueError, KeyError) as exc:
        raise ValueError(f"{str(path)!r}: the saved residual settings {res!r} do not fit this env: {exc}") from exc
    try:
        model.set_parameters(str(path), exact_match=True, device=device)
    except Exception as exc:
        raise ValueError(
            f"{str(path)!r}: the saved network parameters are corrupt or do not match the saved "
            f"architecture ({type(exc).__name__}: {exc})"
        ) from exc
    return agent


# -- plain SB3 zips (ALGO:PATH) --------------------------------------------------------------------
#: Algorithms whose plain SB3 zips :func:`load_sb3_agent` reads (name -> import path).
SB3_ALGOS: dict[str, str] = {
    "sac": "stable_baselines3:SAC",
    "td3": "stable_baselines3:TD3",
    "ddpg": "stable_baselines3:DDPG",
    "ppo": "stable_baselines3:PPO",
    "a2c": "stable_baselines3:A2C",
}
#: Keywords of :func:`load_sb3_agent` that describe the network (``ALGO:PATH:KEY=VALUE``).
SB3_AGENT_KEYWORDS: tuple[str, ...] = ("net_arch", "activation_fn", "use_sde", "n_critics")
_OFF_POLICY = ("sac", "td3", "ddpg")
#: SB3's default activation per algorithm (used when neither the spec nor the file's JSON names one).
_DEFAULT_ACTIVATION = {"sac": "ReLU", "td3": "ReLU", "ddpg": "ReLU", "ppo": "Tanh", "a2c": "Tanh"}
_MAX_DATA_BYTES = 16 * 2**20


class SB3Agent:
    """A plain Stable-Baselines3 model acting on the env's observation (``predict`` passes through).

    It has no ``phi_hat`` / ``model_term``: the harness records NaN for them.
    """

    def __init__(self, model: Any, name: str, source: str = "") -> None:
        self.model = model
        self.name = name
        self.source = source

    def __repr__(self) -> str:
        return f"SB3Agent(name={self.name!r}, algo={type(self.model).__name__}, {self.source})"

    def predict(
        self,
        observation: ArrayLike,
        state: Any = None,
        episode_start: ArrayLike | None = None,
        deterministic: bool = True,
    ) -> tuple[Any, Any]:
        return self.model.predict(observation, state=state, episode_start=episode_start, deterministic=deterministic)


def _sb3_class(algo: str) -> Any:
    if algo not in SB3_ALGOS:
        raise ValueError(f"unknown algorithm {algo!r} for a plain SB3 agent; valid: {', '.join(SB3_ALGOS)}")
    import importlib

    module, _, name = SB3_ALGOS[algo].partition(":")
    return getattr(importlib.import_module(module), name)


def _layer_sizes(sd: Mapping[str, Any], prefix: str) -> list[int]:
    """Output sizes of the ``Linear`` layers ``{prefix}.{i}.weight`` of a ``Sequential``, in order."""
    idx = sorted(
        int(k[len(prefix) + 1 : -len(".weight")])
        for k in sd
        if k.startswith(prefix + ".") and k.endswith(".weight") and k[len(prefix) + 1 : -len(".weight")].isdigit()
    )
    return [int(sd[f"{prefix}.{i}.weight"].shape[0]) for i in idx]


def _from_tensors(algo: str, sd: Mapping[str, Any]) -> dict[str, Any]:
    """What the policy tensors' names and shapes say about the architecture (net_arch, use_sde, n_critics)."""
    out: dict[str, Any] = {}
    if algo in _OFF_POLICY:
        pi = _layer_sizes(sd, "actor.latent_pi") if algo == "sac" else _layer_sizes(sd, "actor.mu")[:-1]
        qf = _layer_sizes(sd, "critic.qf0")[:-1]
        if pi or qf:
            out["net_arch"] = pi if pi == qf else {"pi": pi, "qf": qf}
        n = sum(1 for k in sd if k.startswith("critic.qf") and k.endswith(".0.weight") and k.count(".") == 3)
        if n:
            out["n_critics"] = n
        if algo == "sac":
            out["use_sde"] = "actor.log_std" in sd and "actor.log_std.weight" not in sd
    else:
        pi, vf = _layer_sizes(sd, "mlp_extractor.policy_net"), _layer_sizes(sd, "mlp_extractor.value_net")
        out["net_arch"] = pi if pi == vf else {"pi": pi, "vf": vf}
        log_std = sd.get("log_std")
        if log_std is not None:
            out["use_sde"] = len(log_std.shape) == 2
    return out


def _tensor_family(sd: Mapping[str, Any]) -> tuple[str, ...] | None:
    """The algorithms whose MlpPolicy has these tensor names (None: not recognised)."""
    if any(k.startswith("actor.latent_pi.") for k in sd):
        return ("sac",)
    if any(k.startswith("actor.mu.") for k in sd):
        return ("td3", "ddpg")
    if any(k.startswith("mlp_extractor.") for k in sd):
        return ("ppo", "a2c")
    return None


def _from_data_json(zf: zipfile.ZipFile) -> dict[str, Any]:
    """The plain-JSON architecture fields of SB3's ``data`` member (never its pickled ``:serialized:`` entries)."""
    try:
        info = zf.getinfo("data")
        if info.file_size > _MAX_DATA_BYTES:
            return {}
        d = json.loads(zf.read(info).decode("utf-8"))
    except (KeyError, ValueError, OSError, zipfile.BadZipFile, RecursionError):
        return {}
    out: dict[str, Any] = {}
    if not isinstance(d, dict):
        return out
    pk = d.get("policy_kwargs")
    if isinstance(pk, dict):
        arch = pk.get("net_arch")
        if isinstance(arch, list) and all(isinstance(x, int) for x in arch):
            out["net_arch"] = arch
        elif isinstance(arch, dict) and all(
            isinstance(v, list) and all(isinstance(x, int) for x in v) for v in arch.values()
        ):
            out["net_arch"] = arch
        act = pk.get("activation_fn")
        if isinstance(act, str):  # SB3 writes the class's repr: "<class 'torch.nn.modules.activation.ReLU'>"
            name = act.rstrip("'>").rsplit(".", 1)[-1]
            out["activation_fn"] = name if name in _ACTIVATIONS else act
        if isinstance(pk.get("n_critics"), int) and not isinstance(pk.get("n_critics"), bool):
            out["n_critics"] = pk["n_critics"]
        for key in ("features_extractor_class", "share_features_extractor", "optimizer_class"):
            if key in pk:
                out.setdefault("_unsupported", []).append(key)
    if isinstance(d.get("use_sde"), bool):
        out["use_sde"] = d["use_sde"]
    return out


def _check_keywords(path: str, algo: str, kwargs: Mapping[str, Any]) -> dict[str, Any]:
    bad = sorted(set(kwargs) - set(SB3_AGENT_KEYWORDS))
    if bad:
        raise ValueError(
            f"{path!r}: unknown keyword(s) {bad} for a plain SB3 agent; valid: {', '.join(SB3_AGENT_KEYWORDS)} "
            f"(e.g. {algo}:{path}:net_arch=[64,64]:activation_fn=ReLU)"
        )
    out = dict(kwargs)
    arch = out.get("net_arch")
    if arch is not None:
        ok_list = isinstance(arch, list) and all(isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in arch)
        ok_dict = isinstance(arch, dict) and all(
            isinstance(v, list) and all(isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in v)
            for v in arch.values()
        )
        if not (ok_list or ok_dict):
            raise ValueError(
                f"{path!r}: net_arch must be a list of layer sizes such as [64,64] (or a table such as "
                f"{{pi=[64,64],qf=[400,300]}}), got {arch!r}"
            )
    act = out.get("activation_fn")
    if act is not None and act not in _ACTIVATIONS:
        raise ValueError(f"{path!r}: activation_fn must be one of {', '.join(_ACTIVATIONS)}, got {act!r}")
    if "use_sde" in out and not isinstance(out["use_sde"], bool):
        raise ValueError(f"{path!r}: use_sde must be true or false, got {out['use_sde']!r}")
    nc = out.get("n_critics")
    if nc is not None and (isinstance(nc, bool) or not isinstance(nc, int) or nc < 1):
        raise ValueError(f"{path!r}: n_critics must be an integer >= 1, got {nc!r}")
    return out


def _toml(value: Any) -> str:
    """A value as the TOML text the spec keywords take (``[64,64]``, ``{pi=[64],qf=[64]}``, ``true``)."""
    if isinstance(value, Mapping):
        return "{" + ",".join(f"{k}={_toml(v)}" for k, v in value.items()) + "}"
    if isinstance(value, str):
        return value
    return json.dumps(value).replace(" ", "")


def _fmt_arch(arch: Mapping[str, Any]) -> str:
    return ", ".join(f"{k}={_toml(v)}" for k, v in arch.items() if not k.startswith("_"))


def load_sb3_agent(
    path: str | os.PathLike[str],
    env: Any,
    algo: str,
    *,
    unsafe_pickle: bool = False,
    device: str = "cpu",
    name: str | None = None,
    **kwargs: Any,
) -> SB3Agent:
    """Load a plain SB3 zip (any ``model.save``; RL Zoo) as an :class:`SB3Agent` acting on ``env``'s observation.

    Args:
        path: the ``.zip`` written by ``model.save``.
        env: the env the agent drives: the model is built from its observation and action spaces.
        algo: ``"sac"``, ``"td3"``, ``"ddpg"``, ``"ppo"`` or ``"a2c"`` (the file does not say safely).
        unsafe_pickle: use ``ALGO.load(path)``, which unpickles the file's ``data`` member and can therefore run
            arbitrary code from it. Only for files you trust; never the default.
        device: torch device (default ``"cpu"``).
        name: label (default ``"<algo>:<file stem>"``).
        **kwargs: the network, when neither the file's JSON nor its tensors tell it: ``net_arch`` (``[64, 64]``
            or ``{"pi": [...], "qf": [...]}`` / ``{"pi": [...], "vf": [...]}``), ``activation_fn`` (a
            ``torch.nn`` name such as ``"ReLU"``), ``use_sde``, ``n_critics``.

    Raises:
        ValueError: a missing or corrupt file, not an SB3 model, an unknown keyword or algorithm, tensors that do
            not match the architecture or the env's spaces (the message says what the tensors suggest).
    """
    algo = str(algo).lower()
    cls = _sb3_class(algo)
    p = str(path)
    label = name or f"{algo}:{Path(p).stem}"
    if not Path(p).is_file():
        raise ValueError(f"agent file {p!r} does not exist")
    spec_kw = _check_keywords(p, algo, kwargs)
    obs_space = getattr(env, "observation_space", None)
    act_space = getattr(env, "action_space", None)
    if obs_space is None or act_space is None:
        raise ValueError(f"{p!r}: the env has no observation/action space to build the {algo} model from")
    try:
        with zipfile.ZipFile(p) as zf:
            members = set(zf.namelist())
            if "policy.pth" not in members:
                raise ValueError(
                    f"{p!r} has no policy.pth: it is not a Stable-Baselines3 model file (written by model.save)"
                )
            described = _from_data_json(zf)
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, OSError) as exc:
        raise ValueError(f"{p!r} is not a valid SB3 model file (corrupt or not a zip archive): {exc}") from exc

    if unsafe_pickle:
        import warnings

        if spec_kw:
            raise ValueError(
                f"{p!r}: the keywords {sorted(spec_kw)} are not used with --unsafe-pickle (the file's own "
                f"description is unpickled); drop them"
            )
        warnings.warn(
            f"unsafe_pickle: unpickling {p!r} with {cls.__name__}.load can run arbitrary code from the file",
            UserWarning,
            stacklevel=2,
        )
        try:
            model = cls.load(p, device=device, custom_objects={"learning_rate": 0.0, "lr_schedule": lambda _: 0.0})
        except Exception as exc:
            raise ValueError(f"{p!r}: {cls.__name__}.load failed ({type(exc).__name__}: {exc})") from exc
        for what, have, want in (
            ("observation", model.observation_space, obs_space),
            ("action", model.action_space, act_space),
        ):
            if tuple(getattr(have, "shape", ()) or ()) != tuple(getattr(want, "shape", ()) or ()):
                raise ValueError(
                    f"{p!r}: the agent's {what} space {have} does not fit the env's {want} (a {algo} agent here acts "
                    f"on the env's observation directly)"
                )
        return SB3Agent(model, label, f"unpickled from {p}")

    from stable_baselines3.common.save_util import load_from_zip_file

    try:
        _, params, _ = load_from_zip_file(p, device=device, load_data=False)  # torch.load(weights_only=True)
        sd: dict[str, Any] = dict(params["policy"])
    except Exception as exc:
        raise ValueError(
            f"{p!r}: its policy tensors cannot be read safely ({type(exc).__name__}: {exc}); the file is corrupt "
            f"or holds more than plain tensors"
        ) from exc
    family = _tensor_family(sd)
    if family is not None and algo not in family:
        raise ValueError(
            f"{p!r}: its tensors are those of a {' or '.join(family)} policy, not {algo}; name the algorithm it was "
            f"trained with, e.g. {family[0]}:{p}"
        )
    tensors = _from_tensors(algo, sd)
    for key in ("activation_fn", "net_arch", "use_sde", "n_critics"):
        if key in spec_kw and key in described and spec_kw[key] != described[key]:
            raise ValueError(
                f"{p!r}: {key}={spec_kw[key]!r} is given, but the file says it was trained with "
                f"{key}={described[key]!r}"
            )
    arch = {**tensors, **{k: v for k, v in described.items() if not k.startswith("_")}, **spec_kw}
    arch.setdefault("activation_fn", _DEFAULT_ACTIVATION[algo])
    if arch["activation_fn"] not in _ACTIVATIONS:
        raise ValueError(
            f"{p!r}: the file was trained with activation_fn {arch['activation_fn']!r}, which is not one of "
            f"{', '.join(_ACTIVATIONS)}"
        )
    policy_kwargs: dict[str, Any] = {"activation_fn": arch["activation_fn"]}
    if "net_arch" in arch:
        policy_kwargs["net_arch"] = arch["net_arch"]
    extra: dict[str, Any] = {}
    if algo in _OFF_POLICY:
        extra.update(buffer_size=1, learning_starts=0)
        if "n_critics" in arch:
            policy_kwargs["n_critics"] = arch["n_critics"]
    if algo == "sac":
        extra["ent_coef"] = "auto" if "ent_coef_optimizer.pth" in members else 0.1
    if algo in ("sac", "ppo", "a2c") and "use_sde" in arch:
        extra["use_sde"] = bool(arch["use_sde"])
    tried = _fmt_arch({k: v for k, v in arch.items() if k in SB3_AGENT_KEYWORDS})
    hint = (
        f"; the tensors suggest {_fmt_arch(tensors)}"
        + (" (the activation cannot be read from tensors)" if "activation_fn" not in described else "")
        + f"; pass the architecture as keywords, e.g. {algo}:{p}:{_fmt_arch(tensors).replace(', ', ':')}"
        if tensors
        else ""
    )
    unsupported = described.get("_unsupported", [])
    try:
        model = cls(
            "MlpPolicy",
            _SpacesEnv(obs_space, act_space),
            policy_kwargs=policy_kwargs_from_json(policy_kwargs),
            device=device,
            verbose=0,
            **extra,
        )
    except Exception as exc:
        raise ValueError(f"{p!r}: cannot build a {algo} MlpPolicy with {tried}: {type(exc).__name__}: {exc}") from exc
    try:
        model.set_parameters(p, exact_match=True, device=device)
    except Exception as exc:
        obs_in = None
        first = next((v for k, v in sd.items() if k.endswith("0.weight") and len(v.shape) == 2), None)
        if first is not None:
            obs_in = int(first.shape[1])
        env_dim = int(np.prod(obs_space.shape)) if getattr(obs_space, "shape", None) else None
        where = (
            f"; the agent observes {obs_in} values but this env gives {env_dim} (it must have been trained on "
            f"RFAC-Arm2-v0's own observation)"
            if obs_in is not None and env_dim is not None and algo in _OFF_POLICY + ("ppo", "a2c") and obs_in != env_dim
            else ""
        )
        more = f"; the file's policy_kwargs also set {unsupported}, which is not supported" if unsupported else ""
        first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise ValueError(
            f"{p!r}: its tensors do not fit a {algo} MlpPolicy with {tried} ({type(exc).__name__}: "
            f"{first_line}){where or hint}{more}"
        ) from exc
    return SB3Agent(model, label, f"tensors of {p} ({tried})")

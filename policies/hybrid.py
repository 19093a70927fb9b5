"""Hybrid agents: a base controller plus a trained Stable-Baselines3 residual, as one SB3-style policy.

:class:`HybridAgent` holds a base controller (built for the env it will drive) and an SB3 model trained on
:class:`policies.residual.ResidualEnv`; its ``predict(observation, state, episode_start, deterministic)`` takes the
*environment's* observation (shape (13,) or (n_envs, 13)) and returns the environment's action, running the base
every control step and the residual policy every ``1 / (rate dt)`` steps through the same
:class:`~policies.residual.ResidualComposer` as in training. It therefore works with
``stable_baselines3.common.evaluation.evaluate_policy``, the harness (``eval.harness.evaluate``) and
``rfac-bench compare --policies rfac,path/to/agent.zip``.

Agent files
-----------
:func:`save_agent` writes SB3's usual zip (``model.save``) plus one JSON member, ``rfac_agent.json``, with everything
needed to rebuild the agent: the algorithm, the policy architecture (``policy_kwargs``), the residual composition
(base name and keywords, scale, units, injection, rate, features, filter gains), the observation size and the
env keywords it was trained on. Writes are atomic (temporary file, then ``os.replace``).

:func:`load_agent` never unpickles anything from the file: it reads ``rfac_agent.json``, builds a fresh model of the
saved architecture, and calls ``model.set_parameters(path)``, which reads only the ``*.pth`` tensors with
``torch.load(weights_only=True)`` (SB3's ``data`` member, which holds cloudpickled objects, is never read). A file
that is not a zip, lacks the JSON, has a malformed JSON, or whose tensors do not match the saved architecture
raises ``ValueError`` naming the file and the problem.

Zero initialisation
-------------------
:func:`zero_init_residual` sets the last layer of the residual network to zero (weights and bias) so that an
untrained hybrid *is* its base controller (deterministic action ``tanh(0) = 0`` / mean 0): SAC ``actor.mu``, TD3
``actor.mu``'s last ``Linear`` (copied to ``actor_target``), PPO ``action_net``.
"""

from __future__ import annotations

import json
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
_RESIDUAL_KEYS = ("base", "base_kwargs", "scale", "units", "injection", "rate", "features", "filter_kp", "filter_kv")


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
        rate: residual decisions per second [Hz].
        name: label in benchmark tables (default ``"<algo>+<base>"``).
        config: the agent file's configuration (kept for reference, :attr:`config`).

    After each ``predict`` the base controller's ``phi_hat``, ``model_term`` and ``tau_cmd`` are available as
    attributes (NaN without a base), so the harness records them as for any controller; ``residual`` holds the
    residual torque applied [N m].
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
        without a base, the residual itself."""
        if self.base is None:
            r = self.composer.r
            return r[0].copy() if self._single else r.copy()
        return self._base_attr("tau_cmd")

    @property
    def residual(self) -> NDArray:
        """The residual torque held now [N m] (reference acceleration for ``ctc``)."""
        r = self.composer.r
        return r[0].copy() if self._single else r.copy()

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
                    f"plain SB3 zips are not loaded because their 'data' member would be unpickled"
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

"""Hyperparameters of a training run: the shipped ``eval/hyperparams/<algo>.toml`` files and their overrides.

A file has a ``[default]`` table and optional ``[scenario.<name>]`` tables (merged over the default for that
scenario). Besides the algorithm's own Stable-Baselines3 keywords a set has the sub-tables ``residual``
(:class:`policies.residual.ResidualEnv` keywords with a base controller), ``scratch`` (the same without one) and
``init`` (``zero_init``, ``log_std_bias``). Overrides are dotted keys (``--hp KEY=VALUE`` on the command line,
values read as TOML); :func:`load_hyperparams` rejects unknown keys (listing the valid ones: the layout is declared
as models of :mod:`eval.schema`, the algorithm's keywords read from its constructor) and values of the wrong type
or out of range (:func:`check_model_hyperparams`, naming the key), before any training starts.

The step budget (:func:`check_budget`): SB3's algorithms collect whole rollouts before they stop, so
``learn(total_timesteps=N)`` can train more than ``N`` steps. PPO collects ``n_steps * n_envs`` steps per update
(``n_envs`` is 1 here), SAC and TD3 ``train_freq`` steps between updates; :func:`check_budget` refuses a budget
that is not a whole number of these (the message names ``--timesteps``, the rollout size and the
``--hp n_steps=...`` that would fit) instead of silently training more, and warns when SAC or TD3 would never
learn (``learning_starts`` >= the budget).
"""

from __future__ import annotations

import functools
import inspect
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, ClassVar

import numpy as np
from pydantic import ConfigDict, Field, TypeAdapter, ValidationError

from rfac_gym.io import read_table_file

from ..scenarios import _deep_merge, parse_override
from ..schema import Flag, Int, Number, Schema, Text, describe, table, validate

__all__ = [
    "ALGOS",
    "HYPERPARAM_SECTIONS",
    "N_ENVS",
    "hyperparams_path",
    "load_hyperparams",
    "check_model_hyperparams",
    "check_budget",
    "action_noise",
]

ALGOS: tuple[str, ...] = ("sac", "td3", "ppo")
#: Sub-tables of a hyperparameter set besides the algorithm's own keywords.
HYPERPARAM_SECTIONS: tuple[str, ...] = ("residual", "scratch", "init")
#: Training envs per run (``rfac-bench train`` trains on one env): PPO's rollout is ``n_steps * N_ENVS`` steps.
N_ENVS = 1
#: Folder of the shipped files (package data of :mod:`eval`).
_HYPERPARAMS_DIR = Path(__file__).parent.parent / "hyperparams"


def hyperparams_path(algo: str) -> Path:
    """The shipped hyperparameter file of ``algo``."""
    if algo not in ALGOS:
        raise ValueError(f"unknown algorithm {algo!r}; valid: {', '.join(ALGOS)}")
    return _HYPERPARAMS_DIR / f"{algo}.toml"


def _residual_keywords() -> list[str]:
    from policies.residual import ResidualEnv

    return [
        p for p in inspect.signature(ResidualEnv.__init__).parameters if p not in ("self", "env", "base", "base_kwargs")
    ]


def _algo_keywords(algo: str) -> list[str]:
    from policies.hybrid import algo_class

    return [
        p
        for p in inspect.signature(algo_class(algo)).parameters
        if p not in ("self", "env", "seed", "device", "verbose", "tensorboard_log", "_init_setup_model")
    ]


class _File(Schema):
    what: ClassVar[str] = "table"
    default: dict[str, Any] = {}
    scenario: dict[str, dict[str, Any]] = {}


class _Residual(Schema):
    what: ClassVar[str] = "residual setting"


class _Scratch(Schema):
    what: ClassVar[str] = "scratch setting"


class _Init(Schema):
    what: ClassVar[str] = "init setting"
    zero_init: Flag = True
    log_std_bias: Number | None = None


_Layers = list[Annotated[Int, Field(ge=1)]]


class _PolicyKwargs(Schema):
    """SB3's ``policy_kwargs``: the layer sizes declared here, the other keywords checked by building the model."""

    model_config = ConfigDict(extra="allow")
    allowed: ClassVar[str | None] = "a table, e.g. { net_arch = [64, 64] }"
    net_arch: (
        Annotated[
            _Layers | Annotated[dict[str, _Layers], Field(min_length=1)],
            Field(
                description="a list of layer sizes (integers >= 1), e.g. [64, 64], or a table of them, e.g. "
                "{ pi = [64, 64], vf = [64, 64] }"
            ),
        ]
        | None
    ) = None
    log_std_init: Number | None = None


class _Set(Schema):
    style: ClassVar[str] = "dotted"


@functools.cache
def _set_model(algo: str) -> type[Schema]:
    """A hyperparameter set of ``algo``: its SB3 keywords (types and ranges: :func:`check_model_hyperparams`) and
    the sub-tables, declared as a model of :mod:`eval.schema`."""
    words = type(f"_{algo}", (_Set,), {"what": f"{algo} hyperparameter"})
    residual = {k: (Any, None) for k in _residual_keywords()}  # values: ResidualEnv's checks
    fields: dict[str, Any] = {k: (Any, None) for k in _algo_keywords(algo)}  # values: check_model_hyperparams
    fields.update(
        policy=(Annotated[Text, Field(description="a policy name, e.g. 'MlpPolicy'")], None),
        policy_kwargs=(_PolicyKwargs, {}),
        residual=(table("residual", _Residual, **residual), {}),
        scratch=(table("scratch", _Scratch, **residual), {}),
        init=(_Init, {}),
    )
    return table(algo, words, **fields)


def load_hyperparams(
    algo: str,
    scenario: str | None = None,
    overrides: Mapping[str, Any] | Sequence[str] | None = None,
    file: str | os.PathLike[str] | None = None,
) -> dict[str, Any]:
    """The hyperparameters of ``algo`` for ``scenario``: ``[default]``, then ``[scenario.<name>]``, then ``overrides``.

    Args:
        algo: ``"sac"``, ``"td3"`` or ``"ppo"``.
        scenario: scenario name (its ``[scenario.<name>]`` table applies if the file has one).
        overrides: dotted keys -> values (``{"learning_rate": 1e-3, "residual.scale": 1.0}``) or ``"KEY=VALUE"``
            strings (values read as TOML).
        file: another TOML file with the same layout (default: :func:`hyperparams_path`).

    Returns:
        ``{"model": {SB3 keywords}, "residual": {...}, "scratch": {...}, "init": {...}}``.

    Raises:
        ValueError: a malformed file, or an unknown key (the message lists the valid ones).
    """
    shipped = hyperparams_path(algo)  # refuses an unknown algorithm
    path = Path(file) if file is not None else shipped
    spec = validate(_File, read_table_file(path, "hyperparameter file"), f"hyperparameter file {str(path)!r}")
    hp = dict(spec.default)
    if scenario is not None and scenario in spec.scenario:
        hp = _deep_merge(hp, spec.scenario[scenario], whole=())  # every table merged
    if isinstance(overrides, Mapping):
        items = [(str(k).split("."), v) for k, v in overrides.items()]
    else:
        items = [parse_override(o) for o in overrides or ()]
    for keys, value in items:
        node = hp
        for k in keys[:-1]:
            node = node.setdefault(k, {})
            if not isinstance(node, dict):
                raise ValueError(f"hyperparameter {'.'.join(keys)}: {k!r} is not a table")
        node[keys[-1]] = value
    validate(_set_model(algo), hp, f"{algo} hyperparameters")
    out = {
        "model": {k: v for k, v in hp.items() if k not in HYPERPARAM_SECTIONS},
        **{s: dict(hp.get(s, {})) for s in HYPERPARAM_SECTIONS},
    }
    check_model_hyperparams(algo, out["model"])
    if out["init"].get("log_std_bias") is not None and algo != "sac":
        raise ValueError("hyperparameter init.log_std_bias applies to SAC only (PPO: policy_kwargs.log_std_init)")
    return out


# -- types and ranges --------------------------------------------------------------------------------
def _is_int(v: Any) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


@functools.cache
def _adapter(ann: Any) -> TypeAdapter[Any] | None:
    try:
        return TypeAdapter(ann, config=ConfigDict(strict=True, arbitrary_types_allowed=True))
    except Exception:  # an annotation pydantic cannot check: any value accepted
        return None


def _matches(value: Any, ann: Any) -> bool | None:
    """Whether ``value`` (plain data) fits the annotation ``ann`` (checked strictly by pydantic: a bool is not a
    number, a float not an integer; a TOML list is a tuple); None: cannot tell (any value accepted)."""
    adapter = None if ann is inspect.Parameter.empty or ann is Any else _adapter(ann)
    if adapter is None:
        return None
    value = value.item() if isinstance(value, np.generic) else tuple(value) if isinstance(value, list) else value
    try:
        adapter.validate_python(value)
    except ValidationError:
        return False
    return True


#: Ranges of the common numeric keywords: key -> (lowest, whether it is allowed, highest or None).
_RANGES: dict[str, tuple[int, bool, int | None]] = {
    **dict.fromkeys(("learning_rate", "clip_range", "clip_range_vf", "max_grad_norm", "target_kl"), (0, False, None)),
    **dict.fromkeys(("vf_coef", "target_policy_noise", "target_noise_clip", "learning_starts"), (0, True, None)),
    **dict.fromkeys(("gamma", "gae_lambda"), (0, True, 1)),
    "tau": (0, False, 1),
    **dict.fromkeys(
        ("buffer_size", "batch_size", "n_epochs", "policy_delay", "target_update_interval", "stats_window_size"),
        (1, True, None),
    ),
    "n_steps": (1, True, None),
}


def _range_problem(algo: str, key: str, v: Any) -> str | None:
    """What is wrong with the value ``v`` (of the right type) of ``key``, or None."""
    if _is_number(v) and not math.isfinite(float(v)):
        return "must be finite"
    if algo == "ppo" and key in ("n_steps", "batch_size") and _is_int(v) and v < 2:
        # PPO normalises the advantages over a rollout and over a mini-batch: it needs at least 2 steps
        why = "PPO's rollout" if key == "n_steps" else "PPO normalises the advantages over a mini-batch"
        return f"must be >= 2 ({why})"
    if key in _RANGES and _is_number(v):
        lo, closed, hi = _RANGES[key]
        if v < lo or (v == lo and not closed) or (hi is not None and v > hi):
            bound = f"{'>=' if closed else '>'} {lo}"
            return f"must be in {'[' if closed else '('}{lo}, {hi}]" if hi is not None else f"must be {bound}"
    if key == "gradient_steps" and _is_int(v) and v < 1 and v != -1:
        return "must be >= 1 (or -1: as many as steps collected)"
    if key == "train_freq":
        n, unit_name = (v, "step") if _is_int(v) else (v[0], v[1])
        if n < 1:
            return "must be >= 1"
        if unit_name not in ("step", "episode"):
            return "unit must be 'step' or 'episode'"
    if key in ("ent_coef", "target_entropy") and isinstance(v, str):
        if not v.startswith("auto"):
            return "must be a number or 'auto'" + (" / 'auto_<initial value>'" if key == "ent_coef" else "")
        if key == "ent_coef" and v != "auto":
            try:
                float(v.removeprefix("auto_"))
            except ValueError:
                return "must be 'auto' or 'auto_<initial value>', e.g. 'auto_0.1'"
    if key == "ent_coef" and algo == "sac" and _is_number(v) and v < 0:
        return "must be >= 0"
    return None


def check_model_hyperparams(algo: str, model: Mapping[str, Any]) -> None:
    """Check the types and ranges of an algorithm's keywords (the ``"model"`` part of :func:`load_hyperparams`).

    Types come from the SB3 constructor's annotations (an ``int`` keyword takes an integer, ``float`` a number,
    ...); the common keywords also have their ranges checked (``learning_rate > 0``, ``gamma`` in [0, 1], ...).

    Raises:
        ValueError: naming the key, the value given and what it should be.
    """
    from policies.hybrid import algo_class, policy_kwargs_from_json

    validate(_set_model(algo), dict(model), f"{algo} hyperparameters")
    params = inspect.signature(algo_class(algo)).parameters
    # built to check them: the noise; policy_kwargs' activation_fn names, unsupported classes (its messages name
    # the key, e.g. "policy_kwargs.activation_fn must be ...")
    builders = {"action_noise": (action_noise, "action_noise: "), "policy_kwargs": (policy_kwargs_from_json, "")}
    for key, value in model.items():
        if key in builders:
            build, prefix = builders[key]
            try:
                build(value)
            except ValueError as exc:
                raise ValueError(f"hyperparameter {prefix}{exc}") from None
            continue
        param = params.get(key)  # None: a section (the model checked the keys)
        if param is not None and _matches(value, param.annotation) is False:
            want = describe(param.annotation) or "another kind of value"
            default = param.default  # inspect.Parameter.empty if none
            example = f" (SB3's default: {default!r})" if isinstance(default, (bool, int, float, str)) else ""
            raise ValueError(
                f"hyperparameter {key} = {value!r} ({type(value).__name__}): {algo} expects {want}{example}"
            )
        problem = _range_problem(algo, key, value)
        if problem:
            raise ValueError(f"hyperparameter {key} = {value!r}: {problem}")


# -- the step budget ---------------------------------------------------------------------------------
def _default(algo: str, key: str) -> Any:
    from policies.hybrid import algo_class

    return inspect.signature(algo_class(algo)).parameters[key].default


def _divisors(n: int) -> list[int]:
    small = [d for d in range(1, math.isqrt(n) + 1) if n % d == 0]
    return sorted(set(small + [n // d for d in small]))


def _closest(options: Sequence[int], target: int) -> int:
    return min(options, key=lambda d: (abs(math.log(d / target)), -d))


def check_budget(algo: str, model: Mapping[str, Any], timesteps: int, done: int = 0) -> list[str]:
    """Check that ``algo`` with the keywords ``model`` trains exactly ``timesteps - done`` more steps.

    Args:
        algo: ``"sac"``, ``"td3"`` or ``"ppo"``.
        model: the algorithm's keywords (the ``"model"`` part of :func:`load_hyperparams`).
        timesteps: the total budget (``--timesteps``).
        done: steps already trained (a resumed run).

    Returns:
        Warnings (strings): SAC/TD3 that would never take a gradient step (``learning_starts >= timesteps``),
        or a ``train_freq`` counted in episodes (the budget then ends with a whole episode).

    Raises:
        ValueError: PPO's rollout (``n_steps * n_envs``) or SAC/TD3's ``train_freq`` steps do not divide the
            steps to train; the message names ``--timesteps``, the rollout size and values that fit.
    """
    remaining = int(timesteps) - int(done)
    if remaining <= 0:
        return []
    if done:  # a resumed run: only --timesteps may change
        what = f"--timesteps {timesteps} leaves {remaining} steps to train after the {done} already trained, which is"
    else:
        what = f"--timesteps {timesteps} is"
    if algo == "ppo":
        n_steps = int(model.get("n_steps", _default(algo, "n_steps")))
        rollout = n_steps * N_ENVS
        if remaining % rollout:
            k = remaining // rollout
            totals = " or ".join(str(done + m * rollout) for m in (k, k + 1) if m > 0)
            hint = f"use --timesteps {totals}"
            if not done:
                fit = _closest([d for d in _divisors(remaining) if d >= 2] or [remaining], n_steps)
                batch = int(model.get("batch_size", _default(algo, "batch_size")))
                hint += f", or a rollout size that divides {remaining}, e.g. --hp n_steps={fit}"
                if fit % batch:  # SB3 warns about a truncated mini-batch otherwise
                    hint += f" --hp batch_size={_closest([d for d in _divisors(fit) if d >= 2], batch)}"
            raise ValueError(
                f"{what} not a whole number of PPO rollouts: PPO collects n_steps * n_envs = {n_steps} * {N_ENVS} "
                f"= {rollout} steps per update, so it would train {(k + 1) * rollout} steps; {hint}"
            )
        return []
    warns: list[str] = []
    tf = model.get("train_freq", _default(algo, "train_freq"))
    n, unit = (int(tf), "step") if _is_int(tf) else (int(tf[0]), str(tf[1]))
    if unit == "step" and remaining % n:
        k = remaining // n
        totals = " or ".join(str(done + m * n) for m in (k, k + 1) if m > 0)
        hint = f"use --timesteps {totals}" + ("" if done else f", or --hp train_freq=N with N dividing {remaining}")
        raise ValueError(
            f"{what} not a whole number of {algo.upper()} collection rounds: with train_freq = {n} it collects "
            f"{n} steps between updates, so it would train {(k + 1) * n} steps; {hint}"
        )
    if unit == "episode":
        warns.append(
            f"{algo}: train_freq = [{n}, 'episode'] collects whole episodes, so training ends at the end of an "
            f"episode, possibly after --timesteps {timesteps}"
        )
    ls = int(model.get("learning_starts", _default(algo, "learning_starts")))
    if ls >= int(timesteps):
        warns.append(
            f"{algo}: learning_starts = {ls} >= --timesteps {timesteps}: SB3 takes its first gradient step after "
            f"learning_starts steps, so this run never learns (the agent stays as initialised: with a base "
            f"controller, the base alone); "
            + (
                f"lower it, e.g. --hp learning_starts={max(int(timesteps) // 10, 0)}"
                if not done
                else f"resume with --timesteps above {ls}"
            )
        )
    return warns


def action_noise(spec: Any) -> Any:
    """The SB3 action noise of the ``action_noise`` hyperparameter (``{type = "normal"|"ou", sigma = ...}``).

    ``None`` stays ``None``; anything else that is not such a table raises ``ValueError``.
    """
    if spec is None:
        return None
    if not isinstance(spec, Mapping):
        raise ValueError(f"action_noise must be a table like {{ type = 'normal', sigma = 0.1 }}, got {spec!r}")
    from stable_baselines3.common.noise import NormalActionNoise, OrnsteinUhlenbeckActionNoise

    kind = spec.get("type", "normal")
    sigma = float(spec.get("sigma", 0.1))
    if not (math.isfinite(sigma) and sigma > 0):
        raise ValueError(f"action_noise sigma must be > 0, got {spec.get('sigma')!r}")
    if kind == "normal":
        return NormalActionNoise(np.zeros(2), sigma * np.ones(2))
    if kind == "ou":
        return OrnsteinUhlenbeckActionNoise(np.zeros(2), sigma * np.ones(2))
    raise ValueError(f"action_noise type must be 'normal' or 'ou', got {kind!r}")

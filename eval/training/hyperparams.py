"""Hyperparameters of a training run: the shipped ``eval/hyperparams/<algo>.toml`` files and their overrides.

A file has a ``[default]`` table and optional ``[scenario.<name>]`` tables (merged over the default for that
scenario). Besides the algorithm's own Stable-Baselines3 keywords a set has the sub-tables ``residual``
(:class:`policies.residual.ResidualEnv` keywords with a base controller), ``scratch`` (the same without one) and
``init`` (``zero_init``, ``log_std_bias``). Overrides are dotted keys (``--hp KEY=VALUE`` on the command line,
values read as TOML); :func:`load_hyperparams` rejects unknown keys and lists the valid ones.
"""

from __future__ import annotations

import copy
import inspect
import math
import os
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..scenarios import parse_override

__all__ = ["ALGOS", "HYPERPARAM_SECTIONS", "hyperparams_path", "load_hyperparams", "action_noise"]

ALGOS: tuple[str, ...] = ("sac", "td3", "ppo")
#: Sub-tables of a hyperparameter set besides the algorithm's own keywords.
HYPERPARAM_SECTIONS: tuple[str, ...] = ("residual", "scratch", "init")
_INIT_KEYS = ("zero_init", "log_std_bias")
#: Folder of the shipped files (package data of :mod:`eval`).
_HYPERPARAMS_DIR = Path(__file__).parent.parent / "hyperparams"


def hyperparams_path(algo: str) -> Path:
    """The shipped hyperparameter file of ``algo``."""
    if algo not in ALGOS:
        raise ValueError(f"unknown algorithm {algo!r}; valid: {', '.join(ALGOS)}")
    return _HYPERPARAMS_DIR / f"{algo}.toml"


def _merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(dict(base))
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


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
    path = Path(file) if file is not None else hyperparams_path(algo)
    if algo not in ALGOS:
        raise ValueError(f"unknown algorithm {algo!r}; valid: {', '.join(ALGOS)}")
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ValueError(f"hyperparameter file {str(path)!r} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"hyperparameter file {str(path)!r} is not valid TOML: {exc}") from exc
    unknown_top = sorted(set(raw) - {"default", "scenario"})
    if unknown_top:
        raise ValueError(f"{path}: unknown table(s) {unknown_top}; valid: default, scenario.<name>")
    hp = dict(raw.get("default", {}))
    scen_tables = raw.get("scenario", {})
    if scenario is not None and scenario in scen_tables:
        hp = _merge(hp, scen_tables[scenario])
    items: list[tuple[list[str], Any]]
    if overrides is None:
        items = []
    elif isinstance(overrides, Mapping):
        items = [(str(k).split("."), v) for k, v in overrides.items()]
    else:
        items = [parse_override(o) for o in overrides]
    for keys, value in items:
        node = hp
        for k in keys[:-1]:
            node = node.setdefault(k, {})
            if not isinstance(node, dict):
                raise ValueError(f"hyperparameter {'.'.join(keys)}: {k!r} is not a table")
        node[keys[-1]] = value
    out = {
        "model": {k: v for k, v in hp.items() if k not in HYPERPARAM_SECTIONS},
        **{s: dict(hp.get(s, {})) for s in HYPERPARAM_SECTIONS},
    }
    valid_model = _algo_keywords(algo)
    bad = sorted(set(out["model"]) - set(valid_model))
    if bad:
        raise ValueError(
            f"unknown {algo} hyperparameter(s) {bad}; valid: {', '.join(valid_model)} "
            f"(and the tables {', '.join(HYPERPARAM_SECTIONS)})"
        )
    valid_res = _residual_keywords()
    for section in ("residual", "scratch"):
        bad = sorted(set(out[section]) - set(valid_res))
        if bad:
            raise ValueError(
                f"unknown {section} setting(s) {bad}; valid (ResidualEnv keywords): {', '.join(valid_res)}"
            )
    bad = sorted(set(out["init"]) - set(_INIT_KEYS))
    if bad:
        raise ValueError(f"unknown init setting(s) {bad}; valid: {', '.join(_INIT_KEYS)}")
    return out


def action_noise(spec: Any) -> Any:
    """The SB3 action noise of the ``action_noise`` hyperparameter (``{type = "normal"|"ou", sigma = ...}``).

    ``None`` stays ``None``; anything else that is not such a table raises ``ValueError``.
    """
    if spec is None or not isinstance(spec, Mapping):
        if spec is None:
            return None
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

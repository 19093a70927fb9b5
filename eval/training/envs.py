"""The envs of a training run: the residual training env built from a scenario, and the evaluation agent.

The agent trains on :class:`policies.residual.ResidualEnv` around a fresh env of the scenario (the base
controller runs inside the wrapper; ``base="none"`` learns the whole action). Evaluation runs the current model
as a :class:`policies.hybrid.HybridAgent` with the same residual settings on the harness's own env, so the
agent is scored exactly as a saved agent file would be.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Mapping
from typing import Any

from ..scenarios import Scenario

__all__ = ["make_residual_env", "agent_factory", "takes_model", "base_kwargs_for"]


def make_residual_env(
    scen: Scenario, base: str, residual_kwargs: Mapping[str, Any], base_kwargs: Mapping[str, Any] | None
) -> Any:
    """A :class:`~policies.residual.ResidualEnv` on a new env of ``scen`` (``base="none"``: no base controller).

    The wrapper's episode summaries use the scenario's metric window (``transient``) unless ``residual_kwargs``
    sets it.
    """
    from policies.residual import ResidualEnv

    raw = scen.make_env()
    kwargs = {"transient": scen.transient, **residual_kwargs}
    return ResidualEnv(raw, None if base == "none" else base, base_kwargs=base_kwargs or None, **kwargs)


def agent_factory(
    model: Any, settings: Mapping[str, Any], name: str, base_kwargs: Mapping[str, Any] | None
) -> Callable[[Any], Any]:
    """``env -> HybridAgent`` running ``model`` with the wrapper's ``settings`` (``ResidualEnv.settings()``).

    The model is shared, not copied: the agent evaluates the current weights.
    """
    from policies.hybrid import HybridAgent

    settings, base_kwargs = dict(settings), dict(base_kwargs or {})
    base = settings.pop("base")

    def factory(env: Any) -> Any:
        return HybridAgent(
            model, env, None if base == "none" else base, base_kwargs=base_kwargs or None, name=name, **settings
        )

    return factory


def takes_model(base: str) -> bool:
    """Whether the controller ``base`` takes a ``model`` keyword (model-based: ctc, ...)."""
    import policies

    cls = policies.CONTROLLERS.get(base)
    return cls is not None and "model" in inspect.signature(cls.__init__).parameters


def base_kwargs_for(base: str, scen: Scenario, base_kwargs: Mapping[str, Any] | None) -> dict[str, Any]:
    """The base controller's keywords: ``base_kwargs``, plus the scenario's nominal model for a model-based base."""
    bkw = dict(base_kwargs or {})
    if base != "none" and takes_model(base) and "model" not in bkw:
        bkw["model"] = scen.nominal_model()
    return bkw

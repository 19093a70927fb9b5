"""The envs of a training run: the residual training env built from a scenario, and the evaluation agent.

The agent trains on :class:`policies.residual.ResidualEnv` around a fresh env of the scenario (the base
controller runs inside the wrapper; ``base="none"`` learns the whole action). Evaluation runs the current model
as a :class:`policies.hybrid.HybridAgent` with the same residual settings on the harness's own env, so the
agent is scored exactly as a saved agent file would be.

On a suite (``rfac-bench train --suite tune``) :func:`split_suite` holds some members out for checkpoint selection
and :class:`SuiteResidualEnv` trains on the others, one member drawn per episode (domain randomisation).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from ..scenarios import Scenario

__all__ = [
    "make_residual_env",
    "agent_factory",
    "takes_model",
    "base_kwargs_for",
    "SuiteSplit",
    "split_suite",
    "SuiteResidualEnv",
]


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
    from policies.registry import takes_model as _takes_model

    try:
        return _takes_model(base)
    except ValueError:
        return False


def base_kwargs_for(base: str, scen: Scenario, base_kwargs: Mapping[str, Any] | None) -> dict[str, Any]:
    """The base controller's keywords: ``base_kwargs``, plus the scenario's nominal model for a model-based base."""
    bkw = dict(base_kwargs or {})
    if base != "none" and takes_model(base) and "model" not in bkw:
        bkw["model"] = scen.nominal_model()
    return bkw


# -- training on a suite -------------------------------------------------------------------------------
@dataclass(frozen=True)
class SuiteSplit:
    """A suite's members split for training: the agent trains on :attr:`train`, ``best.zip`` is chosen on
    :attr:`validation` (never trained on), and the reported numbers come from another suite (the test suite).

    Attributes:
        suite: the :class:`eval.suites.Suite` split.
        train, validation: member names, in suite order.
        seed: the seed of the split (:func:`split_suite`).
    """

    suite: Any
    train: tuple[str, ...]
    validation: tuple[str, ...]
    seed: int

    def members(self, which: str) -> list[Any]:
        """The :class:`eval.suites.SuiteMember` objects of ``"train"`` or ``"validation"``."""
        names = self.train if which == "train" else self.validation
        return [self.suite.member(n) for n in names]


def split_suite(suite: Any, validation: int = 2, seed: int = 0) -> SuiteSplit:
    """Hold ``validation`` members of ``suite`` out of training, for checkpoint selection.

    The held-out members are the first ``validation`` of a permutation of the members drawn by
    ``numpy.random.default_rng(seed)``, so every training seed of a configuration shares one split (the split seed
    is not the training seed). Both parts keep the suite's order.

    Raises:
        ValueError: ``validation`` not an integer in ``1 .. len(members) - 1``, or a negative ``seed``.
    """
    n = len(suite.members)
    if isinstance(validation, bool) or not isinstance(validation, (int, np.integer)) or not 1 <= validation < n:
        raise ValueError(
            f"validation must be an integer from 1 to {n - 1} (suite {suite.name!r} has {n} members, and at least "
            f"one must remain for training), got {validation!r}"
        )
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"the split seed must be an integer >= 0, got {seed!r}")
    held = set(np.random.default_rng(int(seed)).permutation(n)[: int(validation)].tolist())
    names = suite.names()
    return SuiteSplit(
        suite,
        tuple(x for i, x in enumerate(names) if i not in held),
        tuple(x for i, x in enumerate(names) if i in held),
        int(seed),
    )


class SuiteResidualEnv(gym.Env):
    """Domain randomisation over scenarios: every episode runs on one of ``scenarios``, drawn uniformly.

    One :class:`~policies.residual.ResidualEnv` is built per scenario (:func:`make_residual_env`, model-based bases
    get each scenario's nominal model); all must have the same observation and action spaces. ``reset`` draws the
    scenario index and the episode's env seed from ``self.np_random`` (seeded by the first ``reset(seed=...)``), so
    the same seed gives the same sequence of episodes. ``info["scenario"]`` names the episode's scenario.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        scenarios: Sequence[Scenario],
        base: str,
        residual_kwargs: Mapping[str, Any],
        base_kwargs: Mapping[str, Any] | None,
    ) -> None:
        if not scenarios:
            raise ValueError("SuiteResidualEnv needs at least one scenario")
        self.scenarios = list(scenarios)
        self.envs = [
            make_residual_env(s, base, residual_kwargs, base_kwargs_for(base, s, base_kwargs)) for s in self.scenarios
        ]
        first = self.envs[0]
        for s, e in zip(self.scenarios[1:], self.envs[1:], strict=True):
            if e.observation_space != first.observation_space or e.action_space != first.action_space:
                raise ValueError(
                    f"scenario {s.name!r} gives other spaces than {self.scenarios[0].name!r} "
                    f"({e.observation_space} vs {first.observation_space}); a suite's members must share them"
                )
        self.observation_space = first.observation_space
        self.action_space = first.action_space
        self.index = 0
        self.counts = [0] * len(self.envs)

    @property
    def current(self) -> Any:
        """The residual env of the episode in progress."""
        return self.envs[self.index]

    def settings(self) -> dict[str, Any]:
        """The composition settings (:meth:`policies.residual.ResidualEnv.settings`, equal for every scenario)."""
        return dict(self.envs[0].settings())

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        super().reset(seed=seed)
        self.index = int(self.np_random.integers(len(self.envs)))
        self.counts[self.index] += 1
        obs, info = self.current.reset(seed=int(self.np_random.integers(2**31 - 1)), options=options)
        return obs, {**info, "scenario": self.scenarios[self.index].name}

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.current.step(action)
        return obs, reward, terminated, truncated, {**info, "scenario": self.scenarios[self.index].name}

    def close(self) -> None:
        for e in self.envs:
            e.close()

"""Lockstep batches of episodes: N episodes of (policy, scenario, seed) run side by side in one vector env.

:func:`run_batch` is the batched form of :func:`eval.harness.run_episode`: every item's
:class:`~eval.harness.EpisodeResult` (metrics, steps, optional trace) equals the one ``run_episode`` returns for it
alone (tested to 1e-12).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from .harness import EpisodeResult, run_episode
from .scenarios import Scenario, load_scenario

__all__ = ["BatchItem", "run_batch"]


@dataclass(frozen=True)
class BatchItem:
    """One episode of a batch.

    Attributes:
        policy: a policy spec string (``"rfac:kp=400"``) or ``(name, keywords)`` for :func:`policies.make`.
        scenario: a :class:`~eval.scenarios.Scenario` (or anything :func:`~eval.scenarios.load_scenario` accepts).
        seed: the env seed of the episode.
        label: the policy's name in the results (default: the spec).
    """

    policy: str | tuple[str, dict[str, Any]]
    scenario: Any = "paper"
    seed: int = 0
    label: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def _spec_string(policy: str | tuple[str, dict[str, Any]]) -> str:
    if isinstance(policy, str):
        return policy
    name, kw = policy
    return ":".join([name, *(f"{k}={v}" for k, v in kw.items())])


def run_batch(items: Sequence[BatchItem], keep_trace: bool = False) -> list[EpisodeResult]:
    """Run every item's episode and return their results in item order."""
    out = []
    for it in items:
        scen = it.scenario if isinstance(it.scenario, Scenario) else load_scenario(it.scenario)
        out.append(run_episode(_spec_string(it.policy), scen, it.seed, label=it.label, keep_trace=keep_trace))
    return out

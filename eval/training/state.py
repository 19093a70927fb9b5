"""The state of one training run, shared by the checkpoint, evaluation and callback code.

:class:`RunState` is plain data plus the wall clock: the resolved configuration (``config.json``), the scenario,
the run folder, the SB3 model and the residual wrapper's settings once built, the evaluations so far and the best
value. A run on a suite also holds its split (:class:`~.envs.SuiteSplit`) and the test suite; ``scen`` is then the
first training member (its transient and name stand for the run's). Everything that acts on a run
(:mod:`.checkpoints`, :mod:`.evaluation`, :mod:`.callbacks`, :mod:`.runner`) takes one.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

from ..scenarios import Scenario
from .envs import SuiteSplit

__all__ = ["RunState"]


class RunState:
    """The configuration, paths, model and bookkeeping of one run (fresh or resumed)."""

    def __init__(
        self,
        cfg: dict[str, Any],
        scen: Scenario,
        out: Path,
        device: str,
        verbose: int,
        split: SuiteSplit | None = None,
        test_suite: Any = None,
    ) -> None:
        self.cfg, self.scen, self.out, self.device, self.verbose = cfg, scen, out, device, verbose
        self.split, self.test_suite = split, test_suite
        self.algo: str = cfg["algo"]
        self.base: str = cfg["base"]
        self.residual_kwargs: dict[str, Any] = dict(cfg["residual"])
        self.base_kwargs: dict[str, Any] = dict(cfg["base_kwargs"])
        self.evaluations: list[dict[str, Any]] = []
        self.best_value = math.inf
        self.wall_before = 0.0  # training wall time of the earlier sessions (resumes) [s]
        self.t_start = time.perf_counter()
        self.model: Any = None
        self.settings: dict[str, Any] = {}  # ResidualEnv.settings() of the training env
        self.base_max_mm: list[float] | None = None  # the base alone's max error per evaluation item [mm]

    def train_scenarios(self) -> list[Scenario]:
        """The scenarios trained on: the run's scenario, or the training members of the suite."""
        return [self.scen] if self.split is None else [m.scenario for m in self.split.members("train")]

    def eval_items(self) -> list[tuple[Scenario, int]]:
        """``(scenario, env seed)`` of every evaluation episode: ``eval.episodes`` episodes of the run's scenario
        seeded ``eval.seed, eval.seed + 1, ...``; on a suite, ``eval.episodes`` per validation member seeded from
        the member's own seed."""
        ev = self.cfg["eval"]
        k = int(ev["episodes"])
        if self.split is None:
            return [(self.scen, int(ev["seed"]) + i) for i in range(k)]
        return [(m.scenario, int(m.seed) + i) for m in self.split.members("validation") for i in range(k)]

    @property
    def label(self) -> str:
        """``"<algo>+<base>"``: the agent's name in evaluations."""
        return f"{self.algo}+{self.base}"

    def wall_s(self) -> float:
        """Training wall time in total, over resumes [s]."""
        return self.wall_before + (time.perf_counter() - self.t_start)

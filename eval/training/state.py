"""The state of one training run, shared by the checkpoint, evaluation and callback code.

:class:`RunState` is plain data plus the wall clock: the resolved configuration (``config.json``), the scenario,
the run folder, the SB3 model and the residual wrapper's settings once built, the evaluations so far and the best
value. Everything that acts on a run (:mod:`.checkpoints`, :mod:`.evaluation`, :mod:`.callbacks`,
:mod:`.runner`) takes one.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

from ..scenarios import Scenario

__all__ = ["RunState"]


class RunState:
    """The configuration, paths, model and bookkeeping of one run (fresh or resumed)."""

    def __init__(self, cfg: dict[str, Any], scen: Scenario, out: Path, device: str, verbose: int) -> None:
        self.cfg, self.scen, self.out, self.device, self.verbose = cfg, scen, out, device, verbose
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

    @property
    def label(self) -> str:
        """``"<algo>+<base>"``: the agent's name in evaluations."""
        return f"{self.algo}+{self.base}"

    def wall_s(self) -> float:
        """Training wall time in total, over resumes [s]."""
        return self.wall_before + (time.perf_counter() - self.t_start)

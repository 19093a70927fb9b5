"""The Stable-Baselines3 callbacks of a training run.

* ``EpisodeMetricsCallback``: at the end of every training episode, logs the residual env's episode summary
  (``info["residual_episode"]``) as ``episode/<key>`` means: ``episode/ee_rms_mm`` (after-transient RMS
  Cartesian error), ``episode/phi_tilde_rms_1/2`` and ``episode/saturation_fraction``, one column per joint for
  per-joint values.
* ``HarnessEvalCallback``: evaluates with the benchmark harness (:func:`.evaluation.evaluate`, which also saves
  ``last.zip`` and, on improvement, ``best.zip``) before training, when starting from step 0, and every
  ``eval_freq`` steps; the final evaluation happens after ``learn()``, in :mod:`.runner`.

The classes are built inside :func:`make_callbacks` so that importing :mod:`eval.training` does not import
Stable-Baselines3.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .evaluation import evaluate
from .state import RunState

__all__ = ["make_callbacks"]


def make_callbacks(run: RunState, eval_freq: int) -> list[Any]:
    """``[EpisodeMetricsCallback, HarnessEvalCallback]`` for ``run`` (``eval_freq`` 0: no periodic evaluation)."""
    total = int(run.cfg["timesteps"])
    from stable_baselines3.common.callbacks import BaseCallback

    class EpisodeMetricsCallback(BaseCallback):
        """Per-episode tracking error, phi-tilde and saturation from the residual env's last info."""

        def _on_step(self) -> bool:
            for info in self.locals.get("infos", []):
                ep = info.get("residual_episode")
                if not ep:
                    continue
                for k, v in ep.items():
                    if k == "steps":
                        continue
                    arr = np.asarray(v, dtype=float).reshape(-1)
                    if arr.size == 1:
                        if math.isfinite(arr[0]):
                            self.logger.record_mean(f"episode/{k}", float(arr[0]))
                    else:
                        for j, x in enumerate(arr, 1):
                            if math.isfinite(x):
                                self.logger.record_mean(f"episode/{k}_{j}", float(x))
            return True

    class HarnessEvalCallback(BaseCallback):
        """Evaluate with the benchmark harness every ``eval_freq`` steps; checkpoint last and best."""

        def __init__(self) -> None:
            super().__init__()
            self.last_eval = -1

        def _on_training_start(self) -> None:
            done = [r["timesteps"] for r in run.evaluations]
            self.last_eval = max(done) if done else -1
            if self.model.num_timesteps == 0 and 0 not in done:
                evaluate(run, self.logger)
                self.last_eval = 0

        def _on_step(self) -> bool:
            # the evaluation at the end happens after learn() (after its last gradient step), on what is saved
            if (
                eval_freq > 0
                and self.model.num_timesteps - max(self.last_eval, 0) >= eval_freq
                and self.model.num_timesteps < total
            ):
                evaluate(run, self.logger)
                self.last_eval = self.model.num_timesteps
            return True

    return [EpisodeMetricsCallback(), HarnessEvalCallback()]

"""Environment speed benchmark: steps per second of ``RFAC-Arm2-v0`` beside MuJoCo's ``Reacher-v5``.

Run ``python -m rfac_gym.benchmark``. Both environments are built with ``gymnasium.make`` (so they carry the
same default wrappers) and driven by the same pre-drawn uniform random actions from a seeded generator, so
the number measures the environment step and not the action sampler (``Box.sample`` alone costs ~20 us).
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import gymnasium as gym
import numpy as np


def env_steps_per_second(env_id: str, steps: int = 20000, seed: int = 0, repeats: int = 3, **kwargs: Any) -> float:
    """Best of ``repeats`` runs of ``steps`` random-action steps [steps/s] (resets included)."""
    if env_id.startswith("RFAC"):
        import rfac_gym  # noqa: F401  (registers the id)
    env = gym.make(env_id, **kwargs)
    rng = np.random.default_rng(seed)
    space = env.action_space
    if not isinstance(space, gym.spaces.Box):
        raise TypeError(f"{env_id}: the benchmark needs a Box action space, got {type(space).__name__}")
    actions = rng.uniform(space.low, space.high, size=(steps,) + space.shape).astype(space.dtype)
    best = 0.0
    for _ in range(repeats):
        env.reset(seed=seed)
        t0 = time.perf_counter()
        for a in actions:
            _, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                env.reset()
        best = max(best, steps / (time.perf_counter() - t0))
    env.close()
    return best


def compare_with_reacher(steps: int = 20000, seed: int = 0) -> dict[str, float | None]:
    """Steps/s of RFAC-Arm2-v0 and, if MuJoCo is installed, Reacher-v5, measured in the same run."""
    out: dict[str, float | None] = {"RFAC-Arm2-v0": env_steps_per_second("RFAC-Arm2-v0", steps, seed)}
    try:
        out["Reacher-v5"] = env_steps_per_second("Reacher-v5", steps, seed)
    except Exception as exc:
        out["Reacher-v5"] = None
        out["reacher_error"] = str(exc)  # type: ignore[assignment]
    if out.get("Reacher-v5"):
        out["ratio"] = out["RFAC-Arm2-v0"] / out["Reacher-v5"]  # type: ignore[operator]
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", help="also write the numbers to this JSON file")
    args = parser.parse_args(argv)
    res = compare_with_reacher(args.steps, args.seed)
    for k, v in res.items():
        print(f"{k:>14}: {v:,.0f} steps/s" if isinstance(v, float) and k != "ratio" else f"{k:>14}: {v}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

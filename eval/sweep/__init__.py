"""Sweeps: grids and random draws over controller keywords, scenario keys and seeds (``rfac-bench sweep``).

:mod:`eval.sweep.spec` reads and expands a sweep spec (TOML; its format is in that module's docstring) into one
:class:`SweepConfig` per episode. Importing this package is light: no Ray, no pandas (the engine imports them when
it runs).
"""

from __future__ import annotations

from typing import Any

from .spec import SweepConfig, SweepSpec, load_sweep

__all__ = ["SweepConfig", "SweepSpec", "load_sweep", "run_sweep"]


def __getattr__(name: str) -> Any:
    # the engine (Ray, pyarrow) only when asked for
    if name == "run_sweep":
        from .engine import run_sweep

        return run_sweep
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

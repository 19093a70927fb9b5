"""Tuned policy files: a controller and its keywords in TOML, as ``rfac-bench tune`` writes them.

.. code-block:: toml

    policy = "rfac"

    [keywords]          # policies.make(policy, env, **keywords)
    order = 1
    kp = 1523.4         # in the law's units (docs/controllers.md)
    kv = 71.2

    [tuning]            # how it was found (information only)
    suite = "tune"
    budget = 100

A path to such a file is a policy spec wherever one is accepted (``rfac-bench compare --policies FILE``, sweeps,
:func:`eval.harness.resolve_policy`, :func:`eval.lockstep.run_batch`).
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from pydantic import Field

from rfac_gym.io import atomic_write_text, read_table_file

from .schema import Schema, Text, validate

__all__ = ["write_tuned", "load_tuned", "is_tuned_file"]


class _TunedFile(Schema):
    policy: Annotated[Text, Field(description="a controller name (rfac-bench list policies) or module:Class")]
    keywords: dict[str, Any] = {}  # policies.make(policy, env, **keywords) checks them
    tuning: dict[str, Any] = {}  # information only


def write_tuned(path: str | os.PathLike[str], law: str, keywords: Mapping[str, Any], info: Mapping[str, Any]) -> Path:
    """Write a tuned policy file (TOML): ``policy``, ``[keywords]`` and ``[tuning]`` (how it was found)."""
    p = Path(path)

    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, np.integer)):
            return str(int(v))
        if isinstance(v, (float, np.floating)):
            return repr(float(v))
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        raise TypeError(f"cannot write {v!r} to TOML")

    lines = [
        "# A tuned policy: rfac-bench compare --policies THIS_FILE (written by rfac-bench tune).",
        f"policy = {json.dumps(law)}",
        "",
        "[keywords]",
        *(f"{k} = {value(v)}" for k, v in keywords.items()),
        "",
        "[tuning]",
        *(f"{k} = {value(v)}" for k, v in info.items() if v is not None),
        "",
    ]
    atomic_write_text(p, "\n".join(lines))
    return p


def is_tuned_file(spec: Any) -> bool:
    """Whether a policy spec names a tuned policy file (a ``.toml`` path that exists)."""
    return isinstance(spec, (str, os.PathLike)) and str(spec).endswith(".toml") and Path(spec).is_file()


def load_tuned(path: str | os.PathLike[str]) -> tuple[str, dict[str, Any]]:
    """``(law, keywords)`` of a tuned policy file.

    Raises:
        ValueError: the file is not valid TOML, lacks ``policy``, has a key other than ``policy``, ``[keywords]``
            and ``[tuning]`` (the format is declared as a model of :mod:`eval.schema`), or names an unknown law.
    """
    import policies

    p = Path(path)
    spec = validate(_TunedFile, read_table_file(p, "tuned policy file"), f"tuned policy file {str(p)!r}")
    try:
        policies.get_class(spec.policy)
    except ValueError as exc:
        raise ValueError(f"tuned policy file {str(p)!r}: policy = {spec.policy!r}: {exc}") from None
    return spec.policy, dict(spec.keywords)

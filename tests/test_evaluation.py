"""eval.evaluation: evaluate's own rules on run folders (the runner and store are tested in test_harness.py,
test_cli.py and test_sweep_engine.py)."""

from __future__ import annotations

import pytest

from eval.evaluation import evaluate
from eval.sweep.engine import run_sweep

TINY = {"base": "paper", "env": {"duration": 0.05}, "metrics": {"transient": 0.01}}


def test_evaluate_never_writes_into_another_commands_folder(tmp_path):
    spec = {
        "name": "s",
        "scenario": "paper",
        "seeds": 1,
        "policies": [{"name": "pd"}],
        "scenarios": {"fixed": {"env.duration": 0.05, "metrics.transient": 0.01}},
    }
    run_sweep(spec, tmp_path / "sw", engine="serial", progress=False)
    before = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "sw").iterdir()}
    with pytest.raises(ValueError, match="rfac-bench sweep"):
        evaluate(["pd"], TINY, out=tmp_path / "sw")
    assert {p.name: p.stat().st_mtime_ns for p in (tmp_path / "sw").iterdir()} == before

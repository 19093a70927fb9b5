"""The per-step cost benchmark and the tracking check (behaviour only; no timing assertions)."""

from __future__ import annotations

import json
import math

import pytest

from policies import NAMES
from policies.bench import benchmark_predict, main, tracking_table


def test_benchmark_predict_shape():
    res = benchmark_predict(["pd", "rfac", "ctc"], n_envs=(1, 3), steps=20, repeats=1)
    assert set(res) == {"pd", "rfac", "ctc"}
    for v in res.values():
        assert set(v) == {1, 3} and all(math.isfinite(x) and x > 0 for x in v.values())
    with pytest.raises(ValueError, match="valid names"):
        benchmark_predict(["nope"])
    with pytest.raises(ValueError, match="n_envs"):
        benchmark_predict(["pd"], n_envs=(0,))


def test_benchmark_covers_every_controller():
    res = benchmark_predict(None, n_envs=(2,), steps=3, repeats=1)
    assert tuple(res) == NAMES


def test_tracking_table_rows():
    rows = tracking_table([("rfac", "rfac", {}), ("ctc", "ctc", {"model": "nominal"})], duration=0.6, t_transient=0.3)
    assert [r["label"] for r in rows] == ["rfac", "ctc"]
    for r in rows:
        assert r["steps"] == 600 and not r["diverged"] and math.isfinite(r["rms_mm"])


def test_cli_json(capsys):
    assert main(["--names", "pd", "rfac", "--n-envs", "1", "2", "--steps", "5", "--repeats", "1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"pd", "rfac"} and set(out["pd"]) == {"1", "2"}
    assert main(["--names", "pd", "--steps", "5", "--repeats", "1"]) == 0
    assert "speed-up" in capsys.readouterr().out

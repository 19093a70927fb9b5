"""Result objects: JSON schema, tidy CSV, Markdown, trace files, atomic writes and figures (synthetic data)."""

from __future__ import annotations

import csv
import io
import json
import math

import numpy as np
import pytest

from eval.metrics import METRICS, episode_metrics
from eval.results import SCHEMA, EpisodeResult, PolicyResult, Results, Trace
from eval.scenarios import load_scenario
from rfac_gym.io import atomic_write_text
from rfac_gym.io import to_jsonable as clean_json

N = 600  # 0.6 s at 1 kHz


def _trace(offset: float, estimate: bool) -> Trace:
    t = 0.001 * np.arange(1, N + 1)
    w = 2 * np.pi
    q_d = np.stack([0.5 * np.sin(w * t), 1.0 + 0.5 * np.cos(w * t)], axis=1)
    q = q_d + offset
    phi = np.stack([np.sin(w * t), np.cos(w * t)], axis=1)
    ee_d = np.stack([0.24 + 0.15 * np.cos(w * t), 0.24 + 0.15 * np.sin(w * t)], axis=1)
    data = {
        "t": t,
        "q": q,
        "qd": np.gradient(q, t, axis=0),
        "q_d": q_d,
        "qd_d": np.gradient(q_d, t, axis=0),
        "ee": ee_d + offset,
        "ee_d": ee_d,
        "ee_error": np.full(N, offset * math.sqrt(2)),
        "q_error": q - q_d,
        "action": np.zeros((N, 2)),
        "tau": phi,
        "current": 2.0 * phi,
        "saturated": np.zeros((N, 2), dtype=bool),
        "phi": phi,
        "phi_hat": phi + 0.1 if estimate else np.full((N, 2), np.nan),
        "model_term": np.full((N, 2), np.nan),
        "tau_cmd": phi,
        "tau_disturbance": np.zeros((N, 2)),
        "reward": np.zeros(N),
        "compute_s": np.full(N, 1e-5),
    }
    meta = {
        "i_max": [4.0, 3.0],
        "tau_max": [20.0, 15.0],
        "dt": 0.001,
        "period": 1.0,
        "q0": [0.0, 0.0],
        "ee0": [0.5, 0.0],
        "transient": 0.2,
        "diverged": False,
    }
    return Trace(data=data, meta=meta)


def _episode(policy: str, seed: int, offset: float, estimate: bool) -> EpisodeResult:
    tr = _trace(offset, estimate)
    m = episode_metrics(
        tr.t, tr.ee_error, tr.q_error, tr.phi, tr.phi_hat, tr.current, tr.saturated, tr.compute_s, transient=0.2
    )
    return EpisodeResult(policy=policy, seed=seed, metrics=m, steps=N, wall_s=0.1, trace=tr)


@pytest.fixture()
def results() -> Results:
    scen = load_scenario("paper", overrides=["env.duration=0.6", "metrics.transient=0.2"])
    pols = [
        PolicyResult("est", [_episode("est", s, 0.001 * (s + 1), True) for s in range(3)]),
        PolicyResult("noest", [_episode("noest", 0, 0.002, False)], failed_seeds=[1]),
    ]
    return Results(scenario=scen.resolved(), policies=pols, seeds=[0, 1, 2])


def test_json_schema_and_nulls(results):
    data = json.loads(results.to_json())
    assert data["schema"] == SCHEMA
    assert data["scenario"]["name"] == "paper" and "env" in data["scenario"]
    assert [r["policy"] for r in data["results"]] == ["est", "noest"]
    est, noest = data["results"]
    assert set(est["metrics"]) == set(METRICS)
    # mean of offsets 1, 2, 3 mm * sqrt(2)
    assert est["metrics"]["ee_rms_mm"] == pytest.approx(2.0 * math.sqrt(2))
    assert est["worst"]["ee_rms_mm"] == pytest.approx(3.0 * math.sqrt(2))
    lo, hi = est["interval95"]["ee_rms_mm"]
    assert lo < est["metrics"]["ee_rms_mm"] < hi
    assert est["metrics"]["phi_tilde_rms"] == pytest.approx([0.1, 0.1])
    assert noest["metrics"]["phi_tilde_rms"] == [None, None]  # NaN -> null
    assert noest["interval95"]["ee_rms_mm"] is None  # one seed
    assert noest["failed_seeds"] == [1] and noest["n_episodes"] == 1
    assert len(est["episodes"]) == 3 and est["episodes"][0]["seed"] == 0
    assert data["units"]["ee_rms_mm"] == "mm"


def test_json_round_trip(results, tmp_path):
    path = tmp_path / "r.json"
    results.to_json(path)
    back = Results.load(path)
    assert back.names == results.names
    assert back["est"].metrics["ee_rms_mm"] == pytest.approx(results["est"].metrics["ee_rms_mm"])
    assert math.isnan(back["noest"].metrics["phi_tilde_rms"][0])
    with pytest.raises(KeyError, match="est"):
        back["missing"]
    with pytest.raises(ValueError, match="schema"):
        Results.from_dict({"schema": "other"})


def test_tidy_csv_has_one_row_per_value(results):
    rows = list(csv.DictReader(io.StringIO(results.to_csv())))
    per_episode = sum(shape[0] if shape else 1 for shape, _, _ in METRICS.values())
    assert len(rows) == 4 * per_episode  # 3 + 1 episodes
    assert set(rows[0]) == {"policy", "seed", "metric", "joint", "value", "unit"}
    r = [x for x in rows if x["policy"] == "noest" and x["metric"] == "phi_tilde_rms"]
    assert [x["joint"] for x in r] == ["1", "2"] and all(x["value"] == "" for x in r)
    summary = list(csv.DictReader(io.StringIO(results.to_csv(kind="summary"))))
    assert [s["policy"] for s in summary] == ["est", "noest"]
    assert float(summary[0]["ee_rms_mm_worst"]) == pytest.approx(3.0 * math.sqrt(2))
    assert "q_rms_rad_2_ci_low" in summary[0]
    with pytest.raises(ValueError, match="kind"):
        results.to_csv(kind="wide")


def test_markdown_and_text_tables(results):
    md = results.to_markdown()
    lines = [ln for ln in md.splitlines() if ln.startswith("|")]
    assert len(lines) == 2 + 2  # header, rule, two policies
    assert "ee RMS [mm]" in lines[0] and lines[1].startswith("|---|")
    assert "n/a" in lines[3]  # noest has no phi-tilde
    assert "±" in lines[2]  # three seeds: interval shown
    text = results.format_table()
    assert "est" in text and "noest (1 failed)" in text


def test_trace_npz_round_trip(tmp_path):
    tr = _trace(0.001, True)
    tr.save(tmp_path / "t.npz")
    back = Trace.load(tmp_path / "t.npz")
    assert set(back.data) == set(tr.data)
    np.testing.assert_array_equal(back.phi_hat, tr.phi_hat)
    assert back.meta["i_max"] == [4.0, 3.0]
    assert len(back) == N


def test_atomic_write_leaves_no_temporary_files(tmp_path):
    p = tmp_path / "sub" / "x.txt"
    atomic_write_text(p, "one")
    atomic_write_text(p, "two")
    assert p.read_text() == "two"
    assert sorted(x.name for x in p.parent.iterdir()) == ["x.txt"]


def test_clean_json():
    assert clean_json({"a": np.float64("nan"), "b": (1, np.int64(2)), "c": np.array([1.0, np.inf])}) == {
        "a": None,
        "b": [1, 2],
        "c": [1.0, None],
    }


def test_save_writes_every_output_and_figures(results, tmp_path):
    paths = results.save(tmp_path / "run")
    for key in ("json", "csv", "summary_csv", "markdown", "scenario"):
        assert (tmp_path / "run").joinpath(paths[key].split("/")[-1]).is_file()
    figs = sorted(p.name for p in (tmp_path / "run" / "figures").iterdir())
    assert figs == ["ee_error.png", "est_fig4-7.png", "fig8_phi_tilde_joint1.png", "fig9_paths.png", "noest_fig4-7.png"]
    for f in (tmp_path / "run" / "figures").iterdir():
        assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((tmp_path / "run" / "scenario.json").read_text())["name"] == "paper"


def test_figure_axes_have_labels_with_units(results):
    from eval import plots

    traces = [(p.policy, p.episodes[0].trace) for p in results.policies]
    figs = [
        plots.plot_policy(traces[0][1], "est"),
        plots.plot_phi_tilde(traces),
        plots.plot_paths(traces),
        plots.plot_errors(traces),
    ]
    for fig in figs:
        xlabels = []
        for ax in fig.axes:
            if not ax.get_visible():
                continue
            assert "[" in ax.get_ylabel() and "]" in ax.get_ylabel(), f"y label without unit: {ax.get_ylabel()!r}"
            if ax.get_xlabel():  # shared x axes label only the bottom row
                assert "[" in ax.get_xlabel() and "]" in ax.get_xlabel(), ax.get_xlabel()
                xlabels.append(ax.get_xlabel())
        assert xlabels
    # Fig. 8 shows only the policies with an estimate, and says which have none
    ax = figs[1].axes[0]
    assert [ln.get_label() for ln in ax.get_lines() if not ln.get_label().startswith("_")] == ["est"]


def test_plot_without_folder_raises(results):
    with pytest.raises(ValueError, match="out_dir"):
        results.plot()


def test_light_trace_keeps_the_figure_fields_as_float32(tmp_path):
    from eval.results import FIGURE_FIELDS

    tr = _trace(0.01, True)
    full, light = tr.to_npz_bytes(), tr.to_npz_bytes(light=True)
    assert len(light) < 0.6 * len(full)
    tr.save(tmp_path / "light.npz", light=True)
    back = Trace.load(tmp_path / "light.npz")
    assert set(back.data) == set(FIGURE_FIELDS) & set(tr.data) and back.meta["stored"] == "light"
    assert back.q.dtype == np.float32 and back.t.dtype == np.float64 and back.saturated.dtype == bool
    np.testing.assert_allclose(back.phi_hat, tr.phi_hat, rtol=1e-6)
    np.testing.assert_array_equal(back.t, tr.t)
    with pytest.raises(AttributeError):
        back.action  # noqa: B018  (not a figure field)
    tr.save(tmp_path / "full.npz")
    assert Trace.load(tmp_path / "full.npz").meta["stored"] == "full"
    # every figure draws from a light trace
    ep = EpisodeResult("rfac", 0, {}, trace_path=str(tmp_path / "light.npz"))
    from eval import plots

    res = Results(scenario={"name": "s"}, policies=[PolicyResult("rfac", [ep])], seeds=[0])
    assert len(plots.plot_results(res, tmp_path / "figs")) == 4

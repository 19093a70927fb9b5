"""``rfac-bench report``: regenerated blocks in docs pages, from run folders written by the real commands."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from eval import cli
from eval.report import ReportError, find_blocks, load_run, render, update_docs

SHORT_TOML = """\
name = "short"
base = "paper"
[env]
duration = 0.3
[metrics]
transient = 0.1
"""

BEFORE = "# Results\n\nSome text *before* the table, kept as it is.\n\n"
AFTER = "\nText after the table.   \n\n| a hand-written | table |\n|---|---|\n| 1 | 2 |\n"


def run(args, capsys):
    code = cli.main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def compare_run(tmp_path_factory) -> Path:
    """A finished ``rfac-bench compare`` run of two controllers on a 0.3 s scenario."""
    root = tmp_path_factory.mktemp("compare")
    scen = root / "short.toml"
    scen.write_text(SHORT_TOML)
    out = root / "run"
    code = cli.main(
        ["compare", "--scenario", str(scen), "--policies", "pd,rfac", "--out", str(out), "--no-plots", "--quiet"]
    )
    assert code == 0 and (out / "results.json").is_file()
    return out


@pytest.fixture()
def docs(tmp_path) -> Path:
    """A docs folder with one page of two blocks, a page without blocks, and a README.md beside it."""
    d = tmp_path / "docs"
    d.mkdir()
    (d / "results.md").write_text(
        BEFORE
        + "<!-- report:short/headline -->\nstale table\n<!-- /report:short/headline -->\n"
        + AFTER
        + "\n<!-- report:short/mismatch -->\n<!-- /report:short/mismatch -->\n"
    )
    (d / "plain.md").write_text("# No generated tables here\n")
    (tmp_path / "README.md").write_text("# Top\n\n<!-- report:short/summary -->\n<!-- /report:short/summary -->\nend\n")
    return d


def test_blocks_are_replaced_and_the_rest_is_untouched(compare_run, docs, capsys):
    readme = docs.parent / "README.md"
    plain_before = (docs / "plain.md").read_bytes()
    code, out, _ = run(["report", compare_run, "--docs", docs], capsys)
    assert code == 0, out
    assert "short/headline: rewritten" in out and "short/summary: rewritten" in out
    page = (docs / "results.md").read_text()
    assert page.startswith(BEFORE + "<!-- report:short/headline -->\n\n")
    assert "stale table" not in page
    expected = render("headline", [load_run(compare_run)])
    assert f"<!-- report:short/headline -->\n\n{expected}\n<!-- /report:short/headline -->\n{AFTER}" in page
    assert "| `pd` |" in page and "| `rfac` |" in page
    assert page.endswith("\n<!-- /report:short/mismatch -->\n")
    # the summary block is the run's own results.md
    assert (compare_run / "results.md").read_text() in readme.read_text()
    assert readme.read_text().startswith("# Top\n\n<!-- report:short/summary -->\n\n")
    assert readme.read_text().endswith("<!-- /report:short/summary -->\nend\n")
    assert (docs / "plain.md").read_bytes() == plain_before


def test_second_run_changes_nothing_and_check_detects_edits(compare_run, docs, capsys):
    assert run(["report", compare_run, "--docs", docs], capsys)[0] == 0
    pages = [docs / "results.md", docs / "plain.md", docs.parent / "README.md"]
    first = [p.read_bytes() for p in pages]
    code, out, _ = run(["report", compare_run, "--docs", docs], capsys)
    assert code == 0 and "rewritten" not in out and "up to date" in out
    assert [p.read_bytes() for p in pages] == first
    assert run(["report", compare_run, "--docs", docs, "--check"], capsys)[0] == 0
    edited = first[0].replace(b"| `pd` |", b"| `pd` (edited) |")
    pages[0].write_bytes(edited)
    code, out, _ = run(["report", compare_run, "--docs", docs, "--check"], capsys)
    assert code == 1 and "short/headline: out of date" in out
    assert pages[0].read_bytes() == edited  # --check writes nothing
    assert run(["report", compare_run, "--docs", docs], capsys)[0] == 0
    assert pages[0].read_bytes() == first[0]


def test_named_runs_and_a_table_across_runs(compare_run, tmp_path, capsys):
    page = tmp_path / "page.md"
    page.write_text("<!-- report:a+b/ee_rms -->\n<!-- /report:a+b/ee_rms -->\n")
    code, _, err = run(["report", f"a={compare_run}", f"b={compare_run / 'results.json'}", "--docs", page], capsys)
    assert code == 0, err
    text = page.read_text()
    assert "| policy | `a` | `b` |" in text and "| `rfac` |" in text
    # the same folder twice under its default name is refused
    code, _, err = run(["report", compare_run, compare_run, "--docs", page], capsys)
    assert code == 2 and "'short'" in err and "NAME=PATH" in err


def test_bad_input_exits_2_naming_it(compare_run, docs, tmp_path, capsys):
    missing = tmp_path / "no-such-run"
    code, _, err = run(["report", missing, "--docs", docs], capsys)
    assert code == 2 and str(missing) in err and "does not exist" in err
    empty = tmp_path / "empty-run"
    empty.mkdir()
    code, _, err = run(["report", empty, "--docs", docs], capsys)
    assert code == 2 and str(empty) in err and "results.json" in err
    code, _, err = run(["report", compare_run, "--docs", docs / "plain.md"], capsys)
    assert code == 2 and "plain.md" in err and "no block" in err
    code, _, err = run(["report", compare_run, "--docs", tmp_path / "nowhere"], capsys)
    assert code == 2 and "nowhere" in err
    lonely = tmp_path / "other" / "docs"  # no README.md beside it
    lonely.mkdir(parents=True)
    (lonely / "a.md").write_text("<!-- report:other/headline -->\n<!-- /report:other/headline -->\n")
    code, _, err = run(["report", compare_run, "--docs", lonely], capsys)
    assert code == 2 and "'short'" in err and "report:short/TABLE" in err
    bad = tmp_path / "bad.md"
    bad.write_text("x\n<!-- report:short/colours -->\n<!-- /report:short/colours -->\n")
    code, _, err = run(["report", compare_run, "--docs", bad], capsys)
    assert code == 2 and "'colours'" in err and "headline" in err
    bad.write_text("x\n<!-- report:short/table1 -->\n<!-- /report:short/table1 -->\n")
    code, _, err = run(["report", compare_run, "--docs", bad], capsys)
    assert code == 2 and "needs identify runs" in err
    bad.write_text("x\n<!-- report:short/headline -->\nno end\n")
    code, _, err = run(["report", compare_run, "--docs", bad], capsys)
    assert code == 2 and "bad.md:2" in err and "not closed" in err
    bad.write_text("<!-- /report:short/headline -->\n")
    code, _, err = run(["report", compare_run, "--docs", bad], capsys)
    assert code == 2 and "without its opening" in err
    # nothing was written by the failed runs
    assert "stale table" in (docs / "results.md").read_text()
    assert "<!-- report:short/summary -->\n<!-- /report:short/summary -->" in (docs.parent / "README.md").read_text()


def test_blocks_of_runs_not_given_are_left_alone(compare_run, tmp_path):
    page = tmp_path / "page.md"
    text = (
        "<!-- report:short/headline -->\n<!-- /report:short/headline -->\n"
        "<!-- report:elsewhere/summary -->\nkept\n<!-- /report:elsewhere/summary -->\n"
        "<!-- report:short+elsewhere/ee_rms -->\nkept too\n<!-- /report:short+elsewhere/ee_rms -->\n"
    )
    page.write_text(text)
    summary = update_docs([compare_run], page)
    new = page.read_text()
    assert "<!-- report:elsewhere/summary -->\nkept\n" in new and "\nkept too\n" in new
    assert [k for _, k, _ in summary.skipped] == ["short+elsewhere/ee_rms"]
    assert len(find_blocks(page, new.split("\n"))) == 3


def test_perf_and_identify_runs(tmp_path, capsys):
    perf = tmp_path / "perf" / "perf.json"
    code = cli.main(
        [
            "perf",
            "--steps",
            "200",
            "--n-envs",
            "1",
            "4",
            "--policies",
            "pd",
            "rfac",
            "--no-compare",
            "--json",
            str(perf),
        ]
    )
    capsys.readouterr()
    assert code == 0 and perf.is_file()
    ident = tmp_path / "id"
    code = cli.main(
        [
            "identify",
            "--no-optimize",
            "--duration",
            "3",
            "--transient",
            "1",
            "--methods",
            "phi_ls",
            "torque_ls",
            "--out",
            str(ident),
        ]
    )
    capsys.readouterr()
    assert code == 0 and (ident / "identification.json").is_file()
    page = tmp_path / "page.md"
    page.write_text(
        "\n".join(
            f"<!-- report:{k} -->\n<!-- /report:{k} -->"
            for k in (
                "perf/env",
                "perf/controllers",
                "identify-default/table1",
                "identify-default/experiment",
                "identify-default+short/accuracy",
            )
        )
        + "\n"
    )
    code, _, err = run(["report", perf.parent, ident, f"short={ident}", "--docs", page], capsys)
    assert code == 0, err
    text = page.read_text()
    assert "| `RFAC-Arm2-v0` |" in text and "| `rfac` |" in text and "n_envs = 4 [us/env]" in text
    assert "| `m11` |" in text and "`torque_ls`" in text and "0.442 / 0.442" in text
    assert "| (no options) |" not in text and "| `--no-optimize --duration 3 --transient 1` |" in text
    with pytest.raises(ReportError, match="compare runs"):
        render("headline", [load_run(ident)])


def test_markers_in_code_and_running_text_are_not_blocks(compare_run, tmp_path):
    page = tmp_path / "page.md"
    text = (
        "Write `<!-- report:short/headline -->` around a table.\n\n```\n<!-- report:short/headline -->\n"
        "example\n<!-- /report:short/headline -->\n```\n\n<!-- report:short/headline -->\n"
        "<!-- /report:short/headline -->\n"
    )
    page.write_text(text)
    update_docs([compare_run], page)
    new = page.read_text()
    assert new.startswith(text.split("\n\n<!-- report:short/headline -->")[0])  # the example is untouched
    assert new.count("| `rfac` |") == 1


def test_sweep_and_sweep_bench_tables(tmp_path):
    from eval.sweep.engine import run_sweep

    spec = {
        "name": "tiny",
        "scenario": "paper",
        "seeds": 2,
        "policies": [{"name": "pd", "grid": {"kp": [100.0, 400.0]}}, {"name": "rfac"}],
        "scenarios": {"fixed": {"env.duration": 0.3, "metrics.transient": 0.1}},
    }
    run_sweep(spec, tmp_path / "sw", engine="serial", progress=False)
    run = load_run(tmp_path / "sw")
    assert (run.kind, run.name) == ("sweep", "sweep-tiny")
    best = render("best", [run])
    assert "the 3 of 3 configurations" in best and best.count("\n| pd |") == 2 and "| rfac |" in best
    lines = [ln for ln in best.splitlines() if ln.startswith("| pd") or ln.startswith("| rfac")]
    errs = [float(ln.split("|")[5]) for ln in lines]  # the ee_rms_mm column, sorted ascending
    assert errs == sorted(errs)
    by = render("by-policy", [run])
    assert "| `pd` | 2 |" in by and "| `rfac` | 1 |" in by
    bench = {
        "machine": {"cpus": 2},
        "command": "python -m eval.sweep.bench --parts lockstep --out /somewhere/x.json",
        "lockstep": [
            {
                "law": "pd",
                "batch": 64,
                "duration_s": 1.0,
                "single": 1e4,
                "lockstep": 5e4,
                "ratio": 5.0,
                "sim_step_floor": 4e5,
                "space_step_floor": 1e6,
            }
        ],
    }
    path = tmp_path / "b" / "sweep-bench.json"
    path.parent.mkdir()
    path.write_text(json.dumps(bench))
    brun = load_run(path.parent)
    assert brun.kind == "sweep-bench"
    table = render("lockstep", [brun])
    assert "| `pd` | 10,000 | 50,000 | 5.0 | 20.00 | 2.50 | 1.00 | 20.0 |" in table
    assert "--out" not in table
    with pytest.raises(ReportError, match="no engines or large part"):
        render("engines", [brun])


def test_tune_and_verdict_tables(tmp_path):
    tune = {
        "suite": "tune",
        "suite_digest": "x",
        "members": 8,
        "budget": 100,
        "batch": 10,
        "seed": 0,
        "constraints": {"chatter_max": 0.3, "saturation_max": 0.1},
        "wall_s": 12.0,
        "laws": {
            "pd": {
                "best": {"kp": 1234.5678, "kv": [10.0, 20.0]},
                "ee_rms_mm": 1.5,
                "wall_s": 3.0,
                "feasible_trials": 40,
            },
            "rfac": {"best": None, "ee_rms_mm": float("nan"), "wall_s": 4.0, "feasible_trials": 0},
        },
    }
    (tmp_path / "t").mkdir()
    (tmp_path / "t" / "tune.json").write_text(json.dumps(tune))
    run = load_run(tmp_path / "t")
    assert run.kind == "tune"
    text = render("tuned", [run])
    assert "| `pd` | kp=1235, kv=[10, 20] | 1.5 | 40 of 100 | 3 |" in text and "none feasible" in text
    rows = [
        {
            "law": "pd",
            "gains": g,
            "keywords": {},
            "members": 8,
            "broken": 0,
            "ee_rms_mm": 2.0,
            "ee_rms_mm_low": 1.0,
            "ee_rms_mm_high": 3.0,
            "ee_max_mm": 5.0,
            "current_chatter_a": 0.1,
            "current_peak_a": 2.0,
            "saturation_fraction": 0.02,
        }
        for g in ("paper", "matched", "tuned")
    ]
    (tmp_path / "v").mkdir()
    (tmp_path / "v" / "verdict.json").write_text(
        json.dumps({"suite": "test", "omega": 20.0, "zeta": 1.0, "rows": rows, "matched_mapping": {}})
    )
    (tmp_path / "v" / "pareto.md").write_text("# Pareto\n\n## Error against chatter\n\n| a |\n")
    vrun = load_run(tmp_path / "v")
    assert vrun.kind == "verdict"
    assert "| `pd` | 2 (1 .. 3) | 0.1 | 2.0 | 2 (1 .. 3) |" in render("three-way", [vrun])
    assert render("pareto", [vrun]).startswith("**Error against chatter**")


def test_identify_validation_table_of_a_log_run(tmp_path, capsys):
    """``validation``: each method's consistency and cross-validation error, from ``identify --data --validate``."""
    import math

    import numpy as np

    from eval.identification import ExperimentData, write_log
    from rfac_gym.model import ArmModel
    from rfac_gym.trajectories import FourierTrajectory

    def log(name: str, seed: int) -> Path:
        traj = FourierTrajectory.random(np.random.default_rng(seed), 4, 2 * math.pi * 0.4, 1.0, q0=(0.2, 1.3))
        q, qd, qdd = traj(np.arange(501) * 0.01)
        mid = (0.5 * (q[1:] + q[:-1]), 0.5 * (qd[1:] + qd[:-1]), np.diff(qd, axis=0) / 0.01)
        tau = ArmModel().inverse_dynamics(*mid)
        data = ExperimentData(0.01, q, qd, q, qd, qdd, tau, np.full_like(tau, np.nan), np.zeros((500, 2), bool))
        return write_log(tmp_path / name, data, groups=["q", "qd", "tau"])

    a, b = log("a.csv", 1), log("b.csv", 2)
    out = tmp_path / "id"
    code, _, err = run(
        ["identify", "--data", a, "--validate", b, "--cutoff", "0", "--transient", "0.5", "--out", out], capsys
    )
    assert code == 0, err
    text = render("validation", [load_run(out)])
    assert "Cross-validation on `b.csv` (" in text and "| `torque_base` | 0.00 / 0.00 | yes |" in text
    assert "| `torque_phys` |" in text and "0.00 / 0.00 |" in text.splitlines()[-1]


def test_every_table_is_documented_and_rendered_by_its_producer():
    """docs/cli.md lists exactly the tables of ``TABLES``, and every table's ``module:function`` resolves."""
    import importlib
    import re

    from eval.report import TABLES

    page = (Path(__file__).resolve().parents[1] / "docs" / "cli.md").read_text(encoding="utf-8")
    section = page[page.index("| table | runs | content |") :]
    section = section[: section.index("\n\n")]
    documented = {n for line in section.splitlines()[2:] for n in re.findall(r"`([a-z0-9-_]+)`", line.split("|")[1])}
    assert documented == set(TABLES)
    for name, table in TABLES.items():
        module, _, fn = table.renderer.partition(":")
        assert callable(getattr(importlib.import_module(module), fn)), name
        assert module != "eval.report" and table.takes in ("run", "runs", "data"), name

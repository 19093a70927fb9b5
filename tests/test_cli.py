"""The rfac-bench command line end to end on a short scenario, in temporary folders."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from eval import cli

ROOT = Path(__file__).resolve().parents[1]
SHORT_TOML = """\
name = "short"
base = "paper"
[env]
duration = 0.3
[metrics]
transient = 0.1
"""


@pytest.fixture()
def short(tmp_path: Path) -> Path:
    p = tmp_path / "short.toml"
    p.write_text(SHORT_TOML)
    return p


def run(args, capsys):
    code = cli.main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


def test_help_lists_subcommands_and_every_option_is_documented(capsys):
    code, out, _ = run(["--help"], capsys)
    assert code == 0 and "compare" in out and "list" in out and "perf" in out
    for name in ("compare", "list", "perf"):
        parser = cli.build_parser([name])
        sub = next(a for a in parser._actions if a.dest == "command").choices[name]
        for action in sub._actions:
            if action.dest != "help":
                assert action.help, f"{name} {action.option_strings or action.dest} has no help"


def test_bad_usage_exits_2(capsys, short):
    assert run(["bogus"], capsys)[0] == 2
    assert run([], capsys)[0] == 2
    code, _, err = run(["compare", "--scenario", "nope"], capsys)
    assert code == 2 and "valid names: " in err and "paper" in err
    code, _, err = run(["compare", "--scenario", short, "--set", "env.omga=3"], capsys)
    assert code == 2 and "'omga'" in err and "omega" in err
    code, _, err = run(["compare", "--scenario", short, "--seeds", "0"], capsys)
    assert code == 2 and "--seeds" in err
    assert run(["compare", "--no-such-option"], capsys)[0] == 2


def test_bad_scenario_file_names_the_key(capsys, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[env]\nduraton = 1.0\n")
    code, _, err = run(["compare", "--scenario", bad], capsys)
    assert code == 2 and "'duraton'" in err and "did you mean 'duration'" in err


def test_list_scenarios_and_metrics(capsys):
    code, out, _ = run(["list", "scenarios"], capsys)
    assert code == 0
    for name in ("paper", "paper-noisy", "unmodeled", "fast"):
        assert name in out
    code, out, _ = run(["list", "metrics"], capsys)
    assert code == 0 and "ee_rms_mm" in out and "[mm]" in out


def test_subcommands_are_one_line_each_and_imported_lazily(monkeypatch, tmp_path, capsys):
    mod = tmp_path / "fake_sub_cmd.py"
    mod.write_text(
        textwrap.dedent("""
        def add_arguments(p):
            p.add_argument("--x", type=int, default=1, help="a number")
        def run(args):
            print("fake ran with", args.x)
            return 0
    """)
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(cli.SUBCOMMANDS, "fake", ("fake_sub_cmd", "a fake subcommand"))
    monkeypatch.setitem(cli.SUBCOMMANDS, "ghost", ("no_such_module_anywhere", "not installed"))
    sys.modules.pop("fake_sub_cmd", None)
    code, out, _ = run(["list", "metrics"], capsys)
    assert code == 0 and "fake_sub_cmd" not in sys.modules  # not imported unless selected
    code, out, _ = run(["fake", "--x", "7"], capsys)
    assert code == 0 and "fake ran with 7" in out
    code, out, _ = run(["--help"], capsys)
    assert "fake" in out and "ghost" not in out  # a missing module is not offered
    assert cli.SUBCOMMANDS["identify"][0] == "eval.identification"
    assert cli.SUBCOMMANDS["train"][0] == "eval.training"


def test_python_dash_m_eval_runs():
    proc = subprocess.run(
        [sys.executable, "-m", "eval", "list", "scenarios"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
    )
    assert proc.returncode == 0, proc.stderr
    assert "paper" in proc.stdout


# -- end to end with the controllers ---------------------------------------------------------------------
policies = pytest.importorskip("policies")


def test_compare_end_to_end(capsys, tmp_path, short):
    out = tmp_path / "run"
    code, stdout, err = run(
        ["compare", "--policies", "pd,rfac", "--scenario", short, "--out", out, "--json", tmp_path / "copy.json"],
        capsys,
    )
    assert code == 0, err
    data = json.loads((out / "results.json").read_text())
    assert data["scenario"]["name"] == "short" and data["scenario"]["env"]["duration"] == 0.3
    assert [r["policy"] for r in data["results"]] == ["pd", "rfac"]
    for r in data["results"]:
        for key in (
            "ee_rms_mm",
            "ee_max_mm",
            "q_rms_rad",
            "phi_tilde_rms",
            "current_peak_a",
            "saturation_fraction",
            "compute_us",
        ):
            assert key in r["metrics"]
    assert data["results"][0]["metrics"]["phi_tilde_rms"] == [None, None]  # pd has no model estimate
    assert all(v is not None for v in data["results"][1]["metrics"]["phi_tilde_rms"])
    assert json.loads((tmp_path / "copy.json").read_text())["results"] == data["results"]
    for name in ("episodes.csv", "summary.csv", "results.md", "scenario.json", "run.json"):
        assert (out / name).is_file(), name
    figs = {p.name for p in (out / "figures").iterdir()}
    assert {"fig8_phi_tilde_joint1.png", "fig9_paths.png", "pd_fig4-7.png", "rfac_fig4-7.png"} <= figs
    # the table and one summary line per policy
    lines = stdout.splitlines()
    assert any(ln.startswith("pd:") for ln in lines) and any(ln.startswith("rfac:") for ln in lines)
    header = next(i for i, ln in enumerate(lines) if ln.startswith("policy"))
    assert lines[header + 2].startswith("pd") and lines[header + 3].startswith("rfac")
    md = (out / "results.md").read_text()
    assert "| pd |" in md and "| rfac |" in md


def test_compare_unknown_policy_lists_valid_names(capsys, short, tmp_path):
    code, _, err = run(["compare", "--policies", "pd,rfca", "--scenario", short, "--out", tmp_path / "x"], capsys)
    assert code == 2 and "did you mean 'rfac'" in err
    for name in policies.NAMES:
        assert name in err
    assert not (tmp_path / "x").exists()  # nothing started


def test_resume_recomputes_only_missing_episodes(capsys, short, tmp_path):
    out = tmp_path / "run"
    args = [
        "compare",
        "--policies",
        "pd",
        "rfac",
        "--scenario",
        short,
        "--seeds",
        "2",
        "--out",
        out,
        "--no-plots",
        "--quiet",
    ]
    assert run(args, capsys)[0] == 0
    assert not (out / "figures").exists()
    episodes = sorted((out / "episodes").glob("*.json"))
    assert len(episodes) == 4
    stamps = {p.name: p.stat().st_mtime_ns for p in episodes}
    before = json.loads((out / "results.json").read_text())["results"]
    episodes[0].unlink()  # as if the run had been interrupted before this episode finished
    code, stdout, _ = run(args + ["--resume"], capsys)
    assert code == 0
    after = sorted((out / "episodes").glob("*.json"))
    assert len(after) == 4
    changed = [p.name for p in after if p.stat().st_mtime_ns != stamps.get(p.name)]
    assert changed == [episodes[0].name]
    again = json.loads((out / "results.json").read_text())["results"]
    for a, b in zip(before, again):
        assert a["metrics"]["ee_rms_mm"] == pytest.approx(b["metrics"]["ee_rms_mm"])


def test_default_folder_and_resume_without_out(capsys, short, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    args = ["compare", "--policies", "pd", "--scenario", short, "--no-plots", "--quiet"]
    assert run(args, capsys)[0] == 0
    runs = list((tmp_path / cli.DEFAULT_RUNS_DIR).iterdir())
    assert len(runs) == 1 and runs[0].name.startswith("short-")
    code, out, _ = run(args + ["--resume"], capsys)
    assert code == 0 and str(runs[0].name) in out
    assert len(list((tmp_path / cli.DEFAULT_RUNS_DIR).iterdir())) == 1  # resumed, no new folder
    code, _, err = run(["compare", "--policies", "pd", "--scenario", short, "--set", "env.omega=3", "--resume"], capsys)
    assert code == 2 and "no earlier run" in err

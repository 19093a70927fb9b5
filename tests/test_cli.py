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


@pytest.fixture(autouse=True)
def _in_tmp(tmp_path, monkeypatch):
    """Every test runs in its own folder: a run that ignores --out never writes into the repository."""
    monkeypatch.chdir(tmp_path)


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
    import pandas as pd

    assert run(args + ["--chunk", "1"], capsys)[0] == 0  # one episode per chunk file
    assert not (out / "figures").exists()
    chunks = sorted((out / "chunks").glob("*.parquet"))
    assert len(chunks) == 4 and len(pd.read_csv(out / "results.csv")) == 4
    stamps = {p.name: p.stat().st_mtime_ns for p in chunks}
    before = json.loads((out / "results.json").read_text())["results"]
    chunks[0].unlink()  # as if the run had been interrupted before this episode finished
    code, stdout, _ = run(args + ["--chunk", "1", "--resume"], capsys)
    assert code == 0
    after = sorted((out / "chunks").glob("*.parquet"))
    assert len(after) == 4
    changed = [p.name for p in after if p.stat().st_mtime_ns != stamps.get(p.name)]
    assert changed == [chunks[0].name]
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


# -- every bad input is named up front (exit 2), before any folder or episode ----------------------------
def _no_traceback(err: str) -> None:
    assert "Traceback" not in err, err


def test_bad_policy_specs_are_all_reported_before_the_run(capsys, short, tmp_path):
    junk = tmp_path / "junk.zip"
    junk.write_bytes(b"not a zip at all" * 20)
    out = tmp_path / "never"
    bad = ["rfac:order=abc", "rfac:foo=1", "rfac:kp=-1", f"ctc:model={tmp_path / 'nope.json'}", str(junk)]
    code, _, err = run(["compare", "--policies", "pd", *bad, "--scenario", short, "--out", out], capsys)
    assert code == 2, err
    _no_traceback(err)
    assert "5 bad policies" in err
    for spec in bad:
        assert repr(spec) in err, spec  # each line names its spec ...
    assert "order must be an integer" in err and "'foo'" in err and "kp must be > 0" in err  # ... and why
    assert "nope.json" in err and "not a valid agent file" in err
    assert "'pd'" not in err  # the good one is not listed
    assert not out.exists()  # nothing started: no folder, no episode
    code, _, err = run(["compare", "--policies", "sac", "--scenario", short, "--out", out], capsys)
    assert code == 2 and "sac:path/to/agent.zip" in err and not out.exists()


def test_empty_policies_and_seed_ranges_exit_2(capsys, short, tmp_path):
    out = tmp_path / "never"
    base = ["compare", "--scenario", short, "--out", out, "--policies"]
    for policies_arg, needle in (("", "--policies got no policy"), (",", "--policies got no policy")):
        code, _, err = run([*base, policies_arg], capsys)
        assert code == 2 and needle in err, err
    for extra, needle in (
        (["--first-seed", "-1"], "--first-seed must be an integer >= 0"),
        (["--seeds", "1000000000"], "--seeds must be between 1 and 10000"),
        (["--seeds", "-3"], "--seeds must be between 1 and 10000"),
        (["--first-seed", str(2**63 - 1), "--seeds", "2"], "2**63 - 1"),
        (["--first-seed", str(2**70)], "2**63 - 1"),
    ):
        code, _, err = run([*base, "pd", *extra], capsys)
        assert code == 2 and needle in err, (extra, err)
        _no_traceback(err)
    assert not out.exists()


def test_bad_output_folder_exits_2_naming_it(capsys, short, tmp_path):
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    for bad, needle in (
        (a_file, "exists and is not a folder"),
        (a_file / "sub", "cannot be created or written to"),
        ("", "must not be empty"),
        (f"{tmp_path}/nul\x00byte", "not a valid path"),
    ):
        code, _, err = run(["compare", "--policies", "pd", "--scenario", short, "--out", bad, "--quiet"], capsys)
        assert code == 2 and needle in err, (bad, err)
        _no_traceback(err)
        if str(bad):
            assert "output folder" in err
    code, _, err = run(
        ["compare", "--policies", "pd", "--scenario", short, "--json", tmp_path / "no/dir/x.json"], capsys
    )
    assert code == 2 and "--json" in err and "does not exist" in err  # checked before the run, not after it


def test_a_folder_holding_a_run_is_refused_unless_resume(capsys, short, tmp_path):
    out = tmp_path / "run"
    args = ["compare", "--policies", "pd", "--scenario", short, "--out", out, "--no-plots", "--quiet"]
    assert run(args, capsys)[0] == 0
    stamp = (out / "run.json").stat().st_mtime_ns
    code, _, err = run(args, capsys)
    assert code == 2 and "already holds a run" in err and "--resume" in err and str(out) in err
    assert (out / "run.json").stat().st_mtime_ns == stamp  # untouched
    assert run([*args, "--resume"], capsys)[0] == 0
    # another scenario in the same folder, even with --resume: refused before any episode
    code, _, err = run([*args, "--resume", "--set", "env.omega=3"], capsys)
    assert code == 2 and "another configuration" in err


def test_a_second_writer_on_the_same_folder_is_refused(capsys, short, tmp_path):
    from eval.runs import lock_output_dir

    out = tmp_path / "run"
    args = ["compare", "--policies", "pd", "--scenario", short, "--out", out, "--no-plots", "--quiet"]
    out.mkdir()
    with lock_output_dir(out):  # as if another compare were writing there
        code, _, err = run(args, capsys)
    assert code == 2 and "in use by another rfac-bench process" in err
    assert not (out / "run.json").exists()
    # another *process* holding the lock
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from eval.runs import lock_output_dir\n"
            f"with lock_output_dir({str(out)!r}):\n    print('locked', flush=True); time.sleep(60)",
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        code, _, err = run(args, capsys)
        assert code == 2 and "in use by another rfac-bench process" in err
    finally:
        holder.kill()
        holder.wait()
    assert run(args, capsys)[0] == 0  # the lock died with its process


def test_explicit_transient_longer_than_the_episode_exits_2(capsys, short):
    code, _, err = run(["compare", "--policies", "pd", "--scenario", short, "--set", "metrics.transient=0.5"], capsys)
    assert code == 2 and "[metrics] transient" in err and "0.3 s" in err


def test_derived_transient_longer_than_a_shortened_episode_warns(capsys, tmp_path):
    out = tmp_path / "run"
    code, _, err = run(
        ["compare", "--policies", "pd", "--set", "env.duration=0.2", "--out", out, "--no-plots", "--quiet"], capsys
    )
    assert code == 0 and "warning" in err and "metrics.transient" in err


def test_closed_standard_output_exits_quietly():
    proc = subprocess.Popen(
        [sys.executable, "-m", "eval", "list"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
    )
    proc.stdout.close()  # like `rfac-bench list | head -n 1` once head has exited
    err = proc.stderr.read().decode()
    assert proc.wait() == cli.EXIT_BROKEN_PIPE
    assert err == "", err


# -- traces: light by default, full on request; resume and figures keep working ---------------------------
def test_default_traces_are_light_and_only_where_figures_need_them(capsys, short, tmp_path):
    import numpy as np

    from eval import runs

    def trace(folder, policy, seed):  # where the engine keeps an episode's trace (DIR/traces/<key>.npz)
        digest = json.loads((folder / "run.json").read_text())["digest"]
        return runs.trace_path(folder, runs.episode_key(policy, seed, digest))

    out = tmp_path / "run"
    args = ["compare", "--policies", "pd,rfac", "--scenario", short, "--seeds", "2", "--out", out, "--quiet"]
    assert run(args, capsys)[0] == 0
    for policy in ("pd", "rfac"):
        assert trace(out, policy, 0).is_file() and not trace(out, policy, 1).is_file()
        with np.load(trace(out, policy, 0)) as z:
            assert z["q"].dtype == np.float32 and z["t"].dtype == np.float64
            assert "action" not in z.files and "compute_s" not in z.files
            assert json.loads(str(z["__meta__"]))["stored"] == "light"
    figs = sorted(p.name for p in (out / "figures").iterdir())
    assert "rfac_fig4-7.png" in figs and "fig9_paths.png" in figs
    # resume redraws every figure from the saved light traces; a lost figure trace is recomputed
    for p in (out / "figures").iterdir():
        p.unlink()
    trace(out, "rfac", 0).unlink()
    assert run([*args, "--resume"], capsys)[0] == 0
    assert sorted(p.name for p in (out / "figures").iterdir()) == figs
    assert trace(out, "rfac", 0).is_file() and not trace(out, "rfac", 1).is_file()
    # --save-traces: the full float64 trace of every episode
    full = tmp_path / "full"
    assert run([*args[:-3], "--out", full, "--quiet", "--no-plots", "--save-traces"], capsys)[0] == 0
    for s in (0, 1):
        with np.load(trace(full, "pd", s)) as z:
            assert z["q"].dtype == np.float64 and "action" in z.files
    none = tmp_path / "none"
    assert run([*args[:-3], "--out", none, "--quiet", "--save-traces", "none"], capsys)[0] == 0
    assert not (none / "traces").exists() or not list((none / "traces").glob("*.npz"))


# -- property-based: any policy spec or seed range works or is a clean exit 2 naming it --------------------
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_VALUES = st.one_of(
    st.integers(-5, 300).map(str),
    st.floats(allow_nan=True, allow_infinity=True, width=32).map(repr),
    st.sampled_from(["true", "false", "abc", "", "[1,2]", "[1, 2]", "{a=1}", "'x'", "nan", "1e400", "-0", "inf"]),
    st.text(alphabet="abcdefgh0123456789.-_/[]{}'\" ", max_size=8),
)
_KEYS = st.one_of(
    st.sampled_from(["order", "a", "kp", "kv", "model", "realisation", "q1", "gain", "f_gain", "anti_windup"]),
    st.text(alphabet="abcxyz_0123", min_size=0, max_size=6),
)
_NAMES = st.one_of(
    st.sampled_from(["pd", "ctc", "rfac", "fat", "tdc", "adrc", "slotine-li", "regressor", "sac", "ppo"]),
    st.text(alphabet="abcdefrst-_./", min_size=1, max_size=8),
)


@st.composite
def _specs(draw):
    name = draw(_NAMES)
    parts = [name]
    for _ in range(draw(st.integers(0, 2))):
        parts.append(f"{draw(_KEYS)}={draw(_VALUES)}" if draw(st.booleans()) or True else draw(_KEYS))
    if draw(st.integers(0, 9)) == 0:
        parts.append(draw(_KEYS))  # a keyword without a value
    return ":".join(parts)


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(spec=_specs())
def test_any_policy_spec_works_or_exits_2_naming_it(spec, capsys, short, tmp_path_factory):
    if "," in spec.replace("[1,2]", "").replace("{a=1}", ""):
        return  # a comma separates policies on the command line
    out = tmp_path_factory.mktemp("prop")
    code, _, err = run(
        ["compare", f"--policies={spec}", "--scenario", short, "--out", out / "run", "--no-plots", "--quiet"], capsys
    )
    _no_traceback(err)
    assert code in (0, 2), (spec, code, err)
    if code == 2:
        assert repr(spec.strip()) in err or repr(spec.strip().split(":")[0]) in err, (spec, err)
        assert not (out / "run").exists()


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seeds=st.integers(-(2**65), 2**65), first=st.integers(-(2**65), 2**65))
def test_any_seed_range_is_accepted_or_named(seeds, first, capsys, short, tmp_path_factory):
    out = tmp_path_factory.mktemp("seeds")
    args = ["compare", "--policies", "nope", "--scenario", short, "--out", out / "run"]
    code, _, err = run([*args, "--seeds", seeds, "--first-seed", first], capsys)
    _no_traceback(err)
    assert code == 2
    ok = 1 <= seeds <= cli.MAX_SEEDS and 0 <= first and first + seeds - 1 <= 2**63 - 1
    assert ("nope" in err) if ok else ("--seeds" in err or "--first-seed" in err), err


def test_seed_bounds_are_one():
    from eval import harness
    from eval.sweep import spec

    assert cli.MAX_SEEDS == harness.MAX_SEEDS == spec.MAX_SEEDS and spec.MAX_SEED_VALUE == harness.MAX_SEED

"""The run folder (eval.runs): layout paths, episode records, resume detection, run.json checks, and the one rule
for run folders where one command meets another's output (claim_output_dir across compare, sweep, tune, verdict,
soak, residual-verdict and report; the options refused before any work). The first part runs offline without an
env; the second runs each command once on tiny horizons."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from eval import cli, runs

DIGEST = "0123456789abcdef"


def test_layout_paths(tmp_path):
    assert runs.results_paths(tmp_path) == {
        "json": tmp_path / "results.json",
        "csv": tmp_path / "episodes.csv",
        "summary_csv": tmp_path / "policies.csv",
        "markdown": tmp_path / "results.md",
        "scenario": tmp_path / "scenario.json",
    }
    assert runs.run_file(tmp_path) == tmp_path / "run.json"
    assert runs.figures_dir(tmp_path) == tmp_path / "figures"
    assert runs.trace_path(tmp_path, "0123456789abcdef") == tmp_path / "traces" / "0123456789abcdef.npz"
    assert runs.results_file(tmp_path) == (tmp_path, tmp_path / "results.json")
    assert runs.results_file(tmp_path / "copy.json") == (tmp_path, tmp_path / "copy.json")


def test_episode_keys_are_stable_and_keep_episodes_apart():
    labels = ["a/b", "a_b", "a b", "x" * 80, "x" * 81, "", "...", "rfac:order=2"]
    keys = {runs.episode_key(label, seed, d) for label in labels for seed in (0, 1) for d in (DIGEST, "other")}
    assert len(keys) == len(labels) * 2 * 2
    assert all(len(k) == 16 and int(k, 16) >= 0 for k in keys)
    assert runs.episode_key("pd", 0, DIGEST) == runs.episode_key("pd", 0, DIGEST)  # stable: resume finds the row


def test_runs_imports_no_other_eval_module():
    import ast
    from pathlib import Path

    tree = ast.parse(Path(runs.__file__).read_text(encoding="utf-8"))
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            assert node.level == 0 and not (node.module or "").startswith("eval"), ast.dump(node)
        elif isinstance(node, ast.Import):
            assert not any(a.name.startswith("eval") for a in node.names)


# -- claiming a folder: check_output_dir and lock_output_dir --------------------------------------------------
def test_check_output_dir_creates_refuses_and_names_the_folder(tmp_path):
    new = tmp_path / "a" / "b"
    assert runs.check_output_dir(new, resume=False) == new and new.is_dir()
    assert list(new.iterdir()) == []  # the write probe leaves nothing behind
    runs.check_output_dir(new, resume=False)  # an existing folder without a run is fine
    (new / runs.RUN_FILE).write_text("{}")
    with pytest.raises(runs.RunFolderError, match=r"already holds a run.*--resume") as exc:
        runs.check_output_dir(new, resume=False)
    assert str(new) in str(exc.value) and isinstance(exc.value, ValueError)
    assert runs.check_output_dir(new, resume=True) == new
    assert runs.check_output_dir(new, resume=False, marker="identification.json") == new  # another marker
    a_file = tmp_path / "file"
    a_file.write_text("x")
    with pytest.raises(runs.RunFolderError, match="exists and is not a folder"):
        runs.check_output_dir(a_file, resume=True)
    with pytest.raises(runs.RunFolderError, match="cannot be created or written to"):
        runs.check_output_dir(a_file / "sub", resume=False)
    with pytest.raises(runs.RunFolderError, match="must not be empty"):
        runs.check_output_dir("", resume=False)
    with pytest.raises(runs.RunFolderError, match="not a valid path"):
        runs.check_output_dir(str(tmp_path / "nul\x00"), resume=False)
    with pytest.raises(runs.RunFolderError, match="cannot be created or written to"):
        runs.check_output_dir(tmp_path / ("x" * 300), resume=False)  # a name longer than the file system takes


def test_lock_output_dir_refuses_a_second_holder_until_released(tmp_path):
    with runs.lock_output_dir(tmp_path):
        with pytest.raises(runs.RunFolderError, match="in use by another rfac-bench process") as exc:
            runs.lock_output_dir(tmp_path)
        assert str(tmp_path) in str(exc.value)
    with runs.lock_output_dir(tmp_path):  # released: can be taken again
        pass
    with pytest.raises(RuntimeError), runs.lock_output_dir(tmp_path):  # released on an error too
        raise RuntimeError("boom")
    with runs.lock_output_dir(tmp_path):
        pass
    with pytest.raises(runs.RunFolderError, match="cannot be locked"):
        runs.lock_output_dir(tmp_path / "missing" / "folder")


def test_lock_output_dir_across_processes(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    code = (
        "import sys\nfrom eval.runs import lock_output_dir, RunFolderError\n"
        "try:\n    lock_output_dir(sys.argv[1])\nexcept RunFolderError as e:\n    print(e); sys.exit(3)\n"
    )
    with runs.lock_output_dir(tmp_path):
        proc = subprocess.run([sys.executable, "-c", code, str(tmp_path)], cwd=root, capture_output=True, text=True)
    assert proc.returncode == 3 and "in use" in proc.stdout, proc.stderr
    proc = subprocess.run([sys.executable, "-c", code, str(tmp_path)], cwd=root, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr


# -- one rule for run folders: where one command meets another's output ----------------------------------
TUNE = """
name = "tiny-tune"
seed = 3
base = "paper"
duration = 0.2
transient = 0.05

[[members]]
name = "circle"
overrides = { }
"""
TEST = """
name = "tiny-test"
seed = 4
base = "paper"
duration = 0.2
transient = 0.05

[[members]]
name = "slow"
overrides = { "env.omega" = 2.0 }
"""
SCENARIO = """
name = "tiny"
base = "paper"
[env]
duration = 0.05
[metrics]
transient = 0.01
"""
SPEC = """
name = "tiny-sweep"
scenario = "{scenario}"
[[policies]]
name = "pd"
grid = {{ kp = [100.0, 200.0] }}
"""


def main(argv: list[str]) -> int:
    return cli.main([str(a) for a in argv])


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("inputs")
    (d / "tune.toml").write_text(TUNE)
    (d / "test.toml").write_text(TEST)
    (d / "tiny.toml").write_text(SCENARIO)
    (d / "spec.toml").write_text(SPEC.format(scenario=d / "tiny.toml"))
    return {
        "dir": d,
        "tune": d / "tune.toml",
        "test": d / "test.toml",
        "scenario": d / "tiny.toml",
        "spec": d / "spec.toml",
    }


def commands(f: dict[str, Path], out: Path) -> dict[str, list[str]]:
    """One cheap invocation of each command that writes a run folder, into ``out``."""
    tuned = f["dir"] / "made" / "tune"
    return {
        "compare": ["compare", "--policies", "pd", "--scenario", f["scenario"], "--no-plots", "--quiet", "--out", out],
        "compare-suite": ["compare", "--suite", f["test"], "--policies", "pd", "--jobs", "1", "--quiet", "--out", out],
        "sweep": ["sweep", f["spec"], "--engine", "serial", "--no-progress", "--out", out],
        "tune": [
            "tune",
            "pd",
            "--suite",
            f["tune"],
            "--budget",
            "1",
            "--batch",
            "1",
            "--engine",
            "serial",
            "--no-progress",
            "--chatter-max",
            "10",
            "--saturation-max",
            "1",
            "--out",
            out,
        ],  # fmt: skip
        "verdict": [
            "verdict",
            "--tuned",
            tuned,
            "--suite",
            f["test"],
            "--laws",
            "pd",
            "--engine",
            "serial",
            "--no-progress",
            "--out",
            out,
        ],  # fmt: skip
        "soak": [
            "soak",
            "--policies",
            "pd",
            "--scenarios",
            f["scenario"],
            "--duration",
            "0.05",
            "--window",
            "0.05",
            "--quiet",
            "--out",
            out,
        ],  # fmt: skip
    }


#: the kind of folder each invocation makes (compare --suite runs a sweep of the suite)
KIND = {"compare": "compare", "compare-suite": "compare", "sweep": "sweep", "tune": "tune", "verdict": "verdict",
        "soak": "soak"}  # fmt: skip


@pytest.fixture(scope="module")
def made(files: dict[str, Path]) -> dict[str, Path]:
    """A finished folder of each command (the tune run first: the verdict reads it)."""
    root = files["dir"] / "made"
    root.mkdir()
    out = {}
    for name in ("tune", "compare", "compare-suite", "sweep", "verdict", "soak"):
        folder = root / name
        code = main(commands(files, folder)[name])
        assert code == 0, name
        out[name] = folder
    return out


def snapshot(folder: Path) -> dict[str, str]:
    """Every file below ``folder`` with its content digest and modification time."""
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            out[str(p.relative_to(folder))] = f"{hashlib.sha1(p.read_bytes()).hexdigest()}:{p.stat().st_mtime_ns}"
    return out


def test_every_command_records_its_kind(made):
    for name, folder in made.items():
        assert runs.folder_kind(folder)[0] == KIND[name], name


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    first=st.sampled_from(sorted(KIND)),
    second=st.sampled_from(sorted(KIND)),
    resume=st.booleans(),
)
def test_a_refused_command_changes_no_file(files, made, tmp_path_factory, first, second, resume, capsys):
    """Random pairs of commands on one --out folder: another command's folder, or the same command without --resume,
    is refused with exit 2 naming the folder, and nothing in it changes."""
    if KIND[first] == KIND[second] and resume:
        return  # continuing a run of the same kind: allowed when the configuration is the same (tested below)
    folder = tmp_path_factory.mktemp("pair") / "out"
    shutil.copytree(made[first], folder)
    before = snapshot(folder)
    argv = commands(files, folder)[second] + (["--resume"] if resume and second not in ("soak",) else [])
    capsys.readouterr()
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2, (first, second, err)
    assert str(folder) in err, err
    assert snapshot(folder) == before


@pytest.mark.parametrize("first, second", [("compare", "sweep"), ("sweep", "compare-suite")])
def test_resume_into_another_commands_folder_names_both_commands(files, made, tmp_path, capsys, first, second):
    folder = tmp_path / "o"
    shutil.copytree(made[first], folder)
    before = snapshot(folder)
    assert main([*commands(files, folder)[second], "--resume"]) == 2
    err = capsys.readouterr().err
    assert f"holds a run of 'rfac-bench {KIND[first]}'; 'rfac-bench {KIND[second]}' does not write" in err, err
    assert snapshot(folder) == before


def test_resume_continues_only_the_same_configuration(files, made, tmp_path, capsys):
    folder = tmp_path / "t"
    shutil.copytree(made["tune"], folder)
    before = snapshot(folder)
    argv = commands(files, folder)["tune"]
    other = [*argv, "--resume"]
    other[other.index("--budget") + 1] = "2"
    assert main(other) == 2
    err = capsys.readouterr().err
    assert "another configuration" in err and "--budget: 1 there, 2 now" in err
    assert snapshot(folder) == before


def test_verdict_finds_the_tuning_suite_by_content(files, made, tmp_path, capsys):
    """A tune run on a suite file works with verdict; a suite named like the shipped one whose members overlap the
    held-out suite is refused (its stored content is compared, not its name)."""
    assert runs.folder_kind(made["verdict"])[0] == "verdict"  # the run on tiny-tune.toml, a file, went through
    fake = tmp_path / "fake"
    shutil.copytree(made["tune"], fake)
    info = json.loads((fake / "tune.json").read_text())
    info["suite_data"]["members"] = json.loads(json.dumps(load_members(files["test"])))
    info["suite_digest"] = None
    (fake / "tune.json").write_text(json.dumps(info))
    code = main(["verdict", "--tuned", fake, "--suite", files["test"], "--laws", "pd", "--out", tmp_path / "v"])
    assert code == 2 and "never saw" in capsys.readouterr().err
    assert not (tmp_path / "v").exists()
    for bad in ("{}", "[]", "{not json"):
        (fake / "tune.json").write_text(bad)
        code = main(["verdict", "--tuned", fake, "--suite", files["test"], "--laws", "pd", "--out", tmp_path / "v"])
        err = capsys.readouterr().err
        assert code == 2 and str(fake / "tune.json") in err and "Traceback" not in err, err


def load_members(path: Path) -> list[dict]:
    from eval.suites import load_suite

    return load_suite(path).to_dict()["members"]


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--omega", "nan"], "--omega must be a finite number > 0"),
        (["--zeta", "-1"], "--zeta must be a finite number > 0"),
        (["--jobs", "100000"], "more than this machine's"),
    ],
)
def test_verdict_options_are_checked_before_any_work(files, made, tmp_path, capsys, extra, needle):
    argv = [*commands(files, tmp_path / "v")["verdict"], *extra]
    assert main(argv) == 2 and needle in capsys.readouterr().err
    assert not (tmp_path / "v").exists()


def test_tune_refuses_a_law_given_twice_and_all_with_others(files, tmp_path, capsys):
    base = commands(files, tmp_path / "t")["tune"]
    twice = [base[0], "pd", "pd", *base[2:]]
    assert main(twice) == 2 and "given twice" in capsys.readouterr().err
    mixed = [base[0], "all", "pd", *base[2:]]
    assert main(mixed) == 2 and "'all' stands alone" in capsys.readouterr().err
    assert not (tmp_path / "t").exists()


def test_sweep_jobs_beyond_the_cpus_is_refused(files, tmp_path, capsys):
    argv = [*commands(files, tmp_path / "s")["sweep"], "--jobs", str((os.cpu_count() or 1) + 1000)]
    assert main(argv) == 2 and "more than this machine's" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()


def test_an_unreachable_cluster_leaves_no_folder_behind(files, tmp_path, capsys, monkeypatch):
    """The engine fails to start (an unreachable --address): the folder is left as it was, so the corrected command
    runs without --resume."""
    from eval.sweep import engine

    def refuse(self):  # what Runner.start raises for an address it cannot reach
        raise ValueError("--address '10.255.255.1:6379': cannot connect to a Ray cluster there: ConnectionError")

    monkeypatch.setattr(engine.Runner, "start", refuse)
    out = tmp_path / "s"
    argv = commands(files, out)["sweep"]
    assert main(argv) == 2 and "cannot connect" in capsys.readouterr().err
    assert not out.exists()
    out.mkdir()
    (out / "mine.txt").write_text("kept")
    assert main(argv) == 2
    assert sorted(p.name for p in out.iterdir()) == ["mine.txt"]
    monkeypatch.undo()
    assert main(argv) == 0  # no --resume needed


def test_a_chunk_without_every_column_is_run_again(files, made, tmp_path, capsys):
    import pandas as pd

    folder = tmp_path / "s"
    shutil.copytree(made["sweep"], folder)
    chunk = sorted((folder / "chunks").glob("*.parquet"))[0]
    df = pd.read_parquet(chunk)
    df[["key", "policy", "kp"]].to_parquet(chunk)  # a chunk that holds only the configuration
    assert main([*commands(files, folder)["sweep"], "--resume"]) == 0
    err = capsys.readouterr().err
    assert "incomplete" in err
    table = pd.read_parquet(folder / "results.parquet")
    assert table["ee_rms_mm"].notna().all()


def test_report_on_a_page_it_cannot_write_exits_2_and_writes_nothing(made, tmp_path, capsys, monkeypatch):
    from eval import report

    page = tmp_path / "page.md"
    page.write_text("<!-- report:tiny/summary -->\nold\n<!-- /report:tiny/summary -->\n")
    before = page.read_text()

    def denied(path, text):
        raise PermissionError(13, "Permission denied", str(path))

    monkeypatch.setattr(report, "atomic_write_text", denied)
    code = main(["report", f"tiny={made['compare']}", "--docs", page])
    err = capsys.readouterr().err
    assert code == 2 and str(page) in err and "Traceback" not in err, err
    assert page.read_text() == before


def test_residual_verdict_bad_numbers_are_refused_before_any_training(made, tmp_path, capsys):
    base = ["residual-verdict", "--tuned", made["tune"], "--out", tmp_path / "rv"]
    for extra, needle in (
        (["--timesteps", "0"], "--timesteps must be"),
        (["--max-error-tolerance", "nan"], "--max-error-tolerance must be a finite"),
        (["--seeds", "1", "1"], "--seeds must be distinct"),
    ):
        assert main([*base, *extra]) == 2 and needle in capsys.readouterr().err
    assert not (tmp_path / "rv").exists()


def test_an_interrupted_command_prints_how_to_resume(files, tmp_path, capsys, monkeypatch):
    from eval import tuning

    def interrupt(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(tuning, "tune_all", interrupt)
    out = tmp_path / "t"
    assert main(commands(files, out)["tune"]) == 130
    err = capsys.readouterr().err
    assert "interrupted" in err and "--resume" in err and str(out) in err


@pytest.mark.parametrize("name", ["compare", "compare-suite", "sweep"])
def test_an_interrupted_run_prints_the_command_line_that_resumes_it(name, files, tmp_path, capsys, monkeypatch):
    import shlex

    from eval.sweep import engine

    def interrupt(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(engine, "_run_in", interrupt)
    out = tmp_path / name
    argv = [str(a) for a in commands(files, out)[name]]
    assert main(argv) == 130
    err = capsys.readouterr().err
    assert f"continue it with: {shlex.join(['rfac-bench', *argv, '--resume'])}" in err


def test_an_interrupted_compare_without_out_names_the_folder_it_chose(files, tmp_path, capsys, monkeypatch):
    from eval.sweep import engine

    def interrupt(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(engine, "_run_in", interrupt)
    monkeypatch.chdir(tmp_path)
    argv = [str(a) for a in commands(files, tmp_path)["compare"][:-2]]  # without --out
    assert main(argv) == 130
    err = capsys.readouterr().err
    (folder,) = (tmp_path / "rfac-bench-runs").iterdir()
    assert "--resume" in err and f"--out {folder.relative_to(tmp_path)}" in err


def test_compare_suite_resume_names_an_added_policy(files, made, tmp_path, capsys):
    folder = tmp_path / "cs"
    shutil.copytree(made["compare-suite"], folder)
    before = snapshot(folder)
    argv = commands(files, folder)["compare-suite"]
    argv[argv.index("--policies") + 1] = "pd,rfac"
    assert main([*argv, "--resume"]) == 2
    err = capsys.readouterr().err
    assert "rfac is not among them" in err, err
    assert snapshot(folder) == before
    assert main([*commands(files, folder)["compare-suite"], "--resume"]) == 0  # the same policies continue

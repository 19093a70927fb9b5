"""The run folder (eval.runs): layout paths, episode records, resume detection, run.json checks. Offline, no env."""

from __future__ import annotations

import json
import math

import pytest

from eval import runs

DIGEST = "0123456789abcdef"


def test_layout_paths(tmp_path):
    j, n = runs.episode_paths(tmp_path, "rfac:order=2", 3)
    assert j.parent == n.parent == tmp_path / "episodes"
    assert j.name.endswith(".s3.json") and n.name.endswith(".s3.npz") and j.stem == n.stem
    assert j.name.startswith("rfac_order=2-")  # ':' is not kept in file names
    assert runs.error_path(tmp_path, "rfac:order=2", 3) == j.with_name(j.name[:-5] + ".error.txt")
    assert runs.results_paths(tmp_path) == {
        "json": tmp_path / "results.json",
        "csv": tmp_path / "episodes.csv",
        "summary_csv": tmp_path / "summary.csv",
        "markdown": tmp_path / "results.md",
        "scenario": tmp_path / "scenario.json",
    }
    assert runs.run_file(tmp_path) == tmp_path / "run.json"
    assert runs.figures_dir(tmp_path) == tmp_path / "figures"
    assert runs.results_file(tmp_path) == (tmp_path, tmp_path / "results.json")
    assert runs.results_file(tmp_path / "copy.json") == (tmp_path, tmp_path / "copy.json")


def test_slugs_keep_distinct_labels_apart():
    labels = ["a/b", "a_b", "a b", "x" * 80, "x" * 81, "", "..."]
    slugs = [runs.policy_slug(s) for s in labels]
    assert len(set(slugs)) == len(labels)
    assert all(len(s) <= 60 + 7 and "/" not in s and " " not in s for s in slugs)
    assert runs.policy_slug("pd") == runs.policy_slug("pd")  # stable: resume finds the same files


def test_saved_episode_reads_back_and_counts_as_finished(tmp_path):
    metrics = {"ee_rms_mm": 1.5, "phi_tilde_rms": [math.nan, 0.25], "diverged": 0}
    trace = runs.save_episode(tmp_path, "pd", 0, DIGEST, metrics=metrics, steps=300, wall_s=0.5, trace_npz=b"npz bytes")
    j, n = runs.episode_paths(tmp_path, "pd", 0)
    assert trace == n and n.read_bytes() == b"npz bytes"
    rec = json.loads(j.read_text())
    assert rec["status"] == "ok" and rec["scenario_digest"] == DIGEST and rec["trace"] == n.name
    assert rec["metrics"]["phi_tilde_rms"] == [None, 0.25]  # strict JSON on disk
    back = runs.load_episode(tmp_path, "pd", 0, DIGEST)
    assert back["steps"] == 300 and back["wall_s"] == 0.5 and back["trace_path"] == str(n)
    assert math.isnan(back["metrics"]["phi_tilde_rms"][0]) and back["metrics"]["ee_rms_mm"] == 1.5
    assert runs.trace_file(tmp_path, "pd", 0) == n and runs.trace_file(tmp_path, "pd", 1) is None
    # without a trace: no .npz, and the record says so
    assert runs.save_episode(tmp_path, "pd", 1, DIGEST, metrics={"ee_rms_mm": None}, steps=1, wall_s=0.1) is None
    assert runs.load_episode(tmp_path, "pd", 1, DIGEST)["trace_path"] is None
    assert math.isnan(runs.load_episode(tmp_path, "pd", 1, DIGEST)["metrics"]["ee_rms_mm"])
    assert sorted(p.name for p in (tmp_path / "episodes").iterdir()) == sorted(
        [j.name, n.name, runs.episode_paths(tmp_path, "pd", 1)[0].name]
    )  # atomic writes leave no temporaries


def test_resume_finds_exactly_the_finished_episodes(tmp_path):
    for policy, seed in (("pd", 0), ("pd", 2), ("rfac", 1)):
        runs.save_episode(tmp_path, policy, seed, DIGEST, metrics={"ee_rms_mm": 1.0}, steps=10, wall_s=0.1)
    runs.save_error(tmp_path, "rfac", 0, "Traceback ...")  # a failed episode is not finished
    bad = runs.episode_paths(tmp_path, "rfac", 2)[0]  # an unreadable record: recompute, do not crash
    bad.write_text("{not json")
    other = runs.episode_paths(tmp_path, "ctc", 0)[0]  # a record of another policy under this name
    other.write_text(json.dumps({"policy": "someone else", "scenario_digest": DIGEST, "status": "ok", "metrics": {}}))
    done = runs.finished_episodes(tmp_path, ["pd", "rfac", "ctc"], [0, 1, 2], DIGEST)
    assert sorted(done) == [("pd", 0), ("pd", 2), ("rfac", 1)]
    assert done[("rfac", 1)]["policy"] == "rfac" and done[("rfac", 1)]["seed"] == 1
    assert runs.error_path(tmp_path, "rfac", 0).read_text() == "Traceback ..."
    assert runs.finished_episodes(tmp_path / "empty", ["pd"], [0], DIGEST) == {}
    with pytest.raises(ValueError, match="different scenario"):
        runs.finished_episodes(tmp_path, ["pd"], [0], "another digest")


def test_start_run_merges_and_refuses_another_scenario(tmp_path):
    folder = tmp_path / "run"
    runs.start_run(
        folder, scenario="fast", digest=DIGEST, policies=["pd"], seeds=[0, 1], scenario_json="{}\n", argv=["rfac-bench"]
    )
    runs.start_run(
        folder, scenario="fast", digest=DIGEST, policies=["rfac"], seeds=[2], scenario_json="{}\n", argv=["rfac-bench"]
    )
    info = json.loads(runs.run_file(folder).read_text())
    assert info["policies"] == ["pd", "rfac"] and info["seeds"] == [0, 1, 2]
    assert info["scenario"] == "fast" and info["scenario_digest"] == DIGEST
    assert (folder / "scenario.json").read_text() == "{}\n"
    with pytest.raises(ValueError, match="different scenario"):
        runs.start_run(
            folder, scenario="paper", digest="another", policies=["pd"], seeds=[0], scenario_json="{}\n", argv=[]
        )
    assert json.loads(runs.run_file(folder).read_text())["scenario_digest"] == DIGEST  # untouched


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

"""The sweep engine (eval.sweep.engine, tasks, table) end to end on a tiny sweep of 0.3 s episodes.

Serial, process and Ray (a two-node cluster on this machine) give the same table; the rows equal
eval.lockstep.run_episode; an interrupted sweep resumes without recomputing a finished key; a killed Ray worker is
retried; failed episodes and failed chunks are reported and kept apart.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

pd = pytest.importorskip("pandas")
pytest.importorskip("pyarrow")

from eval import cli  # noqa: E402
from eval.lockstep import run_episode  # noqa: E402
from eval.sweep import load_sweep  # noqa: E402
from eval.sweep import tasks as sweep_tasks  # noqa: E402
from eval.sweep.engine import SWEEP_FILE, load_sweep_result, make_chunks, run_sweep  # noqa: E402
from eval.sweep.tasks import TASKS, flatten_metrics, metric_columns  # noqa: E402

#: 2 policies x 2 gains x 2 seeds = 8 episodes of 0.3 s, in chunks of at most 3 (noisy sensors: seeds differ).
TINY: dict = {
    "name": "tiny",
    "scenario": "paper-noisy",
    "seeds": 2,
    "chunk": 3,
    "policies": [{"name": "rfac", "grid": {"kp": [100.0, 400.0]}}, {"name": "pd", "grid": {"kp": [100.0, 400.0]}}],
    "scenarios": {"fixed": {"env.duration": 0.3, "metrics.transient": 0.1}},
    "figures": [
        {"kind": "heatmap", "x": "kp", "y": "policy", "value": "ee_rms_mm", "log": True},
        {"kind": "line", "x": "kp", "y": "ee_rms_mm", "hue": "policy"},
    ],
}
CONFIG_COLUMNS = ["policy", "kp", "env.duration", "metrics.transient", "seed"]
#: Columns that hold wall time (differ between runs).
WALL = ("wall_s", "compute_us")


def _spec(**changes):
    return load_sweep({**TINY, **changes})


def assert_same_table(a, b) -> None:
    """The same rows (keys in the same order), configuration columns equal, metrics equal to 1e-12."""
    assert list(a.columns) == list(b.columns)
    assert a["key"].tolist() == b["key"].tolist()
    for col in a.columns:
        if col in WALL:
            continue
        x, y = a[col], b[col]
        if pd.api.types.is_float_dtype(x) and pd.api.types.is_float_dtype(y):
            np.testing.assert_allclose(x.to_numpy(), y.to_numpy(), rtol=1e-12, atol=1e-12, err_msg=col)
        else:
            assert x.tolist() == y.tolist(), col


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    """The reference: the tiny sweep run in-process."""
    out = tmp_path_factory.mktemp("serial") / "sweep"
    return run_sweep(_spec(), out, engine="serial", progress=False)


# -- serial end to end -------------------------------------------------------------------------------------
def test_serial_sweep_writes_one_row_per_config(serial):
    spec = _spec()
    keys = [c.key for c in spec.configs()]
    out = serial.path
    for name in ("results.parquet", "results.csv", "summary.csv", "summary.md", "sweep.json"):
        assert (out / name).is_file(), name
    assert sorted(p.name for p in (out / "figures").iterdir()) == ["1-heatmap.png", "2-line.png"]
    expected = CONFIG_COLUMNS + metric_columns()
    for table in (pd.read_parquet(out / "results.parquet"), pd.read_csv(out / "results.csv"), serial.table):
        cols = list(table.columns)
        assert cols[: len(expected)] == expected
        assert cols[-4:] == ["steps", "wall_s", "error", "key"]
        assert table["key"].tolist() == keys  # config order, each key once
        assert table["error"].isna().all()
        assert (table["steps"] == 300).all()
    assert_same_table(pd.read_parquet(out / "results.parquet"), serial.table)
    info = json.loads((out / SWEEP_FILE).read_text())
    assert info["status"] == "complete" and info["digest"] == spec.digest() and info["engine"] == "serial"
    assert info["counts"]["configs"] == 8 and info["counts"]["computed"] == 8 and info["counts"]["chunks"] == 3
    assert info["spec"] == json.loads(json.dumps(spec.to_dict()))
    assert sorted(p.name for p in (out / "chunks").iterdir()) == sorted(f"{c.id}.parquet" for c in _chunks(spec))
    summary = pd.read_csv(out / "summary.csv")
    assert len(summary) == 4 and (summary["n"] == 2).all() and "seed" not in summary.columns
    assert {"ee_rms_mm_mean", "ee_rms_mm_ci_low", "ee_rms_mm_ci_high", "saturation_fraction_mean"} <= set(summary)
    assert "| rfac | 100 |" in (out / "summary.md").read_text()
    assert serial.exit_code == 0 and serial.complete
    assert_same_table(load_sweep_result(out).table, serial.table)


def _chunks(spec):
    return make_chunks(spec.configs(), spec.base_scenario(), spec.chunk, 1)


def test_rows_equal_run_episode(serial):
    spec = _spec()
    base = spec.base_scenario()
    table = serial.table.set_index("key")
    for cfg in spec.configs():
        ep = run_episode(cfg.policy_spec(), cfg.scenario(base), cfg.seed, keep_trace=False)
        row = table.loc[cfg.key]
        for col, value in cfg.columns.items():
            assert row[col] == value
        assert row["steps"] == ep.steps
        for col, value in flatten_metrics(ep.metrics).items():
            if col in WALL:
                continue
            got = float(row[col])
            assert (math.isnan(value) and math.isnan(got)) or got == pytest.approx(value, rel=1e-12, abs=1e-12), col
    # the seeds differ (noisy sensors), so a mixed-up seed would show
    assert table["ee_rms_mm"].nunique() == 8


def test_chunks_do_not_mix_episode_lengths():
    spec = _spec(scenarios={"grid": {"env.duration": [0.3, 0.2, 0.4]}, "fixed": {"metrics.transient": 0.1}})
    configs = spec.configs()
    chunks = make_chunks(configs, spec.base_scenario(), 64, 1)
    by_key = {c.key: c for c in configs}
    order = [c.key for c in configs]
    seen = []
    for ch in chunks:
        durations = {by_key[k].overrides["env.duration"] for k in ch.keys}
        assert len(durations) == 1 and len(ch.keys) <= 64
        assert list(ch.keys) == sorted(ch.keys, key=order.index)  # config order inside a chunk
        seen.extend(ch.keys)
    assert sorted(seen) == sorted(order)
    assert [by_key[ch.keys[0]].overrides["env.duration"] for ch in chunks] == [0.2, 0.3, 0.4]
    # at most ceil(n / workers) per chunk, so every worker gets work
    assert max(len(ch.keys) for ch in make_chunks(configs, spec.base_scenario(), 64, 4)) <= math.ceil(len(configs) / 4)


def test_a_run_of_at_most_one_chunk_per_worker_is_dealt_out():
    """8 episodes of one length on 2 workers: chunks 0, 2, 4, 6 and 1, 3, 5, 7 (each a mix of both laws, since the
    chunks run at once), and with 1 worker or more chunks than workers, cuts in config order."""
    spec = _spec()
    configs, base = spec.configs(), spec.base_scenario()
    keys = [c.key for c in configs]
    assert [list(ch.keys) for ch in make_chunks(configs, base, 64, 2)] == [keys[0::2], keys[1::2]]
    assert {configs[keys.index(k)].columns["policy"] for k in make_chunks(configs, base, 64, 2)[0].keys} == {
        "rfac",
        "pd",
    }
    assert [list(ch.keys) for ch in make_chunks(configs, base, 3, 1)] == [keys[0:3], keys[3:6], keys[6:8]]
    assert [list(ch.keys) for ch in make_chunks(configs, base, 3, 2)] == [keys[0:3], keys[3:6], keys[6:8]]
    assert [list(ch.keys) for ch in make_chunks(configs, base, 3, 3)] == [keys[0::3], keys[1::3], keys[2::3]]


# -- resume ----------------------------------------------------------------------------------------------
def test_resume_after_interrupt_runs_only_missing_keys(serial, tmp_path, monkeypatch):
    real = TASKS["episodes"]
    calls: list[int] = []

    def interrupted(payload):
        if calls:
            raise KeyboardInterrupt
        calls.append(len(payload["configs"]))
        return real(payload)

    monkeypatch.setitem(TASKS, "episodes", interrupted)
    out = tmp_path / "sweep"
    with pytest.raises(KeyboardInterrupt):
        run_sweep(_spec(), out, engine="serial", progress=False)
    info = json.loads((out / SWEEP_FILE).read_text())
    assert info["status"] == "interrupted" and info["counts"]["computed"] == 3
    assert len(list((out / "chunks").glob("*.parquet"))) == 1 and not (out / "results.parquet").exists()
    partial = load_sweep_result(out)
    assert len(partial.table) == 3 and len(partial.missing) == 5

    ran: list[str] = []

    def counting(payload):
        ran.extend(c["key"] for c in payload["configs"])
        return real(payload)

    monkeypatch.setitem(TASKS, "episodes", counting)
    with pytest.raises(ValueError, match="already holds a run"):
        run_sweep(_spec(), out, engine="serial", progress=False)
    res = run_sweep(_spec(), out, engine="serial", progress=False, resume=True)
    assert sorted(ran) == sorted(partial.missing)  # only the missing keys ran, each once
    assert res.info["counts"]["resumed"] == 3 and res.info["counts"]["computed"] == 5
    assert_same_table(res.table, serial.table)
    ran.clear()
    again = run_sweep(_spec(), out, engine="serial", progress=False, resume=True)
    assert ran == [] and again.exit_code == 0  # a finished sweep resumes to the same table, nothing recomputed
    assert_same_table(again.table, serial.table)


def _copy(result, tmp_path: Path) -> Path:
    """A copy of a finished sweep folder (the module's reference folder stays as it is)."""
    import shutil

    return Path(shutil.copytree(result.path, tmp_path / "copy"))


def test_resume_with_a_changed_spec_is_refused(serial, tmp_path):
    out = _copy(serial, tmp_path)
    changed = _spec(policies=[{"name": "rfac", "grid": {"kp": [100.0, 800.0]}}])
    with pytest.raises(ValueError) as err:
        run_sweep(changed, out, engine="serial", progress=False, resume=True)
    msg = str(err.value)
    assert _spec().digest() in msg and changed.digest() in msg and str(out) in msg
    # the chunk size and the figures are not part of the digest: the same sweep resumes
    same = run_sweep(_spec(chunk=5, figures=[]), out, engine="serial", progress=False, resume=True)
    assert same.info["counts"]["computed"] == 0


# -- failures --------------------------------------------------------------------------------------------
def test_a_failed_episode_keeps_the_others_of_its_batch(serial, tmp_path, monkeypatch):
    import eval.lockstep

    real = eval.lockstep.run_batch

    def flaky(items, keep_trace=False):
        if any(it.seed == 1 and it.policy.startswith("pd") for it in items):
            raise RuntimeError("boom: a pd episode of seed 1")
        return real(items, keep_trace=keep_trace)

    monkeypatch.setattr(eval.lockstep, "run_batch", flaky)
    res = run_sweep(_spec(), tmp_path / "sweep", engine="serial", progress=False)
    bad = (res.table["policy"] == "pd") & (res.table["seed"] == 1)
    assert res.table.loc[bad, "error"].str.contains("boom").all() and bad.sum() == 2
    assert res.table.loc[bad, "ee_rms_mm"].isna().all()
    assert res.table.loc[~bad, "error"].isna().all()
    good = serial.table[~bad.to_numpy()].reset_index(drop=True)
    assert_same_table(res.table[~bad].reset_index(drop=True), good)
    assert res.exit_code == 1 and res.complete and len(res.failed) == 2
    assert json.loads((res.path / SWEEP_FILE).read_text())["counts"]["failed_episodes"] == 2


def test_a_failed_chunk_is_left_for_resume(serial, tmp_path, monkeypatch):
    real = TASKS["episodes"]
    victim = _chunks(_spec())[1]

    def broken(payload):
        if payload["configs"][0]["key"] == victim.keys[0]:
            raise RuntimeError("worker lost")
        return real(payload)

    monkeypatch.setitem(TASKS, "episodes", broken)
    out = tmp_path / "sweep"
    res = run_sweep(_spec(), out, engine="serial", progress=False)
    assert sorted(res.missing) == sorted(victim.keys) and res.exit_code == 1
    assert res.info["status"] == "incomplete" and res.info["failed_chunks"][0]["chunk"] == victim.id
    assert len(res.table) == 8 - len(victim.keys)
    monkeypatch.setitem(TASKS, "episodes", real)
    done = run_sweep(_spec(), out, engine="serial", progress=False, resume=True)
    assert done.exit_code == 0 and done.info["counts"]["computed"] == len(victim.keys)
    assert_same_table(done.table, serial.table)


# -- other engines ---------------------------------------------------------------------------------------
def test_process_engine_gives_the_serial_table(serial, tmp_path):
    res = run_sweep(_spec(), tmp_path / "sweep", engine="process", jobs=2, progress=False)
    assert res.info["engine"] == "process" and res.info["workers"] == 2
    assert_same_table(res.table, serial.table)


# -- argument checks and the command line ----------------------------------------------------------------
def test_bad_arguments_are_refused_before_anything_runs(tmp_path):
    out = tmp_path / "never"
    for kwargs, match in (
        ({"jobs": 0}, "--jobs"),
        ({"jobs": True}, "--jobs"),
        ({"address": "not an address"}, "'not an address'"),
        ({"address": "host:99999"}, "port"),
        ({"engine": "spark"}, "'spark'"),
        ({"engine": "serial", "address": "localhost:6379"}, "--address"),
    ):
        with pytest.raises(ValueError, match=match):
            run_sweep(_spec(), out, progress=False, **kwargs)
    with pytest.raises(ValueError, match="nope.toml"):
        run_sweep(tmp_path / "nope.toml", out, progress=False)
    assert not out.exists()


def test_cli_bad_input_exits_2_naming_the_value(serial, tmp_path, capsys):
    spec = tmp_path / "tiny.json"
    spec.write_text(json.dumps(TINY))

    def run(*args):
        code = cli.main(["sweep", *map(str, args)])
        return code, capsys.readouterr().err

    code, err = run(tmp_path / "missing.toml", "--out", tmp_path / "a")
    assert code == 2 and "missing.toml" in err
    code, err = run(spec, "--out", tmp_path / "a", "--jobs", "0")
    assert code == 2 and "--jobs" in err and "0" in err
    code, err = run(spec, "--out", tmp_path / "a", "--jobs", "two")
    assert code == 2 and "'two'" in err
    out = _copy(serial, tmp_path)
    code, err = run(spec, "--out", out, "--engine", "serial")
    assert code == 2 and str(out) in err and "--resume" in err
    assert not (tmp_path / "a").exists()
    code, _ = run(spec, "--out", out, "--engine", "serial", "--resume", "--no-progress")
    assert code == 0


def test_cli_interrupt_exits_130_with_the_resume_line(tmp_path, monkeypatch, capsys):
    spec = tmp_path / "tiny.json"
    spec.write_text(json.dumps({**TINY, "figures": []}))

    def interrupt(payload):
        raise KeyboardInterrupt

    monkeypatch.setitem(TASKS, "episodes", interrupt)
    code = cli.main(["sweep", str(spec), "--out", str(tmp_path / "s"), "--engine", "serial", "--no-progress"])
    assert code == 130 and "--resume" in capsys.readouterr().err
    monkeypatch.setitem(TASKS, "episodes", sweep_tasks.episode_chunk)
    code = cli.main(["sweep", str(spec), "--out", str(tmp_path / "s"), "--engine", "serial", "--resume"])
    out = capsys.readouterr().out
    assert code == 0 and "8 of 8 episodes" in out


# -- Ray: a two-node cluster on this machine -------------------------------------------------------------
@pytest.fixture(scope="module")
def ray_cluster():
    ray = pytest.importorskip("ray")
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    try:
        cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        yield cluster
    finally:
        ray.shutdown()
        cluster.shutdown()


def test_ray_cluster_gives_the_serial_table(serial, ray_cluster, tmp_path):
    import ray

    res = run_sweep(_spec(), tmp_path / "sweep", address=ray_cluster.address, progress=False)
    assert res.info["engine"] == "ray" and res.info["address"] == ray_cluster.address and res.info["workers"] == 2
    assert_same_table(res.table, serial.table)
    assert not ray.is_initialized()  # the engine disconnects what it connected


def test_ray_worker_killed_mid_sweep_is_retried(serial, ray_cluster, tmp_path, monkeypatch):
    marker = str(tmp_path / "killed-once")

    def dies_once(payload):  # pickled by value (a closure) into the Ray workers
        import os
        import signal

        from eval.sweep.tasks import episode_chunk

        try:
            fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            return episode_chunk(payload)
        os.close(fd)
        os.kill(os.getpid(), signal.SIGKILL)  # the first attempt of the first chunk to start kills its worker
        raise AssertionError("unreachable")

    monkeypatch.setitem(TASKS, "episodes", dies_once)
    res = run_sweep(_spec(), tmp_path / "sweep", address=ray_cluster.address, jobs=2, progress=False)
    assert os.path.exists(marker)  # a worker did die
    assert res.exit_code == 0 and res.complete and res.info["failed_chunks"] == []
    assert len(res.table) == 8 and res.table["key"].is_unique
    assert_same_table(res.table, serial.table)


def test_files_are_under_the_sweep_folder_only(serial):
    names = {p.relative_to(serial.path).as_posix() for p in Path(serial.path).rglob("*") if p.is_file()}
    assert all(not n.split("/")[-1].endswith(".tmp") for n in names)
    assert {"results.parquet", "results.csv", "summary.csv", "summary.md", "sweep.json"} <= names


def test_without_ray_the_engine_falls_back_to_processes(monkeypatch, capsys, tmp_path):
    from eval.sweep import engine

    monkeypatch.setattr(engine, "_ray_installed", lambda: False)
    assert engine.choose_engine(None, None, None) == "process"
    assert '.[sweep]"' in capsys.readouterr().err  # one line saying how to get Ray
    assert engine.choose_engine(None, None, 1) == "serial"
    for kwargs in ({"address": "localhost:6379"}, {"engine": "ray"}):
        with pytest.raises(ValueError, match=r"\.\[sweep\]"):
            run_sweep(_spec(), tmp_path / "never", progress=False, **kwargs)
    assert not (tmp_path / "never").exists()


def test_sweep_options_all_have_help(capsys):
    parser = cli.build_parser(["sweep"])
    sub = next(a for a in parser._actions if a.dest == "command").choices["sweep"]
    for action in sub._actions:
        if action.dest != "help":
            assert action.help, action.option_strings or action.dest
    assert cli.main(["sweep", "--help"]) == 0
    assert "--address" in capsys.readouterr().out


def test_small_work_runs_in_process_without_starting_ray():
    """Without --engine / --address: Ray only when the work pays for its start (eval.sweep.engine.SMALL_WORK_S)."""
    import logging

    from eval.sweep import engine as eng

    assert eng.choose_engine(None, None, None, work_s=0.5) == "serial"
    big = eng.choose_engine(None, None, None, work_s=10 * eng.SMALL_WORK_S)
    assert big == ("ray" if eng._ray_installed() else "process")
    assert eng.choose_engine("process", None, None, work_s=0.5) == "process"  # --engine always wins
    eng.local_ray_auth()
    lg = logging.getLogger("ray._private.authentication.authentication_token_setup")
    notice = lg.makeRecord(lg.name, logging.WARNING, __file__, 1, "Token authentication is enabled for this Ray "
                           "cluster. Set RAY_AUTH_MODE=disabled to opt out.", None, None)  # fmt: skip
    other = lg.makeRecord(lg.name, logging.WARNING, __file__, 1, "Token authentication is disabled", None, None)
    assert not lg.filter(notice) and lg.filter(other)

"""Tests of eval.identification.logs: the log format, its checks, the exports and identification from a log."""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import math
import re
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from eval.identification import (
    METHODS,
    ExperimentData,
    LogError,
    LogWarning,
    LowPass,
    cross_validate,
    identify,
    identify_log,
    load_log,
    read_log,
    run_identification,
    write_log,
)
from eval.identification.excitation import design_excitation
from rfac_gym.model import ArmModel, ArmParams
from rfac_gym.trajectories import FourierTrajectory

pytestmark = pytest.mark.filterwarnings("ignore::eval.identification.IdentificationWarning")


def _experiment(
    arm: ArmParams | None = None, seconds: float = 5.0, dt: float = 0.01, sampled: bool = False, seed: int = 11
) -> ExperimentData:
    """Sampled data of a Fourier excitation that satisfy the identification's midpoint relation exactly: the torque
    of interval k is ``Y(q_mid, qd_mid, (qd_{k+1} - qd_k) / dt) p`` (a zero-order hold logged at its own rate). With
    ``sampled=True`` the torque is instead the inverse dynamics *at* the sample times (a torque measured at t_k),
    stored per sample in ``meta["tau_samples"]`` ``(K + 1, 2)``."""
    model = ArmModel(arm or ArmParams())
    traj = FourierTrajectory.random(
        np.random.default_rng(seed), harmonics=4, omega_f=2 * math.pi * 0.4, amplitude=1.0, q0=(0.2, 1.3)
    )
    K = int(round(seconds / dt))
    t = np.arange(K + 1) * dt
    q, qd, qdd = traj(t)
    acc = np.diff(qd, axis=0) / dt
    tau = model.inverse_dynamics(0.5 * (q[1:] + q[:-1]), 0.5 * (qd[1:] + qd[:-1]), acc, include_coulomb=False)
    meta = {"tau_samples": model.inverse_dynamics(q, qd, qdd, include_coulomb=False)} if sampled else {}
    return ExperimentData(
        dt=dt,
        q=q,
        qd=qd,
        q_d=q,
        qd_d=qd,
        qdd_d=qdd,
        tau=tau,
        phi_hat=np.full_like(tau, np.nan),
        saturated=np.zeros((K, 2), bool),
        meta=meta,
    )


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _cli(argv: list[str]) -> tuple[int, str, str]:
    from eval.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, out.getvalue(), err.getvalue()


# ---------------------------------------------------------------------------------------------------------------
# the format: what is written is read back exactly
# ---------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["log.csv", "log.csv.gz", "log.parquet"])
def test_write_then_read_gives_the_experiment_back_exactly(tmp_path, name) -> None:
    data = _experiment()
    path = write_log(tmp_path / name, data, arm=ArmParams(m2=0.5), estimator_lag=[80.0])
    log, back = load_log(path)
    assert log.metadata["format"] == "rfac-gym-log/1" and log.estimator_lag == [80.0]
    assert log.arm == ArmParams(m2=0.5) and log.dt == data.dt and log.ignored == []
    for f in ("q", "qd", "q_d", "qd_d", "qdd_d", "tau", "saturated"):
        np.testing.assert_array_equal(getattr(back, f), getattr(data, f), err_msg=f)
    assert back.steps == data.steps and not back.has_phi_hat and back.has_reference
    # an existing file is never overwritten
    before = _digest(path)
    with pytest.raises(ValueError, match="exists"):
        write_log(path, data)
    assert _digest(path) == before


def test_identify_log_recovers_exact_coefficients_and_lists_extra_columns(tmp_path) -> None:
    arm = ArmParams(m2=0.55, viscous1=0.02)
    path = write_log(tmp_path / "x.csv", _experiment(arm), arm=arm)
    text = path.read_text().replace("t,q1", "note,t,q1", 1)
    text = "\n".join(l if l.startswith("#") or l.startswith("note") else "7," + l for l in text.splitlines())
    (tmp_path / "y.csv").write_text(text + "\n")
    res = identify_log(tmp_path / "y.csv", lowpass=LowPass(None), transient=0.5)
    assert res.settings["log"]["ignored_columns"] == ["note"]
    assert res.methods == ["torque_ls", "torque_wls", "torque_base", "torque_iv", "torque_phys"]
    true = ArmModel(arm).coefficients()
    for m in res.methods:
        np.testing.assert_allclose(res.estimates[m], true, rtol=1e-8, atol=1e-11, err_msg=m)
        assert res.consistency[m]["consistent"]
    assert res.settings["reference"] == "the log's arm metadata"
    from eval.identification.report import _report_text

    assert "ignored columns: note" in _report_text(res)


def test_round_trip_simulated_experiment_export_log_then_data_equals_in_process_for_every_method(tmp_path) -> None:
    """The issue's round trip: identify (simulated) -> --export-log -> identify --data, every method, to 1e-9."""
    methods = ",".join(METHODS)
    common = ["--transient", "1", "--methods", methods, "--cutoff", "10"]
    log = tmp_path / "exp.csv"
    code, _, err = _cli(
        [
            "identify",
            "--duration",
            "4",
            "--no-optimize",
            *common,
            "--out",
            str(tmp_path / "a"),
            "--export-log",
            str(log),
        ]
    )
    assert code == 0, err
    code, out, err = _cli(["identify", "--data", str(log), *common, "--out", str(tmp_path / "b")])
    assert code == 0, err
    a = json.loads((tmp_path / "a" / "identification.json").read_text())
    b = json.loads((tmp_path / "b" / "identification.json").read_text())
    assert set(b["relative_error"]) == set(METHODS)
    worst = 0.0
    for name, c in a["coefficients"].items():
        assert b["coefficients"][name]["true"] == c["true"]
        for m in METHODS:
            worst = max(worst, abs(b["coefficients"][name][m] - c[m]) / abs(c[m]))
    assert worst <= 1e-9, worst
    assert a["selection"] == b["selection"] and a["warnings"] == b["warnings"]
    assert a["physical_consistency"] == b["physical_consistency"]
    assert "log: " in out and "phi_hat logged" in out


@pytest.fixture(scope="module")
def run_4khz():
    """A short noise-free identification experiment on the default arm controlled at 4 kHz (2 physics substeps)."""
    design = design_excitation(kind="circle+fourier", n_starts=1, maxiter=40, n_grid=200)
    return run_identification(
        design=design,
        duration=4.0,
        transient=1.0,
        methods=["torque_base"],
        lowpass=LowPass(10.0),
        env_kwargs={"dt": 0.00025},
    )


def test_sample_rates_currents_and_no_velocity_keep_idim_base_within_one_percent(tmp_path, run_4khz) -> None:
    """The issue's target on the noise-free default arm: logs at 4 kHz and 200 Hz, currents instead of torques,
    velocities not logged: IDIM-base within 1 % on every inertial coefficient (decimation included)."""
    res = run_4khz
    cases = [(4000.0, ["q", "i"], 1), (4000.0, ["q", "i"], 20), (200.0, ["q", "i"], 1), (200.0, ["q", "qd", "tau"], 1)]
    for k, (rate, groups, decimate) in enumerate(cases):
        path = res.write_log(tmp_path / f"log{k}.csv", rate_hz=rate, groups=groups)
        log = read_log(path)
        assert log.dt == pytest.approx(1 / rate) and log.metadata["hold_s"] == 0.00025
        out = identify_log(log, methods=["torque_base"], lowpass=LowPass(10.0), transient=1.0, decimate=decimate)
        err = out.max_error("torque_base", "inertial")
        assert err < 0.01, (rate, groups, decimate, out.summary())
        assert out.selection["torque"]["decimate"] == decimate


def test_the_friction_lost_without_velocities_is_the_simulators_half_step(tmp_path, run_4khz) -> None:
    """Without logged velocities friction is off because the simulator's angles trail its velocities by half a
    physics step (pymunk's semi-implicit Euler, dt / (2 substeps)): the differentiated velocities advanced by that
    much are as good as the logged ones."""
    res = run_4khz
    _, data = load_log(res.write_log(tmp_path / "noqd.csv", groups=["q", "tau"]))
    half_step = 0.5 * data.dt / 2  # 2 substeps
    advanced = ExperimentData(
        **{**{f: getattr(data, f) for f in ("dt", "q", "q_d", "qd_d", "qdd_d", "tau", "phi_hat", "saturated")}},
        qd=data.qd + half_step * np.gradient(data.qd, data.dt, axis=0),
    )
    kw = dict(methods=["torque_base"], lowpass=LowPass(10.0), transient=1.0, x_threshold=None)
    viscous = {
        name: identify(d, ArmParams(), **kw).max_error("torque_base", "viscous")
        for name, d in (("logged", res.data), ("differentiated", data), ("advanced", advanced))
    }
    assert viscous["differentiated"] > 0.1 and viscous["advanced"] < 0.02 and viscous["logged"] < 0.02, viscous


# ---------------------------------------------------------------------------------------------------------------
# timing, units, warnings
# ---------------------------------------------------------------------------------------------------------------
def test_hold_interpolates_a_torque_measured_at_the_sample_times(tmp_path) -> None:
    data = _experiment(sampled=True, dt=0.01)
    rows = data.meta.pop("tau_samples")
    lines = ["# hold_s: 0", "t,q1,q2,qd1,qd2,tau1,tau2"]
    for k in range(data.steps + 1):
        lines.append(",".join(repr(float(v)) for v in (k * data.dt, *data.q[k], *data.qd[k], *rows[k])))
    (tmp_path / "s.csv").write_text("\n".join(lines) + "\n")
    kw = dict(methods=["torque_base"], lowpass=LowPass(None), transient=0.5, arm=ArmParams())
    measured = identify_log(tmp_path / "s.csv", **kw)
    held = identify_log(tmp_path / "s.csv", hold_s=0.01, **kw)  # the same numbers taken as held: half a step late
    e_measured, e_held = measured.max_error("torque_base", "inertial"), held.max_error("torque_base", "inertial")
    # the tiny viscous coefficients (0.001 N m s/rad) feel the half-step error most: measured 6 % against 8000 %
    assert measured.max_error("torque_base", "viscous") < 0.1 < held.max_error("torque_base", "viscous")
    assert e_measured < 1e-3 < e_held, (e_measured, e_held)
    assert measured.settings["log"]["hold_s"] == 0.0
    with pytest.raises(LogError, match=r"hold_s = 0.02 must be between 0 .* and the sample period 0.01 s"):
        identify_log(tmp_path / "s.csv", hold_s=0.02, **kw)


def test_declared_units_are_converted(tmp_path) -> None:
    data = _experiment()
    ref = write_log(tmp_path / "si.csv", data, groups=["q", "qd", "i"])
    deg = 180 / math.pi
    head, body = [], []
    for line in ref.read_text().splitlines():
        (head if line.startswith("#") else body).append(line)
    head = [h for h in head if not h.startswith("# units")] + ["# units: t=ms, q1=deg, qd1=deg/s, i2=mA"]
    rows = [body[0]]
    for line in body[1:]:
        v = line.split(",")
        f = [float(x) if x else math.nan for x in v]
        new = [f[0] * 1e3, f[1] * deg, f[2], f[3] * deg, f[4], f[5], f[6] * 1e3]
        rows.append(",".join("" if math.isnan(x) else repr(x) for x in new))
    (tmp_path / "units.csv").write_text("\n".join(head + rows) + "\n")
    a, b = load_log(ref)[1], load_log(tmp_path / "units.csv")[1]
    for f in ("q", "qd", "tau"):
        np.testing.assert_allclose(getattr(b, f), getattr(a, f), rtol=1e-12, atol=1e-12, err_msg=f)
    assert b.dt == pytest.approx(a.dt, rel=1e-12)


def test_small_jitter_warns_and_is_treated_as_uniform(tmp_path) -> None:
    data = _experiment()
    path = write_log(tmp_path / "x.csv", data)
    lines = path.read_text().splitlines()
    first = next(i for i, l in enumerate(lines) if l.startswith("t,"))
    v = lines[first + 10].split(",")
    v[0] = repr(float(v[0]) + 0.001 * data.dt)
    lines[first + 10] = ",".join(v)
    lines = [l for l in lines if not l.startswith("# sample_rate_hz")]
    (tmp_path / "j.csv").write_text("\n".join(lines) + "\n")
    with pytest.warns(LogWarning, match=r"column 't' jitters by up to 0.1 % of the sample period .*row"):
        log = read_log(tmp_path / "j.csv")
    res = identify_log(log, methods=["torque_base"], lowpass=LowPass(None), transient=0.5)
    assert any("jitters" in w for w in res.warnings)
    assert res.max_error("torque_base", "all") < 1e-6


def test_parquet_type_errors_and_a_missing_pyarrow(tmp_path, monkeypatch) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    t = np.arange(300) * 0.01
    table = pa.table({"t": t, "q1": np.sin(t), "q2": ["1.0"] * 120 + ["x"] + ["1.0"] * 179, "tau1": t, "tau2": t})
    pq.write_table(table, tmp_path / "bad.parquet")
    with pytest.raises(LogError, match=r"column 'q2' has values that are not numbers in row 121, e.g. 'x'"):
        read_log(tmp_path / "bad.parquet")
    monkeypatch.setitem(sys.modules, "pyarrow", None)
    with pytest.raises(LogError, match="reading Parquet needs pyarrow .* or write the log as CSV"):
        read_log(tmp_path / "bad.parquet")


def test_no_reference_arm_leaves_the_true_column_empty(tmp_path) -> None:
    data = _experiment()
    path = tmp_path / "x.csv"
    text = write_log(tmp_path / "w.csv", data, groups=["q", "qd", "tau"]).read_text()
    path.write_text("\n".join(l for l in text.splitlines() if not l.startswith("# arm")) + "\n")
    res = identify_log(path, lowpass=LowPass(None), transient=0.5)
    assert np.all(np.isnan(res.true)) and res.arm is None and res.settings["reference"] is None
    doc = json.loads(res.to_json())
    assert doc["coefficients"]["m11"]["true"] is None and doc["max_relative_error"]["torque_ls"]["inertial"] is None
    assert "n/a" in res.summary() and "n/a" in res.markdown()
    assert res.save_parameters(tmp_path / "p.json", "torque_base").is_file()


def test_cross_validation_separates_a_good_model_from_a_wrong_one(tmp_path) -> None:
    arm = ArmParams(m2=0.5)
    a = write_log(tmp_path / "a.csv", _experiment(arm, seed=11), arm=arm)
    b = write_log(tmp_path / "b.csv", _experiment(arm, seed=12), arm=arm)
    res = identify_log(a, methods=["torque_base"], lowpass=LowPass(None), transient=0.5, validate=b)
    v = res.validation
    assert v is not None and v["data"] == str(b) and v["samples"] > 400
    assert max(v["methods"]["torque_base"]["relative_rms_error"]) < 1e-6
    res.estimates["torque_base"] = res.estimates["torque_base"] * 1.1  # a model 10 % off
    worse = cross_validate(res, load_log(b)[1], LowPass(None), 0.5)
    assert 0.05 < max(worse["methods"]["torque_base"]["relative_rms_error"]) < 0.15


# ---------------------------------------------------------------------------------------------------------------
# the command line
# ---------------------------------------------------------------------------------------------------------------
def test_cli_data_with_validate_and_currents(tmp_path) -> None:
    arm = ArmParams(m2=0.5, viscous2=0.004)
    arm_file = tmp_path / "arm.toml"
    arm_file.write_text("m2 = 0.5\nviscous2 = 0.004\n")
    a = write_log(tmp_path / "a.csv", _experiment(arm, seed=11), groups=["q", "i", "reference"], arm=arm)
    b = write_log(tmp_path / "b.csv", _experiment(arm, seed=12), groups=["q", "i"], arm=arm)
    digests = {p: _digest(p) for p in (a, b)}
    code, out, err = _cli(
        ["identify", "--data", str(a), "--arm", str(arm_file), "--validate", str(b), "--transient", "0.5"]
        + ["--cutoff", "0", "--out", str(tmp_path / "run"), "--json", str(tmp_path / "r.json")]
    )
    assert code == 0, err
    doc = json.loads((tmp_path / "r.json").read_text())
    assert set(doc["relative_error"]) == {"torque_ls", "torque_wls", "torque_base", "torque_iv", "torque_phys"}
    assert doc["settings"]["reference"] == f"--arm {arm_file}"
    assert doc["max_relative_error"]["torque_base"]["inertial"] < 0.01  # velocities differentiated, currents
    assert max(doc["validation"]["methods"]["torque_base"]["relative_rms_error"]) < 0.01
    assert "cross-validation on" in out and "currents i1, i2" in out and "velocities differentiated" in out
    assert json.loads((tmp_path / "run" / "identified.json").read_text())["method"] == "torque_base"
    assert {p: _digest(p) for p in (a, b)} == digests  # the logs are only read


def test_cli_simulation_cross_validated_on_a_log(tmp_path) -> None:
    """``--validate`` beside a simulated run: the identified model predicts another experiment's torque."""
    other = write_log(tmp_path / "other.csv", _experiment(), groups=["q", "qd", "tau"])
    code, out, err = _cli(
        ["identify", "--duration", "3", "--transient", "1", "--no-optimize", "--methods", "phi_ls", "torque_ls"]
        + ["--validate", str(other), "--out", str(tmp_path / "run")]
    )
    assert code == 0, err
    doc = json.loads((tmp_path / "run" / "identification.json").read_text())
    rel = doc["validation"]["methods"]
    assert max(rel["torque_ls"]["relative_rms_error"]) < 0.02 < max(rel["phi_ls"]["relative_rms_error"])
    assert "cross-validation on" in out


@pytest.mark.parametrize(
    "extra, match",
    [
        (["--scenario", "paper"], "--scenario describe the simulated experiment and do not apply to --data"),
        (["--duration", "5", "--order", "2"], "--duration, --order describe the simulated experiment"),
        (["--methods", "phi_ls"], "method 'phi_ls' needs the phi_hat1, phi_hat2 columns"),
        (["--methods", "torque_iv"], "uses the reference as instruments: columns q_d1"),
        (["--cutoff", "60"], "--cutoff 60 Hz must be below the Nyquist frequency .* of the log"),
        (["--decimate", "20", "--cutoff", "5"], "decimate=20 leaves 5 Hz .* at most 5"),
        (["--hold", "0.5"], "hold_s = 0.5 must be between 0"),
        (["--transient", "4.5"], r"only \d+ usable samples"),
    ],
)
def test_cli_data_refuses_what_does_not_apply(tmp_path, extra, match) -> None:
    path = write_log(tmp_path / "x.csv", _experiment(), groups=["q", "qd", "tau"])
    code, _, err = _cli(["identify", "--data", str(path), *extra, "--out", str(tmp_path / "o")])
    assert code == 2 and re.search(match, err), err
    assert "Traceback" not in err and not (tmp_path / "o").exists()


def test_cli_export_options_are_checked_before_the_simulation(tmp_path) -> None:
    taken = tmp_path / "taken.csv"
    taken.write_text("mine\n")
    for argv, match in (
        (["--export-log", str(taken)], "--export-log: .* exists; choose a new file"),
        (["--export-log", str(tmp_path / "x.txt")], "must end in .csv, .csv.gz or .parquet"),
        (["--export-log", str(tmp_path / "no" / "x.csv")], "does not exist"),
        (["--export-columns", "q", "tau"], "--export-columns applies to --export-log"),
        (["--export-log", str(tmp_path / "y.csv"), "--export-columns", "q", "torque"], "unknown group 'torque'"),
        (["--export-log", str(tmp_path / "y.csv"), "--export-rate", "300"], "must divide the simulation's 1000 Hz"),
        (["--hold", "0"], "--hold applies to a recorded log"),
        (["--design-only"], "--design-only needs --export FILE"),
        (["--design-only", "--export", str(tmp_path / "e.csv"), "--validate", "v.csv"], "--validate do not apply"),
    ):
        out = [] if "--design-only" in argv else ["--out", str(tmp_path / "o")]
        code, _, err = _cli(["identify", *argv, *out])
        assert code == 2 and re.search(match, err), (argv, err)
    assert taken.read_text() == "mine\n" and not (tmp_path / "o").exists()


def test_design_only_export_limits_are_reverified_from_the_file_alone(tmp_path) -> None:
    """The excitation file carries the limits it was checked against; this test reads nothing but the file (plain
    csv and json) and checks the joint range, the speed and the current, and that the columns are one consistent
    trajectory with the feed-forward of the nominal arm the file names."""
    path = tmp_path / "excitation.csv"
    code, out, err = _cli(
        ["identify", "--design-only", "--no-optimize", "--duration", "6", "--export", str(path), "--export-rate", "500"]
    )
    assert code == 0, err
    assert "wrote" in out and "identify --data" in out
    meta, rows = {}, []
    with path.open(newline="") as f:
        for line in f:
            if line.startswith("#"):
                key, _, value = line[1:].partition(":")
                meta[key.strip()] = value.strip()
            else:
                rows = [line.strip().split(",")] + [r for r in csv.reader(f)]
                break
    header, table = rows[0], np.array(rows[1:], dtype=float)
    col = {name: table[:, j] for j, name in enumerate(header)}
    lim = json.loads(meta["limits"])
    rate = float(meta["sample_rate_hz"])
    assert rate == 500.0 and col["t"][-1] == pytest.approx(6.0) and np.allclose(np.diff(col["t"]), 1 / rate)
    for j in (0, 1):
        q, qd, i = col[f"q_d{j + 1}"], col[f"qd_d{j + 1}"], col[f"i_ff{j + 1}"]
        assert lim["q_min"][j] <= q.min() and q.max() <= lim["q_max"][j]
        assert np.max(np.abs(qd)) <= lim["qd_max"][j]
        assert np.max(np.abs(i)) <= lim["i_limit_a"][j] == pytest.approx(lim["current_fraction"] * lim["i_max_a"][j])
        # one trajectory: qd and qdd are the derivatives of q and qd (central differences, 2 ms apart)
        for x, xd in ((q, qd), (qd, col[f"qdd_d{j + 1}"])):
            np.testing.assert_allclose(np.gradient(x, 1 / rate)[1:-1], xd[1:-1], atol=2e-3 * np.max(np.abs(xd)))
    # the feed-forward is the inverse dynamics of the nominal arm the file names, and the current its torque / (n k_t)
    arm = ArmParams.from_dict(json.loads(meta["nominal_arm"]))
    Q = np.column_stack([col["q_d1"], col["q_d2"]])
    QD = np.column_stack([col["qd_d1"], col["qd_d2"]])
    QDD = np.column_stack([col["qdd_d1"], col["qdd_d2"]])
    tau = ArmModel(arm).inverse_dynamics(Q, QD, QDD)
    np.testing.assert_allclose(np.column_stack([col["tau_ff1"], col["tau_ff2"]]), tau, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.column_stack([col["i_ff1"], col["i_ff2"]]), tau / arm.torque_per_amp, rtol=1e-12)
    usage = json.loads(meta["usage"])
    assert max(usage["current"]) == pytest.approx(
        max(np.max(np.abs(tau[:, j])) / arm.torque_per_amp[j] / lim["i_limit_a"][j] for j in (0, 1))
    )
    # the file is never overwritten
    before = _digest(path)
    code, _, err = _cli(["identify", "--design-only", "--no-optimize", "--export", str(path)])
    assert code == 2 and "exists" in err and _digest(path) == before


# ---------------------------------------------------------------------------------------------------------------
# malformed logs (Hypothesis): refused with the column and the row named, never a traceback, never modified
# ---------------------------------------------------------------------------------------------------------------
_BASE: dict[str, tuple[list[str], list[str], list[list[str]]]] = {}


def _base_table(tmp_path_factory) -> tuple[list[str], list[str], list[list[str]]]:
    """Metadata lines, header, rows (strings) of a valid log: 501 rows at 100 Hz with every optional group."""
    if "table" not in _BASE:
        path = tmp_path_factory.mktemp("base") / "base.csv"
        write_log(path, _experiment(), groups=["q", "qd", "tau", "reference", "saturated"], digits=12)
        lines = path.read_text().splitlines()
        body = [l.split(",") for l in lines if not l.startswith("#")]
        _BASE["table"] = ([l for l in lines if l.startswith("#")], body[0], body[1:])
    meta, header, rows = _BASE["table"]
    return list(meta), list(header), [list(r) for r in rows]


MUTATIONS = (
    "nan",
    "empty",
    "text",
    "inf",
    "drop",
    "rename",
    "repeat_t",
    "back_t",
    "gap",
    "jitter",
    "degrees",
    "qd_units",
    "width",
    "few",
    "flag",
    "unit",
    "partial",
    "duplicate",
    "rate",
)


def _rows_named(message: str) -> set[int]:
    """Every row number the message names after "row"/"rows" (ranges "3-7" and "2 to 9" expanded)."""
    out: set[int] = set()
    for m in re.finditer(r"\brows? ((?:\d+(?:\s*(?:-|to)\s*\d+)?(?:,\s*|\s+and\s+)?)+)", message):
        for part in re.split(r",\s*|\s+and\s+", m.group(1)):
            if not part.strip():
                continue
            ends = re.split(r"\s*(?:-|to)\s*", part.strip())
            a, b = int(ends[0]), int(ends[-1])
            out.update(range(a, b + 1))
    return out


@settings(
    max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow]
)
@given(kind=st.sampled_from(MUTATIONS), data=st.data())
def test_malformed_logs_are_refused_naming_column_and_row(tmp_path_factory, kind, data) -> None:
    meta, header, rows = _base_table(tmp_path_factory)
    rows = [list(r) for r in rows]
    n = len(rows)
    cols = list(header)
    col = data.draw(st.sampled_from(cols), label="column")
    j = cols.index(col)
    r = data.draw(st.integers(1, n - 3), label="row")  # 0-based data row, away from the ends
    expect_col: str | None = col
    expect_rows: set[int] | None = {r + 1}
    dt = 0.01
    if kind in ("nan", "empty", "text", "inf"):
        rows[r][j] = {
            "nan": "nan",
            "empty": "",
            "text": data.draw(st.sampled_from(["abc", "1.2.3", "--"])),
            "inf": "-inf",
        }[kind]
    elif kind == "drop":
        col = data.draw(st.sampled_from(["t", "q1", "q2", "tau1", "tau2", "qd2", "qdd_d1"]), label="dropped")
        j = cols.index(col)
        header = [h for h in header if h != col]
        rows = [row[:j] + row[j + 1 :] for row in rows]
        expect_col, expect_rows = col, None
    elif kind == "rename":
        header = [h if h != col else col + data.draw(st.sampled_from(["_", "x", " 2"])) for h in header]
        header = [h.replace(" ", "") for h in header]
        expect_rows = None
    elif kind in ("repeat_t", "back_t", "jitter"):
        t_prev = float(rows[r - 1][0])
        t = {"repeat_t": t_prev, "back_t": t_prev - dt / 2, "jitter": float(rows[r][0]) + 0.2 * dt}[kind]
        rows[r][0] = repr(t)
        expect_col = "t"
    elif kind == "gap":
        k = data.draw(st.integers(1, min(20, n - 2 - r)), label="deleted")  # rows remain after the gap
        del rows[r : r + k]
        expect_col, expect_rows = "t", {r}
    elif kind == "degrees":
        col = data.draw(st.sampled_from(["q1", "q2", "q_d2"]), label="angle")
        j = cols.index(col)
        values = [float(row[j]) * 180 / math.pi for row in rows]
        for row, v in zip(rows, values):
            row[j] = repr(v)
        expect_col, expect_rows = col, {i + 1 for i, v in enumerate(values) if abs(v) > 2 * math.pi}
    elif kind == "qd_units":
        col = data.draw(st.sampled_from(["qd1", "qd2"]), label="velocity")
        j = cols.index(col)
        for row in rows:
            row[j] = repr(float(row[j]) * 180 / math.pi)
        expect_col, expect_rows = col, set(range(2, n))
    elif kind == "width":
        rows[r] = rows[r] + ["1"] if data.draw(st.booleans(), label="longer") else rows[r][:-1]
        expect_col = None
    elif kind == "few":
        rows = rows[: data.draw(st.integers(3, 80), label="kept")]
        expect_col, expect_rows = None, {1}
    elif kind == "flag":
        j = cols.index("saturated1")
        rows[r][j] = data.draw(st.sampled_from(["2", "0.5", "-1"]), label="flag")
        expect_col = "saturated1"
    elif kind == "unit":
        meta = [m for m in meta if not m.startswith("# units")] + [f"# units: {col}=furlong"]
        expect_rows = None
    elif kind == "partial":
        pair = data.draw(st.sampled_from([("qd1", "qd2"), ("tau1", "tau2"), ("q_d1", "q_d2")]), label="pair")
        j = cols.index(pair[1])
        header = [h for h in header if h != pair[1]]
        rows = [row[:j] + row[j + 1 :] for row in rows]
        expect_col, expect_rows = pair[1], None
    elif kind == "duplicate":
        other = data.draw(st.sampled_from([c for c in cols if c != col]), label="other")
        header = [col if h == other else h for h in header]
        expect_rows = None
    elif kind == "rate":
        meta = [m for m in meta if not m.startswith("# sample_rate_hz")] + ["# sample_rate_hz: 50"]
        expect_col, expect_rows = "t", {n}
    path = tmp_path_factory.mktemp("bad") / "log.csv"
    path.write_text("\n".join(meta + [",".join(header)] + [",".join(row) for row in rows]) + "\n")
    before = _digest(path)
    out = tmp_path_factory.mktemp("out") / "run"
    code, _, err = _cli(["identify", "--data", str(path), "--transient", "0.5", "--cutoff", "5", "--out", str(out)])
    assert code == 2, (kind, err)
    assert "Traceback" not in err and err.startswith("rfac-bench identify: error: log "), err
    message = err.splitlines()[0]
    if expect_col is not None:
        assert re.search(rf"(?<![\w]){re.escape(expect_col)}(?![\w])", message), (kind, expect_col, message)
    if expect_rows is not None:
        named = _rows_named(message)
        assert named & expect_rows, (kind, sorted(expect_rows)[:5], message)
    assert _digest(path) == before and not out.exists()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(LogError):  # the Python API refuses it the same way
            identify_log(path, transient=0.5, lowpass=LowPass(5.0))


def test_the_base_of_the_malformed_logs_is_valid(tmp_path_factory) -> None:
    meta, header, rows = _base_table(tmp_path_factory)
    path = tmp_path_factory.mktemp("ok") / "log.csv"
    path.write_text("\n".join(meta + [",".join(header)] + [",".join(r) for r in rows]) + "\n")
    res = identify_log(path, transient=0.5, lowpass=LowPass(5.0))
    assert res.max_error("torque_base") < 1e-3
    assert (
        identify(load_log(path)[1], ArmParams(), ["torque_ls"], LowPass(None), transient=0.5).max_error("torque_ls")
        < 1e-6
    )

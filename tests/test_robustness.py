"""Robustness margins (eval.robustness): axes, failure criteria, the bisection, outputs, resume and bad input."""

import json
import math
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import eval.robustness as rb
from eval.policy_files import write_tuned
from eval.scenarios import load_scenario

#: A short base scenario (0.6 s episodes scored after 0.2 s) for the end-to-end runs.
TINY = {"name": "tiny", "base": "paper", "env": {"duration": 0.6}, "metrics": {"transient": 0.2}}


# -- axes ---------------------------------------------------------------------------------------------------------
def test_inertia_axes_scale_the_true_inertia_matrix_and_leave_the_nominal_model():
    base = rb.prepare_scenario("paper", 2.0)
    rng = rb._ranges(base, ["inertia-down"])["inertia-down"]
    scen = base.with_overrides(rb._overrides(rng, 0.25, base))
    q = np.array([[0.3, 1.1], [-0.5, 2.0]])
    from rfac_gym.model import ArmModel

    m_base, m_new = ArmModel(base.true_arm()).mass_matrix(q), ArmModel(scen.true_arm()).mass_matrix(q)
    np.testing.assert_allclose(m_new, 0.25 * m_base, rtol=1e-12)
    assert scen.nominal_model() == base.nominal_model()  # the change is unmodelled
    assert scen.true_arm().viscous1 == base.true_arm().viscous1  # friction is not inertia


def test_the_other_axes_set_their_keys():
    base = rb.prepare_scenario("paper", 2.0)
    r = rb._ranges(base, list(rb.AXES))
    env = base.with_overrides(rb._overrides(r["action-delay"], 5.0, base)).make_env().unwrapped
    assert env.action_delay == 5
    env = base.with_overrides(rb._overrides(r["current-bandwidth"], 25.0, base)).make_env().unwrapped
    assert env.current_bandwidth == 25.0
    assert base.with_overrides(rb._overrides(r["velocity-noise"], 0.03, base)).env["qd_noise_std"] == 0.03
    nom = base.with_overrides(rb._overrides(r["model-error"], 1.5, base)).nominal_model()
    true = base.true_arm()
    for f in rb.MODEL_ERROR_FIELDS:
        assert getattr(nom, f) == pytest.approx(2.5 * getattr(true, f))
    assert nom.viscous1 == base.nominal_model().viscous1  # the scenario's friction error stays


def test_ranges_start_at_the_scenario_and_search_on_log_or_whole_steps():
    base = rb.prepare_scenario(load_scenario("paper-noisy"), 2.0)
    r = rb._ranges(base, list(rb.AXES))
    sigma = base.env["qd_noise_std"]
    assert r["velocity-noise"].value(0) == sigma and r["velocity-noise"].value(1) == 1.0
    assert r["velocity-noise"].value(0.5) == pytest.approx(math.sqrt(sigma * 1.0), rel=1e-5)
    assert r["model-error"].value(0) == 0.2 and r["model-error"].value(1) == pytest.approx(7.0)
    assert r["model-error"].value(0.5) == pytest.approx(math.sqrt(1.2 * 8.0) - 1, rel=1e-5)  # on 1 + e
    assert r["current-bandwidth"].value(0) is None and r["current-bandwidth"].value(1) == 1.0
    assert r["action-delay"].value(17.0) == 17 and r["action-delay"].top == 64
    assert r["inertia-down"].value(1) == 0.125 and r["inertia-up"].value(1) == 8.0


def test_model_error_applies_only_to_model_based_laws():
    base = rb.prepare_scenario("paper", 2.0)
    assert rb._applies(rb.AXES["model-error"], "pd", base) and not rb._applies(rb.AXES["model-error"], "ctc", base)
    assert not rb._applies(rb.AXES["action-delay"], "pd", base)
    oracle = base.with_overrides({"nominal": {"source": "true"}})
    assert "source" in rb._applies(rb.AXES["model-error"], "ctc", oracle)


# -- failure ------------------------------------------------------------------------------------------------------
def test_failure_criteria():
    c = rb.Criteria(chatter_max=0.5, error_factor=10.0)
    ok = {"ee_rms_mm": 1.0, "current_chatter_a": 0.1, "diverged": 0.0, "error": None}
    assert c.judge(ok, 0.2) == "" and c.judge(ok, None) == ""
    assert c.judge({**ok, "ee_rms_mm": 2.01}, 0.2) == "error"
    assert c.judge({**ok, "current_chatter_a": 0.6}, 0.2) == "chatter"
    assert c.judge({**ok, "diverged": 1.0}, 0.2) == "diverged"
    assert c.judge({**ok, "ee_rms_mm": math.nan}, 0.2) == "diverged"
    assert c.judge({**ok, "error": "Traceback ..."}, 0.2) == "failed"
    for bad in (dict(chatter_max=0.0), dict(error_factor=1.0), dict(chatter_max=math.inf), dict(error_factor=True)):
        with pytest.raises(ValueError):
            rb.Criteria(**bad)


# -- the bisection, on synthetic episodes -------------------------------------------------------------------------
_AXIS_NAMES = ["inertia-down", "inertia-up", "velocity-noise", "action-delay", "current-bandwidth"]
BASE = rb.prepare_scenario("paper", 4.0)
RANGES = rb._ranges(BASE, _AXIS_NAMES)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    edges=st.fixed_dictionaries(
        {
            "inertia-down": st.floats(0.1, 1.0),
            "inertia-up": st.floats(1.0, 9.0),
            "velocity-noise": st.floats(1e-4, 2.0),
            "action-delay": st.integers(0, 70),
            "current-bandwidth": st.floats(0.5, 1200.0),
        }
    ),
    steps=st.integers(1, 7),
)
def test_bisection_brackets_the_failure_edge(monkeypatch, edges, steps):
    """A fake engine fails every probe beyond a known edge: each margin passes, its first failing value fails, the
    edge lies between them, and the bracket has the width the number of steps allows."""
    calls = []

    def fake_step(step, probes, base, seed, folder, jobs, engine, resume, progress):
        rows = {}
        for s, p, _, value, over in probes:
            bad = False
            if s is not None:
                name, v = s.rng.axis.name, value
                bad = (v < edges[name]) if s.rng.axis.decreasing else (v > edges[name])
            rows[rb._key(base, p, over, seed)] = {
                "ee_rms_mm": 50.0 if bad else 1.0,
                "current_chatter_a": 0.01,
                "diverged": 0.0,
                "error": None,
            }
        calls.append(len(probes))
        return rows, len(probes), 0.0

    monkeypatch.setattr(rb, "_run_step", fake_step)
    with tempfile.TemporaryDirectory() as tmp:
        res = rb.robustness(
            None,
            Path(tmp) / "r",
            laws=["pd"],
            scenario=BASE,
            axes=_AXIS_NAMES,
            steps=steps,
            plots=False,
            engine="serial",
        )
    assert len(calls) <= steps + 1
    for m in res.data["margins"]:
        name, edge = m["axis"], edges[m["axis"]]
        axis = rb.AXES[name]
        rng = RANGES[name]
        beyond_far = (rng.far < edge) if axis.decreasing else (rng.far > edge)
        if m["status"] == "not reached":
            assert not beyond_far or rng.far == edge
            continue
        assert m["status"] == "bracketed" and m["reason"] == "error"
        margin = m["margin"] if m["margin"] is not None else math.inf
        fails = m["fails_at"]
        if axis.decreasing:
            assert fails < edge <= margin
        else:
            assert margin <= edge < fails
        if axis.integer:
            assert fails - margin == 1 or len(m["probes"]) == steps + 1
        elif m["margin"] not in (None, rng.nominal) and len(m["probes"]) == steps + 1:
            n, f, o = rng.near + rng.offset, rng.far + rng.offset, rng.offset
            width = abs(math.log((fails + o) / (m["margin"] + o)))
            assert width == pytest.approx(abs(math.log(f / n)) / 2**steps, rel=1e-3)


# -- end to end ---------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tuned_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("tuned")
    write_tuned(d / "tuned-pd.toml", "pd", {"kp": 900.0, "kv": 60.0}, {"suite": "tune", "budget": 3})
    write_tuned(d / "tuned-tdc.toml", "tdc", {}, {"suite": "tune", "budget": 3})  # tuned = the defaults
    return d


@pytest.fixture(scope="module")
def tiny(tmp_path_factory, tuned_dir):
    out = tmp_path_factory.mktemp("robustness") / "run"
    res = rb.robustness(
        tuned_dir,
        out,
        laws=["pd", "tdc"],
        scenario=TINY,
        duration=None,
        axes=["action-delay", "model-error"],
        steps=2,
        engine="serial",
    )
    return out, res


def test_end_to_end_outputs(tiny):
    out, res = tiny
    data = json.loads((out / rb.ROBUSTNESS_FILE).read_text())
    assert data["schema"] == rb.SCHEMA and data == res.data
    assert [(p["law"], p["gains"]) for p in data["points"]] == [
        ("pd", "tuned"),
        ("pd", "paper"),
        ("tdc", "tuned"),
        ("tdc", "paper"),
    ]
    assert (
        (out / rb.MARGINS_FILE).read_text() == rb.margins_markdown(out) == rb.margins_markdown(out / "robustness.json")
    )
    assert sorted(p.name for p in (out / "figures").iterdir()) == ["action-delay.png", "model-error.png"]
    by = {(m["law"], m["gains"], m["axis"]): m for m in data["margins"]}
    assert by[("pd", "paper", "model-error")]["status"] == "n/a"
    # tdc tuned = its defaults: the same episodes, the same margins
    a, b = by[("tdc", "tuned", "action-delay")], by[("tdc", "paper", "action-delay")]
    assert (a["status"], a["margin"], a["probes"]) == (b["status"], b["margin"], b["probes"])
    for m in data["margins"]:
        if m["status"] == "bracketed":
            probes = {p["value"]: p for p in m["probes"]}
            assert m["fails_at"] in probes and probes[m["fails_at"]]["reason"] == m["reason"] != ""
            assert m["margin"] == 0 or not probes[m["margin"]]["reason"]
    table = (out / rb.MARGINS_FILE).read_text()
    assert "| `pd` | tuned |" in table and "input delay [steps of 1 ms] (largest tolerated)" in table
    assert data["episodes"] == sum(len(m["probes"]) for m in data["margins"]) + 4


def test_resume_reruns_nothing_and_other_settings_are_refused(tiny, tuned_dir):
    out, res = tiny
    kw = dict(laws=["pd", "tdc"], scenario=TINY, duration=None, axes=["action-delay", "model-error"], engine="serial")
    again = rb.robustness(tuned_dir, out, steps=2, resume=True, **kw)
    assert again.data["episodes_run"] == 0 and again.data["margins"] == res.data["margins"]
    with pytest.raises(ValueError, match="already holds a run"):
        rb.robustness(tuned_dir, out, steps=2, **kw)
    with pytest.raises(ValueError, match="steps"):
        rb.robustness(tuned_dir, out, steps=3, resume=True, **kw)


def test_report_renders_the_margins_table(tiny):
    from eval.report import load_run, render

    out, res = tiny
    run = load_run(out)
    assert run.kind == "robustness" and run.name == "robustness"
    assert render("margins", [run]) == res.markdown()


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(axes=["inertia"]), "unknown axis 'inertia'"),
        (dict(gains=["best"]), "unknown gain point 'best'"),
        (dict(laws=["pid"]), "pid"),
        (dict(steps=0), "steps"),
        (dict(seed=-1), "seed"),
        (dict(jobs=0), "jobs"),
        (dict(engine="spark"), "engine"),
        (dict(duration=0.1, scenario="paper"), "transient"),
        (dict(duration=-1.0), "duration"),
        (dict(scenario="papr"), "papr"),
        (dict(tuned="/nonexistent/tuned"), "is not a folder"),
    ],
)
def test_bad_input_is_refused_before_any_work(tmp_path, kw, match):
    args = dict(laws=["pd"], scenario=TINY, duration=None, engine="serial")
    args.update(kw)
    tuned = args.pop("tuned", None)
    with pytest.raises(ValueError, match=match):
        rb.robustness(tuned, tmp_path / "out", **args)
    assert not (tmp_path / "out").exists()


def test_tuned_folders_without_files_or_with_another_law_are_refused(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="holds no tuned file"):
        rb.robustness(empty, tmp_path / "out", laws=["pd"], scenario=TINY, duration=None)
    wrong = tmp_path / "wrong"
    write_tuned(wrong / "tuned-pd.toml", "tdc", {}, {})
    with pytest.raises(ValueError, match="holds a tuned 'tdc', not 'pd'"):
        rb.robustness(wrong, tmp_path / "out", laws=["pd"], scenario=TINY, duration=None)
    bad = tmp_path / "bad"
    write_tuned(bad / "tuned-pd.toml", "pd", {"kp": -5.0}, {})
    with pytest.raises(ValueError, match="pd/tuned"):
        rb.robustness(bad, tmp_path / "out", laws=["pd"], scenario=TINY, duration=None)
    assert not (tmp_path / "out").exists()


def test_command_line(tmp_path, capsys):
    from eval.cli import SUBCOMMANDS, main

    assert SUBCOMMANDS["robustness"][0] == "eval.robustness"
    assert main(["robustness", "--laws", "pd", "--axes", "warp", "--out", str(tmp_path / "o")]) == 2
    assert "unknown axis 'warp'" in capsys.readouterr().err
    assert main(["robustness", "--chatter-max", "0", "--out", str(tmp_path / "o")]) == 2
    assert "--chatter-max" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
    scen = tmp_path / "tiny.json"
    scen.write_text(json.dumps(TINY))
    argv = ["robustness", "--laws", "pd", "--gains", "paper", "--axes", "action-delay", "--steps", "1"]
    argv += ["--scenario", str(scen), "--duration", "0", "--engine", "serial", "--no-plots", "--no-progress"]
    assert main([*argv, "--out", str(tmp_path / "o")]) == 0
    out = capsys.readouterr().out
    assert "| `pd` | paper |" in out and "margins.md" in out


def test_load_robustness_refuses_other_files(tmp_path):
    (tmp_path / "robustness.json").write_text(json.dumps({"schema": "something-else"}))
    with pytest.raises(ValueError, match="is not a robustness run"):
        rb.margins_markdown(tmp_path)
    with pytest.raises(ValueError, match="is not a robustness run"):
        rb.load_robustness(tmp_path / "missing.json")


def test_an_engine_that_cannot_start_leaves_no_folder(tmp_path, monkeypatch):
    import contextlib

    @contextlib.contextmanager
    def broken(engine, jobs):
        raise RuntimeError("no cluster here")
        yield

    monkeypatch.setattr(rb, "_engine_session", broken)
    with pytest.raises(ValueError, match="could not start.*no cluster here"):
        rb.robustness(None, tmp_path / "out", laws=["pd"], scenario=TINY, duration=None, axes=["action-delay"])
    assert not (tmp_path / "out").exists()

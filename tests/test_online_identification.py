"""Online identification in the harness (eval.identification.online): streaming LS, identifiability, agreement
with ``rfac-bench identify``, and the ``ident_*`` metric keys of every law."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

import policies
from eval.harness import run_episode
from eval.identification.estimators import per_row_ls
from eval.identification.excitation import design_excitation
from eval.identification.experiment import identify_scenario, run_identification
from eval.identification.online import OnlineIdentifier, RowNormalEquations, group_error
from eval.identification.signals import DiscreteFilter, LowPass
from eval.metrics import IDENT_KEYS, METRICS, identification_metrics
from eval.scenarios import load_scenario
from rfac_gym.lumped import COEFFICIENTS
from rfac_gym.model import ArmModel, ArmParams


def _rows(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    scales = 10.0 ** rng.uniform(-3, 2, size=12)  # badly scaled columns: the column scaling matters
    Y = rng.normal(size=(n, 2, 12)) * scales
    p = rng.normal(size=12)
    B = np.einsum("nij,j->ni", Y, p) + 1e-3 * rng.normal(size=(n, 2))
    return Y, B


def test_streaming_ls_equals_batch_per_row_ls() -> None:
    Y, B = _rows(3000)
    eqs = RowNormalEquations()
    for k in range(0, 3000, 37):  # uneven chunks
        eqs.add(Y[k : k + 37], B[k : k + 37])
    sol = eqs.solve()
    batch = per_row_ls(Y, B)
    assert sol.samples == 3000 and sol.identifiable.all()
    np.testing.assert_allclose(sol.p, batch, rtol=1e-9, atol=0)
    assert np.all(np.isfinite(sol.condition)) and np.all(sol.condition >= 1)


def test_streaming_ls_flags_a_dead_and_a_collinear_column() -> None:
    Y, B = _rows(500, seed=1)
    Y[:, 0, 1] = 0.0  # m11p never excited
    Y[:, 1, 8] = 2.0 * Y[:, 1, 7]  # m21p collinear with m21
    eqs = RowNormalEquations()
    eqs.add(Y, B)
    sol = eqs.solve()
    bad = {COEFFICIENTS[i] for i in np.flatnonzero(~sol.identifiable)}
    assert bad == {"m11p", "m21", "m21p"}
    assert np.all(np.isnan(sol.p[~sol.identifiable])) and np.all(np.isfinite(sol.p[sol.identifiable]))
    assert math.isinf(sol.condition[1]) or sol.condition[1] > 1e6


def test_online_identifier_equals_build_regression_on_the_same_rows() -> None:
    """The causal streaming filter/selection reproduces identify's batch regression (rfac's lag included)."""
    D, T = 3.0, 1.0
    design = design_excitation(kind="circle+fourier", nominal=ArmParams(), optimize_coefficients=False, duration=D)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = run_identification(
            design=design,
            duration=D,
            transient=T,
            lowpass=LowPass(20.0, causal=True),
            methods=["phi_ls", "phi_lag_ls", "torque_ls"],
        )
    d = res.data
    lf = res.settings["lag_filter"]
    lag = DiscreteFilter(tuple(lf["b"]), tuple(lf["a"]))
    oi = OnlineIdentifier(d.dt, LowPass(20.0, causal=True), lag, transient=T, x_threshold=0.5, batch=23)
    oi.start(d.q[0], d.qd[0])
    for k in range(d.steps):
        oi.push(d.q[k + 1], d.qd[k + 1], d.tau[k], d.phi_hat[k])
    sols = oi.finish()
    for source, method in (("phi", "phi_ls"), ("phi_lag", "phi_lag_ls"), ("torque", "torque_ls")):
        np.testing.assert_allclose(sols[source].p, res.estimates[method], rtol=1e-9)
        assert sols[source].samples == res.selection[source]["selected"]


def test_harness_online_identification_agrees_with_identify() -> None:
    """rfac on identify's motion through the harness: the online numbers equal identify --causal's to 1 %."""
    D, T = 4.0, 1.0
    design = design_excitation(kind="circle+fourier", nominal=ArmParams(), optimize_coefficients=False, duration=D)
    scen = identify_scenario(design, duration=D, transient=T)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = run_episode("rfac", scen, 0).metrics
        res = run_identification(
            design=design,
            duration=D,
            transient=T,
            lowpass=LowPass(20.0, causal=True),
            methods=["phi_ls", "phi_lag_ls", "torque_ls"],
        )
    est = np.array(m["ident_estimate"])
    ok = np.array(m["ident_identifiable"]) > 0.5
    assert ok.sum() >= 10
    ref = res.estimates["phi_ls"]
    np.testing.assert_allclose(est[ok], ref[ok], rtol=1e-2)
    true = ArmModel(ArmParams()).coefficients()
    np.testing.assert_allclose(m["ident_true"], true)
    for key, method in (("phi_lag", "phi_lag_ls"), ("torque", "torque_ls")):
        rel = np.where(ok, (res.estimates[method] - true) / np.abs(true), np.nan)
        gi, gv = group_error(rel)
        assert m[f"ident_inertial_rel_err_{key}"] == pytest.approx(gi, rel=1e-2)
        assert m[f"ident_viscous_rel_err_{key}"] == pytest.approx(gv, rel=1e-2, nan_ok=True)


def test_identifiability_on_a_rank_deficient_circle() -> None:
    """A circle about the base at constant speed (q2 constant, qdd1 = 0): most columns of row 1 are not excited,
    and the report says so (NaN estimates, flags 0) instead of printing a meaningless error."""
    scen = load_scenario(
        "paper",
        ["env.circle_center=[0.0, 0.0]", "env.circle_radius=0.35", "env.duration=3.0", 'env.initial_q="reference"'],
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = run_episode("tdc", scen, 0).metrics
    flags = np.array(m["ident_identifiable"])
    bad = {COEFFICIENTS[i] for i in np.flatnonzero(flags < 0.5)}
    assert {"m12p", "n11", "n12", "f11"} <= bad
    est = np.array(m["ident_estimate"])
    assert np.all(np.isnan(est[flags < 0.5])) and np.all(np.isfinite(est[flags > 0.5]))
    assert m["ident_n_identifiable"] == float((flags > 0.5).sum()) < 12


def test_paper_circle_report_for_rfac() -> None:
    """The paper's circle (after its transient) excites the inertial coefficients: conditions are finite."""
    scen = load_scenario("paper", ["env.duration=3.0"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ep = run_episode("rfac", scen, 0)
    m = ep.metrics
    assert all(math.isfinite(c) for c in m["ident_condition"])
    assert math.isfinite(m["ident_inertial_rel_err"]) and math.isfinite(m["ident_inertial_rel_err_torque"])
    assert m["ident_inertial_rel_err_torque"] < 0.05  # the IDIM anchor is accurate on the same samples
    assert ep.trace is not None and ep.trace.ident_rel_err.shape == (len(ep.trace), 12)
    assert ep.trace.meta["ident_mode"] == "phi"


@pytest.fixture(scope="module")
def short_metrics() -> dict[str, dict]:
    scen = load_scenario("paper", ["env.duration=2.2"])
    out = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for name in policies.NAMES:
            out[name] = run_episode(name, scen, 0, keep_trace=False).metrics
    return out


IDENTIFIES = {"regressor", "slotine-li", "rfac", "tdc", "adrc"}


@pytest.mark.parametrize("name", policies.NAMES)
def test_ident_keys_for_every_law(name: str, short_metrics: dict[str, dict]) -> None:
    m = short_metrics[name]
    for key in IDENT_KEYS:
        assert key in m and key in METRICS
        shape = METRICS[key][0]
        assert np.shape(m[key]) == shape
    if name in IDENTIFIES:
        assert math.isfinite(m["ident_inertial_rel_err"])
        assert m["ident_n_identifiable"] >= 1
        np.testing.assert_allclose(m["ident_true"], ArmModel(ArmParams()).coefficients())
    else:  # pd, ctc (fixed model), fat (time-domain weights): nothing identified
        for key in IDENT_KEYS:
            assert np.all(np.isnan(m[key])), key
    lagged = name == "rfac"
    assert math.isfinite(m["ident_inertial_rel_err_phi_lag"]) == lagged


def test_identification_metrics_none_is_all_nan_and_json_null() -> None:
    import json

    from eval.results import _to_jsonable  # type: ignore[attr-defined]

    m = identification_metrics(None)
    assert set(m) == set(IDENT_KEYS)
    text = json.dumps(_to_jsonable(m))
    assert "NaN" not in text and "null" in text

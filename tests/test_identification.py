"""Tests of eval.identification: estimators, filters, the lag model, parameter files and the procedure."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest
from scipy import signal

from eval import identification as ident
from eval.identification import (
    DiscreteFilter,
    ExperimentData,
    LowPass,
    base_ls,
    build_regression,
    estimate,
    estimate_acceleration,
    estimator_lag_filter,
    load_parameters,
    per_row_ls,
    relative_error,
    save_parameters,
    total_ls,
    weighted_ls,
)
from rfac_gym.model import BASE_PARAMETERS, COEFFICIENTS, ArmModel, ArmParams
from rfac_gym.trajectories import FourierTrajectory

#: The default arm and two others with different masses, lengths, hubs and friction.
ARMS = {
    "default": ArmParams(),
    "long-light": ArmParams(
        l1=0.35,
        l2=0.2,
        m1=0.9,
        m2=0.3,
        c1=0.2,
        c2=0.08,
        I1=0.01,
        I2=0.002,
        rotor_inertia1=5e-5,
        rotor_inertia2=3e-5,
        viscous1=0.004,
        viscous2=0.002,
    ),
    "heavy-payload": ArmParams(
        l1=0.3,
        l2=0.3,
        m1=2.0,
        m2=1.2,
        c1=0.15,
        c2=0.16,
        I1=0.02,
        I2=0.01,
        gear_ratio1=80,
        gear_ratio2=60,
        rotor_inertia1=1e-4,
        rotor_inertia2=6e-5,
        viscous1=0.02,
        viscous2=0.01,
        payload=0.3,
        i_max1=6.0,
        i_max2=5.0,
    ),
}
INERTIAL_IDX = [COEFFICIENTS.index(n) for n in ident.INERTIAL]


def _excitation(rng: np.random.Generator, n: int = 600) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    traj = FourierTrajectory.random(rng, harmonics=4, omega_f=2 * math.pi * 0.5, amplitude=1.0, q0=(0.3, 1.2))
    t = np.linspace(0.0, 2.0, n, endpoint=False)
    return traj(t)


@pytest.fixture(params=list(ARMS))
def arm(request: pytest.FixtureRequest) -> ArmParams:
    return ARMS[request.param]


# ---------------------------------------------------------------------------------------------------------
# estimators on synthetic data
# ---------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("estimator", ident.ESTIMATORS)
def test_estimators_recover_exact_coefficients_noise_free(arm: ArmParams, estimator: str) -> None:
    model = ArmModel(arm)
    q, qd, qdd = _excitation(np.random.default_rng(1))
    Y = model.regressor(q, qd, qdd)
    B = model.inverse_dynamics(q, qd, qdd, include_coulomb=False)
    p = estimate(Y, B, estimator, instruments=Y)
    np.testing.assert_allclose(p, model.coefficients(), rtol=1e-8, atol=1e-12)


def test_weighted_ls_with_given_weights_is_exact_and_uses_them() -> None:
    model = ArmModel()
    rng = np.random.default_rng(2)
    q, qd, qdd = _excitation(rng)
    Y = model.regressor(q, qd, qdd)
    B = model.inverse_dynamics(q, qd, qdd, include_coulomb=False)
    w = rng.uniform(0.5, 2.0, size=B.shape)
    np.testing.assert_allclose(weighted_ls(Y, B, w), model.coefficients(), rtol=1e-8)
    # gross outliers on a few samples: zero weight there removes them exactly, plain LS is biased
    Bo = B.copy()
    Bo[:5] += 50.0
    w = np.ones(len(B))
    w[:5] = 0.0
    np.testing.assert_allclose(weighted_ls(Y, Bo, w), model.coefficients(), rtol=1e-8)
    assert np.max(np.abs(relative_error(per_row_ls(Y, Bo), model.coefficients()))) > 0.05


def test_base_ls_returns_consistent_base_parameters(arm: ArmParams) -> None:
    model = ArmModel(arm)
    q, qd, qdd = _excitation(np.random.default_rng(3))
    Y = model.regressor(q, qd, qdd)
    B = model.inverse_dynamics(q, qd, qdd, include_coulomb=False)
    p, beta = base_ls(Y, B, return_base=True)
    np.testing.assert_allclose(beta, model.base_parameters(), rtol=1e-8)
    np.testing.assert_allclose(p, ArmModel.base_to_coefficients_matrix() @ beta, rtol=1e-12)
    assert len(beta) == len(BASE_PARAMETERS)


@pytest.mark.parametrize("estimator", ["ls", "wls", "tls", "base", "iv"])
def test_estimators_within_statistical_tolerance_with_noise(estimator: str) -> None:
    """Gaussian torque noise: every error within 5 standard deviations of the LS covariance."""
    model = ArmModel(ARMS["heavy-payload"])
    rng = np.random.default_rng(4)
    q, qd, qdd = _excitation(rng, n=4000)
    Y = model.regressor(q, qd, qdd)
    B0 = model.inverse_dynamics(q, qd, qdd, include_coulomb=False)
    sigma = 0.02 * np.sqrt(np.mean(B0**2, axis=0))  # 2 % of the RMS torque per joint
    B = B0 + rng.normal(size=B0.shape) * sigma
    p = estimate(Y, B, estimator, instruments=Y)
    true = model.coefficients()
    std = np.empty(12)
    for row, cols in enumerate(ident.ROW_COLUMNS):
        A = Y[:, row, cols]
        std[cols] = sigma[row] * np.sqrt(np.diag(np.linalg.inv(A.T @ A)))
    assert np.all(np.abs(p - true) <= 5 * std), (p - true) / std
    # and it is not exact: the noise really was there
    assert np.max(np.abs(p - true) / std) > 0.05


def test_total_ls_handles_errors_in_the_regressor_better_than_ls() -> None:
    """Independent noise on some regressor columns (errors in variables) biases LS towards zero; TLS told
    which columns are noisy and how much (mixed LS-TLS) removes the bias."""
    model = ArmModel()
    rng = np.random.default_rng(5)
    q, qd, qdd = _excitation(rng, n=40000)
    Y0 = model.regressor(q, qd, qdd)
    B0 = model.inverse_dynamics(q, qd, qdd, include_coulomb=False)
    true = model.coefficients()
    col_err = np.zeros(12)
    noisy = [0, 2, 7, 9]  # the plain acceleration columns; the rest exact
    col_err[noisy] = 0.1 * np.sqrt(np.mean(Y0[:, [0, 0, 1, 1], noisy] ** 2, axis=0))
    s_b = 0.01 * np.std(B0, axis=0)
    Y = Y0.copy()
    for c in noisy:
        row = 0 if c < 7 else 1
        Y[:, row, c] += rng.normal(size=len(Y)) * col_err[c]
    B = B0 + rng.normal(size=B0.shape) * s_b
    e_ls = np.abs(relative_error(per_row_ls(Y, B), true))
    e_tls = np.abs(relative_error(total_ls(Y, B, col_err, s_b), true))
    i = COEFFICIENTS.index("m11")
    assert e_ls[i] > 0.05  # attenuation bias of LS
    assert e_tls[i] < 0.2 * e_ls[i]
    # TLS has a larger variance than LS (small coefficients stay uncertain) but far less bias overall
    assert np.median(e_tls[INERTIAL_IDX]) < 0.3 * np.median(e_ls[INERTIAL_IDX])
    # without noise, mixed LS-TLS and scaled TLS are exact
    np.testing.assert_allclose(total_ls(Y0, B0, col_err, s_b), true, rtol=1e-7)
    np.testing.assert_allclose(total_ls(Y0, B0), true, rtol=1e-7)
    with pytest.raises(ValueError, match="column_error"):
        total_ls(Y0, B0, -np.ones(12))


def test_instrumental_variables_remove_closed_loop_noise_bias() -> None:
    """Closed loop: the acceleration noise also drives the torque (feedback), so regressor and torque errors
    are correlated and LS is biased; the reference regressor as instrument removes the bias."""
    model = ArmModel(ARMS["long-light"])
    rng = np.random.default_rng(8)
    q, qd, qdd = _excitation(rng, n=40000)
    true = model.coefficients()
    eps = rng.normal(size=qdd.shape) * 0.3 * np.std(qdd, axis=0)
    Y = model.regressor(q, qd, qdd + eps)
    B = model.inverse_dynamics(q, qd, qdd, include_coulomb=False) - 0.5 * eps  # feedback of the noise
    Z = model.regressor(q + 0.01, qd, qdd)  # a slightly different but noise-free "reference" regressor
    e_ls = np.abs(relative_error(per_row_ls(Y, B), true))
    e_iv = np.abs(relative_error(estimate(Y, B, "iv", instruments=Z), true))
    i = COEFFICIENTS.index("m11")
    assert e_ls[i] > 0.1
    assert e_iv[i] < 0.02
    with pytest.raises(ValueError, match="needs instruments"):
        estimate(Y, B, "iv")
    with pytest.raises(ValueError, match="instruments Z"):
        estimate(Y, B, "iv", instruments=Z[:10])


def test_rank_deficient_excitation_is_reported() -> None:
    model = ArmModel()
    t = np.linspace(0, 1, 200)
    q = np.stack([0.3 * np.sin(2 * t), np.full_like(t, 1.0)], axis=1)  # joint 2 never moves
    qd = np.stack([0.6 * np.cos(2 * t), np.zeros_like(t)], axis=1)
    qdd = np.stack([-1.2 * np.sin(2 * t), np.zeros_like(t)], axis=1)
    Y = model.regressor(q, qd, qdd)
    B = model.inverse_dynamics(q, qd, qdd, include_coulomb=False)
    with pytest.raises(ValueError, match="not excite|rank deficient"):
        per_row_ls(Y, B)


def test_estimator_input_validation() -> None:
    with pytest.raises(ValueError, match="shape"):
        per_row_ls(np.zeros((10, 2, 11)), np.zeros((10, 2)))
    with pytest.raises(ValueError, match="B must have shape"):
        per_row_ls(np.zeros((10, 2, 12)), np.zeros((9, 2)))
    Y = np.ones((30, 2, 12))
    Y[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        per_row_ls(Y, np.zeros((30, 2)))
    with pytest.raises(ValueError, match="unknown estimator 'lsq'.*valid"):
        estimate(np.zeros((30, 2, 12)), np.zeros((30, 2)), "lsq")


# ---------------------------------------------------------------------------------------------------------
# filters, accelerations and the estimator lag
# ---------------------------------------------------------------------------------------------------------
def test_acceleration_from_velocities_zero_phase_and_causal() -> None:
    dt = 1e-3
    t = np.arange(4000) * dt
    w = 2 * math.pi * 1.5
    qd = np.stack([np.sin(w * t), 0.5 * np.cos(2 * w * t)], axis=1)
    qdd = np.stack([w * np.cos(w * t), -w * np.sin(2 * w * t)], axis=1)
    est = estimate_acceleration(qd, dt, LowPass(30.0))
    inner = slice(300, -300)
    assert np.max(np.abs(est[inner] - qdd[inner])) < 1e-3 * w
    causal = estimate_acceleration(qd, dt, LowPass(30.0, causal=True))
    # causal: correct shape, delayed by the group delay (plus half a sample)
    err_now = np.max(np.abs(causal[inner] - qdd[inner]))
    assert err_now > 10 * np.max(np.abs(est[inner] - qdd[inner]))
    w0 = 2 * math.pi * 1.5
    _, gd = signal.group_delay(signal.butter(4, 30.0, fs=1 / dt), w=[w0 * dt])
    shift = int(round(gd[0] + 0.5))
    assert np.max(np.abs(causal[inner][shift:, 0] - qdd[inner][:-shift, 0])) < 0.02 * w
    with pytest.raises(ValueError, match="Nyquist"):
        LowPass(600.0).apply(qd, dt)
    with pytest.raises(ValueError, match="cutoff_hz"):
        LowPass(-1.0)
    with pytest.raises(ValueError, match="order"):
        LowPass(10.0, order=0)


def test_lowpass_none_is_identity_and_noise_is_reduced() -> None:
    rng = np.random.default_rng(6)
    x = rng.normal(size=(2000, 3))
    np.testing.assert_array_equal(LowPass(None).apply(x, 1e-3), x)
    assert np.std(LowPass(20.0).apply(x, 1e-3)) < 0.3 * np.std(x)
    assert np.std(LowPass(20.0, causal=True).apply(x, 1e-3)) < 0.3 * np.std(x)


def test_lag_filter_m1_euler_matches_a_sampled_update_law() -> None:
    """phi_hat_{k+1} = phi_hat_k - a dt (phi_hat_k - phi_k): the forward-Euler m = 1 law of eq. 22."""
    a, dt = 80.0, 1e-3
    rng = np.random.default_rng(7)
    phi = np.cumsum(rng.normal(size=3000))
    ph = np.zeros_like(phi)
    for k in range(len(phi) - 1):
        ph[k + 1] = ph[k] - a * dt * (ph[k] - phi[k])
    H = estimator_lag_filter([a], dt, "euler")
    np.testing.assert_allclose(H.apply(phi), ph, rtol=1e-9, atol=1e-9)
    assert H.dc_gain() == pytest.approx(1.0)


@pytest.mark.parametrize("method", ["euler", "bilinear", "zoh"])
def test_lag_filter_m2_matches_continuous_transfer_function(method: str) -> None:
    """H(s) = (2 p s + p^2) / (s + p)^2 for m = 2 with a double pole at -p, at low frequency."""
    p, dt = 60.0, 1e-3
    H = estimator_lag_filter([p * p, 2 * p], dt, method)
    w = 2 * math.pi * 2.0
    _, hz = signal.freqz(H.b, H.a, worN=[w * dt])
    hs = (2 * p * 1j * w + p * p) / (1j * w + p) ** 2
    assert abs(hz[0] - hs) < 0.01
    assert H.dc_gain() == pytest.approx(1.0, rel=1e-9)


def test_lag_filter_validation() -> None:
    with pytest.raises(ValueError, match="non-empty"):
        estimator_lag_filter([], 1e-3)
    with pytest.raises(ValueError, match="method"):
        estimator_lag_filter([80.0], 1e-3, "rk4")
    with pytest.raises(ValueError, match="unstable"):
        estimator_lag_filter([3000.0], 1e-3, "euler")  # a dt = 3: outside the unit circle
    with pytest.raises(ValueError, match="unstable"):
        DiscreteFilter((1.0,), (1.0, -1.5))


# ---------------------------------------------------------------------------------------------------------
# regression assembly on a synthetic sampled experiment
# ---------------------------------------------------------------------------------------------------------
def _synthetic_experiment(
    arm: ArmParams,
    a: float = 80.0,
    seconds: float = 6.0,
    dt: float = 1e-3,
    qd_noise: float = 0.0,
    seed: int = 0,
    traj=None,
) -> ExperimentData:
    """Sampled data that satisfies the midpoint relation exactly: tau_k = Y(q_mid, qd_mid, dqd/dt) p,
    and phi_hat = H[phi] (the m = 1 forward-Euler law) with phi_k = tau_k - (qd_{k+1} - qd_k)/dt."""
    model = ArmModel(arm)
    rng = np.random.default_rng(seed)
    if traj is None:
        traj = FourierTrajectory.random(
            np.random.default_rng(11), harmonics=4, omega_f=2 * math.pi * 0.4, amplitude=1.0, q0=(0.2, 1.3)
        )
    K = int(round(seconds / dt))
    t = np.arange(K + 1) * dt
    q, qd, qdd = traj(t)
    acc = np.diff(qd, axis=0) / dt
    tau = model.inverse_dynamics(0.5 * (q[1:] + q[:-1]), 0.5 * (qd[1:] + qd[:-1]), acc, include_coulomb=False)
    phi = tau - acc
    phi_hat = estimator_lag_filter([a], dt).apply(phi)
    qd_meas = qd + rng.normal(size=qd.shape) * qd_noise
    return ExperimentData(
        dt=dt,
        q=q,
        qd=qd_meas,
        q_d=q,
        qd_d=qd,
        qdd_d=qdd,
        tau=tau,
        phi_hat=phi_hat,
        saturated=np.zeros((K, 2), bool),
        phi_true=phi,
    )


def test_build_regression_torque_and_lag_exact_plain_phi_biased(arm: ArmParams) -> None:
    data = _synthetic_experiment(arm)
    true = ArmModel(arm).coefficients()
    lag = estimator_lag_filter([80.0], data.dt)
    kw = dict(lowpass=LowPass(None), lag=lag, transient=1.0, x_threshold=None)
    for source in ("torque", "phi_lag"):
        reg = build_regression(data, source, **kw)
        np.testing.assert_allclose(per_row_ls(reg.Y, reg.B), true, rtol=1e-6, atol=1e-9)
    # the paper's plain form ignores the estimator lag: visibly biased (the bias the issue asks to show)
    reg = build_regression(data, "phi", **kw)
    assert np.max(np.abs(relative_error(per_row_ls(reg.Y, reg.B), true)[INERTIAL_IDX])) > 0.02


def test_build_regression_with_filters_stays_accurate() -> None:
    data = _synthetic_experiment(ARMS["long-light"])
    true = ArmModel(ARMS["long-light"]).coefficients()
    lag = estimator_lag_filter([80.0], data.dt)
    for lp in (LowPass(25.0), LowPass(25.0, causal=True)):
        for source in ("torque", "phi_lag"):
            reg = build_regression(data, source, lowpass=lp, lag=lag, transient=1.0, x_threshold=None)
            e = relative_error(per_row_ls(reg.Y, reg.B), true)
            assert np.max(np.abs(e[INERTIAL_IDX])) < 2e-3, (lp, source, e)


def test_build_regression_selection_and_errors() -> None:
    data = _synthetic_experiment(ArmParams(), seconds=3.0)
    data.saturated[1500:1600, 0] = True
    reg = build_regression(data, "torque", LowPass(20.0), transient=0.5, x_threshold=None)
    assert reg.mask[1500:1600].all()  # saturated steps are kept by default (the applied torque is known)
    reg = build_regression(data, "torque", LowPass(20.0), transient=0.5, x_threshold=None, exclude_saturated=True)
    assert not reg.mask[:500].any()
    assert not reg.mask[1500:1600].any()
    assert reg.selection["unsaturated"] < reg.selection["after_transient"]
    X_true = data.phi_hat - data.phi_true
    reg = build_regression(data, "phi", LowPass(None), transient=0.5, x_threshold=0.5)
    np.testing.assert_allclose(reg.X, X_true, atol=1e-9)  # the measured mismatch is the true one
    assert np.all(np.abs(X_true[reg.mask]) <= 0.5 + 1e-9)
    with pytest.raises(ValueError, match="unknown source"):
        build_regression(data, "current")
    with pytest.raises(ValueError, match="lag filter"):
        build_regression(data, "phi_lag")
    with pytest.raises(ValueError, match="samples selected"):
        build_regression(data, "phi", x_threshold=1e-9)
    nodata = ExperimentData(
        dt=data.dt,
        q=data.q,
        qd=data.qd,
        q_d=data.q_d,
        qd_d=data.qd_d,
        qdd_d=data.qdd_d,
        tau=data.tau,
        phi_hat=np.full_like(data.tau, np.nan),
        saturated=data.saturated,
    )
    with pytest.raises(ValueError, match="no finite phi_hat"):
        build_regression(nodata, "phi")
    build_regression(nodata, "torque", x_threshold=None)  # torque alone needs no phi_hat


def test_experiment_data_round_trip(tmp_path) -> None:
    data = _synthetic_experiment(ArmParams(), seconds=0.5)
    data.meta["note"] = "x"
    path = data.save(tmp_path / "exp.npz")
    back = ExperimentData.load(path)
    np.testing.assert_array_equal(back.tau, data.tau)
    np.testing.assert_array_equal(back.saturated, data.saturated)
    assert back.meta == {"note": "x"} and back.dt == data.dt
    with pytest.raises(ValueError, match="shape"):
        ExperimentData(
            dt=1e-3,
            q=np.zeros((3, 2)),
            qd=np.zeros((3, 2)),
            q_d=np.zeros((3, 2)),
            qd_d=np.zeros((3, 2)),
            qdd_d=np.zeros((3, 2)),
            tau=np.zeros((3, 2)),
            phi_hat=np.zeros((2, 2)),
            saturated=np.zeros((2, 2)),
        )


# ---------------------------------------------------------------------------------------------------------
# parameter files
# ---------------------------------------------------------------------------------------------------------
def test_parameter_file_round_trip(tmp_path) -> None:
    model = ArmModel(ARMS["heavy-payload"])
    path = save_parameters(
        tmp_path / "sub" / "p.json", model.coefficients(), method="torque_ls", arm=ARMS["heavy-payload"]
    )
    doc = json.loads(path.read_text())
    assert list(doc["coefficients"]) == list(COEFFICIENTS)
    assert doc["method"] == "torque_ls" and doc["arm"]["m2"] == 1.2
    loaded = load_parameters(path)
    np.testing.assert_allclose([loaded[n] for n in COEFFICIENTS], model.coefficients(), rtol=0, atol=0)
    assert not list((tmp_path / "sub").glob("*.tmp"))  # atomic write leaves no temp file
    # a hand-written minimal file
    (tmp_path / "min.json").write_text(json.dumps({"coefficients": dict(zip(COEFFICIENTS, [0.1] * 12))}))
    assert load_parameters(tmp_path / "min.json")["m22"] == 0.1


@pytest.mark.parametrize(
    "doc, match",
    [
        ({"coefficients": {**dict(zip(COEFFICIENTS[:-1], [0.1] * 11))}}, "missing coefficient.*f22"),
        ({"coefficients": {**dict(zip(COEFFICIENTS, [0.1] * 12)), "m33": 1.0}}, "unknown coefficient.*m33"),
        ({"coefficients": {**dict(zip(COEFFICIENTS, [0.1] * 12)), "m11": "big"}}, "'m11' must be a finite number"),
        ({"coefficients": {**dict(zip(COEFFICIENTS, [0.1] * 12)), "n21": float("nan")}}, "'n21' must be a finite"),
        ({"coeficients": dict(zip(COEFFICIENTS, [0.1] * 12))}, "unknown key.*coeficients"),
        ({"method": "phi_ls"}, "missing key 'coefficients'"),
        ([1, 2, 3], "JSON object"),
        ({"coefficients": dict(zip(COEFFICIENTS, [0.1] * 12)), "arm": {"mass": 1.0}}, "unknown ArmParams field"),
    ],
)
def test_bad_parameter_file_gives_clear_error(tmp_path, doc, match) -> None:
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=match):
        load_parameters(path)


def test_parameter_file_not_json(tmp_path) -> None:
    path = tmp_path / "bad.json"
    path.write_text("coefficients = 1")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_parameters(path)
    with pytest.raises(ValueError, match="12 coefficients"):
        save_parameters(tmp_path / "x.json", [1.0, 2.0])
    with pytest.raises(ValueError, match="unknown parameter-file key"):
        save_parameters(tmp_path / "x.json", np.ones(12), comment="no")


# ---------------------------------------------------------------------------------------------------------
# the full procedure: rfac on a (short) excitation in RFAC-Arm2-v0
# ---------------------------------------------------------------------------------------------------------
FULL_METHODS = ["phi_ls", "phi_lag_ls", "phi_lag_base", "torque_ls", "torque_base", "torque_iv"]


def _short_run(name: str, kind: str = "circle+fourier", duration: float = 8.0, **kw):
    from eval.identification.excitation import design_excitation

    arm = ARMS[name]
    design = design_excitation(kind=kind, nominal=arm, n_starts=1, maxiter=40, n_grid=200)
    return ident.run_identification(
        arm=arm, design=design, duration=duration, transient=1.0, methods=FULL_METHODS, lowpass=LowPass(10.0), **kw
    )


@pytest.mark.parametrize(
    "name, kind, phi_bound",
    [("default", "circle+fourier", 0.05), ("long-light", "fourier", None), ("heavy-payload", "circle+fourier", 0.05)],
)
def test_full_procedure_reaches_targets_noise_free(name: str, kind: str, phi_bound: float | None) -> None:
    res = _short_run(name, kind)
    assert res.selection["phi"]["selected"] > 1000
    assert res.selection["torque"]["selected"] >= res.selection["phi"]["selected"]
    assert res.selection["torque"]["x_threshold_nm"] is None and res.selection["phi"]["x_threshold_nm"] == 0.5
    assert res.settings["x_threshold_nm"] == 0.5
    # the torque anchor (IDIM) meets the targets on every arm
    for m in ("torque_ls", "torque_base"):
        assert res.max_error(m, "inertial") < ident.TARGETS["inertial"], (m, res.summary())
        assert res.max_error(m, "viscous") < ident.TARGETS["viscous"], (m, res.summary())
    # from phi_hat: the paper's plain form is biased by the estimator lag (measured 16-2000 % here), the
    # lag-compensated form much less (measured 1.5-80 % per row, 0.7-21 % in base form; the light arm is
    # the hard case because phi = tau - qdd is dominated by qdd when M is small)
    assert res.max_error("phi_ls", "inertial") > 3 * res.max_error("phi_lag_ls", "inertial")
    assert res.max_error("phi_lag_base", "inertial") < res.max_error("phi_lag_ls", "inertial")
    if phi_bound is not None:
        assert res.max_error("phi_lag_base", "inertial") < phi_bound, res.summary()
    # the data are what the controller really produced
    assert res.data is not None and res.data.steps == 8000
    assert np.all(np.isfinite(res.data.phi_hat))


def test_full_procedure_with_paper_noisy_sensors() -> None:
    res = _short_run("default", env_kwargs=ident.PAPER_NOISY_SENSORS)
    assert res.settings["env"]["qd_noise_std"] == 0.02
    assert res.max_error("torque_base", "inertial") < ident.TARGETS["inertial_noisy"], res.summary()
    assert res.max_error("phi_lag_base", "inertial") < 0.15, res.summary()
    # noise really reached the measurements
    assert np.max(np.abs(res.data.qd - res.data.qd_true)) > 0.04


def test_result_json_markdown_and_round_trip_into_ctc(tmp_path) -> None:
    import policies
    from rfac_gym.env import RFACArm2Env

    res = _short_run("default", duration=5.0)
    doc = json.loads(res.to_json(tmp_path / "r.json"))
    assert set(doc["coefficients"]) == set(COEFFICIENTS)
    assert doc["coefficients"]["m11"]["true"] == pytest.approx(ArmModel().coefficients()[0])
    for m in FULL_METHODS:
        assert m in doc["coefficients"]["m22"] and m in doc["relative_error"]
        assert set(doc["relative_error"][m]) == set(COEFFICIENTS)
    assert doc["relative_error"]["torque_ls"]["m11"] == pytest.approx(res.relative_error("torque_ls")[0])
    md = res.markdown()
    assert md.count("\n") >= 14 and "`m11p`" in md and "m2 l1 l2" in md
    path = res.save_parameters(tmp_path / "identified.json", "torque_base")
    assert load_parameters(path)["m22"] == pytest.approx(res.estimates["torque_base"][9])
    env = RFACArm2Env(duration=2.0)
    ctrl = policies.make("ctc", env, model=str(path))
    oracle = policies.make("ctc", env, model="true")

    def rms(c) -> float:
        obs, _ = env.reset(seed=0)
        errs = []
        for _ in range(env.n_steps):
            obs, _, _, trunc, info = env.step(c.predict(obs)[0])
            errs.append(info["ee_error"])
        return float(np.sqrt(np.mean(np.square(errs[1000:]))))

    e_id, e_true = rms(ctrl), rms(oracle)
    assert e_id < 1.1 * e_true + 1e-5  # identified model tracks like the oracle
    with pytest.raises(ValueError, match="not run"):
        res.save_parameters(tmp_path / "x.json", "phi_tls")


def test_identify_validation() -> None:
    data = _synthetic_experiment(ArmParams(), seconds=2.0)
    with pytest.raises(ValueError, match="unknown identification method 'phi_magic'"):
        ident.identify(data, None, ["phi_magic"])
    with pytest.raises(ValueError, match="at least one"):
        ident.identify(data, None, [])
    res = ident.identify(data, None, ["torque_ls", "torque_iv"], LowPass(None), transient=0.5, x_threshold=None)
    assert res.max_error("torque_ls") < 1e-6


# ---------------------------------------------------------------------------------------------------------
# rfac-bench identify
# ---------------------------------------------------------------------------------------------------------
def test_cli_identify_end_to_end(tmp_path, capsys) -> None:
    from eval.cli import main

    arm_file = tmp_path / "arm.toml"
    arm_file.write_text("# a different arm\nm2 = 0.6\nl1 = 0.28\n")
    out = tmp_path / "run"
    code = main(
        [
            "identify",
            "--arm",
            str(arm_file),
            "--duration",
            "4",
            "--transient",
            "1",
            "--no-optimize",
            "--methods",
            "phi_ls,phi_lag_base",
            "torque_ls",
            "--out",
            str(out),
            "--json",
            str(tmp_path / "res.json"),
        ]
    )
    text = capsys.readouterr().out
    assert code == 0, text
    assert "max |err| inertial" in text and "condition number" in text
    doc = json.loads((tmp_path / "res.json").read_text())
    assert doc["arm"]["m2"] == 0.6 and doc["arm"]["l1"] == 0.28
    assert doc["coefficients"]["m11"]["true"] == pytest.approx(ArmModel(ArmParams(m2=0.6, l1=0.28)).coefficients()[0])
    assert set(doc["relative_error"]) == {"phi_ls", "phi_lag_base", "torque_ls"}
    assert (out / "table1.md").read_text().startswith("# Table I")
    assert load_parameters(out / "identified.json")  # valid parameter file for ctc
    assert sorted(p.name for p in (out / "params").iterdir()) == ["phi_lag_base.json", "phi_ls.json", "torque_ls.json"]


def test_cli_identify_bad_input(tmp_path, capsys) -> None:
    from eval.cli import main

    bad = tmp_path / "arm.toml"
    bad.write_text("[arm]\nmass2 = 0.6\n")
    assert main(["identify", "--arm", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "mass2" in capsys.readouterr().err
    assert main(["identify", "--methods", "phi_foo", "--out", str(tmp_path / "o")]) == 2
    assert "phi_foo" in capsys.readouterr().err
    assert main(["identify", "--duration", "2", "--transient", "3", "--out", str(tmp_path / "o")]) == 2
    assert "--transient" in capsys.readouterr().err
    assert main(["identify", "--arm", str(tmp_path / "missing.toml")]) == 2
    assert "does not exist" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------------------
# reliability: limits over the whole run, validation before the simulation, warnings on thin data
# ---------------------------------------------------------------------------------------------------------
def test_default_run_respects_the_current_limit_over_the_whole_run_and_does_not_saturate() -> None:
    """The excitation run_identification designs by default (the one `rfac-bench identify` uses) keeps its
    feed-forward current within the design fraction over the entire 12 s run, not only over a design window, and
    the closed loop does not saturate after the transient (before, with a 5 s design window: 1.27 / 1.12 i_max
    instead of 0.7, and 2.4 % of the steps saturated on joint 1)."""
    res = ident.run_identification(methods=["phi_lag_base", "torque_ls"])
    d = res.design
    assert res.settings["duration_s"] == 12.0 and res.data.steps == 12000
    t = np.arange(res.data.steps + 1) * res.data.dt
    model = ArmModel(d.nominal)
    q, qd, qdd = d.trajectory(t)
    np.testing.assert_allclose(q, res.data.q_d, atol=1e-12)  # the trajectory the run really followed
    cur = np.abs(model.inverse_dynamics(q, qd, qdd)) / model.params.torque_per_amp
    frac = cur.max(axis=0) / model.params.i_max
    assert np.all(frac <= d.limits.current_fraction * (1 + 1e-3)), frac
    assert res.excitation["usage_run"]["current"] == pytest.approx((frac / d.limits.current_fraction).tolist())
    assert max(res.selection["torque"]["saturated_fraction"]) < 1e-3
    assert not res.warnings
    # the CLI's defaults are run_identification's: the same design
    import argparse

    parser = argparse.ArgumentParser()
    ident.add_arguments(parser)
    defaults = parser.parse_args([])
    assert defaults.omega_f is None and defaults.duration == 12.0 and defaults.harmonics == 5
    assert defaults.current_fraction == d.limits.current_fraction


def _no_simulation(monkeypatch) -> None:
    """Make the excitation design and the simulation fail loudly: validation must come first."""
    from eval.identification import experiment

    def boom(*a, **k):
        raise AssertionError("the slow part started before the arguments were checked")

    monkeypatch.setattr(experiment, "design_excitation", boom)
    monkeypatch.setattr(experiment, "collect_data", boom)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"duration": -1.0}, "duration must be a finite number > 0"),
        ({"duration": float("nan")}, "duration must be"),
        ({"duration": "12"}, "duration must be"),
        ({"duration": 3.0, "transient": 3.0}, r"transient \(3 s\) must be shorter than duration \(3 s\)"),
        ({"transient": -0.5}, "transient must be a finite number >= 0"),
        ({"harmonics": 0}, "harmonics must be an integer >= 1"),
        ({"harmonics": 2.5}, "harmonics must be an integer"),
        ({"omega_f": 0.0}, "omega_f must be a finite number > 0"),
        ({"excitation": "square"}, r"excitation must be one of \['circle\+fourier', 'fourier', 'circle'\]"),
        ({"optimize_excitation": "yes"}, "optimize_excitation must be True or False"),
        ({"methods": ["phi_magic"]}, "unknown identification method 'phi_magic'"),
        ({"methods": []}, "at least one"),
        ({"controller": "nosuch"}, "unknown controller 'nosuch'; valid"),
        ({"controller_kwargs": {"order": 0}}, "order must be an integer"),
        ({"controller_kwargs": {"a": -80.0}}, "a must be a positive pole"),
        ({"controller_kwargs": {"bogus": 1}}, "bogus"),
        ({"controller": "pd", "methods": ["phi_lag_ls"]}, "no regressor-free update law"),
        ({"env_kwargs": {"qd_noise_std": -1.0}}, "qd_noise_std must be a finite .*>= 0"),
        ({"env_kwargs": {"q_noise": 0.1}}, r"unknown key\(s\) \['q_noise'\]; valid: .*q_noise_std"),
        ({"env_kwargs": {"trajectory": "circle"}}, "must not set 'trajectory'"),
        ({"env_kwargs": {"dt": 0.01}, "lowpass": LowPass(60.0)}, "Nyquist"),
        ({"lowpass": 10.0}, "lowpass must be a LowPass or None"),
        ({"x_threshold": -0.5}, "x_threshold must be a finite number > 0"),
        ({"exclude_saturated": 1}, "exclude_saturated must be True or False"),
        ({"limits": {"current_fraction": 1.5}}, r"current_fraction must be in \(0, 1\]"),
        ({"limits": {"i_max": 1.0}}, r"unknown field\(s\) \['i_max'\]; valid: \['q_min'"),
        ({"arm": "no/such/arm.toml"}, "does not exist"),
        ({"arm": {"mass2": 0.6}}, "mass2"),
        ({"seed": -1}, "seed must be an integer >= 0"),
        ({"design": "circle"}, "design must be an ExcitationDesign"),
    ],
)
def test_run_identification_validates_before_the_simulation(monkeypatch, kwargs, match) -> None:
    _no_simulation(monkeypatch)
    with pytest.raises(ValueError, match=match):
        ident.run_identification(**kwargs)


def test_a_design_that_does_not_cover_the_run_is_refused_before_the_simulation(monkeypatch) -> None:
    from eval.identification import experiment
    from eval.identification.excitation import design_excitation

    short = design_excitation(omega_f=2 * math.pi * 0.2, horizon=5.0, n_starts=1, maxiter=25, n_grid=150)
    monkeypatch.setattr(experiment, "collect_data", lambda *a, **k: (_ for _ in ()).throw(AssertionError("ran")))
    with pytest.raises(ValueError, match="exceeds its limits during the 12 s run"):
        ident.run_identification(design=short, duration=12.0)


def test_identify_warns_when_the_samples_are_too_few() -> None:
    data = _synthetic_experiment(ArmParams(), a=10.0, seconds=3.5, dt=0.05)  # 60 samples after 0.5 s, over 3 s
    with pytest.warns(ident.IdentificationWarning, match="row 1: only 60 equations for 7 unknowns"):
        res = ident.identify(data, None, ["torque_ls"], LowPass(None), transient=0.5, x_threshold=None)
    assert len(res.warnings) == 1 and "fewer than 10 per unknown" in res.warnings[0]
    assert res.to_dict()["warnings"] == res.warnings
    from eval.identification.report import _report_markdown, _report_text

    assert "WARNING: torque methods: row 1: only 60 equations" in _report_text(res)
    assert "WARNING:" in _report_markdown(res)
    # enough samples: no warning
    import warnings as _w

    with _w.catch_warnings():
        _w.simplefilter("error", ident.IdentificationWarning)
        ok = ident.identify(
            _synthetic_experiment(ArmParams(), seconds=2.0),
            None,
            ["torque_ls"],
            LowPass(None),
            transient=0.5,
            x_threshold=None,
        )
    assert ok.warnings == []


def test_identify_names_badly_conditioned_and_unidentifiable_coefficients() -> None:
    def wobble(amplitude: float):
        """Joint 1 swings; joint 2 moves by ``amplitude`` [rad] only, so cos q2 hardly changes."""

        def traj(t):
            t = np.asarray(t, dtype=np.float64)
            q = np.stack([0.8 * np.sin(2 * t) + 0.3 * np.sin(5 * t), 1.2 + amplitude * np.sin(3 * t)], axis=-1)
            qd = np.stack([1.6 * np.cos(2 * t) + 1.5 * np.cos(5 * t), 3 * amplitude * np.cos(3 * t)], axis=-1)
            qdd = np.stack([-3.2 * np.sin(2 * t) - 7.5 * np.sin(5 * t), -9 * amplitude * np.sin(3 * t)], axis=-1)
            return q, qd, qdd

        return traj

    data = _synthetic_experiment(ArmParams(), seconds=3.0, traj=wobble(1e-3))
    with pytest.warns(ident.IdentificationWarning, match="badly conditioned") as rec:
        res = ident.identify(data, None, ["torque_ls"], LowPass(None), transient=0.5, x_threshold=None)
    text = " ".join(str(w.message) for w in rec)
    assert "row 1" in text and "m11p" in text and "m11" in text, text
    assert any("badly conditioned" in w for w in res.warnings)
    # joint 2 fixed: the cos q2 columns are copies of the constant ones and its velocity columns are zero
    frozen = _synthetic_experiment(ArmParams(), seconds=3.0, traj=wobble(0.0))
    with pytest.raises(ValueError, match=r"rank deficient|not excited") as err:
        ident.identify(frozen, None, ["torque_ls"], LowPass(None), transient=0.5, x_threshold=None)
    assert "f22" in str(err.value) or "m11p" in str(err.value)


def _main_quiet(argv):
    from eval.cli import main

    return main(argv)


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--duration", "-1"], "--duration must be a finite number > 0"),
        (["--duration", "nan"], "--duration must be"),
        (["--transient", "-1"], "--transient must be a finite number >= 0"),
        (["--harmonics", "0"], "--harmonics must be an integer >= 1"),
        (["--omega-f", "0"], "--omega-f must be a finite number > 0"),
        (["--current-fraction", "1.5"], "--current-fraction must be a finite number > 0 and <= 1"),
        (["--order", "0"], "--order must be an integer >= 1"),
        (["--pole", "-80"], "--pole must be a finite number > 0"),
        (["--x-threshold", "-0.5"], "--x-threshold must be a finite number >= 0"),
        (["--cutoff", "600"], "--cutoff 600 Hz must be below the Nyquist frequency 500 Hz of the control step"),
        (["--qd-noise-std", "-0.1"], "--qd-noise-std must be a finite number >= 0"),
        (["--seed", "-3"], "--seed must be an integer >= 0"),
        (["--scenario", "nosuch"], "nosuch"),
        (["--methods", "torque_ls", "--save-method", "phi_ls"], "--save-method 'phi_ls' is not among the methods"),
        (["--methods", "phi_foo"], "--methods: unknown method 'phi_foo'"),
        (["--json", "no/such/folder/r.json"], "--json: folder"),
    ],
)
def test_cli_identify_validates_before_the_simulation(tmp_path, capsys, monkeypatch, argv, match) -> None:
    _no_simulation(monkeypatch)
    assert _main_quiet(["identify", *argv, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert re.search(match, err), err


FAST_CLI = ["--duration", "3", "--transient", "1", "--no-optimize", "--methods", "torque_ls", "--x-threshold", "0"]


def test_cli_identify_json_to_stdout_is_only_json_and_folders_are_not_reused(tmp_path, capsys) -> None:
    out = tmp_path / "run"
    assert _main_quiet(["identify", *FAST_CLI, "--out", str(out), "--json", "-"]) == 0
    captured = capsys.readouterr()
    doc = json.loads(captured.out)  # standard output is the JSON and nothing else
    assert set(doc["relative_error"]) == {"torque_ls"}
    assert "max |err| inertial" in captured.err and "wrote" in captured.err
    assert (out / "identification.json").is_file() and (out / "table1.md").is_file()
    # a second run into the same folder is refused before it starts (stale files would sit beside new ones)
    before = (out / "identification.json").read_text()
    assert _main_quiet(["identify", *FAST_CLI, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "already holds an identify run (identification.json)" in err and "new --out" in err
    assert (out / "identification.json").read_text() == before
    # an existing folder without a run is fine
    other = tmp_path / "empty"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    assert _main_quiet(["identify", *FAST_CLI, "--out", str(other)]) == 0
    assert (other / "notes.txt").read_text() == "mine"


def test_cli_identify_refuses_a_locked_folder(tmp_path, capsys, monkeypatch) -> None:
    from eval.runs import lock_output_dir

    _no_simulation(monkeypatch)
    out = tmp_path / "busy"
    out.mkdir()
    with lock_output_dir(out):
        assert _main_quiet(["identify", *FAST_CLI, "--out", str(out)]) == 2
    assert "in use by another rfac-bench process" in capsys.readouterr().err


def test_default_output_folder_has_one_name_everywhere(tmp_path, monkeypatch, capsys) -> None:
    import datetime
    from pathlib import Path

    from eval.identification.cli import DEFAULT_OUT, default_output_dir

    monkeypatch.chdir(tmp_path)
    now = datetime.datetime(2026, 1, 2, 3, 4, 5)
    assert default_output_dir("default", now) == Path("rfac-bench-runs/identify-default-20260102-030405")
    Path("rfac-bench-runs/identify-paper-noisy-20260102-030405").mkdir(parents=True)
    assert default_output_dir("paper-noisy", now) == Path("rfac-bench-runs/identify-paper-noisy-20260102-030405-2")
    assert DEFAULT_OUT == "rfac-bench-runs/identify-<arm>-<date>-<time>"
    assert _main_quiet(["identify", "--help"]) == 0
    assert DEFAULT_OUT in re.sub(r"\s+", "", capsys.readouterr().out)  # argparse may wrap at the hyphens
    docs = Path(__file__).resolve().parents[1] / "docs"
    assert DEFAULT_OUT in (docs / "identification.md").read_text()
    assert DEFAULT_OUT in (docs / "cli.md").read_text()


# ---------------------------------------------------------------------------------------------------------
# physical consistency, the constrained fit, decimation
# ---------------------------------------------------------------------------------------------------------
def test_physical_consistency_of_true_and_broken_coefficients() -> None:
    p = ArmModel().coefficients()
    c = ident.physical_consistency(p, (-2.9, 2.9))
    assert c["consistent"] and c["symmetric"] and c["min_eigenvalue"] > 0 and c["problems"] == []
    bad = p.copy()
    bad[COEFFICIENTS.index("m11p")] = 1.5 * p[0]  # M11 = m11 (1 + 1.5 cos q2) < 0 near q2 = +-pi
    bad[COEFFICIENTS.index("f22")] = -0.01
    c = ident.physical_consistency(bad, (-2.9, 2.9))
    assert not c["consistent"] and not c["mass_matrix_positive_definite"] and not c["friction_nonnegative"]
    assert re.search(r"not positive definite for q2 in \[-2.9, .*\] rad", c["problems"][0]) and abs(c["at_q2"]) > 2
    assert c["problems"][1] == "viscous friction f22 = -0.01 N m s/rad < 0"
    assert ident.physical_consistency(bad, (0.0, 0.5))["mass_matrix_positive_definite"]  # fine near q2 = 0
    with pytest.raises(ValueError, match="12 finite numbers"):
        ident.physical_consistency(p[:11])


def test_consistent_ls_enforces_the_constraints_and_is_the_constrained_optimum() -> None:
    from scipy import optimize

    from eval.identification.estimators import _base_problem

    # an arm at the edge of consistency (almost no link inertia about the centres, no hubs, no friction): noise
    # pushes the unconstrained base fit out of the physically possible set
    arm = ArmParams(I1=1e-6, I2=1e-6, rotor_inertia1=0, rotor_inertia2=0, m1=0.01, c2=0.25, viscous1=0, viscous2=0)
    q, qd, qdd = _excitation(np.random.default_rng(3), 1500)
    Y = ArmModel.regressor(q, qd, qdd)
    B = np.einsum("nij,j->ni", Y, ArmModel(arm).coefficients())
    np.testing.assert_allclose(ident.consistent_ls(Y, B), base_ls(Y, B), rtol=1e-9, atol=1e-12)  # feasible: unchanged
    Bn = B + np.random.default_rng(0).normal(size=B.shape) * 0.05
    free, fit = base_ls(Y, Bn), ident.consistent_ls(Y, Bn)
    assert not ident.physical_consistency(free)["consistent"] and ident.physical_consistency(fit)["consistent"]
    # the same problem solved directly on the base parameters (SLSQP with the constraints) is no better
    A, b, beta = _base_problem(Y, Bn, True)
    n = np.linalg.norm(A, axis=0)
    cons = [
        {"type": "ineq", "fun": lambda x: (x[0] / n[0] - x[1] / n[1]) * x[1] / n[1] - (x[2] / n[2]) ** 2},
        {"type": "ineq", "fun": lambda x: x[1:2]},
        {"type": "ineq", "fun": lambda x: x[3:5]},
    ]
    ref = optimize.minimize(lambda x: np.sum((A / n @ x - b) ** 2), beta * n, constraints=cons, method="SLSQP")
    cost = float(np.sum((A @ ArmModel.coefficients_to_base(fit) - b) ** 2))
    assert cost <= ref.fun * (1 + 1e-9), (cost, ref.fun)


def test_decimation_keeps_every_nth_step_and_is_checked_against_the_filter() -> None:
    data = _synthetic_experiment(ArmParams(), seconds=3.0)
    kw = dict(lowpass=LowPass(20.0), transient=0.5, x_threshold=None)
    full = build_regression(data, "torque", **kw)
    thin = build_regression(data, "torque", decimate=5, **kw)
    assert np.all(np.flatnonzero(thin.mask) % 5 == 0) and thin.selection["decimate"] == 5
    assert abs(int(thin.mask.sum()) - int(full.mask.sum()) / 5) <= 1
    np.testing.assert_allclose(base_ls(thin.Y, thin.B), base_ls(full.Y, full.B), rtol=1e-4)
    with pytest.raises(ValueError, match=r"decimate=20 leaves 50 Hz .* this filter allows at most 12"):
        build_regression(data, "torque", decimate=20, **kw)
    with pytest.raises(ValueError, match="needs a low-pass filter"):
        build_regression(data, "torque", LowPass(None), transient=0.5, x_threshold=None, decimate=2)
    with pytest.raises(ValueError, match="decimate must be an integer >= 1"):
        build_regression(data, "torque", decimate=0, **kw)


def test_identify_reports_consistency_and_refuses_iv_without_a_reference() -> None:
    from eval.identification.report import _report_text

    data = _synthetic_experiment(ArmParams(), seconds=2.0)
    res = ident.identify(data, None, ["torque_ls", "torque_phys"], LowPass(None), transient=0.5, x_threshold=None)
    assert all(c["consistent"] for c in res.consistency.values())
    text = _report_text(res)
    assert "physically consistent (mass matrix positive definite for q2 in [-2.9, 2.9] rad" in text
    assert re.search(r"^consistent +yes +yes$", text, re.M) and "physically consistent" in res.markdown()
    assert set(res.to_dict()["physical_consistency"]) == {"torque_ls", "torque_phys"}
    data.q_d[:] = np.nan  # a log without the reference
    with pytest.raises(ValueError, match=r"\['torque_iv'\] use the reference trajectory .* as instruments"):
        ident.identify(data, None, ["torque_iv"], LowPass(None), transient=0.5, x_threshold=None)

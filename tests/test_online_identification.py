"""Online identification in the harness (eval.identification.online): streaming LS, identifiability, agreement
with ``rfac-bench identify``, and the ``ident_*`` metric keys of every law."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

import policies
from eval.identification.estimators import per_row_ls
from eval.identification.excitation import design_excitation
from eval.identification.experiment import identify_scenario, run_identification
from eval.identification.online import OnlineIdentifier, RowNormalEquations, group_error
from eval.identification.signals import DiscreteFilter, LowPass
from eval.lockstep import run_episode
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


# -- the batched identification of lockstep batches ------------------------------------------------------------
class _ReferenceEpisode:
    """The one-episode identification as it was before :class:`BatchIdentification` (its code, verbatim, on
    :class:`OnlineIdentifier`, with the former per-row eigen-solve): the reference the batch must reproduce."""

    def __init__(self, n_steps, dt, true, transient, mode, *, param_fn=None, lag=None, record_every=10):
        self.mode, self.true, self.param_fn = mode, np.asarray(true, dtype=np.float64), param_fn
        self.record_every, self.transient = record_every, transient
        sources = ("torque",) if mode == "params" else ("phi", "phi_lag", "torque")
        self.ident = OnlineIdentifier(dt, None, lag if mode == "phi" else None, transient, 0.5, sources=sources)
        self.rel_err = np.full((n_steps, 12), np.nan)
        self._abs_true = np.where(self.true != 0, np.abs(self.true), np.nan)

    def _estimate_now(self):
        if self.mode == "params":
            return np.asarray(self.param_fn(), dtype=np.float64)
        return self.ident.eqs["phi"].quick_solve()

    def push(self, k, q, qd, tau, phi_hat):
        self.ident.push(q, qd, tau, phi_hat)
        if (k + 1) % self.record_every == 0:
            self.rel_err[k] = (self._estimate_now() - self.true) / self._abs_true

    @staticmethod
    def _solve(eq, sc, rcond=1e-3, loading=0.05, min_share=1e-3):
        from eval.identification.online import _ROWS, Solution

        p, ident, cond = np.full(12, np.nan), np.zeros(12, dtype=bool), np.full(2, np.nan)
        for row, cols in enumerate(_ROWS):
            G, h = eq.G[row], eq.h[row]
            if eq.n < len(cols):
                continue
            d = np.sqrt(np.maximum(np.diag(G), 0.0))
            live = d > 0
            excited = live & (d * sc[cols] >= min_share * math.sqrt(max(float(eq.bb[row]), 0.0)))
            if not live.any():
                cond[row] = math.inf
                continue
            ds = np.where(live, d, 1.0)
            Gs = G / ds[:, None] / ds[None, :]
            Gs[~live, :] = 0.0
            Gs[:, ~live] = 0.0
            w, V = np.linalg.eigh(Gs)
            s = np.sqrt(np.maximum(w, 0.0))
            smax = float(s[-1])
            if smax <= 0:
                cond[row] = math.inf
                continue
            cond[row] = smax / float(s[0]) if s[0] > 0 else math.inf
            good = s > rcond * smax
            ok = excited.copy()
            weak = V[:, ~good]
            if weak.size:
                ok &= ~np.any(np.abs(weak) >= loading, axis=1)
            Vg = V[:, good]
            est = (Vg @ ((Vg.T @ (h / ds)) / w[good])) / ds
            est[~ok] = np.nan
            p[cols], ident[cols] = est, ok
        return Solution(p, ident, cond, eq.n)

    def finish(self, steps, t):
        self.ident._flush()
        sc = np.abs(self.true)
        sols = {s: self._solve(e, sc) for s, e in self.ident.eqs.items()}
        rel = self.rel_err[:steps]
        if self.mode == "params":
            est, ident, cond = self._estimate_now(), sols["torque"].identifiable, sols["torque"].condition
        else:
            est, ident, cond = sols["phi"].p, sols["phi"].identifiable, sols["phi"].condition
        est = np.where(ident, est, np.nan)
        rel_final = (est - self.true) / self._abs_true
        tt = np.asarray(t)[:steps]
        rows = np.flatnonzero((tt > self.transient) & np.any(np.isfinite(rel), axis=1))
        masked = np.where(ident[None, :], rel[rows], np.nan) if rows.size else np.full((0, 12), np.nan)
        over_time = np.array([group_error(r) for r in masked]) if rows.size else np.full((0, 2), np.nan)
        out = {
            "mode": self.mode,
            "estimate": est,
            "true": self.true.copy(),
            "rel_err": rel_final,
            "identifiable": ident.copy(),
            "condition": cond.copy(),
            "group_final": group_error(rel_final),
            "group_mean": tuple(float(np.nanmean(c)) if np.any(np.isfinite(c)) else math.nan for c in over_time.T)
            if over_time.size
            else (math.nan, math.nan),
        }
        for s in ("phi_lag", "torque"):
            sol = sols.get(s)
            ok = sol is not None and self.mode == "phi"
            out[f"group_{s}"] = group_error((sol.p - self.true) / self._abs_true) if ok else (math.nan, math.nan)
        return out


DT = 1e-3
#: five episodes of one batch: lengths (not all whole blocks), transients, estimator lags (rfac m = 1, m = 2, none)
EP_LENGTHS = (2350, 1870, 2500, 2000, 950)
EP_TRANSIENTS = (1.0, 0.5, 1.2, 1.0, 0.3)


def _episodes():
    """Synthetic measured episodes: multisine motions, torques from the true model plus noise, ``phi_hat = tau -
    qdd`` plus noise; episode 3 keeps joint 2 still (rank-deficient: most coefficients not identifiable)."""
    from eval.identification.signals import estimator_lag_filter
    from rfac_gym.lumped import LumpedModel

    true = ArmModel(ArmParams()).coefficients()
    eps = []
    for i, n in enumerate(EP_LENGTHS):
        r = np.random.default_rng(i)
        t = np.arange(n + 1) * DT
        w, ph, A = r.uniform(1, 6, (3, 2)), r.uniform(0, 6, (3, 2)), r.uniform(0.1, 0.5, (3, 2))
        arg = w[None] * t[:, None, None] + ph[None]
        q, qd, qdd = (A * np.sin(arg)).sum(1), (A * w * np.cos(arg)).sum(1), -(A * w**2 * np.sin(arg)).sum(1)
        if i == 3:
            q[:, 1], qd[:, 1], qdd[:, 1] = 0.7, 0.0, 0.0
        tau = np.einsum("nij,j->ni", LumpedModel.regressor(q[1:], qd[1:], qdd[1:]), true) + 0.01 * r.normal(size=(n, 2))
        phi_hat = tau - qdd[1:] + 0.05 * r.normal(size=(n, 2))
        params = true * (1 + 0.5 * np.exp(-np.arange(n)[:, None] * DT) * r.normal(size=(1, 12)))
        eps.append((q + 1e-4 * r.normal(size=q.shape), qd + 1e-3 * r.normal(size=qd.shape), tau, phi_hat, params))
    lags = [estimator_lag_filter([80.0], DT), estimator_lag_filter([900.0, 60.0], DT), None]
    lags += [estimator_lag_filter([40.0], DT), None]
    return true, eps, lags


def _batch_run(mode, true, eps, lags, idx, sizes=(37, 163, 1, 99, 300), lens=None, lowpass=None):
    """Episodes ``idx`` through one BatchIdentification, fed in uneven blocks, each ended at its own length (``lens``:
    other lengths, at most the episodes' own)."""
    from eval.identification.online import BatchIdentification

    lens = [EP_LENGTHS[i] for i in idx] if lens is None else list(lens)
    T = max(lens)
    E = len(idx)
    arr = {k: np.zeros((T + (k in "qv"), E, 12 if k == "p" else 2)) for k in "qvtfp"}
    for j, i in enumerate(idx):
        q, qd, tau, ph, par = eps[i]
        n = lens[j]
        arr["q"][: n + 1, j], arr["v"][: n + 1, j], arr["t"][:n, j], arr["f"][:n, j], arr["p"][:n, j] = (
            q[: n + 1],
            qd[: n + 1],
            tau[:n],
            ph[:n],
            par[:n],
        )
    b = BatchIdentification(
        lens,
        DT,
        np.tile(true, (E, 1)),
        [EP_TRANSIENTS[i] for i in idx],
        mode,
        lags=[lags[i] for i in idx],
        lowpass=lowpass,
    )
    b.start(arr["q"][0], arr["v"][0])
    k = j = 0
    while k < T:
        m = min(sizes[j % len(sizes)], T - k)
        j += 1
        for e, n in enumerate(lens):  # an episode that ends within the block: said before the block is pushed
            if k < n <= k + m:
                b.end([e], n)
                b.final_params[e] = arr["p"][n - 1, e]
        b.push_block(
            arr["q"][k + 1 : k + m + 1],
            arr["v"][k + 1 : k + m + 1],
            arr["t"][k : k + m],
            arr["f"][k : k + m],
            arr["p"][k : k + m] if mode == "params" else None,
        )
        k += m
    b.close()
    return b


def _assert_summary_equal(ref, got, rtol=1e-12):
    assert set(ref) == set(got) and ref["mode"] == got["mode"]
    for key in ref:
        if key != "mode":
            np.testing.assert_allclose(
                np.array(got[key], float), np.array(ref[key], float), rtol=rtol, atol=0, err_msg=key
            )


@pytest.mark.parametrize("mode", ["phi", "params"])
@pytest.mark.parametrize("lfilter_groups", [8, 0])  # scipy's lfilter per distinct lag filter, or the recursion
def test_batch_identification_equals_separate_episodes(mode, lfilter_groups, monkeypatch) -> None:
    """One BatchIdentification of five episodes (other lengths, ends, transients, lags, a rank-deficient one) gives
    each episode's summary and recorded history of the former one-episode identification (to 1e-12; in fact
    bitwise), and an episode's numbers do not depend on the batch it is in (bitwise)."""
    import eval.identification.online as online

    monkeypatch.setattr(online, "_LFILTER_GROUPS", lfilter_groups)
    true, eps, lags = _episodes()
    b = _batch_run(mode, true, eps, lags, list(range(5)))
    for i, n in enumerate(EP_LENGTHS):
        q, qd, tau, ph, par = eps[i]
        k_now = [0]
        ref = _ReferenceEpisode(n, DT, true, EP_TRANSIENTS[i], mode, param_fn=lambda: par[k_now[0]], lag=lags[i])
        ref.ident.start(q[0], qd[0])
        for k in range(n):
            k_now[0] = k
            ref.push(k, q[k + 1], qd[k + 1], tau[k], ph[k])
        t = np.arange(1, n + 1) * DT
        want = ref.finish(n, t)
        got = b.summary(i, n, t)
        _assert_summary_equal(want, got)
        np.testing.assert_allclose(b.rel_err_of(i)[:n], ref.rel_err[:n], rtol=1e-12, atol=0)
        assert np.isfinite(ref.rel_err).any()
        alone = _batch_run(mode, true, eps, lags, [i])  # the same episode in a batch of one
        np.testing.assert_array_equal(alone.rel_err_of(0), b.rel_err_of(i))
        _assert_summary_equal(alone.summary(0, n, t), got, rtol=0)
    ident = [b.summary(i, n, np.arange(1, n + 1) * DT)["identifiable"].sum() for i, n in enumerate(EP_LENGTHS)]
    assert ident[3] < 6 and min(ident[:3]) >= 9  # the still joint leaves most of row 2 undetermined


def test_episode_identification_is_a_batch_of_one() -> None:
    """EpisodeIdentification (run_episode's) is the one-episode view of BatchIdentification: same numbers."""
    from eval.identification.online import EpisodeIdentification

    true, eps, lags = _episodes()
    q, qd, tau, ph, _ = eps[0]
    n = EP_LENGTHS[0]
    one = EpisodeIdentification(n, DT, true, EP_TRANSIENTS[0], "phi", lag=lags[0])
    one.start(q[0], qd[0])
    for k in range(n):
        one.push(k, q[k + 1], qd[k + 1], tau[k], ph[k])
    t = np.arange(1, n + 1) * DT
    got = one.finish(n, t)
    b = _batch_run("phi", true, eps, lags, [0, 2])
    _assert_summary_equal(b.summary(0, n, t), got, rtol=0)
    np.testing.assert_array_equal(one.rel_err, b.rel_err_of(0))
    view = b.episode(0)
    assert view.mode == "phi" and np.array_equal(view.true, true)
    with pytest.raises(TypeError, match="BatchIdentification"):
        view.push(0, q[1], qd[1], tau[0], ph[0])


@pytest.mark.parametrize("cutoff", [None, 100.0, 20.0])  # edge 0 and 30 steps (< one block of 100), and 150
def test_batch_identification_partial_last_block_and_shared_lags(cutoff) -> None:
    """A batch whose last block is partial (the longest episode ends 1 step into it) and whose low-pass edge is
    shorter than a block (so samples of that block are accumulated), with one lag filter shared by episodes that
    are not neighbours: every episode's numbers are bitwise those of the episode alone."""
    true, eps, lags = _episodes()
    idx, lens = [0, 2, 0], [1801, 2250, 2301]  # episodes 0 and 2 share episode 0's lag; episode 1 has none
    lp = LowPass(cutoff, causal=True)
    b = _batch_run("phi", true, eps, lags, idx, lens=lens, lowpass=lp)
    for j, (i, n) in enumerate(zip(idx, lens)):
        alone = _batch_run("phi", true, eps, lags, [i], lens=[n], lowpass=lp)
        t = np.arange(1, n + 1) * DT
        np.testing.assert_array_equal(alone.rel_err_of(0), b.rel_err_of(j))
        _assert_summary_equal(alone.summary(0, n, t), b.summary(j, n, t), rtol=0)
        for src in alone.sources:  # (an episode without a lag has no phi_lag source alone)
            np.testing.assert_array_equal(alone.solution(src, 0).p, b.solution(src, j).p)
    assert b.solution("phi", 2).samples > b.solution("phi", 0).samples > 0


def test_packed_regressor_rows_is_packed_regressor() -> None:
    """The time-last regressor of the batch identification is bitwise rfac_gym.lumped.packed_regressor."""
    from eval.identification.online import _packed_regressor_rows
    from rfac_gym.lumped import packed_regressor

    r = np.random.default_rng(3)
    q2, qd, qdd = r.normal(size=(4, 37)), r.normal(size=(4, 37, 2)) * 3, r.normal(size=(4, 37, 2)) * 10
    out = np.empty((4, 12, 37))
    _packed_regressor_rows(q2, qd[..., 0], qd[..., 1], qdd.transpose(0, 2, 1), out)
    want = packed_regressor(np.cos(q2), np.sin(q2), qd, qd, qdd)
    np.testing.assert_array_equal(out.transpose(0, 2, 1), want)

"""Figures of the paper's Section V from recorded traces (matplotlib, headless Agg; imported lazily).

* :func:`plot_policy` - one figure per policy in the layout of the paper's Fig. 4-7: per joint (rows) the true
  ``phi = tau - qdd`` against the controller's estimate (Fig. 4-7 a, c), joint angle and velocity against the
  reference (Fig. 4-7 b, d), and the motor current with its limits.
* :func:`plot_phi_tilde` - Fig. 8: ``phi_tilde = phi_hat - phi`` of joint 1 for every policy that has an
  estimate (linear, and a moving RMS on a log scale that shows convergence).
* :func:`plot_paths` - Fig. 9: end-effector path against the desired circle, one panel per policy.
* :func:`plot_errors` - Cartesian error norm of every policy over time (log scale).

:func:`plot_results` draws all of them for a :class:`eval.results.Results`, read through its attributes only:
this module imports no other module of :mod:`eval`, so ``Results.plot`` can import it. Nothing here touches
pyplot's global state: figures are ``matplotlib.figure.Figure`` objects saved through the Agg canvas, so this
is safe in worker processes and on machines without a display.
"""

from __future__ import annotations

import io
import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rfac_gym.io import atomic_write_bytes

__all__ = ["plot_results", "plot_policy", "plot_phi_tilde", "plot_paths", "plot_errors", "moving_rms"]


def _figure(figsize: tuple[float, float], **adjust: float) -> Any:
    # fixed margins (subplots_adjust) instead of constrained layout: the figures save about 2x faster
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    fig.subplots_adjust(**adjust)
    return fig


#: tab10 without its grey (the desired path is drawn in black/grey).
_PALETTE = (
    "#1f77b4",
    "#ff7f0e",
    "#2ca02c",
    "#d62728",
    "#9467bd",
    "#8c564b",
    "#e377c2",
    "#bcbd22",
    "#17becf",
    "#000080",
    "#808000",
    "#800000",
)


def _color(i: int) -> Any:
    return _PALETTE[i % len(_PALETTE)]


def _save(fig: Any, path: Path, dpi: int) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format=path.suffix[1:], dpi=dpi)
    atomic_write_bytes(path, buf.getvalue())
    return str(path)


def _fname(label: str) -> str:
    return re.sub(r"[^A-Za-z0-9._=-]+", "_", label).strip("._") or "policy"


def moving_rms(x: np.ndarray, n: int) -> np.ndarray:
    """Centred moving RMS of ``x`` over ``n`` samples (NaN-aware, same length as ``x``)."""
    x = np.asarray(x, dtype=np.float64)
    n = max(1, int(n))
    sq = np.where(np.isnan(x), 0.0, x * x)
    ok = (~np.isnan(x)).astype(np.float64)
    k = np.ones(n)
    num = np.convolve(sq, k, mode="same")
    den = np.convolve(ok, k, mode="same")
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.sqrt(num / den)


def _transient_line(ax: Any, trace: Any) -> None:
    tr = trace.meta.get("transient")
    if tr is not None and math.isfinite(tr) and tr < float(trace.t[-1]):
        ax.axvline(tr, color="0.6", lw=0.8, ls=":", zorder=0)


def plot_policy(trace: Any, label: str, scenario_name: str = "", path: Path | None = None, dpi: int = 110) -> Any:
    """Fig. 4-7 layout for one policy; rows: joint 1 and 2; columns: model term, angle, velocity, current.

    Returns the figure (and saves it when ``path`` is given).
    """
    fig = _figure((16.0, 6.6), left=0.045, right=0.99, bottom=0.08, top=0.89, wspace=0.3, hspace=0.28)
    axs = fig.subplots(2, 4, sharex=True)
    t = trace.t
    has_est = bool(np.any(np.isfinite(trace.phi_hat)))
    ref = trace.data.get("model_term_ref")
    has_ref = ref is not None and bool(np.any(np.isfinite(ref))) and bool(np.any(np.isfinite(trace.model_term)))
    imax = np.asarray(trace.meta.get("i_max", [np.nan, np.nan]), dtype=float)
    letters = ("a", "c")
    for j in range(2):
        ax = axs[j, 0]
        if has_ref:  # the paper's Fig. 4-6 a, c: the law's own model term, real (true model) vs estimated
            real, est = trace.model_term_ref[:, j], trace.model_term[:, j]
            ax.plot(t, real, color="k", lw=1.0, label="real (true model)")
            ax.plot(t, est, color="tab:red", lw=1.0, ls="--", label="estimated")
        else:  # Fig. 7 a, c: phi and its estimate
            real, est = trace.phi[:, j], trace.phi_hat[:, j]
            ax.plot(t, real, color="k", lw=1.0, label=r"true $\phi = \tau - \ddot q$")
            if has_est:
                ax.plot(t, est, color="tab:red", lw=1.0, ls="--", label=r"estimate $\hat\phi$")
            else:
                ax.text(0.5, 0.92, "no model estimate", transform=ax.transAxes, ha="center", va="top", color="tab:red")
        ax.set_ylabel(f"joint {j + 1} [N m]")
        ax.set_title(f"({letters[j]}) model term, joint {j + 1}", fontsize=10, y=1.0)
        # the start-up transient dwarfs the steady state: zoom the y axis on the after-transient window
        tr = trace.meta.get("transient", 0.0) or 0.0
        sel = t > tr
        if np.any(sel):
            vals = np.concatenate([real[sel], est[sel]])
            vals = vals[np.isfinite(vals)]
            lo, hi = float(np.min(vals)), float(np.max(vals))
            pad = 0.15 * (hi - lo) + 1e-3
            ax.set_ylim(lo - pad, hi + pad)
        ax.legend(loc="lower right", fontsize=8)

        ax = axs[j, 1]
        ax.plot(t, trace.q_d[:, j], color="k", lw=1.0, label=r"reference $q_d$")
        ax.plot(t, trace.q[:, j], color="tab:blue", lw=1.0, ls="--", label=r"$q$")
        ax.set_ylabel(f"q{j + 1} [rad]")
        ax.set_title(f"({'bd'[j]}) joint {j + 1} angle", fontsize=10, y=1.0)
        ax.legend(loc="lower right", fontsize=8)

        ax = axs[j, 2]
        ax.plot(t, trace.qd_d[:, j], color="k", lw=1.0, label=r"reference $\dot q_d$")
        ax.plot(t, trace.qd[:, j], color="tab:blue", lw=1.0, ls="--", label=r"$\dot q$")
        ax.set_ylabel(f"dq{j + 1}/dt [rad/s]")
        ax.set_title(f"({'bd'[j]}) joint {j + 1} velocity", fontsize=10, y=1.0)
        ax.legend(loc="lower right", fontsize=8)

        ax = axs[j, 3]
        ax.plot(t, trace.current[:, j], color="tab:green", lw=1.0, label="current")
        if math.isfinite(imax[j]):
            for s in (1, -1):
                ax.axhline(
                    s * imax[j], color="tab:red", lw=0.9, ls="--", label=r"limit $\pm i_{max}$" if s == 1 else None
                )
        sat = float(np.mean(trace.saturated[:, j])) * 100
        ax.set_ylabel(f"i{j + 1} [A]")
        ax.set_title(f"motor {j + 1} current (saturated {sat:.1f} % of steps)", fontsize=10, y=1.0)
        ax.legend(loc="lower right", fontsize=8)
        for a in axs[j]:
            _transient_line(a, trace)
            a.grid(alpha=0.3)
    for a in axs[1]:
        a.set_xlabel("t [s]")
    fig.suptitle(
        f"{label}"
        + (f" on '{scenario_name}'" if scenario_name else "")
        + " (cf. paper Fig. 4-7; dotted line: end of transient)",
        fontsize=12,
    )
    if path is not None:
        _save(fig, path, dpi)
    return fig


def plot_phi_tilde(
    traces: Sequence[tuple[str, Any]],
    joint: int = 0,
    scenario_name: str = "",
    path: Path | None = None,
    dpi: int = 110,
    colors: dict[str, Any] | None = None,
) -> Any:
    """Fig. 8: ``phi_tilde = phi_hat - phi`` [N m] of one joint for every policy with an estimate."""
    fig = _figure((11.0, 9.5), left=0.09, right=0.98, bottom=0.06, top=0.95, hspace=0.2)
    ax1, ax2, ax3 = fig.subplots(3, 1, sharex=True)
    shown, missing = 0, []
    for i, (label, tr) in enumerate(traces):
        tilde = tr.phi_hat[:, joint] - tr.phi[:, joint]
        c = (colors or {}).get(label, _color(i))
        win = max(1, int(round(0.05 / float(tr.meta.get("dt", 0.001)))))
        mt = tr.data.get("model_term")
        if mt is not None and np.any(np.isfinite(mt[:, joint])):
            ref = tr.data.get("model_term_ref")
            own = tilde if ref is None else np.where(np.isnan(ref[:, joint]), tilde, mt[:, joint] - ref[:, joint])
            ax3.semilogy(tr.t, moving_rms(own, win), color=c, lw=1.1, label=label)
        if not np.any(np.isfinite(tilde)):
            missing.append(label)
            continue
        ax1.plot(tr.t, tilde, color=c, lw=0.9, label=label)
        ax2.semilogy(tr.t, moving_rms(tilde, win), color=c, lw=1.1, label=label)
        shown += 1
    if shown:
        t0 = traces[0][1]
        for a in (ax1, ax2, ax3):
            _transient_line(a, t0)
        tr_s = t0.meta.get("transient", 0.0) or 0.0
        # y range: twice the median over policies of their 99th percentile |phi_tilde| after the transient,
        # so one badly-matched law does not flatten the others (the log panel below shows everything)
        p99 = []
        for _, tr in traces:
            v = np.abs(tr.phi_hat[:, joint] - tr.phi[:, joint])[tr.t > tr_s]
            v = v[np.isfinite(v)]
            if v.size:
                p99.append(float(np.percentile(v, 99)))
        if p99:
            lim = 2.0 * float(np.median(p99)) + 1e-6
            ax1.set_ylim(-lim, lim)
            clipped = [
                lb for (lb, tr), q in zip([x for x in traces if np.any(np.isfinite(x[1].phi_hat))], p99) if q > lim
            ]
            if clipped:
                ax1.text(
                    0.01,
                    0.04,
                    f"y clipped at ±{lim:.2g} N m (see the RMS panel): " + ", ".join(clipped),
                    transform=ax1.transAxes,
                    fontsize=8,
                    color="0.2",
                    bbox={"facecolor": "white", "edgecolor": "0.7", "alpha": 0.9},
                )
        ax1.legend(loc="upper right", fontsize=8, ncol=2)
    ax1.axhline(0.0, color="k", lw=0.6)
    ax1.set_ylabel(rf"$\tilde\phi_{joint + 1} = \hat\phi_{joint + 1} - \phi_{joint + 1}$ [N m]")
    ax1.set_title(
        f"Fig. 8: model mismatch of joint {joint + 1}"
        + (f" on '{scenario_name}'" if scenario_name else "")
        + " (cf. paper Fig. 8)",
        fontsize=11,
        y=1.0,
    )
    ax2.set_ylabel(rf"RMS of $\tilde\phi_{joint + 1}$ over 50 ms [N m]")
    ax3.set_ylabel("RMS over 50 ms [N m]")
    ax3.set_title(
        f"each law's own model-term mismatch, joint {joint + 1} (paper's Fig. 8 quantity: "
        r"$Y\tilde p$, $W^TZ$ error, $\tilde\phi$)",
        fontsize=10,
        y=1.0,
    )
    ax3.set_xlabel("t [s]")
    if missing:
        ax2.text(
            0.01, 0.02, "no model estimate: " + ", ".join(missing), transform=ax2.transAxes, fontsize=8, color="0.3"
        )
    for a in (ax1, ax2, ax3):
        a.grid(alpha=0.3, which="both")
    if path is not None:
        _save(fig, path, dpi)
    return fig


def plot_paths(
    traces: Sequence[tuple[str, Any]],
    scenario_name: str = "",
    path: Path | None = None,
    dpi: int = 110,
    colors: dict[str, Any] | None = None,
) -> Any:
    """Fig. 9: end-effector path [m] against the desired path, one panel per policy."""
    n = max(1, len(traces))
    ncols = min(4, n)
    nrows = math.ceil(n / ncols)
    fig = _figure(
        (3.6 * ncols + 0.4, 3.6 * nrows + 0.6),
        left=0.07,
        right=0.98,
        bottom=0.5 / (3.6 * nrows + 0.6),
        top=1 - 0.75 / (3.6 * nrows + 0.6),
        wspace=0.35,
        hspace=0.45,
    )
    axs = np.atleast_1d(fig.subplots(nrows, ncols, squeeze=False)).reshape(-1)
    for i, (label, tr) in enumerate(traces):
        ax = axs[i]
        ee0 = np.asarray(tr.meta.get("ee0", tr.ee[0]), dtype=float)
        ax.plot(tr.ee_d[:, 0], tr.ee_d[:, 1], color="k", lw=1.0, ls="--", label="desired")
        ax.plot(
            np.r_[ee0[0], tr.ee[:, 0]],
            np.r_[ee0[1], tr.ee[:, 1]],
            color=(colors or {}).get(label, _color(i)),
            lw=1.0,
            label="end effector",
        )
        ax.plot([ee0[0]], [ee0[1]], "o", color="tab:red", ms=4, label="start")
        ax.set_aspect("equal", adjustable="datalim")
        tr_s = tr.meta.get("transient", 0.0) or 0.0
        sel = tr.t > tr_s
        rms_txt = (
            f" (RMS {1e3 * np.sqrt(np.mean(tr.ee_error[sel] ** 2)):.3g} mm after t = {tr_s:.2f} s)"
            if np.any(sel)
            else ""
        )
        ax.set_title(label + rms_txt, fontsize=9, y=1.0)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.grid(alpha=0.3)
        if i == 0:
            ax.legend(loc="lower left", fontsize=7)
    for ax in axs[len(traces) :]:
        ax.set_visible(False)
    fig.suptitle(
        "Fig. 9: end-effector path against the desired circle"  # placed above the panel titles
        + (f" on '{scenario_name}'" if scenario_name else ""),
        fontsize=12,
    )
    if path is not None:
        _save(fig, path, dpi)
    return fig


def plot_errors(
    traces: Sequence[tuple[str, Any]],
    scenario_name: str = "",
    path: Path | None = None,
    dpi: int = 110,
    colors: dict[str, Any] | None = None,
) -> Any:
    """Cartesian tracking error norm [mm] of every policy over time (log scale)."""
    fig = _figure((11.0, 4.8), left=0.08, right=0.98, bottom=0.11, top=0.92)
    ax = fig.subplots()
    for i, (label, tr) in enumerate(traces):
        ax.semilogy(
            tr.t, np.maximum(1e3 * tr.ee_error, 1e-6), color=(colors or {}).get(label, _color(i)), lw=0.9, label=label
        )
    if traces:
        _transient_line(ax, traces[0][1])
    ax.set_xlabel("t [s]")
    ax.set_ylabel("end-effector error |x - x_d| [mm]")
    ax.set_title("Cartesian tracking error" + (f" on '{scenario_name}'" if scenario_name else ""), fontsize=11, y=1.0)
    ax.grid(alpha=0.3, which="both")
    ax.legend(loc="upper right", fontsize=8, ncol=2)
    if path is not None:
        _save(fig, path, dpi)
    return fig


def plot_identification(
    traces: Sequence[tuple[str, Any]],
    scenario_name: str = "",
    path: Path | None = None,
    dpi: int = 110,
    colors: dict[str, Any] | None = None,
) -> Any:
    """Convergence of the identified coefficients per law: the worst ``|relative error|`` over the inertial
    (solid) and the viscous (dashed) coefficients over time (log scale), from ``Trace.ident_rel_err`` (recorded
    every 10 ms by the harness, :mod:`eval.identification.online`; coefficients the episode does not identify,
    ``meta["ident_identifiable"]`` when present, are left out). Laws that identify nothing are not drawn."""
    from eval.identification.estimators import INERTIAL, VISCOUS
    from rfac_gym.lumped import COEFFICIENTS

    fig = _figure((11.0, 4.8), left=0.08, right=0.98, bottom=0.11, top=0.92)
    ax = fig.subplots()
    gi = [COEFFICIENTS.index(c) for c in INERTIAL]
    gv = [COEFFICIENTS.index(c) for c in VISCOUS]
    drawn = 0
    for i, (label, tr) in enumerate(traces):
        rel = tr.data.get("ident_rel_err")
        if rel is None:
            continue
        rel = np.abs(np.asarray(rel, dtype=np.float64))
        keep = np.flatnonzero(np.any(np.isfinite(rel), axis=1))
        if not keep.size:
            continue
        ok = tr.meta.get("ident_identifiable")
        if ok is not None:
            rel = np.where(np.asarray(ok, dtype=bool)[None, :], rel, np.nan)
        t = np.asarray(tr.t)[keep]
        color = (colors or {}).get(label, _color(i))
        for idx, style, suffix in ((gi, "-", "inertial"), (gv, "--", "viscous")):
            block = rel[keep][:, idx]
            worst = np.fmax.reduce(block, axis=1)  # NaN only where no coefficient of the group is identified
            ax.semilogy(t, np.maximum(worst, 1e-6), style, color=color, lw=0.9, label=f"{label} ({suffix})")
        drawn += 1
    if traces:
        _transient_line(ax, traces[0][1])
    ax.set_xlabel("t [s]")
    ax.set_ylabel("worst |relative error| of the estimate [-]")
    ax.set_title(
        "Identification: estimate convergence (inertial solid, viscous dashed)"
        + (f" on '{scenario_name}'" if scenario_name else ""),
        fontsize=11,
        y=1.0,
    )
    ax.grid(alpha=0.3, which="both")
    if drawn:
        ax.legend(loc="upper right", fontsize=7, ncol=2)
    if path is not None:
        _save(fig, path, dpi)
    return fig


def _policy_figure(trace: Any, label: str, scenario_name: str, path: Path, dpi: int) -> str:
    return _save(plot_policy(trace, label, scenario_name), path, dpi)


def plot_results(
    results: Any, folder: Path, policies: Sequence[str] | None = None, fmt: str = "png", dpi: int = 110, jobs: int = 1
) -> list[str]:
    """Draw the whole figure set for ``results`` into ``folder``; returns the file paths.

    Files: ``fig8_phi_tilde_joint1.<fmt>``, ``fig9_paths.<fmt>``, ``ee_error.<fmt>``, ``identification.<fmt>``
    (when a law identifies, :func:`plot_identification`) and, per policy,
    ``<policy>_fig4-7.<fmt>``. The first seed of every policy is drawn (the first seed that has a trace, when
    only some episodes kept theirs). With ``jobs > 1`` the per-policy
    figures are drawn in parallel processes.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    wanted = list(policies) if policies is not None else results.names
    traces = []
    for pr in results.policies:
        if pr.policy not in wanted or not pr.episodes:
            continue
        for ep in sorted(pr.episodes, key=lambda e: e.seed):  # the first seed that has a trace
            tr = ep.get_trace()
            if tr is not None:
                traces.append((pr.policy, tr))
                break
    if not traces:
        return []
    colors = {label: _color(i) for i, (label, _) in enumerate(traces)}
    name = results.scenario.get("name", "")
    written = [
        _save(plot_phi_tilde(traces, 0, name, colors=colors), folder / f"fig8_phi_tilde_joint1.{fmt}", dpi),
        _save(plot_paths(traces, name, colors=colors), folder / f"fig9_paths.{fmt}", dpi),
        _save(plot_errors(traces, name, colors=colors), folder / f"ee_error.{fmt}", dpi),
    ]
    if any("ident_rel_err" in tr.data for _, tr in traces):
        written.append(_save(plot_identification(traces, name, colors=colors), folder / f"identification.{fmt}", dpi))
    jobs_ = [(tr, label, name, folder / f"{_fname(label)}_fig4-7.{fmt}", dpi) for label, tr in traces]
    if jobs > 1 and len(jobs_) > 1:
        import concurrent.futures as cf

        with cf.ProcessPoolExecutor(max_workers=min(jobs, len(jobs_))) as pool:
            written += list(pool.map(_policy_figure, *zip(*jobs_)))
    else:
        written += [_policy_figure(*j) for j in jobs_]
    return written

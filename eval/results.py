"""Result objects of the harness: per-step traces, per-episode metrics, aggregation and every output format.

* :class:`Trace`: the arrays recorded during one episode (saved as ``.npz``).
* :class:`EpisodeResult`: metrics of one (policy, seed) episode, with its trace (in memory or on disk).
* :class:`PolicyResult`: all episodes of one policy, aggregated over seeds (mean, 95 % interval, worst case).
* :class:`Results`: the scenario and every policy: ``.to_json()``, ``.to_csv()``, ``.table()`` (tidy rows),
  ``.to_markdown()``, ``.format_table()``, ``.plot()``, ``.save(folder)`` and :meth:`Results.load`.

JSON schema (``schema = "rfac-bench/1"``)::

    {"schema": "rfac-bench/1",
     "scenario": {... resolved scenario ...},
     "seeds": [0, ...],
     "results": [{"policy": NAME,
                  "metrics": {KEY: mean over seeds, ...},       # the keys of eval.metrics.METRICS
                  "interval95": {KEY: [low, high] | None},      # per joint: [[lo, hi], [lo, hi]]
                  "worst": {KEY: max over seeds},
                  "n_episodes": N, "failed_seeds": [...],
                  "episodes": [{"seed": S, "metrics": {...}, "steps": T, "wall_s": W}, ...]}, ...],
     "units": {KEY: unit}}

Undefined values (a law without a model estimate has no phi-tilde) are ``null``.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rfac_gym.io import atomic_write_bytes as _atomic_write_bytes
from rfac_gym.io import atomic_write_text as _atomic_write_text
from rfac_gym.io import to_jsonable as _to_jsonable

from . import runs
from .metrics import METRIC_UNITS, METRICS, aggregate
from .tables import ReportError, Run, markdown_table, number

__all__ = [
    "SCHEMA",
    "TRACE_FIELDS",
    "FIGURE_FIELDS",
    "Trace",
    "EpisodeResult",
    "PolicyResult",
    "Results",
]

SCHEMA = "rfac-bench/1"

#: Per-step arrays of a trace: name -> (shape per step, unit, meaning). Row ``k`` is control step ``k``.
TRACE_FIELDS: dict[str, tuple[tuple[int, ...], str, str]] = {
    "t": ((), "s", "time after the step"),
    "q": ((2,), "rad", "true joint angles after the step"),
    "qd": ((2,), "rad/s", "true joint velocities after the step"),
    "q_d": ((2,), "rad", "desired joint angles at t"),
    "qd_d": ((2,), "rad/s", "desired joint velocities at t"),
    "ee": ((2,), "m", "end-effector position"),
    "ee_d": ((2,), "m", "desired end-effector position"),
    "ee_error": ((), "m", "Cartesian error norm"),
    "q_error": ((2,), "rad", "q - q_d"),
    "action": ((2,), "-", "policy output (normalised current command)"),
    "tau": ((2,), "N m", "applied joint torque"),
    "current": ((2,), "A", "applied motor current"),
    "saturated": ((2,), "-", "current limit reached"),
    "phi": ((2,), "N m", "true phi = tau - qdd (eq. 19)"),
    "phi_hat": ((2,), "N m", "controller's estimate of phi (NaN: none)"),
    "model_term": ((2,), "N m", "controller's estimated model term of Fig. 4-7 a, c (NaN: none)"),
    "model_term_ref": (
        (2,),
        "N m",
        "the same model term with the true model: the 'real' curve of Fig. 4-7 a, c "
        "(NaN: the law's model term estimates phi itself)",
    ),
    "tau_cmd": ((2,), "N m", "controller's torque command before saturation (NaN: unknown)"),
    "tau_disturbance": ((2,), "N m", "external disturbance torque"),
    "reward": ((), "-", "env reward"),
    "compute_s": ((), "s", "wall time of the predict call"),
    "ident_rel_err": (
        (12,),
        "-",
        "signed relative error of the identified coefficients (order of rfac_gym.COEFFICIENTS), recorded every "
        "10 ms (NaN between, and where not identifiable); only for laws that identify (eval.identification.online)",
    ),
}


#: The fields the figures draw (:mod:`eval.plots`): what a *light* trace (``Trace.to_npz_bytes(light=True)``, the
#: default of ``rfac-bench compare``) keeps, as float32 (``t`` stays float64).
FIGURE_FIELDS: tuple[str, ...] = (
    "t",
    "q",
    "qd",
    "q_d",
    "qd_d",
    "ee",
    "ee_d",
    "ee_error",
    "current",
    "saturated",
    "phi",
    "phi_hat",
    "model_term",
    "model_term_ref",
    "ident_rel_err",
)


def _nan_from_json(value: Any) -> Any:
    if value is None:
        return math.nan
    if isinstance(value, list):
        return [_nan_from_json(v) for v in value]
    return value


@dataclass
class Trace:
    """Arrays recorded during one episode (see :data:`TRACE_FIELDS`), plus constants of the run.

    Attributes:
        data: field name -> array of shape ``(T, ...)``.
        meta: constants: ``i_max`` [A], ``tau_max`` [N m], ``dt`` [s], ``period`` [s] or None, ``q0`` [rad],
            ``ee0`` [m] (initial state), ``diverged``, ``center``/``radius`` of the circle if any.
    """

    data: dict[str, NDArray[Any]]
    meta: dict[str, Any] = field(default_factory=dict)

    def __getattr__(self, name: str) -> NDArray[Any]:
        data = self.__dict__.get("data", {})
        if name in data:
            return data[name]
        raise AttributeError(name)

    def __len__(self) -> int:
        return int(self.data["t"].shape[0])

    def to_npz_bytes(self, light: bool = False) -> bytes:
        """The trace as compressed ``.npz`` bytes (plain arrays, no pickle; ``__meta__`` is JSON text).

        ``light=True`` keeps only :data:`FIGURE_FIELDS`, stored as float32 (``t`` as float64): about a third of
        the full float64 trace, enough to redraw every figure; metrics are always computed from the full
        float64 arrays before saving. The meta records which (``"stored": "light"`` or ``"full"``).
        """
        if light:
            data = {
                k: (v.astype(np.float32) if v.dtype == np.float64 and k != "t" else v)
                for k, v in self.data.items()
                if k in FIGURE_FIELDS
            }
        else:
            data = dict(self.data)
        meta = {**self.meta, "stored": "light" if light else "full"}
        buf = io.BytesIO()
        # numpy stubs: a **dict of arrays could also fill the bool allow_pickle keyword
        np.savez_compressed(buf, **data, __meta__=np.array(json.dumps(_to_jsonable(meta))))  # type: ignore[arg-type]
        return buf.getvalue()

    def save(self, path: Path, light: bool = False) -> None:
        """Write as a compressed ``.npz`` (atomically); see :meth:`to_npz_bytes` for ``light``."""
        _atomic_write_bytes(Path(path), self.to_npz_bytes(light=light))

    @classmethod
    def load(cls, path: Path) -> Trace:
        with np.load(Path(path), allow_pickle=False) as z:
            data = {k: z[k] for k in z.files if k != "__meta__"}
            meta = json.loads(str(z["__meta__"])) if "__meta__" in z.files else {}
        return cls(data=data, meta=meta)


@dataclass
class EpisodeResult:
    """One episode: a policy on the scenario with one seed.

    Attributes:
        policy: the policy's label (name, ``name:key=value``, or agent path).
        seed: the env seed.
        metrics: see :mod:`eval.metrics` (NaN where undefined).
        steps: control steps run.
        wall_s: wall time of the episode [s].
        trace: the recorded arrays, or None if not kept.
        trace_path: where the trace was saved, if it was.
    """

    policy: str
    seed: int
    metrics: dict[str, Any]
    steps: int = 0
    wall_s: float = math.nan
    trace: Trace | None = None
    trace_path: str | None = None

    def get_trace(self) -> Trace | None:
        """The trace, loaded from disk on first use if it was saved."""
        if self.trace is None and self.trace_path and Path(self.trace_path).is_file():
            self.trace = Trace.load(Path(self.trace_path))
        return self.trace

    def to_dict(self) -> dict[str, Any]:
        return _to_jsonable({"seed": self.seed, "metrics": self.metrics, "steps": self.steps, "wall_s": self.wall_s})


@dataclass
class PolicyResult:
    """All episodes of one policy, and their aggregate over seeds (:func:`eval.metrics.aggregate`)."""

    policy: str
    episodes: list[EpisodeResult]
    failed_seeds: list[int] = field(default_factory=list)
    #: the aggregate as a results file holds it (:meth:`Results.from_dict`), or None: computed from the episodes.
    #: (A file writes an infinite value as null, so the episodes read back could give another aggregate.)
    stored: dict[str, dict[str, Any]] | None = field(default=None, repr=False, compare=False)

    @property
    def aggregate(self) -> dict[str, dict[str, Any]]:
        """``{"mean", "interval95", "worst"}`` over the seeds (:func:`eval.metrics.aggregate`; see :attr:`stored`)."""
        if self.stored is not None:
            return self.stored
        if not self.episodes:
            nan = {k: (math.nan if not METRICS[k][0] else [math.nan] * METRICS[k][0][0]) for k in METRICS}
            return {"mean": nan, "interval95": {k: None for k in METRICS}, "worst": dict(nan)}
        return aggregate([e.metrics for e in sorted(self.episodes, key=lambda e: e.seed)])

    @property
    def metrics(self) -> dict[str, Any]:
        """Mean over seeds of every metric."""
        return self.aggregate["mean"]

    def to_dict(self, episodes: bool = True) -> dict[str, Any]:
        agg = self.aggregate
        out: dict[str, Any] = {
            "policy": self.policy,
            "metrics": agg["mean"],
            "interval95": agg["interval95"],
            "worst": agg["worst"],
            "n_episodes": len(self.episodes),
            "failed_seeds": list(self.failed_seeds),
        }
        if episodes:
            out["episodes"] = [e.to_dict() for e in sorted(self.episodes, key=lambda e: e.seed)]
        return _to_jsonable(out)


# -- table layout -------------------------------------------------------------------------------------
#: Columns of the summary table: (header, metric key, joint index or None, scale, format).
_COLUMNS: tuple[tuple[str, str, int | None, float, str], ...] = (
    ("ee RMS [mm]", "ee_rms_mm", None, 1.0, "{:.3f}"),
    ("ee max [mm]", "ee_max_mm", None, 1.0, "{:.3f}"),
    ("q1 RMS [mrad]", "q_rms_rad", 0, 1e3, "{:.3f}"),
    ("q2 RMS [mrad]", "q_rms_rad", 1, 1e3, "{:.3f}"),
    ("phi~1 RMS [N m]", "phi_tilde_rms", 0, 1.0, "{:.4f}"),
    ("phi~2 RMS [N m]", "phi_tilde_rms", 1, 1.0, "{:.4f}"),
    ("phi~1/phi1 [%]", "phi_tilde_rel", 0, 100.0, "{:.2f}"),
    ("I1 peak [A]", "current_peak_a", 0, 1.0, "{:.2f}"),
    ("I2 peak [A]", "current_peak_a", 1, 1.0, "{:.2f}"),
    ("sat [%]", "saturation_fraction", None, 100.0, "{:.1f}"),
    ("compute [us]", "compute_us", None, 1.0, "{:.1f}"),
    ("ident inertial [%]", "ident_inertial_rel_err", None, 100.0, "{:.2f}"),
    ("ident viscous [%]", "ident_viscous_rel_err", None, 100.0, "{:.2f}"),
)


def _flags(p: PolicyResult) -> str:
    """`` (diverged 2/3, 1 failed)`` or empty."""
    parts = []
    nd = sum(1 for e in p.episodes if (e.metrics.get("diverged") or 0) > 0)
    if nd:
        parts.append(f"diverged {nd}/{len(p.episodes)}")
    if p.failed_seeds:
        parts.append(f"{len(p.failed_seeds)} failed")
    return f" ({', '.join(parts)})" if parts else ""


def _pick(value: Any, joint: int | None) -> float:
    if value is None:
        return math.nan
    v = value[joint] if joint is not None else value
    return math.nan if v is None else float(v)


def _fmt(value: float, fmt: str) -> str:
    return "n/a" if not math.isfinite(value) else fmt.format(value)


def _cell(agg: Mapping[str, Mapping[str, Any]], key: str, j: int | None, fmt: str, scale: float = 1.0) -> str:
    """Mean over seeds of ``key`` (joint ``j``) times ``scale``, with `` ± half-width`` of its 95 % interval when it
    has one; ``n/a`` where undefined."""
    m = _pick(agg["mean"].get(key), j) * scale
    text = _fmt(m, fmt)
    ci = agg["interval95"].get(key)
    if ci is not None and math.isfinite(m):
        lo, hi = ci if j is None else ci[j]
        text += " ± " + _fmt((hi - lo) / 2 * scale, fmt)
    return text


#: The columns of :meth:`Results.headline`, :meth:`~Results.mismatch`, :meth:`~Results.identification` and
#: :meth:`~Results.episode`, as :data:`_COLUMNS` (joint ``-1``: both, ``"joint 1 / joint 2"``).
_HEADLINE = (
    ("ee RMS [mm]", "ee_rms_mm", None, 1.0, "{:.3f}"),
    ("ee max [mm]", "ee_max_mm", None, 1.0, "{:.3f}"),
    ("phi~ RMS, joint 1 / 2 [N m]", "phi_tilde_rms", -1, 1.0, "{:.3f}"),
    ("saturated steps [%]", "saturation_fraction", None, 100.0, "{:.1f}"),
    ("predict [us]", "compute_us", None, 1.0, "{:.1f}"),
)
_MISMATCH = (
    ("phi~ RMS [N m]", "phi_tilde_rms", -1, 1.0, "{:.3f}"),
    ("phi~ RMS, last period [N m]", "phi_tilde_rms_final", -1, 1.0, "{:.3f}"),
    ("phi~ RMS / phi RMS [%]", "phi_tilde_rel", -1, 100.0, "{:.1f}"),
    ("own model-term mismatch RMS [N m]", "model_tilde_rms", -1, 1.0, "{:.3f}"),
)
_IDENTIFICATION = (
    ("inertial err, end [%]", "ident_inertial_rel_err", None, 100.0, "{:.2f}"),
    ("viscous err, end [%]", "ident_viscous_rel_err", None, 100.0, "{:.1f}"),
    ("inertial err, mean after transient [%]", "ident_inertial_rel_err_mean", None, 100.0, "{:.2f}"),
    ("inertial err, phi_lag [%]", "ident_inertial_rel_err_phi_lag", None, 100.0, "{:.2f}"),
    ("inertial err, torque IDIM-LS [%]", "ident_inertial_rel_err_torque", None, 100.0, "{:.3f}"),
    ("condition, row 1 / 2", "ident_condition", -1, 1.0, "{:.3g}"),
    ("identified of 12", "ident_n_identifiable", None, 1.0, "{:.0f}"),
)
_EPISODE = (
    ("ee RMS, whole episode [mm]", "ee_rms_mm_total", None, 1.0, "{:.2f}"),
    ("ee max, whole episode [mm]", "ee_max_mm_total", None, 1.0, "{:.1f}"),
    ("peak current, joint 1 / 2 [A]", "current_peak_a", -1, 1.0, "{:.2f}"),
    ("RMS current, joint 1 / 2 [A]", "current_rms_a", -1, 1.0, "{:.3f}"),
    ("saturated steps [%]", "saturation_fraction", None, 100.0, "{:.1f}"),
)


@dataclass
class Results:
    """Everything one evaluation produced.

    Attributes:
        scenario: the resolved scenario (:meth:`eval.scenarios.Scenario.resolved`).
        policies: one :class:`PolicyResult` per policy, in the order asked for.
        seeds: the seeds of the run.
        out_dir: the folder the run was saved in, if any.
    """

    scenario: dict[str, Any]
    policies: list[PolicyResult]
    seeds: list[int] = field(default_factory=list)
    out_dir: str | None = None
    info: dict[str, Any] = field(default_factory=dict)

    def __getitem__(self, policy: str) -> PolicyResult:
        for p in self.policies:
            if p.policy == policy:
                return p
        raise KeyError(f"no results for policy {policy!r}; have {[p.policy for p in self.policies]}")

    @property
    def names(self) -> list[str]:
        return [p.policy for p in self.policies]

    # -- JSON ----------------------------------------------------------------------------------------
    def to_dict(self, episodes: bool = True) -> dict[str, Any]:
        return _to_jsonable(
            {
                "schema": SCHEMA,
                "scenario": self.scenario,
                "seeds": list(self.seeds),
                "results": [p.to_dict(episodes) for p in self.policies],
                "units": METRIC_UNITS,
                "info": self.info,
            }
        )

    def to_json(self, path: str | os.PathLike[str] | None = None, episodes: bool = True) -> str:
        """JSON text (schema in the module docstring); written atomically to ``path`` if given."""
        text = json.dumps(self.to_dict(episodes), indent=2, allow_nan=False) + "\n"
        if path is not None:
            _atomic_write_text(Path(path), text)
        return text

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Results:
        """Rebuild from :meth:`to_dict` output (traces are not part of the JSON)."""
        if data.get("schema") != SCHEMA:
            raise ValueError(f"not an rfac-bench result (schema {data.get('schema')!r}, expected {SCHEMA!r})")
        pols = []
        for r in data["results"]:
            eps = [
                EpisodeResult(
                    policy=r["policy"],
                    seed=int(e["seed"]),
                    metrics={k: _nan_from_json(v) for k, v in e["metrics"].items()},
                    steps=int(e.get("steps", 0)),
                    wall_s=_nan_from_json(e.get("wall_s")),
                )
                for e in r.get("episodes", [])
            ]
            stored = None
            if all(isinstance(r.get(k), Mapping) for k in ("metrics", "interval95", "worst")):
                stored = {
                    "mean": {k: _nan_from_json(v) for k, v in r["metrics"].items()},
                    "interval95": {k: None if v is None else _nan_from_json(v) for k, v in r["interval95"].items()},
                    "worst": {k: _nan_from_json(v) for k, v in r["worst"].items()},
                }
            pols.append(PolicyResult(r["policy"], eps, list(r.get("failed_seeds", [])), stored))
        return cls(
            scenario=dict(data["scenario"]),
            policies=pols,
            seeds=list(data.get("seeds", [])),
            info=dict(data.get("info", {})),
        )

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Results:
        """Load a ``results.json`` (or a run folder holding one; traces are re-attached from the folder)."""
        folder, p = runs.results_file(path)
        res = cls.from_dict(json.loads(p.read_text(encoding="utf-8")))
        res.out_dir = str(folder)
        digest = res.info.get("scenario_digest")
        for pr in res.policies:
            for e in pr.episodes:
                if digest is None:
                    continue
                tp = runs.trace_path(folder, runs.episode_key(pr.policy, e.seed, str(digest)))
                if tp.is_file():
                    e.trace_path = str(tp)
        return res

    # -- tables --------------------------------------------------------------------------------------
    def table(self) -> list[dict[str, Any]]:
        """Tidy rows, one per (policy, seed, metric, joint): keys policy, seed, metric, joint, value, unit.

        ``joint`` is 1 or 2 for per-joint metrics and empty for scalars; ``value`` is NaN where undefined.
        """
        rows = []
        for p in self.policies:
            for e in sorted(p.episodes, key=lambda e: e.seed):
                for key, (shape, unit, _) in METRICS.items():
                    v = e.metrics.get(key, math.nan)
                    if shape:
                        for j in range(shape[0]):
                            rows.append(
                                {
                                    "policy": p.policy,
                                    "seed": e.seed,
                                    "metric": key,
                                    "joint": j + 1,
                                    "value": _pick(v, j),
                                    "unit": unit,
                                }
                            )
                    else:
                        rows.append(
                            {
                                "policy": p.policy,
                                "seed": e.seed,
                                "metric": key,
                                "joint": "",
                                "value": _pick(v, None),
                                "unit": unit,
                            }
                        )
        return rows

    def summary_rows(self) -> list[dict[str, Any]]:
        """One row per policy: for every metric (and joint) the mean, interval bounds and worst case."""
        rows = []
        for p in self.policies:
            agg = p.aggregate
            row: dict[str, Any] = {"policy": p.policy, "n_episodes": len(p.episodes)}
            for key, (shape, _, _) in METRICS.items():
                joints = range(shape[0]) if shape else [None]
                for j in joints:
                    col = key if j is None else f"{key}_{j + 1}"
                    ci = agg["interval95"][key]
                    lo, hi = (math.nan, math.nan) if ci is None else (ci if j is None else ci[j])
                    row[col] = _pick(agg["mean"][key], j)
                    row[f"{col}_ci_low"] = lo
                    row[f"{col}_ci_high"] = hi
                    row[f"{col}_worst"] = _pick(agg["worst"][key], j)
            rows.append(row)
        return rows

    def to_csv(self, path: str | os.PathLike[str] | None = None, kind: str = "episodes") -> str:
        """CSV text: ``kind="episodes"`` the tidy :meth:`table`, ``"summary"`` the :meth:`summary_rows`.

        Written atomically to ``path`` if given; undefined values are empty cells.
        """
        if kind == "episodes":
            rows = self.table()
        elif kind == "summary":
            rows = self.summary_rows()
        else:
            raise ValueError(f"kind must be 'episodes' or 'summary', got {kind!r}")
        buf = io.StringIO()
        if rows:
            w = csv.DictWriter(buf, fieldnames=list(rows[0].keys()), lineterminator="\n")
            w.writeheader()
            for r in rows:
                w.writerow(
                    {
                        k: (
                            ""
                            if isinstance(v, float) and not math.isfinite(v)
                            else (f"{v:.9g}" if isinstance(v, float) else v)
                        )
                        for k, v in r.items()
                    }
                )
        text = buf.getvalue()
        if path is not None:
            _atomic_write_text(Path(path), text)
        return text

    def _cells(self) -> tuple[list[str], list[list[str]]]:
        multi = any(len(p.episodes) > 1 for p in self.policies)
        headers = ["policy"] + [c[0] for c in _COLUMNS]
        if multi:
            headers.insert(2, "ee RMS worst [mm]")
        body = []
        for p in self.policies:
            agg = p.aggregate
            row = [p.policy + _flags(p)]
            for header, key, j, scale, fmt in _COLUMNS:
                row.append(_cell(agg, key, j, fmt, scale))
                if multi and key == "ee_rms_mm" and header.startswith("ee RMS"):
                    row.append(_fmt(_pick(agg["worst"][key], j) * scale, fmt))
            body.append(row)
        return headers, body

    def format_table(self) -> str:
        """Plain-text table, one row per policy (mean over seeds ± half-width of the 95 % interval)."""
        headers, body = self._cells()
        widths = [max(len(h), *(len(r[i]) for r in body)) if body else len(h) for i, h in enumerate(headers)]
        line = "  ".join(h.rjust(w) if i else h.ljust(w) for i, (h, w) in enumerate(zip(headers, widths)))
        out = [line, "-" * len(line)]
        for r in body:
            out.append("  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths))))
        return "\n".join(out)

    def to_markdown(self, path: str | os.PathLike[str] | None = None) -> str:
        """A Markdown table (same columns as :meth:`format_table`) with a one-line caption."""
        headers, body = self._cells()
        text = self._caption() + "\n\n" + markdown_table(headers, body)
        if path is not None:
            _atomic_write_text(Path(path), text)
        return text

    def _caption(self, window: bool = True) -> str:
        n = len(self.seeds) or max((len(p.episodes) for p in self.policies), default=0)
        name = f"Scenario `{self.scenario.get('name', '?')}`"
        if not window:
            return f"{name}, {'one seed' if n == 1 else f'{n} seeds'}; the whole episode, transient included."
        seeds = f"{n} seeds; mean ± 95 % interval half-width" if n > 1 else "one seed"
        t = number(self.scenario.get("metrics", {}).get("transient_s"))
        return f"{name}, {seeds}; errors after the transient (t > {t:.3f} s)."

    def _report(self, columns: Sequence[tuple[str, str, int | None, float, str]], caption: str) -> str:
        """A Markdown table of one row per policy: ``columns`` as :data:`_COLUMNS` (joint ``-1``: both joints,
        ``"joint 1 / joint 2"``), under ``caption``."""
        body = []
        for p in self.policies:
            agg = p.aggregate
            row = [f"`{p.policy}`{_flags(p)}"]
            for _, key, j, scale, fmt in columns:
                if j == -1:
                    a, b = (_cell(agg, key, jj, fmt, scale) for jj in (0, 1))
                    row.append("n/a" if a == b == "n/a" else f"{a} / {b}")
                else:
                    row.append(_cell(agg, key, j, fmt, scale))
            body.append(row)
        return caption + "\n\n" + markdown_table(["policy", *(c[0] for c in columns)], body)

    def headline(self) -> str:
        """The headline table: tracking error, phi-tilde, saturation and the cost of ``predict``."""
        return self._report(_HEADLINE, self._caption())

    def mismatch(self) -> str:
        """phi-tilde and each law's own model-term mismatch (Fig. 8), joint 1 / joint 2."""
        return self._report(_MISMATCH, self._caption() + " Joint 1 / joint 2.")

    def identification(self) -> str:
        """Per law: worst relative error of the identifiable inertial / viscous coefficients at the end of the
        episode (the law's own estimate, or eq. 25 on its phi_hat), the lag-modelled and torque (IDIM-LS)
        regressions beside it, the row condition numbers and how many of the 12 coefficients the episode
        identifies."""
        note = (
            " Worst relative error over the identifiable coefficients of each group; n/a: the law identifies nothing "
            "(pd, ctc's fixed model, fat's time-domain weights)."
        )
        return self._report(_IDENTIFICATION, self._caption() + note)

    def episode(self) -> str:
        """Whole-episode errors and currents (transient included)."""
        return self._report(_EPISODE, self._caption(window=False))

    def summary_line(self, policy: str) -> str:
        """One line for a finished policy (printed by the CLI as each policy completes)."""
        return summary_line(self[policy])

    # -- figures -------------------------------------------------------------------------------------
    def plot(
        self,
        out_dir: str | os.PathLike[str] | None = None,
        policies: Sequence[str] | None = None,
        fmt: str = "png",
        dpi: int = 110,
        jobs: int = 1,
    ) -> list[str]:
        """Draw the paper's figure set (see :mod:`eval.plots`) from the first seed of every policy.

        Args:
            out_dir: folder for the image files (default: the run folder's ``figures``,
                :func:`eval.runs.figures_dir`).
            policies: subset of policy labels (default: all).
            fmt, dpi: image format and resolution.
            jobs: processes for the per-policy figures.
        Returns:
            the paths written.
        """
        folder = Path(out_dir) if out_dir is not None else (runs.figures_dir(self.out_dir) if self.out_dir else None)
        if folder is None:
            raise ValueError("plot needs out_dir (this result was not saved to a folder)")
        from . import plots  # lazy: matplotlib only when figures are drawn; plots does not import this module

        return plots.plot_results(self, folder, policies=policies, fmt=fmt, dpi=dpi, jobs=jobs)

    def save(self, out_dir: str | os.PathLike[str], plots: bool = True) -> dict[str, str]:
        """Write ``results.json``, ``episodes.csv``, ``policies.csv``, ``results.md``, ``scenario.json`` and
        (with ``plots``) the figures into ``out_dir``. Returns name -> path."""
        folder = Path(out_dir)
        folder.mkdir(parents=True, exist_ok=True)
        self.out_dir = str(folder)
        paths = runs.results_paths(folder)
        _atomic_write_text(paths["scenario"], json.dumps(_to_jsonable(self.scenario), indent=2) + "\n")
        self.to_json(paths["json"])
        self.to_csv(paths["csv"], kind="episodes")
        self.to_csv(paths["summary_csv"], kind="summary")
        self.to_markdown(paths["markdown"])
        out = {k: str(v) for k, v in paths.items()}
        if plots:
            for i, p in enumerate(self.plot(runs.figures_dir(folder))):
                out[f"figure{i}"] = p
        return out


def summary_line(p: PolicyResult) -> str:
    """``name: ee RMS 0.123 mm, max 0.456 mm, phi~ RMS (0.01, 0.02) N m, sat 1.2 %, 23.4 us/step``."""
    m = p.metrics
    tr = m["phi_tilde_rms"]
    tr_s = (
        "n/a"
        if tr is None or all(not math.isfinite(_pick(tr, j)) for j in range(2))
        else f"({_pick(tr, 0):.4f}, {_pick(tr, 1):.4f}) N m"
    )
    nd = sum(1 for e in p.episodes if (e.metrics.get("diverged") or 0) > 0)
    fail = (f", {len(p.failed_seeds)} FAILED" if p.failed_seeds else "") + (f", {nd} DIVERGED" if nd else "")
    return (
        f"{p.policy}: ee RMS {_fmt(_pick(m['ee_rms_mm'], None), '{:.3f}')} mm, "
        f"max {_fmt(_pick(m['ee_max_mm'], None), '{:.3f}')} mm, phi~ RMS {tr_s}, "
        f"sat {_fmt(100 * _pick(m['saturation_fraction'], None), '{:.1f}')} %, "
        f"{_fmt(_pick(m['compute_us'], None), '{:.1f}')} us/step "
        f"[{len(p.episodes)} episode(s){fail}]"
    )


# -- the tables of rfac-bench report ------------------------------------------------------------------
def _of(run: Run) -> Results:
    try:
        return Results.from_dict(run.data)
    except (KeyError, TypeError, ValueError) as exc:
        raise ReportError(f"{str(run.path)!r}: cannot read the results ({exc})") from exc


def render_summary(run: Run) -> str:
    """``summary``: the run's ``results.md`` table (every column, :meth:`Results.to_markdown`)."""
    return _of(run).to_markdown()


def render_headline(run: Run) -> str:
    """``headline``: :meth:`Results.headline`."""
    return _of(run).headline()


def render_mismatch(run: Run) -> str:
    """``mismatch``: :meth:`Results.mismatch`."""
    return _of(run).mismatch()


def render_identification(run: Run) -> str:
    """``identification``: :meth:`Results.identification`."""
    return _of(run).identification()


def render_episode(run: Run) -> str:
    """``episode``: :meth:`Results.episode`."""
    return _of(run).episode()


def render_ee_rms(runs: Sequence[Run]) -> str:
    """``ee_rms``: the RMS error after the transient of every policy (rows) in every run (columns, by run name)."""
    results = [_of(run) for run in runs]
    order = list(dict.fromkeys(p.policy for res in results for p in res.policies))
    n_seeds = [len(res.seeds) or max((len(p.episodes) for p in res.policies), default=1) for res in results]
    head = ["policy"] + [f"`{run.name}`" + (f" ({n} seeds)" if n > 1 else "") for run, n in zip(runs, n_seeds)]
    rows = []
    for pol in order:
        row = [f"`{pol}`"]
        for res in results:
            found = next((p for p in res.policies if p.policy == pol), None)
            row.append("-" if found is None else _cell(found.aggregate, "ee_rms_mm", None, "{:.3f}") + _flags(found))
        rows.append(row)
    starts = [number(res.scenario.get("metrics", {}).get("transient_s")) for res in results]
    window = (
        f"t > {starts[0]:.3f} s"
        if len(set(starts)) == 1
        else ", ".join(f"`{run.name}` t > {t:.3f} s" for run, t in zip(runs, starts))
    )
    cap = (
        f"RMS Cartesian error after the transient ({window}) [mm]"
        + ("; mean ± 95 % interval half-width over the seeds" if any(n > 1 for n in n_seeds) else "")
        + "."
    )
    return cap + "\n\n" + markdown_table(head, rows)

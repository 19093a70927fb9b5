"""Identification methods, :func:`identify` and its result: Table I as text, Markdown, JSON and parameter files.

* Methods are ``SOURCE_ESTIMATOR`` (:data:`METHODS`, :func:`parse_method`): a right-hand side of
  :data:`~eval.identification.regression.SOURCES` with an estimator of
  :data:`~eval.identification.estimators.ESTIMATORS`; :data:`DEFAULT_METHODS` is the set run by default.
* :func:`identify` runs several methods on one :class:`~eval.identification.data.ExperimentData` (the
  ``phi*`` methods on the same samples, in the paper's regime ``|X| <= x_threshold``) and returns an
  :class:`IdentificationResult`: the true coefficients and every estimate, with the paper's Table I as
  Markdown (:meth:`IdentificationResult.markdown`), a terminal table (:meth:`IdentificationResult.summary`),
  JSON (:meth:`IdentificationResult.to_json`) and parameter files for ``policies.make("ctc", env,
  model=FILE)`` (:meth:`IdentificationResult.save_parameters`).
* :func:`save_parameters` / :func:`load_parameters`: the coefficient file of :mod:`rfac_gym.io` (plain JSON,
  written atomically, never a pickle).
* Every estimate is checked for physical consistency (:func:`~eval.identification.estimators.physical_consistency`:
  positive-definite mass matrix over the elbow's joint range, friction >= 0), and :func:`cross_validate` adds the
  torque prediction error of every method on a second experiment (the usual check of an identified model).
* ``_report_text`` / ``_report_markdown``: the run header (arm, excitation, filter, sample counts) plus the
  table, as printed and written by ``rfac-bench identify``.

Coefficients in kg m^2 (inertial) and N m s/rad (viscous); relative errors are dimensionless.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rfac_gym.io import atomic_write_text as _atomic_write_text
from rfac_gym.io import coefficients_dict, load_coefficients, save_coefficients, to_jsonable
from rfac_gym.model import BASE_PARAMETERS, COEFFICIENT_FORMULAS, COEFFICIENTS, ArmModel, ArmParams

from ..tables import Run, cell, markdown_table, number
from .data import ExperimentData
from .estimators import ESTIMATORS, INERTIAL, ROW_COLUMNS, VISCOUS, estimate, physical_consistency, relative_error
from .excitation import ExcitationLimits
from .regression import SOURCES, build_regression
from .signals import DiscreteFilter, LowPass

__all__ = [
    "METHODS",
    "DEFAULT_METHODS",
    "TARGETS",
    "MIN_SAMPLES_PER_UNKNOWN",
    "COND_WARN",
    "COND_RANK_DEFICIENT",
    "IdentificationWarning",
    "regression_diagnostics",
    "parse_method",
    "save_parameters",
    "load_parameters",
    "IdentificationResult",
    "identify",
    "cross_validate",
]

#: The coefficient file lives in :mod:`rfac_gym.io` (one format for ``identify`` and ``policies.make(model=FILE)``).
save_parameters = save_coefficients
load_parameters = load_coefficients


#: Every method name ``SOURCE_ESTIMATOR`` understood by :func:`identify`.
METHODS: tuple[str, ...] = tuple(f"{s}_{e}" for s in SOURCES for e in ESTIMATORS)
#: The default set: the paper's method and its improvements from phi_hat, and the torque anchor (IDIM).
DEFAULT_METHODS: tuple[str, ...] = (
    "phi_ls",
    "phi_wls",
    "phi_tls",
    "phi_base",
    "phi_lag_ls",
    "phi_lag_base",
    "torque_ls",
    "torque_base",
)
#: Accuracy thresholds (relative error of the inertial and viscous coefficients; noise-free unless "_noisy") that
#: the test suite holds the identification methods to on the default excitation.
TARGETS: dict[str, float] = {"inertial": 0.01, "viscous": 0.10, "inertial_noisy": 0.05}


#: Fewest samples per unknown of a row (7 for joint 1, 5 for joint 2 and the base form) below which
#: :func:`identify` warns that the data are too few.
MIN_SAMPLES_PER_UNKNOWN: int = 10
#: Condition number of a column-normalised regressor above which :func:`identify` warns that the regression is
#: badly conditioned (and names the coefficients it does not determine well).
COND_WARN: float = 1e3
#: Condition number at which the regression counts as rank deficient (the estimators refuse it).
COND_RANK_DEFICIENT: float = 1e10
#: The elbow range [rad] over which :func:`identify` checks that the identified mass matrix is positive definite:
#: the joint range of joint 2 (``ExcitationLimits().q_min[1]``, ``q_max[1]``).
Q2_RANGE: tuple[float, float] = (ExcitationLimits().q_min[1], ExcitationLimits().q_max[1])


def parse_method(method: str) -> tuple[str, str]:
    """Split ``"phi_lag_ls"`` into ``("phi_lag", "ls")``; ValueError listing the valid names otherwise."""
    if method in METHODS:
        source, _, est = method.rpartition("_")
        return source, est
    raise ValueError(f"unknown identification method {method!r}; valid: {list(METHODS)}")


@dataclass
class IdentificationResult:
    """Table I reproduced: the true coefficients of the simulated arm and every method's estimate.

    Attributes:
        true: ``(12,)`` true coefficients (``ArmModel(arm).coefficients()``), order ``rfac_gym.COEFFICIENTS``;
            all NaN when no reference arm is known (a log of a real arm identified without ``--arm``).
        estimates: ``{METHOD: (12,)}``.
        arm: the true ``ArmParams`` of the simulation (for a log: the reference arm), or None.
        selection: ``{SOURCE: selection info}`` from :func:`build_regression` (threshold, counts, X stats).
        condition: condition numbers of the regressor actually used (column-normalised, per row).
        settings: every setting of the run (excitation, controller, filter, noise, durations).
        excitation: the excitation design summary (or None when the data came from elsewhere).
        warnings: what :func:`identify` warned about (too few samples, a badly conditioned regression), one
            sentence each (also issued as :class:`IdentificationWarning`).
        consistency: ``{METHOD: physical_consistency(...)}`` (positive-definite mass matrix over ``q2_range``,
            friction >= 0).
        validation: the torque prediction error of every method on a second experiment (:func:`cross_validate`),
            or None.
        data: the :class:`ExperimentData` (not serialised); design: the
            :class:`~eval.identification.excitation.ExcitationDesign` (not serialised).
    """

    true: NDArray[np.float64]
    estimates: dict[str, NDArray[np.float64]]
    arm: ArmParams | None
    selection: dict[str, Any] = field(default_factory=dict)
    condition: dict[str, Any] = field(default_factory=dict)
    settings: dict[str, Any] = field(default_factory=dict)
    excitation: dict[str, Any] | None = None
    warnings: list[str] = field(default_factory=list)
    consistency: dict[str, dict[str, Any]] = field(default_factory=dict)
    validation: dict[str, Any] | None = None
    data: ExperimentData | None = field(default=None, repr=False)
    design: Any = field(default=None, repr=False)

    @property
    def methods(self) -> list[str]:
        return list(self.estimates)

    def relative_error(self, method: str) -> NDArray[np.float64]:
        return relative_error(self.estimates[method], self.true)

    def max_error(self, method: str, group: str = "inertial") -> float:
        """Largest |relative error| of a method over ``group`` = ``"inertial"``, ``"viscous"`` or ``"all"``."""
        names = {"inertial": INERTIAL, "viscous": VISCOUS, "all": COEFFICIENTS}[group]
        e = np.abs([self.relative_error(method)[COEFFICIENTS.index(n)] for n in names])
        return float(np.nanmax(e)) if np.any(np.isfinite(e)) else math.nan

    def coefficients(self, method: str) -> dict[str, float]:
        return coefficients_dict(self.estimates[method])

    def save_parameters(self, path: str | os.PathLike[str], method: str = "phi_lag_base") -> Path:
        """Write one method's coefficients as a parameter file for ``policies.make("ctc", env, model=FILE)``."""
        if method not in self.estimates:
            raise ValueError(f"method {method!r} was not run; available: {self.methods}")
        base = ArmModel.coefficients_to_base(self.estimates[method])
        return save_parameters(
            path,
            self.estimates[method],
            method=method,
            arm=self.arm,
            base_parameters=dict(zip(BASE_PARAMETERS, base.tolist())),
            source="rfac-bench identify",
        )

    def write_log(
        self,
        path: str | os.PathLike[str],
        rate_hz: float | None = None,
        groups: Sequence[str] | None = None,
        digits: int = 17,
    ) -> Path:
        """Write the experiment as a log (:func:`eval.identification.logs.write_log`, with this result's arm, the
        update law's ``estimator_lag`` and the controller in the metadata): ``identify_log`` of it at the
        experiment's rate reproduces this result."""
        from .logs import write_log

        if self.data is None:
            raise ValueError("this result holds no experiment data (loaded from JSON?) to write as a log")
        s = self.settings
        return write_log(
            path,
            self.data,
            rate_hz=rate_hz,
            groups=groups,
            arm=self.arm,
            estimator_lag=s.get("estimator_lag"),
            metadata={"controller": f"{s.get('controller')} {json.dumps(s.get('controller_kwargs') or {})}"},
            digits=digits,
        )

    def to_dict(self) -> dict[str, Any]:
        coeffs: dict[str, Any] = {}
        for i, name in enumerate(COEFFICIENTS):
            entry: dict[str, Any] = {
                "true": float(self.true[i]),
                "formula_paper": COEFFICIENT_FORMULAS[name][0],
                "formula_arm": COEFFICIENT_FORMULAS[name][1],
            }
            for m, p in self.estimates.items():
                entry[m] = float(p[i])
            coeffs[name] = entry
        rel = {m: {n: _json_float(v) for n, v in zip(COEFFICIENTS, self.relative_error(m))} for m in self.estimates}
        worst = {m: {g: self.max_error(m, g) for g in ("inertial", "viscous")} for m in self.estimates}
        base_true = ArmModel.coefficients_to_base(self.true) if np.all(np.isfinite(self.true)) else np.full(5, np.nan)
        base = {"true": dict(zip(BASE_PARAMETERS, base_true.tolist()))}
        for m, p in self.estimates.items():
            base[m] = dict(zip(BASE_PARAMETERS, ArmModel.coefficients_to_base(p).tolist()))
        return {
            "coefficients": coeffs,
            "relative_error": rel,
            "max_relative_error": worst,
            "targets": TARGETS,
            "base_parameters": base,
            "selection": self.selection,
            "condition": self.condition,
            "excitation": self.excitation,
            "warnings": list(self.warnings),
            "physical_consistency": self.consistency,
            "validation": self.validation,
            "settings": self.settings,
            "arm": None if self.arm is None else self.arm.to_dict(),
        }

    def to_json(self, path: str | os.PathLike[str] | None = None) -> str:
        text = json.dumps(_jsonable(self.to_dict()), indent=2) + "\n"
        if path is not None:
            _atomic_write_text(path, text)
        return text

    def markdown(self) -> str:
        """Table I as Markdown: coefficient, the paper's formula, the true value, each estimate with its
        relative error, then the worst inertial and viscous error of each method."""
        head = ["Var.", "Paper's equivalent", "This arm", "True"] + self.methods
        lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * len(head)) + "|"]
        for i, name in enumerate(COEFFICIENTS):
            row = [f"`{name}`", COEFFICIENT_FORMULAS[name][0], COEFFICIENT_FORMULAS[name][1], _num(self.true[i], ".5g")]
            for m in self.methods:
                row.append(f"{self.estimates[m][i]:.5g}{_pct(self.relative_error(m)[i], '+.2f', ' (', ')')}")
            lines.append("| " + " | ".join(row) + " |")
        for g, fmt in (("inertial", ".2f"), ("viscous", ".1f")):
            lines.append(
                f"| **max \\|err\\| {g}** | | | "
                + "".join(f"| {_pct(self.max_error(m, g), fmt)} " for m in self.methods)
                + "|"
            )
        lines.append(
            "| **physically consistent** | | | " + "".join(f"| {self._consistent_word(m)} " for m in self.methods) + "|"
        )
        return "\n".join(lines) + "\n"

    def _consistent_word(self, method: str) -> str:
        c = self.consistency.get(method)
        if c is None:
            return "n/a"
        if c["consistent"]:
            return "yes"
        what = [] if c["mass_matrix_positive_definite"] else ["M not PD"]
        return "no (" + ", ".join(what + ([] if c["friction_nonnegative"] else ["f < 0"])) + ")"

    def summary(self) -> str:
        """Plain-text table for the terminal: estimate and relative error per coefficient and method."""
        cells = {
            m: [f"{self.estimates[m][i]:.4g}{_pct(self.relative_error(m)[i], '+.2f', ' (', ')')}" for i in range(12)]
            for m in self.methods
        }
        consistent = {m: self._consistent_word(m) for m in self.methods}
        w = {m: max(len(m), len(consistent[m]), *(len(c) for c in cells[m])) for m in self.methods}
        out = [f"{'coef':16s} {'true':>9s}  " + "  ".join(f"{m:>{w[m]}s}" for m in self.methods)]
        for i, name in enumerate(COEFFICIENTS):
            out.append(
                f"{name:16s} {_num(self.true[i], '9.4g')}  "
                + "  ".join(f"{cells[m][i]:>{w[m]}s}" for m in self.methods)
            )
        for g, fmt in (("inertial", ".2f"), ("viscous", ".1f")):
            out.append(
                f"{'max |err| ' + g:16s} {'':9s}  "
                + "  ".join(f"{_pct(self.max_error(m, g), fmt):>{w[m]}s}" for m in self.methods)
            )
        out.append(f"{'consistent':16s} {'':9s}  " + "  ".join(f"{consistent[m]:>{w[m]}s}" for m in self.methods))
        return "\n".join(out)


def _num(v: float, fmt: str) -> str:
    """``v`` formatted, or ``n/a`` (right-aligned to the format's width) when it is not finite."""
    if math.isfinite(float(v)):
        return format(float(v), fmt)
    width = "".join(ch for ch in fmt.split(".")[0] if ch.isdigit())
    return format("n/a", f">{width}") if width else "n/a"


def _pct(v: float, fmt: str, before: str = "", after: str = "") -> str:
    """``100 v`` as a percentage with ``before``/``after`` around it; ``n/a`` alone (or nothing when ``before`` is
    given: the cell then shows only the estimate) when ``v`` is not finite."""
    if not math.isfinite(float(v)):
        return "" if before else "n/a"
    return f"{before}{format(100 * float(v), fmt)} %{after}"


def _json_float(v: float) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


_jsonable = to_jsonable


def _row_conditions(Y: NDArray[np.float64]) -> list[float]:
    out = []
    for row, cols in enumerate(ROW_COLUMNS):
        A = Y[:, row, cols]
        n = np.linalg.norm(A, axis=0)
        s = np.linalg.svd(A / np.where(n > 0, n, 1.0), compute_uv=False)
        out.append(float(s[0] / s[-1]) if s[-1] > 0 else math.inf)
    return out


class IdentificationWarning(UserWarning):
    """The identification ran but its data are too few, or its regression is badly conditioned."""


def _weak_directions(A: NDArray[np.float64], names: Sequence[str], limit: float) -> tuple[float, list[str]]:
    """Condition number of the column-normalised ``A`` and, for the (at most three) weakest singular values below
    ``s_max / limit``, the combination of coefficients each leaves undetermined, e.g. ``"1.00 m11p - 0.98 n12"``
    (coefficients of at least 0.2 of the largest)."""
    n = np.linalg.norm(A, axis=0)
    dead = [nm for nm, v in zip(names, n) if v == 0.0]
    if dead:
        return math.inf, [f"{nm} (column is zero: not excited)" for nm in dead]
    _, sv, Vt = np.linalg.svd(A / n, full_matrices=False)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf
    weak = []
    for s_i, v in list(zip(sv, Vt))[::-1][:3]:  # the (at most three) weakest directions, weakest first
        if not (s_i * limit < sv[0]):
            continue
        v = v / np.max(np.abs(v)) * (1 if v[np.argmax(np.abs(v))] > 0 else -1)
        parts = [(abs(c), c, nm) for c, nm in zip(v, names) if abs(c) >= 0.2]
        parts.sort(reverse=True)
        weak.append(" ".join(f"{'+' if c > 0 else '-'} {abs(c):.2f} {nm}" for _, c, nm in parts).lstrip("+ "))
    return cond, weak


def regression_diagnostics(
    Y: NDArray[np.float64], estimators: Sequence[str], label: str = ""
) -> tuple[list[str], list[str], dict[str, Any]]:
    """Check one stacked regression ``Y`` (n, 2, 12) before estimating: enough samples per unknown, and the
    conditioning of each problem the ``estimators`` solve (the two joint rows; the stacked base form for ``base``).

    Returns:
        ``(warnings, errors, info)``: sentences for a badly conditioned or thin regression, sentences for a
        rank-deficient one (the estimators cannot run), and the numbers (condition numbers, samples).
    """
    n = int(Y.shape[0])
    warn: list[str] = []
    errors: list[str] = []
    info: dict[str, Any] = {"samples": n}
    problems: list[tuple[str, NDArray[np.float64], list[str]]] = []
    if any(e != "base" for e in estimators):
        for row, cols in enumerate(ROW_COLUMNS):
            problems.append((f"row {row + 1}", Y[:, row, cols], list(COEFFICIENTS[cols])))
    if "base" in estimators:
        W = (Y @ ArmModel.base_to_coefficients_matrix()).reshape(-1, len(BASE_PARAMETERS))
        problems.append(("base form", W, list(BASE_PARAMETERS)))
    prefix = f"{label}: " if label else ""
    for where, A, names in problems:
        unknowns = len(names)
        if A.shape[0] < MIN_SAMPLES_PER_UNKNOWN * unknowns:
            warn.append(
                f"{prefix}{where}: only {A.shape[0]} equations for {unknowns} unknowns (fewer than "
                f"{MIN_SAMPLES_PER_UNKNOWN} per unknown) after the transient, saturation and |X| masks; the "
                "estimates are unreliable: use a longer run, a larger x_threshold or a shorter transient"
            )
        if A.shape[0] < unknowns:
            errors.append(f"{prefix}{where}: {A.shape[0]} equations for {unknowns} unknowns")
            continue
        cond, weak = _weak_directions(A, names, COND_WARN)
        info[where] = cond
        if not cond < COND_RANK_DEFICIENT:
            _, null = _weak_directions(A, names, COND_RANK_DEFICIENT)
            errors.append(
                f"{prefix}{where} is rank deficient (condition number {cond:.3g} of the column-normalised "
                f"regressor): not identifiable from these data: {'; '.join(null or weak)}"
            )
        elif cond > COND_WARN:
            warn.append(
                f"{prefix}{where} is badly conditioned (condition number {cond:.3g} of the column-normalised "
                f"regressor, above {COND_WARN:g}): poorly determined: {'; '.join(weak)}"
            )
    return warn, errors, info


def identify(
    data: ExperimentData,
    arm: ArmParams | Mapping[str, float] | None,
    methods: Sequence[str] = DEFAULT_METHODS,
    lowpass: LowPass | None = None,
    lag: DiscreteFilter | None = None,
    transient: float = 2.0,
    x_threshold: float | None = 0.5,
    exclude_saturated: bool = False,
    decimate: int = 1,
    q2_range: tuple[float, float] = Q2_RANGE,
) -> IdentificationResult:
    """Estimate the 12 lumped coefficients from one experiment with several methods.

    All ``phi*`` methods use the same samples: those in the paper's regime ``|X| <= x_threshold`` [N m]
    after the ``transient`` [s] (see :func:`build_regression`); the ``torque*`` methods (IDIM needs no regime)
    use every step after the transient of the same experiment. A method is ``SOURCE_ESTIMATOR`` with SOURCE in ``phi``
    (the paper: ``Y p = phi_hat + qdd``, eq. 25), ``phi_lag`` (the same with the regressor filtered by the
    estimator's lag ``lag``) or ``torque`` (IDIM from the applied torque), and ESTIMATOR in ``ls``, ``wls``,
    ``tls``, ``base``, ``iv`` (see :func:`estimate`).

    Args:
        data: the experiment (:func:`collect_data`).
        arm: the true arm of the simulation (for the "true" column only; None = default arm).
        lag: the estimator's transfer function (needed for ``phi_lag_*``, :func:`lag_filter_for`).
        decimate: keep every ``decimate``-th step after the parallel filter (:func:`build_regression`, step 5).
        q2_range: the elbow range [rad] over which each estimate's mass matrix must be positive definite
            (:func:`~eval.identification.estimators.physical_consistency`; default :data:`Q2_RANGE`).

    Before estimating, each regression is checked (:func:`regression_diagnostics`): fewer than
    :data:`MIN_SAMPLES_PER_UNKNOWN` samples per unknown, or a column-normalised condition number above
    :data:`COND_WARN`, issues an :class:`IdentificationWarning` naming the poorly determined coefficients and adds a
    line to the report (:attr:`IdentificationResult.warnings`).

    Returns:
        :class:`IdentificationResult`, with the physical consistency of every estimate.

    Raises:
        ValueError: an unknown method, an ``iv`` method without the reference trajectory (its instruments), too
            few samples, or a rank-deficient regression (the message names the coefficients the data do not
            determine).
    """
    arm = arm if isinstance(arm, ArmParams) else ArmParams.from_dict(arm or {})
    methods = list(dict.fromkeys(methods))
    if not methods:
        raise ValueError(f"methods must name at least one of {list(METHODS)}")
    parsed = [parse_method(m) for m in methods]
    sources = sorted({s for s, _ in parsed}, key=SOURCES.index)
    needs_reference = [m for m, (_, est) in zip(methods, parsed) if est == "iv"]
    if needs_reference and not data.has_reference:
        raise ValueError(
            f"method(s) {needs_reference} use the reference trajectory (q_d, qd_d, qdd_d) as instruments, and these "
            "data have none (a log without the q_d1 ... qdd_d2 columns): drop them or log the reference"
        )
    lp = lowpass if lowpass is not None else LowPass()
    # the regime |X| <= x_threshold is the paper's requirement on phi_hat; the torque method needs no regime
    # and uses every step after the transient of the same experiment
    regs = {
        s: build_regression(
            data, s, lp, lag, transient, None if s == "torque" else x_threshold, exclude_saturated, decimate
        )
        for s in sources
    }
    phi_sources = [s for s in sources if s != "torque"]
    phi_mask = np.logical_and.reduce([regs[s].mask for s in phi_sources]) if phi_sources else None
    if phi_mask is not None and int(phi_mask.sum()) < 24:
        raise ValueError(f"only {int(phi_mask.sum())} samples are common to the selections of {phi_sources}")
    estimates: dict[str, NDArray[np.float64]] = {}
    condition: dict[str, Any] = {}
    selection: dict[str, Any] = {}
    notes: list[str] = []
    kept: dict[str, tuple[NDArray, NDArray, NDArray]] = {}
    for s, r in regs.items():
        mask = r.mask if s == "torque" else phi_mask
        assert mask is not None
        keep = mask[r.mask]
        Y, B, Z = r.Y[keep], r.B[keep], r.Z[keep]
        ests = [est for src, est in parsed if src == s]
        warn, errors, info = regression_diagnostics(Y, ests, f"{s} methods")
        if errors:
            raise ValueError("; ".join(errors) + " (use a richer excitation, a longer run or a larger x_threshold)")
        notes.extend(warn)
        condition[s] = {
            "row_condition_column_normalised": _row_conditions(Y),
            "samples": int(len(B)),
            "diagnostics": info,
        }
        selection[s] = {**r.selection, "selected": int(keep.sum()), "b_rms_nm": np.sqrt(np.mean(B**2, axis=0)).tolist()}
        kept[s] = (Y, B, Z)
    for note in notes:
        warnings.warn(note, IdentificationWarning, stacklevel=2)
    for (src, est), m in zip(parsed, methods):
        Y, B, Z = kept[src]
        estimates[m] = estimate(Y, B, est, instruments=Z)
    settings = {
        "methods": methods,
        "filter": lp.describe(),
        "cutoff_hz": lp.cutoff_hz,
        "causal": lp.causal,
        "transient_s": transient,
        "x_threshold_nm": x_threshold,
        "exclude_saturated": exclude_saturated,
        "decimate": decimate,
        "lag_filter": None if lag is None else {"b": list(lag.b), "a": list(lag.a)},
        "q2_range_rad": [float(q2_range[0]), float(q2_range[1])],
    }
    return IdentificationResult(
        ArmModel(arm).coefficients(),
        {m: estimates[m] for m in methods},
        arm,
        selection,
        condition,
        settings,
        warnings=notes,
        consistency={m: physical_consistency(estimates[m], q2_range) for m in methods},
        data=data,
    )


def cross_validate(
    result: IdentificationResult,
    data: ExperimentData,
    lowpass: LowPass | None = None,
    transient: float | None = None,
    label: str = "",
) -> dict[str, Any]:
    """The torque prediction error of every method of ``result`` on another experiment ``data`` (cross-validation).

    ``data`` goes through the torque regression of :func:`build_regression` with the same filter (the result's own,
    unless ``lowpass`` is given) and transient [s] (the result's, unless given), every step after it (no regime
    selection): ``tau_hat = Y(q, qd, qdd) p`` against the measured torque. Stored as ``result.validation`` and returned:
    ``{"data": label, "samples": n, "tau_rms_nm": [2], "methods": {METHOD: {"rms_error_nm": [2],
    "relative_rms_error": [2]}}}`` (the relative error is the RMS error over the RMS torque, per joint).
    """
    s = result.settings
    if lowpass is None:
        lowpass = LowPass(s.get("cutoff_hz"), causal=bool(s.get("causal", False)))
    if transient is None:
        transient = float(s.get("transient_s", 2.0))
    reg = build_regression(data, "torque", lowpass, None, transient, None, False)
    tau_rms = np.sqrt(np.mean(reg.B**2, axis=0))
    methods: dict[str, Any] = {}
    for m, p in result.estimates.items():
        err = np.sqrt(np.mean((np.einsum("nij,j->ni", reg.Y, p) - reg.B) ** 2, axis=0))
        methods[m] = {
            "rms_error_nm": err.tolist(),
            "relative_rms_error": (err / np.where(tau_rms > 0, tau_rms, np.nan)).tolist(),
        }
    result.validation = {
        "data": label,
        "samples": int(reg.B.shape[0]),
        "transient_s": transient,
        "filter": lowpass.describe(),
        "tau_rms_nm": tau_rms.tolist(),
        "methods": methods,
    }
    return result.validation


def _log_lines(s: Mapping[str, Any]) -> list[str]:
    """The header lines of an identification from a recorded log (``settings["log"]``, see
    :func:`~eval.identification.experiment.identify_log`)."""
    log = s["log"]
    decimate = s.get("decimate", 1)
    lines = [
        f"log: {log.get('path')} ({log.get('rows')} rows at {log.get('rate_hz', math.nan):.6g} Hz, "
        f"{log.get('duration_s', math.nan):.4g} s; source: {log.get('source') or 'not given'}); "
        f"{log.get('signals')}",
        f"reference coefficients ('true' column): {s.get('reference') or 'none (no arm known)'}; filter: "
        f"{s.get('filter')}; transient {s.get('transient_s')} s discarded"
        + (f"; decimated by {decimate}" if decimate and decimate > 1 else ""),
    ]
    if log.get("ignored_columns"):
        lines.append(f"ignored columns: {', '.join(log['ignored_columns'])}")
    return lines


def _report_header(result: IdentificationResult) -> list[str]:
    s = result.settings
    ex = result.excitation or {}
    if s.get("log"):
        lines = _log_lines(s)
    else:
        lines = [
            f"arm: {s.get('scenario', 'default')}; controller: {s.get('controller')} {s.get('controller_kwargs')}; "
            f"dt {s.get('dt_s')} s; env settings: {s.get('env', {})}",
            f"excitation: {ex.get('kind')} (optimised: {ex.get('optimized')}), condition number "
            f"{ex.get('condition_number', float('nan')):.4g} ({ex.get('criterion')}, scaling {ex.get('scaling')}), "
            f"duration {s.get('duration_s')} s; filter: {s.get('filter')}; transient {s.get('transient_s')} s "
            "discarded" + (f"; decimated by {s['decimate']}" if s.get("decimate", 1) > 1 else ""),
        ]
    usage = ex.get("usage_run") or ex.get("usage")
    if usage:
        frac = (ex.get("limits") or {}).get("current_fraction")
        lines.append(
            f"excitation limit use over the run (1 = at the limit; current limit {frac} i_max): q "
            f"{_fmt_pair(usage.get('q'))}, qd {_fmt_pair(usage.get('qd'))}, feed-forward current "
            f"{_fmt_pair(usage.get('current'))}"
        )
    for src, sel in result.selection.items():
        regime = (
            f"|X| <= {sel.get('x_threshold_nm')} N m"
            if sel.get("x_threshold_nm") is not None
            else "no regime selection"
        )
        x_rms = sel.get("x_rms_nm") or []
        measured = f"measured |X| RMS {_fmt_pair(x_rms)} N m; " if all(_finite(v) for v in x_rms) else ""
        saturated = (
            f"; saturated after the transient {_fmt_pair([100 * v for v in sel.get('saturated_fraction') or []])} %"
            if (s.get("log") or {}).get("saturated", True)
            else ""
        )
        lines.append(
            f"{src} samples: {sel.get('selected')} of {sel.get('steps')} ({regime}); {measured}right-hand side RMS "
            f"{_fmt_pair(sel.get('b_rms_nm'))} N m{saturated}"
        )
    bad = {m: c for m, c in result.consistency.items() if not c["consistent"]}
    if result.consistency:
        lo, hi = next(iter(result.consistency.values()))["q2_range"]
        ok = [m for m in result.consistency if m not in bad]
        lines.append(
            f"physically consistent (mass matrix positive definite for q2 in [{lo:.3g}, {hi:.3g}] rad, friction "
            f">= 0): {', '.join(ok) or 'none'}"
        )
        lines.extend(f"  not consistent: {m}: {'; '.join(c['problems'])}" for m, c in bad.items())
    if result.validation:
        v = result.validation
        lines.append(
            f"cross-validation on {v.get('data') or 'a second experiment'} ({v['samples']} samples, torque RMS "
            f"{_fmt_pair(v['tau_rms_nm'])} N m): torque prediction error RMS per joint, N m (% of the torque RMS):"
        )
        for m, e in v["methods"].items():
            rel = ", ".join(_pct(x, ".2f") for x in e["relative_rms_error"])
            lines.append(f"  {m}: {_fmt_pair(e['rms_error_nm'])} ({rel})")
    lines.extend(f"WARNING: {w}" for w in result.warnings)
    return lines


def _finite(v: Any) -> bool:
    try:
        return math.isfinite(float(v))
    except (TypeError, ValueError):
        return False


def _fmt_pair(v: Any) -> str:
    try:
        return "(" + ", ".join(f"{float(x):.3g}" for x in v) + ")"
    except TypeError:
        return str(v)


def _report_text(result: IdentificationResult) -> str:
    return "\n".join(_report_header(result)) + "\n\n" + result.summary()


def _report_markdown(result: IdentificationResult) -> str:
    return "# Table I reproduced\n\n" + "\n".join(f"- {l}" for l in _report_header(result)) + "\n\n" + result.markdown()


# -- the tables of rfac-bench report (eval.report.TABLES) ----------------------------------------
#: The paper's Table I, columns "Cal." and "Sim." (coefficient names of ``rfac_gym.COEFFICIENTS``).
PAPER_TABLE_I: dict[str, tuple[float, float]] = {
    "m11": (0.442, 0.442),
    "m11p": (0.028, 0.027),
    "m12": (0.009, 0.008),
    "m12p": (0.014, 0.015),
    "n11": (0.014, 0.014),
    "n12": (0.030, 0.028),
    "f11": (0.001, 0.004),
    "m21": (0.009, 0.009),
    "m21p": (0.014, 0.015),
    "m22": (0.222, 0.222),
    "n21": (0.014, 0.013),
    "f22": (0.001, 0.006),
}


def _methods(run: Run) -> list[str]:
    methods = run.data.get("settings", {}).get("methods")
    if not methods:
        methods = list(run.data.get("relative_error", {}))
    return [str(m) for m in methods]


def _sig(x: Any) -> str:
    """Two or three significant digits, as a percentage table wants them."""
    v = number(x)
    if not math.isfinite(v):
        return "n/a"
    a = abs(v)
    return f"{v:.0f}" if a >= 10 else (f"{v:.1f}" if a >= 1 else f"{v:.2f}")


def render_table1(run: Run) -> str:
    """``table1``: the paper's Table I with every method's estimates."""
    coeffs = run.data["coefficients"]
    rel = run.data.get("relative_error", {})
    worst = run.data.get("max_relative_error", {})
    methods = _methods(run)
    head = ["Var.", "paper's formula", "this arm", "paper Cal. / Sim.", "true"] + [f"`{m}`" for m in methods]
    rows = []
    for name, c in coeffs.items():
        paper = PAPER_TABLE_I.get(name)
        row = [
            f"`{name}`",
            str(c.get("formula_paper", "")),
            str(c.get("formula_arm", "")),
            f"{paper[0]:.3f} / {paper[1]:.3f}" if paper else "",
            cell(c.get("true"), "{:.5g}"),
        ]
        for m in methods:
            e = number(rel.get(m, {}).get(name))
            row.append(cell(c.get(m), "{:.5g}") + (f" ({100 * e:+.2f} %)" if math.isfinite(e) else ""))
        rows.append(row)
    for group, fmt in (("inertial", "{:.2f} %"), ("viscous", "{:.1f} %")):
        rows.append(
            [f"**max \\|err\\| {group}**", "", "", "", ""]
            + [cell(worst.get(m, {}).get(group), fmt, 100.0) for m in methods]
        )
    return markdown_table(head, rows, ["---"] * len(head))


def _pair_text(v: Any, fmt: str = "{:.3g}") -> str:
    if isinstance(v, (list, tuple)):
        return "(" + ", ".join(cell(x, fmt) for x in v) + ")"
    return cell(v, fmt)


def _slash(v: Any, fmt: str) -> str:
    """``"a / b"`` for a pair, the number for a scalar, ``n/a`` for nothing."""
    if isinstance(v, (list, tuple)):
        return " / ".join(cell(x, fmt) for x in v) if v else "n/a"
    return cell(v, fmt)


def render_experiment(run: Run) -> str:
    """``experiment``: excitation, samples and regime of the experiment."""
    s = run.data.get("settings", {})
    ex = run.data.get("excitation") or {}
    dt = number(s.get("dt_s"))
    rate = cell(1.0 / dt if dt > 0 else math.nan, "{:g}")
    lines = [
        (
            f"- arm: `{s.get('scenario', 'default')}`; controller `{s.get('controller')}` "
            f"{json.dumps(s.get('controller_kwargs', {}), sort_keys=True)}; {cell(s.get('duration_s'), '{:g}')} s "
            f"at {rate} Hz, the first {cell(s.get('transient_s'), '{:g}')} s discarded; filter: {s.get('filter')}"
        )
    ]
    if ex:
        start = number(ex.get("initial_condition_number"))
        lines.append(
            f"- excitation `{ex.get('kind')}`: condition number {cell(ex.get('condition_number'), '{:.0f}')}"
            + (f" (random start: {start:.3g})" if math.isfinite(start) else "")
            + f"; peak feed-forward current {_pair_text((ex.get('usage_run') or ex.get('usage') or {}).get('current'), '{:.2f}')}"
            f" of the limit {cell((ex.get('limits') or {}).get('current_fraction'), '{:g}')} i_max"
            + (" over the whole run" if ex.get("usage_run") else "")
        )
    for src, sel in (run.data.get("selection") or {}).items():
        thr = sel.get("x_threshold_nm")
        regime = f"|X| <= {cell(thr, '{:g}')} N m" if thr is not None else "all samples after the transient"
        lines.append(
            f"- `{src}` methods: {sel.get('selected')} of the {sel.get('after_transient')} samples after "
            f"the transient ({regime}); measured "
            f"|X| RMS {_pair_text(sel.get('x_rms_nm'))} N m; right-hand side RMS "
            f"{_pair_text(sel.get('b_rms_nm'))} N m"
        )
    sat = ((run.data.get("selection") or {}).get("torque") or {}).get("saturated_fraction")
    if sat is not None:
        lines.append(
            f"- current saturated after the transient: {_slash([100 * number(v) for v in sat], '{:.2g}')} % of the steps"
        )
    lines.extend(f"- warning: {w}" for w in run.data.get("warnings") or [])
    return "\n".join(lines) + "\n"


def render_validation(run: Run) -> str:
    """Per method: worst errors, physical consistency and the cross-validation error (``--validate LOG2``)."""
    worst = run.data.get("max_relative_error", {})
    cons = run.data.get("physical_consistency") or {}
    val = run.data.get("validation") or {}
    rows = []
    for m in _methods(run):
        w, c = worst.get(m, {}), cons.get(m) or {}
        v = (val.get("methods") or {}).get(m) or {}
        ok = c.get("consistent")
        rows.append(
            [
                f"`{m}`",
                f"{_sig(100 * number(w.get('inertial')))} / {_sig(100 * number(w.get('viscous')))}",
                "n/a" if ok is None else ("yes" if ok else "no: " + "; ".join(c.get("problems") or [])),
                cell(c.get("min_eigenvalue"), "{:.3g}"),
                _slash(v.get("rms_error_nm"), "{:.3g}"),
                _slash([100 * number(x) for x in v.get("relative_rms_error") or []], "{:.2f}"),
            ]
        )
    head = ["method", "max \\|err\\| inertial / viscous [%]", "physically consistent", "min eig M [kg m^2]"]
    head += ["validation RMS error [N m]", "[% of torque RMS]"]
    caption = (
        f"Cross-validation on `{Path(str(val.get('data'))).name}` ({val.get('samples')} samples): torque prediction "
        "error per joint (1 / 2)."
        if val
        else "No validation log (`--validate LOG2`)."
    )
    return (
        caption
        + " Physically consistent: mass matrix positive definite over the elbow range, friction >= 0.\n\n"
        + markdown_table(head, rows, ["---", "---:", "---", "---:", "---:", "---:"])
    )

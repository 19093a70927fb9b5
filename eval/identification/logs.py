"""The identification log: the format of a recorded experiment, its reader and checks, and the exports.

A log is a table with one row per sample (CSV, or Parquet with the ``sweep``/``test`` extra's pyarrow), named
columns, and metadata in ``#`` comment lines at the top of a CSV (``# key: value``) or in the Parquet schema's
key-value metadata (the same keys and values). Anything that can record the arm, a real arm's controller or
another simulator, can write one; ``rfac-bench identify --data LOG`` identifies from it
(:func:`~eval.identification.experiment.identify_log`), and ``rfac-bench identify --export-log FILE`` writes
the simulated experiment in this format (:func:`write_log`).

Columns (units in brackets; a declared ``units`` entry may choose another unit of the same kind, see below):

==============================================  ==========  =======================================================
column                                          unit        meaning
==============================================  ==========  =======================================================
``t``                                           s           sample time, uniformly spaced (the first row is t = 0
                                                            for the transient)
``q1``, ``q2``                                  rad         measured joint angles (required)
``qd1``, ``qd2``                                rad/s       measured joint velocities (optional: else central
                                                            differences of ``q``, then the parallel low-pass)
``tau1``, ``tau2``                              N m         applied joint torques, or ...
``i1``, ``i2``                                  A           ... motor currents: ``tau = n_r k_t i`` (paper eq. 5)
                                                            with the drive constants of the arm
``phi_hat1``, ``phi_hat2``                      N m         the adaptive controller's estimate of ``phi`` (optional;
                                                            the paper's route, eq. 25)
``q_d1`` ... ``qd_d1`` ... ``qdd_d1`` ...       rad, rad/s, the reference and its derivatives (optional, all six:
                                                rad/s^2     the instruments of IDIM-IV)
``saturated1``, ``saturated2``                  0 / 1       whether the drive's current was at its limit (optional)
==============================================  ==========  =======================================================

One of the torque pairs is required (with both, ``tau`` is used and ``i`` ignored). Other columns are ignored and
listed in the report. Metadata keys (all optional): ``format`` (``rfac-gym-log/1``), ``source`` (free text),
``sample_rate_hz`` (checked against ``t``), ``hold_s``, ``units`` (``q1=deg, i1=mA, ...``: ``t`` in s or ms,
angles rad or deg, velocities rad/s or deg/s, accelerations rad/s^2 or deg/s^2, torques N m, currents A or mA;
values are converted when the log is read), ``arm`` (a JSON object of ``ArmParams`` fields: the arm the log
comes from, for the drive constants and the reference column of the report; ``--arm`` overrides it),
``estimator_lag`` (a JSON list ``[a_0, ..., a_{m-1}]`` of the ``rfac`` update law, eq. 22, for the ``phi_lag``
methods) and ``controller`` (free text).

Timing (``hold_s``): the joint signals are samples at ``t``; the torque (or current), ``phi_hat`` and
``saturated`` of a row were applied for ``hold_s`` seconds after it (a zero-order hold), so the value stands for
the time ``t + hold_s / 2``. The default is the sample period: the controller's own log at its own rate, where the
row's torque is held until the next row (then the last row's torque is not used and may be empty). ``hold_s =
0`` is a torque measured at the row's instant; a controller faster than the logger has ``hold_s`` = its control
period. The reader interpolates the torque linearly to the middle of each sample interval, where the
identification takes the state and the acceleration (:func:`~eval.identification.regression.build_regression`).

Checks (every one before any fit; a :class:`LogError`, a ``ValueError``, names the column and the rows, data rows
numbered from 1, with the file's line numbers for a CSV): an unreadable or empty file, duplicate or missing
columns (with a "did you mean"), incomplete pairs or reference, rows of the wrong length, values that are not
numbers, NaN or infinite values, a time that does not increase, gaps and non-uniform sampling (timestamps whose
intervals differ from the median by more than :data:`JITTER_WARN` but at most :data:`JITTER_MAX` give a
:class:`LogWarning` and are treated as uniform),
a ``sample_rate_hz`` that disagrees with ``t``, angles beyond a full turn (degrees?) unless their unit is
declared, velocities that are not the derivative of the angles, ``saturated`` values other than 0 and 1, and an
unknown ``format`` or unit. A log is only ever read: nothing here writes to it.

Public API: :data:`LOG_COLUMNS`, :func:`read_log` -> :class:`Log` (:meth:`Log.to_experiment` gives the
:class:`~eval.identification.data.ExperimentData` the estimators use), :func:`load_log` (both at once),
:func:`write_log` (an experiment as a log) and :func:`write_excitation` (an excitation design as a table to run on
an arm, with the limits it was checked against).
"""

from __future__ import annotations

import difflib
import gzip
import io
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

from rfac_gym.io import atomic_write_bytes, atomic_write_text
from rfac_gym.model import ArmModel, ArmParams

from .data import ExperimentData
from .excitation import ExcitationDesign, limit_usage

__all__ = [
    "LOG_FORMAT",
    "EXCITATION_FORMAT",
    "LOG_COLUMNS",
    "COLUMN_GROUPS",
    "EXPORT_GROUPS",
    "UNITS",
    "JITTER_WARN",
    "JITTER_MAX",
    "LogError",
    "LogWarning",
    "Log",
    "read_log",
    "load_log",
    "write_log",
    "write_excitation",
    "EXCITATION_COLUMNS",
]

#: The ``format`` metadata of a log and of an exported excitation.
LOG_FORMAT = "rfac-gym-log/1"
EXCITATION_FORMAT = "rfac-gym-excitation/1"

#: Column -> (kind of unit, meaning). The kind selects the allowed units (:data:`UNITS`, first = the default).
LOG_COLUMNS: dict[str, tuple[str, str]] = {
    "t": ("time", "sample time"),
    "q1": ("angle", "joint 1 angle"),
    "q2": ("angle", "joint 2 angle"),
    "qd1": ("velocity", "joint 1 velocity"),
    "qd2": ("velocity", "joint 2 velocity"),
    "tau1": ("torque", "joint 1 applied torque"),
    "tau2": ("torque", "joint 2 applied torque"),
    "i1": ("current", "motor 1 current"),
    "i2": ("current", "motor 2 current"),
    "phi_hat1": ("torque", "controller's phi estimate, joint 1"),
    "phi_hat2": ("torque", "controller's phi estimate, joint 2"),
    "q_d1": ("angle", "reference angle, joint 1"),
    "q_d2": ("angle", "reference angle, joint 2"),
    "qd_d1": ("velocity", "reference velocity, joint 1"),
    "qd_d2": ("velocity", "reference velocity, joint 2"),
    "qdd_d1": ("acceleration", "reference acceleration, joint 1"),
    "qdd_d2": ("acceleration", "reference acceleration, joint 2"),
    "saturated1": ("flag", "drive 1 at its current limit (0/1)"),
    "saturated2": ("flag", "drive 2 at its current limit (0/1)"),
}
#: Groups of columns that come together (all or none).
COLUMN_GROUPS: dict[str, tuple[str, ...]] = {
    "t": ("t",),
    "q": ("q1", "q2"),
    "qd": ("qd1", "qd2"),
    "tau": ("tau1", "tau2"),
    "i": ("i1", "i2"),
    "phi_hat": ("phi_hat1", "phi_hat2"),
    "reference": ("q_d1", "q_d2", "qd_d1", "qd_d2", "qdd_d1", "qdd_d2"),
    "saturated": ("saturated1", "saturated2"),
}
#: Groups :func:`write_log` can write (``t`` always).
EXPORT_GROUPS: tuple[str, ...] = ("q", "qd", "tau", "i", "phi_hat", "reference", "saturated")
#: Groups held over the sample interval (``hold_s``); the others are samples at ``t``.
_HELD = ("tau", "i", "phi_hat", "saturated")

#: Kind -> {unit: factor to SI}; the first unit of each kind is the format's own.
UNITS: dict[str, dict[str, float]] = {
    "time": {"s": 1.0, "ms": 1e-3},
    "angle": {"rad": 1.0, "deg": math.pi / 180.0},
    "velocity": {"rad/s": 1.0, "deg/s": math.pi / 180.0},
    "acceleration": {"rad/s^2": 1.0, "rad/s2": 1.0, "deg/s^2": math.pi / 180.0, "deg/s2": math.pi / 180.0},
    "torque": {"N m": 1.0, "Nm": 1.0, "N.m": 1.0, "N*m": 1.0},
    "current": {"A": 1.0, "mA": 1e-3},
    "flag": {"0/1": 1.0, "1": 1.0, "bool": 1.0},
}
#: Metadata keys the reader uses (others are kept and listed as not used).
METADATA_KEYS: tuple[str, ...] = (
    "format",
    "source",
    "sample_rate_hz",
    "hold_s",
    "units",
    "arm",
    "estimator_lag",
    "controller",
)
#: Timestamps whose intervals differ from the median by more than this fraction (but at most :data:`JITTER_MAX`)
#: give a :class:`LogWarning` and the log is treated as uniformly sampled.
JITTER_WARN: float = 1e-6
#: Intervals farther than this fraction from the median are an error (non-uniform sampling, or a gap).
JITTER_MAX: float = 0.05
#: A velocity column must match the derivative of its angle with a least-squares slope in this range.
_SLOPE_RANGE = (0.5, 2.0)
#: The columns of an exported excitation (:func:`write_excitation`).
EXCITATION_COLUMNS: tuple[str, ...] = (
    "t",
    "q_d1",
    "q_d2",
    "qd_d1",
    "qd_d2",
    "qdd_d1",
    "qdd_d2",
    "tau_ff1",
    "tau_ff2",
    "i_ff1",
    "i_ff2",
)


class LogError(ValueError):
    """A log that cannot be used: the message names the file, the column(s) and the rows."""


class LogWarning(UserWarning):
    """A log that can be used with care (jittered timestamps, currents far above the drive limit, ...)."""


# -- rows in messages -------------------------------------------------------------------------------------------
def _runs(idx: Sequence[int]) -> list[tuple[int, int]]:
    out: list[tuple[int, int]] = []
    for i in idx:
        if out and i == out[-1][1] + 1:
            out[-1] = (out[-1][0], i)
        else:
            out.append((i, i))
    return out


def _ranges(values: Sequence[int]) -> str:
    runs = _runs(values)
    text = ", ".join(str(a) if a == b else f"{a}-{b}" for a, b in runs[:6])
    return text + (", ..." if len(runs) > 6 else "")


# -- the table --------------------------------------------------------------------------------------------------
@dataclass
class Log:
    """A log as read by :func:`read_log`: the columns it uses (floats, in the format's units), its metadata and
    what the checks found.

    Attributes:
        path: the file.
        columns: used column -> ``(rows,)`` float64 array, converted to the format's units (NaN = empty).
        metadata: every metadata entry (``key -> str``, JSON values parsed where the key expects them).
        lines: for a CSV, the file line of each data row (for messages); None for Parquet.
        ignored: columns present but not used (extra columns, or ``i1, i2`` when torques are given).
        unused_metadata: metadata keys the reader does not use.
        units: the unit each used column was declared in (default: the format's own).
        warnings: what the checks warned about (also issued as :class:`LogWarning`), one sentence each.
        dt: the sample period [s].
    """

    path: str
    columns: dict[str, NDArray[np.float64]]
    metadata: dict[str, Any]
    lines: NDArray[np.int64] | None
    ignored: list[str] = field(default_factory=list)
    unused_metadata: list[str] = field(default_factory=list)
    units: dict[str, str] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    dt: float = math.nan

    # -- what the log holds
    @property
    def rows(self) -> int:
        return int(self.columns["t"].shape[0])

    def has(self, group: str) -> bool:
        return all(c in self.columns for c in COLUMN_GROUPS[group])

    @property
    def torque_source(self) -> str:
        """``"tau"`` (torques) or ``"i"`` (currents)."""
        return "tau" if self.has("tau") else "i"

    @property
    def estimator_lag(self) -> list[float] | None:
        """The update-law coefficients ``a_0..a_{m-1}`` of the metadata ``estimator_lag`` (or None)."""
        v = self.metadata.get("estimator_lag")
        return None if v is None else [float(x) for x in v]

    @property
    def arm(self) -> ArmParams | None:
        """The arm of the metadata ``arm`` (or None)."""
        v = self.metadata.get("arm")
        return None if v is None else ArmParams.from_dict(v)

    def where(self, rows: Sequence[int] | NDArray[np.integer]) -> str:
        """``"rows 5-7, 12 (file lines 11-13, 18)"`` for 0-based row indices (data rows are numbered from 1)."""
        idx = [int(i) for i in rows]
        text = f"row{'s' if len(idx) > 1 else ''} {_ranges([i + 1 for i in idx])}"
        if len(idx) > 1 and len(_runs(idx)) > 1:
            text += f" ({len(idx)} rows)"
        if self.lines is not None:
            text += f" (file line{'s' if len(idx) > 1 else ''} {_ranges([int(self.lines[i]) for i in idx])})"
        return text

    def error(self, message: str) -> LogError:
        return LogError(f"log {self.path!r}: {message}")

    def describe(self) -> str:
        """One line on the signals: torque or current, velocity logged or differentiated, reference, phi_hat."""
        parts = [
            "torques tau1, tau2" if self.torque_source == "tau" else "currents i1, i2 (tau = n_r k_t i, eq. 5)",
            "velocities logged" if self.has("qd") else "velocities differentiated from q",
            "reference logged" if self.has("reference") else "no reference",
            "phi_hat logged" if self.has("phi_hat") else "no phi_hat",
        ]
        if self.has("saturated"):
            parts.append("saturation logged")
        return "; ".join(parts)

    def info(self, hold_s: float | None = None) -> dict[str, Any]:
        """The log's description for the result JSON (``settings["log"]``)."""
        t = self.columns["t"]
        return {
            "path": self.path,
            "rows": self.rows,
            "rate_hz": 1.0 / self.dt,
            "duration_s": float(t[-1] - t[0]),
            "source": self.metadata.get("source"),
            "controller": self.metadata.get("controller"),
            "signals": self.describe(),
            "torque": self.torque_source,
            "velocity": "logged" if self.has("qd") else "differentiated",
            "reference": self.has("reference"),
            "phi_hat": self.has("phi_hat"),
            "saturated": self.has("saturated"),
            "hold_s": self._hold(hold_s),
            "units": dict(self.units),
            "ignored_columns": list(self.ignored),
            "unused_metadata": list(self.unused_metadata),
        }

    # -- conversion
    def _hold(self, hold_s: float | None) -> float:
        if hold_s is None:
            hold_s = self.metadata.get("hold_s")
        if hold_s is None:
            return self.dt
        h = float(hold_s)
        if not (math.isfinite(h) and -1e-9 * self.dt <= h <= self.dt * (1 + 1e-9)):
            raise self.error(
                f"hold_s = {hold_s!r} must be between 0 (a torque measured at the row's instant) and the sample "
                f"period {self.dt:.6g} s (the torque held until the next row)"
            )
        return min(max(h, 0.0), self.dt)

    def torque_per_amp(self, arm: ArmParams | None) -> NDArray[np.float64]:
        """``n_r k_t`` [N m/A] per joint of ``arm`` (default: the log's metadata arm, else ``ArmParams()``)."""
        a = arm if arm is not None else (self.arm or ArmParams())
        return a.torque_per_amp

    def to_experiment(self, arm: ArmParams | None = None, hold_s: float | None = None) -> ExperimentData:
        """The log as the :class:`ExperimentData` the estimators use: ``K = rows - 1`` sample intervals.

        Args:
            arm: the arm whose drive constants convert currents to torques (paper eq. 5, ``tau = n_r k_t i``);
                default: the log's metadata ``arm``, else ``ArmParams()``.
            hold_s: how long [s] each row's torque was applied after ``t`` (default: the metadata's
                ``hold_s``, else the sample period; see the module docstring). The torque, ``phi_hat`` and
                ``saturated`` of interval k are interpolated to its middle ``t_k + dt / 2``.

        Without ``qd1, qd2`` the velocities are central differences of ``q`` (``numpy.gradient``, second order);
        the parallel low-pass that :func:`~eval.identification.regression.build_regression` applies to every
        signal then makes them the derivative of the low-passed angles (the filter is linear).

        Raises:
            LogError: a held column empty in the last row although ``hold_s`` is shorter than the period.
        """
        c = self.columns
        dt = self.dt
        hold = self._hold(hold_s)
        w = hold / dt
        exact_hold = abs(w - 1.0) <= 1e-9
        K = self.rows - 1
        q = np.column_stack([c["q1"], c["q2"]])
        qd = np.column_stack([c["qd1"], c["qd2"]]) if self.has("qd") else np.gradient(q, dt, axis=0, edge_order=2)
        if self.has("tau"):
            tau_rows = np.column_stack([c["tau1"], c["tau2"]])
        else:
            tau_rows = np.column_stack([c["i1"], c["i2"]]) * self.torque_per_amp(arm)
        phi_rows = np.column_stack([c["phi_hat1"], c["phi_hat2"]]) if self.has("phi_hat") else None
        sat_rows = np.column_stack([c["saturated1"], c["saturated2"]]) > 0.5 if self.has("saturated") else None
        if not exact_hold:
            for group in _HELD:
                if self.has(group):
                    empty = [n for n in COLUMN_GROUPS[group] if not math.isfinite(c[n][-1])]
                    if empty:
                        raise self.error(
                            f"column(s) {', '.join(empty)} empty in the last {self.where([K])}: with hold_s = "
                            f"{hold:.6g} s, shorter than the sample period {dt:.6g} s, the last row's value is used"
                        )

        def step(v: NDArray[np.float64]) -> NDArray[np.float64]:
            if exact_hold:
                return v[:-1].copy()
            return v[:-1] + 0.5 * (1.0 - w) * (v[1:] - v[:-1])

        nan = np.full((K + 1, 2), np.nan)
        ref = (
            [np.column_stack([c[f"{p}1"], c[f"{p}2"]]) for p in ("q_d", "qd_d", "qdd_d")]
            if self.has("reference")
            else [nan, nan.copy(), nan.copy()]
        )
        if sat_rows is None:
            saturated = np.zeros((K, 2), dtype=bool)
        else:
            saturated = sat_rows[:-1] if exact_hold else sat_rows[:-1] | sat_rows[1:]
        return ExperimentData(
            dt=dt,
            q=q,
            qd=qd,
            q_d=ref[0],
            qd_d=ref[1],
            qdd_d=ref[2],
            tau=step(tau_rows),
            phi_hat=step(phi_rows) if phi_rows is not None else np.full((K, 2), np.nan),
            saturated=saturated,
            meta={"log": self.path, "source": self.metadata.get("source"), "hold_s": hold},
        )


# -- reading ----------------------------------------------------------------------------------------------------
def _kind(path: Path) -> str:
    name = path.name.lower()
    if name.endswith((".csv", ".csv.gz")):
        return "csv"
    if name.endswith((".parquet", ".pq")):
        return "parquet"
    raise LogError(f"log {str(path)!r}: unknown file type; a log is a .csv, .csv.gz or .parquet file")


def _parse_metadata_value(key: str, value: str, where: str) -> Any:
    """JSON for ``arm`` and ``estimator_lag``, a float for ``sample_rate_hz`` and ``hold_s``, else the text."""
    if key in ("arm", "estimator_lag"):
        try:
            v = json.loads(value)
        except json.JSONDecodeError as exc:
            raise LogError(f"{where}: metadata {key!r} is not valid JSON ({exc.msg}): {value[:80]!r}") from None
        if key == "arm":
            if not isinstance(v, dict):
                raise LogError(f"{where}: metadata 'arm' must be a JSON object of ArmParams fields, got {value[:80]!r}")
            try:
                ArmParams.from_dict(v)
            except (TypeError, ValueError) as exc:
                raise LogError(f"{where}: metadata 'arm': {exc}") from None
        elif not (
            isinstance(v, list)
            and v
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)
        ):
            raise LogError(
                f"{where}: metadata 'estimator_lag' must be a JSON list of the update law's a_0 .. a_(m-1), e.g. "
                f"[80.0], got {value[:80]!r}"
            )
        return v
    if key in ("sample_rate_hz", "hold_s"):
        try:
            f = float(value)
        except ValueError:
            raise LogError(f"{where}: metadata {key!r} must be a number, got {value!r}") from None
        ok = math.isfinite(f) and (f > 0 if key == "sample_rate_hz" else f >= 0)
        if not ok:
            rel = "> 0 Hz" if key == "sample_rate_hz" else ">= 0 s"
            raise LogError(f"{where}: metadata {key!r} must be a finite number {rel}, got {value!r}")
        return f
    return value


def _read_text(path: Path) -> str:
    from rfac_gym.io import read_file_bytes

    try:
        raw = read_file_bytes(path, f"log {str(path)!r}")
    except ValueError as exc:
        raise LogError(str(exc)) from None
    if path.name.lower().endswith(".gz"):
        try:
            raw = gzip.decompress(raw)
        except (OSError, EOFError) as exc:
            raise LogError(f"log {str(path)!r} is not a valid gzip file: {exc}") from None
    if raw.startswith(b"\xef\xbb\xbf"):
        raw = raw[3:]
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise LogError(f"log {str(path)!r} is not UTF-8 text (byte offset {exc.start}); save it as UTF-8") from None


def _read_csv(path: Path) -> tuple[list[str], dict[str, list[str]], list[int], dict[str, str]]:
    """Header, column -> cells (strings), the file line of each data row, raw metadata."""
    import csv

    label = f"log {str(path)!r}"
    text = _read_text(path)
    header: list[str] | None = None
    header_line = 0
    meta: dict[str, str] = {}
    cells: list[list[str]] = []
    lines: list[int] = []
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped:
            continue
        if stripped.startswith("#"):
            if header is None:
                key, sep, value = stripped[1:].partition(":")
                key = key.strip()
                if sep and key and " " not in key:
                    if key in meta:
                        raise LogError(f"{label}: metadata {key!r} given twice (line {number})")
                    meta[key] = value.strip()
            continue
        row = next(csv.reader([line])) if '"' in line else line.split(",")
        row = [v.strip() for v in row]
        if header is None:
            header, header_line = row, number
            continue
        if len(row) != len(header):
            raise LogError(
                f"{label}: data row {len(cells) + 1} (file line {number}) has {len(row)} values, the header "
                f"(line {header_line}) names {len(header)} columns"
            )
        cells.append(row)
        lines.append(number)
    if header is None:
        raise LogError(f"{label} holds no header line (and no data): expected a CSV with a header such as t,q1,q2,...")
    by_column = {name: [r[j] for r in cells] for j, name in enumerate(header)}
    return header, by_column, lines, meta


def _read_parquet(path: Path) -> tuple[list[str], dict[str, Any], dict[str, str]]:
    try:
        import pyarrow as pa
        import pyarrow.compute as pc
        import pyarrow.parquet as pq
    except ImportError:
        raise LogError(
            f"log {str(path)!r}: reading Parquet needs pyarrow (install the 'sweep' or 'test' extra, e.g. "
            "pip install -e '.[sweep]'), or write the log as CSV"
        ) from None
    if not path.exists():
        raise LogError(f"log {str(path)!r} does not exist")
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowException) as exc:
        raise LogError(f"log {str(path)!r} is not a readable Parquet file: {exc}") from None
    meta = {
        k.decode("utf-8", "replace"): v.decode("utf-8", "replace")
        for k, v in (table.schema.metadata or {}).items()
        if not k.startswith(b"pandas") and not k.startswith(b"ARROW")
    }
    columns: dict[str, Any] = {}
    for name in table.column_names:
        col = table.column(name)
        if pa.types.is_floating(col.type) or pa.types.is_integer(col.type) or pa.types.is_boolean(col.type):
            columns[name] = pc.cast(col, pa.float64()).to_numpy(zero_copy_only=False)
        else:
            columns[name] = [None if v is None else str(v) for v in col.to_pylist()]
    return list(table.column_names), columns, meta


def _to_float(name: str, values: Any, where: Any, label: str) -> NDArray[np.float64]:
    """A column of strings (or floats) as float64; empty cells are NaN; a cell that is not a number is an error
    naming the column, the rows and the text."""
    if isinstance(values, np.ndarray) and values.dtype == np.float64:
        return values
    cells = ["nan" if v is None or v == "" else v for v in values]
    try:
        return np.asarray(cells, dtype=np.float64)
    except ValueError:
        pass
    bad = []
    for i, v in enumerate(cells):
        try:
            float(v)
        except ValueError:
            bad.append(i)
    first = cells[bad[0]]
    raise LogError(
        f"{label}: column {name!r} has values that are not numbers in {where(bad)}, e.g. {first!r}: every cell must "
        "be a number (empty = no value)"
    )


def _units(meta: Mapping[str, str], header: Sequence[str], label: str) -> dict[str, str]:
    """Parse ``units`` (``name=unit, ...``); unknown units of known columns are errors."""
    text = meta.get("units")
    out: dict[str, str] = {}
    if not text:
        return out
    for part in text.split(","):
        if not part.strip():
            continue
        name, sep, unit = part.partition("=")
        name, unit = name.strip(), unit.strip()
        if not sep or not name:
            raise LogError(
                f"{label}: metadata 'units' must read 'column=unit, ...' (e.g. 'q1=deg, i1=mA'), got {text!r}"
            )
        if name not in LOG_COLUMNS:
            continue  # an extra column's unit: not ours to check
        allowed = UNITS[LOG_COLUMNS[name][0]]
        if unit not in allowed:
            raise LogError(
                f"{label}: metadata 'units': column {name!r} in {unit!r} is not supported; allowed: "
                f"{', '.join(repr(u) for u in allowed)}"
            )
        out[name] = unit
    return out


def read_log(path: str | os.PathLike[str]) -> Log:
    """Read and check a log (CSV, ``.csv.gz`` or Parquet; see the module docstring for the format).

    Every structural check runs here, before anything is estimated; :meth:`Log.to_experiment` does the
    conversion. The file is only read.

    Returns:
        :class:`Log`, with the warnings of the checks (also issued as :class:`LogWarning`).

    Raises:
        LogError: (a ``ValueError``) naming the file, the column(s) and the rows of the problem.
    """
    p = Path(path)
    label = f"log {str(p)!r}"
    kind = _kind(p)
    if kind == "csv":
        header, raw, line_list, meta_raw = _read_csv(p)
        lines: NDArray[np.int64] | None = np.asarray(line_list, dtype=np.int64)
    else:
        header, raw, meta_raw = _read_parquet(p)
        lines = None
    dupes = sorted({h for h in header if header.count(h) > 1})
    if dupes:
        raise LogError(f"{label}: column(s) {dupes} appear more than once in the header")
    n_rows = len(next(iter(raw.values()))) if raw else 0
    if len(header) == 1 and any(sep in header[0] for sep in (";", "\t", " ")):
        raise LogError(
            f"{label}: the header has one column {header[0]!r}: the log must be comma-separated (t,q1,q2,...)"
        )
    # -- columns
    present = set(header)
    missing_required = [c for c in ("t", "q1", "q2") if c not in present]
    torque_groups = [g for g in ("tau", "i") if any(c in present for c in COLUMN_GROUPS[g])]
    if missing_required or not torque_groups:
        missing = missing_required + ([] if torque_groups else ["tau1", "tau2 (or i1, i2)"])
        unknown = [h for h in header if h not in LOG_COLUMNS]
        hints = []
        for m in missing_required + ([] if torque_groups else ["tau1", "tau2", "i1", "i2"]):
            close = difflib.get_close_matches(m, unknown, n=1, cutoff=0.6)
            if close:
                hints.append(f"{close[0]!r} for {m!r}?")
        hint = f" (did you mean {', '.join(hints)})" if hints else ""
        raise LogError(
            f"{label}: missing column(s) {', '.join(missing)}{hint}; the header has {', '.join(header) or 'nothing'}. "
            "A log needs t [s], q1, q2 [rad] and tau1, tau2 [N m] or i1, i2 [A]"
        )
    for group, cols in COLUMN_GROUPS.items():
        have = [c for c in cols if c in present]
        if have and len(have) != len(cols):
            lack = [c for c in cols if c not in present]
            raise LogError(
                f"{label}: column(s) {', '.join(have)} without {', '.join(lack)}: the {group} columns "
                f"{', '.join(cols)} come together (all or none)"
            )
    used_groups = [g for g in COLUMN_GROUPS if all(c in present for c in COLUMN_GROUPS[g])]
    if "tau" in used_groups and "i" in used_groups:
        used_groups.remove("i")
    used = [c for g in used_groups for c in COLUMN_GROUPS[g]]
    ignored = [h for h in header if h not in used]
    if n_rows == 0:
        raise LogError(f"{label} has a header but no data rows")
    units = _units(meta_raw, header, label)

    def where(idx: Sequence[int] | NDArray[np.integer]) -> str:
        return Log(str(p), {}, {}, lines).where(idx)

    # -- metadata
    metadata: dict[str, Any] = {}
    for key, value in meta_raw.items():
        metadata[key] = _parse_metadata_value(key, value, label) if key in METADATA_KEYS else value
    fmt = metadata.get("format")
    if fmt is not None and fmt != LOG_FORMAT:
        raise LogError(f"{label}: metadata format {fmt!r} is not a log; this reader knows {LOG_FORMAT!r}")
    unused = [k for k in metadata if k not in METADATA_KEYS]
    # -- values
    columns: dict[str, NDArray[np.float64]] = {}
    for name in used:
        v = _to_float(name, raw[name], where, label)
        columns[name] = v * UNITS[LOG_COLUMNS[name][0]][units.get(name, next(iter(UNITS[LOG_COLUMNS[name][0]])))]
    log = Log(str(p), columns, metadata, lines, ignored, unused, units)
    _check_values(log, used_groups)
    for w in log.warnings:
        warnings.warn(w, LogWarning, stacklevel=2)
    return log


def _check_values(log: Log, groups: Sequence[str]) -> None:
    """NaN/inf, time, sample rate, degrees, velocity consistency, flags; fills ``log.dt`` and ``log.warnings``."""
    c = log.columns
    n = log.rows
    for name, v in c.items():
        held = any(name in COLUMN_GROUPS[g] for g in _HELD)
        check = v[:-1] if held else v  # the last row's held value may be empty (checked with hold_s later)
        bad = np.flatnonzero(~np.isfinite(check))
        if bad.size:
            kinds = sorted({"empty or NaN" if np.isnan(check[i]) else "infinite" for i in bad[:50]})
            raise log.error(
                f"column {name!r} is {' / '.join(kinds)} in {log.where(bad)}: every used cell must be a finite "
                "number" + (" (only the last row of a held column may be empty)" if held else "")
            )
        if held and np.isinf(v[-1]):
            raise log.error(f"column {name!r} is infinite in the last {log.where([n - 1])}")
    if n < 3:
        raise log.error(f"has {n} data row(s); identification needs many (at least 10 per unknown)")
    # -- time: increasing, uniform
    t = c["t"]
    d = np.diff(t)
    back = np.flatnonzero(d <= 0)
    if back.size:
        i = int(back[0])
        raise log.error(
            f"column 't' does not increase at {log.where(back + 1)} (t = {t[i]:.9g} s, then {t[i + 1]:.9g} s): "
            "timestamps must be strictly increasing (sort the log, or remove repeated rows)"
        )
    period = float(np.median(d))
    rel = d / period - 1.0
    gaps = np.flatnonzero(rel > 0.5)
    if gaps.size:
        i = int(gaps[0])
        raise log.error(
            f"column 't' has a gap of {d[i]:.6g} s ({d[i] / period:.3g} sample periods) between rows {i + 1} and "
            f"{i + 2}{'' if log.lines is None else f' (file lines {log.lines[i]} and {log.lines[i + 1]})'}"
            f" (t = {t[i]:.9g} to {t[i + 1]:.9g} s; {gaps.size} gap(s) in all): the log must be uniformly sampled "
            "without gaps; split it at the gap or resample it"
        )
    far = np.flatnonzero(np.abs(rel) > JITTER_MAX)
    if far.size:
        i = int(far[np.argmax(np.abs(rel[far]))])
        raise log.error(
            f"column 't' is not uniformly sampled: intervals differ from the median {period:.6g} s by up to "
            f"{100 * abs(rel[i]):.3g} % (more than {100 * JITTER_MAX:g} %) at the intervals ending in "
            f"{log.where(far + 1)}: resample the log to a uniform rate (or, if t was written with too few digits, write "
            "it with more)"
        )
    jitter = float(np.max(np.abs(rel)))
    if jitter > JITTER_WARN:
        worst = np.argsort(-np.abs(rel))[:5]
        log.warnings.append(
            f"log {log.path!r}: column 't' jitters by up to {100 * jitter:.3g} % of the sample period (worst at "
            f"{log.where(np.sort(worst + 1))}); treated as uniformly sampled at {1 / period:.6g} Hz"
        )
    dt = float((t[-1] - t[0]) / (n - 1))
    rate = log.metadata.get("sample_rate_hz")
    if rate is not None:
        if abs(rate * dt - 1.0) > max(1e-6, jitter):
            raise log.error(
                f"metadata sample_rate_hz = {rate:g} Hz disagrees with column 't' ({1 / dt:.6g} Hz from rows 1 to {n})"
            )
        dt = 1.0 / rate
    log.dt = dt
    # -- angles in degrees? velocities that are not the derivative of the angles?
    for name in ("q1", "q2", "q_d1", "q_d2"):
        if name in c and name not in log.units:
            big = np.flatnonzero(np.abs(c[name]) > 2 * math.pi)
            if big.size:
                raise log.error(
                    f"column {name!r} exceeds a full turn (|{name}| > 2 pi rad, up to {np.max(np.abs(c[name])):.4g}) "
                    f"in {log.where(big)}: it looks like degrees. Angles are in rad; if they are degrees, declare "
                    f"'# units: {name}=deg'; if the joint really turns that far, declare '# units: {name}=rad'"
                )
    pairs = [
        ("q1", "qd1"),
        ("q2", "qd2"),
        ("q_d1", "qd_d1"),
        ("q_d2", "qd_d2"),
        ("qd_d1", "qdd_d1"),
        ("qd_d2", "qdd_d2"),
    ]
    for x, xd in pairs:
        if x in c and xd in c and n >= 5:
            a = (c[x][2:] - c[x][:-2]) / (2 * dt)
            b = c[xd][1:-1]
            bb = float(b @ b)
            if bb <= 0 or float(a @ a) <= 1e-12 * max(bb, 1e-300):
                continue  # the joint does not move: nothing to compare
            slope = float(a @ b) / bb
            if not _SLOPE_RANGE[0] <= slope <= _SLOPE_RANGE[1]:
                raise log.error(
                    f"column {xd!r} is not the derivative of {x!r}: the least-squares slope of d{x}/dt on {xd} over rows "
                    f"2 to {n - 1} is {slope:.4g}, not 1 (degrees against radians gives 57.3 or 0.0175; a wrong "
                    f"unit, sign or column?). Declare the units ('# units: {x}=deg, {xd}=deg/s') or fix the column"
                )
    for name in ("saturated1", "saturated2"):
        if name in c:
            v = c[name]
            bad = np.flatnonzero(np.isfinite(v) & (v != 0) & (v != 1))
            if bad.size:
                raise log.error(f"column {name!r} must be 0 or 1, got {v[bad[0]]:g} in {log.where(bad)}")
    if "i1" in c and log.torque_source == "i":
        arm = log.arm or ArmParams()
        for j, name in enumerate(("i1", "i2")):
            lim = float(arm.i_max[j])
            over = np.flatnonzero(np.abs(c[name]) > 3 * lim)
            if over.size:
                log.warnings.append(
                    f"log {log.path!r}: column {name!r} exceeds 3 times the arm's current limit i_max{j + 1} = "
                    f"{lim:g} A in {log.where(over)}: mA instead of A ('# units: {name}=mA')? the drive constants "
                    "of another arm (--arm)?"
                )


def load_log(
    path: str | os.PathLike[str], arm: ArmParams | None = None, hold_s: float | None = None
) -> tuple[Log, ExperimentData]:
    """:func:`read_log` and :meth:`Log.to_experiment` in one call: ``(log, data)``."""
    log = read_log(path)
    return log, log.to_experiment(arm, hold_s)


# -- writing ----------------------------------------------------------------------------------------------------
def _metadata_lines(meta: Mapping[str, Any]) -> list[str]:
    out = []
    for k, v in meta.items():
        if v is None:
            continue
        text = v if isinstance(v, str) else json.dumps(v, separators=(", ", ": "))
        if "\n" in text:
            raise ValueError(f"metadata {k!r} must be one line, got {text!r}")
        out.append(f"{k}: {text}")
    return out


def _format_column(v: NDArray[np.float64], digits: int) -> list[str]:
    out = np.char.mod(f"%.{digits}g", v).tolist()
    return ["" if not math.isfinite(x) else s for s, x in zip(out, v.tolist())]


def _write_table(path: Path, columns: Mapping[str, NDArray[np.float64]], meta: Mapping[str, Any], digits: int) -> Path:
    """CSV (with ``# key: value`` lines) or Parquet (schema metadata), atomically; never over an existing file."""
    if path.exists():
        raise ValueError(f"{str(path)!r} exists; choose a new file name (an existing file is never overwritten)")
    if not path.parent.is_dir():
        raise ValueError(f"folder {str(path.parent)!r} of {str(path)!r} does not exist")
    kind = _kind(path)
    if kind == "parquet":
        try:
            import pyarrow as pa
            import pyarrow.parquet as pq
        except ImportError:
            raise ValueError("writing Parquet needs pyarrow (the 'sweep' or 'test' extra); or write a .csv") from None
        table = pa.table({k: pa.array(np.asarray(v, dtype=np.float64)) for k, v in columns.items()})
        table = table.replace_schema_metadata(
            {k: v for k, v in (line.split(": ", 1) for line in _metadata_lines(meta))}
        )
        sink = pa.BufferOutputStream()
        pq.write_table(table, sink)
        atomic_write_bytes(path, sink.getvalue().to_pybytes())
        return path
    cols = [_format_column(np.asarray(v, dtype=np.float64), digits) for v in columns.values()]
    buf = io.StringIO()
    for line in _metadata_lines(meta):
        buf.write(f"# {line}\n")
    buf.write(",".join(columns) + "\n")
    for row in zip(*cols):
        buf.write(",".join(row) + "\n")
    data = buf.getvalue()
    if path.name.lower().endswith(".gz"):
        atomic_write_bytes(path, gzip.compress(data.encode("utf-8"), mtime=0))
    else:
        atomic_write_text(path, data)
    return path


def write_log(
    path: str | os.PathLike[str],
    data: ExperimentData,
    *,
    rate_hz: float | None = None,
    groups: Sequence[str] | None = None,
    arm: ArmParams | None = None,
    estimator_lag: Sequence[float] | None = None,
    source: str = "rfac-bench identify (simulated RFAC-Arm2-v0)",
    metadata: Mapping[str, Any] | None = None,
    digits: int = 17,
) -> Path:
    """Write an experiment as a log (CSV, ``.csv.gz`` or Parquet, by the file name); a new file only.

    At the experiment's own rate (``rate_hz`` None or ``1 / data.dt``) the log has ``K + 1`` rows, the torque of
    row k held until row k + 1 (``hold_s`` = the period; the last row's torque is empty), and reading it back
    (:func:`load_log`) gives exactly ``data`` (17 significant digits). At a lower rate (a logger slower than the
    control loop: ``1 / (rate_hz data.dt)`` must be an integer) every n-th sample is written, up to the last one
    with a torque, with ``hold_s = data.dt`` (the control period).

    Args:
        groups: the column groups to write (:data:`EXPORT_GROUPS`; ``t`` always): default ``q, qd, tau``, and
            ``phi_hat``, ``reference`` and ``saturated`` when the data have them. ``i`` writes currents
            ``tau / (n_r k_t)`` [A] with ``arm``'s drive constants (paper eq. 5).
        arm: the arm of the experiment (metadata ``arm``; the drive constants of ``i``). Default ``ArmParams()``.
        estimator_lag: the ``rfac`` update law's ``a_0..a_{m-1}`` (metadata ``estimator_lag``, for ``phi_lag``).
        metadata: more ``# key: value`` entries (``controller``, a description, ...).
        digits: significant digits of the CSV numbers (17: exact; fewer: a smaller file).

    Raises:
        ValueError: the file exists or its folder does not, an unknown group, a group the data do not have, or a
            rate that does not divide the experiment's.
    """
    p = Path(path)
    _kind(p)
    arm = arm if arm is not None else ArmParams()
    available = {"q", "qd", "tau", "i", "saturated"} | ({"phi_hat"} if data.has_phi_hat else set())
    available |= {"reference"} if data.has_reference else set()
    if groups is None:
        groups = [g for g in EXPORT_GROUPS if g in available and g != "i"]
    groups = list(dict.fromkeys(groups))
    for g in groups:
        if g not in EXPORT_GROUPS:
            raise ValueError(f"unknown column group {g!r}; valid: {', '.join(EXPORT_GROUPS)}")
        if g not in available:
            raise ValueError(f"the experiment has no {g} to write (a controller without phi_hat?)")
    if "q" not in groups or not ({"tau", "i"} & set(groups)):
        raise ValueError(f"a log needs q and tau or i; got {', '.join(groups)}")
    if not isinstance(digits, int) or not 6 <= digits <= 17:
        raise ValueError(f"digits must be an integer in [6, 17], got {digits!r}")
    dt, K = data.dt, data.steps
    n = 1
    if rate_hz is not None:
        ratio = 1.0 / (float(rate_hz) * dt)
        n = int(round(ratio))
        if not (math.isfinite(ratio) and n >= 1 and abs(ratio - n) <= 1e-9 * n):
            raise ValueError(
                f"rate {rate_hz!r} Hz must divide the experiment's {1 / dt:g} Hz by an integer (e.g. "
                f"{1 / dt:g}, {1 / (2 * dt):g}, {1 / (5 * dt):g} Hz)"
            )
    rows = np.arange(0, K + 1, n) if n == 1 else np.arange(0, K, n)
    held = rows < K

    def at(v: NDArray[np.float64], step: bool) -> NDArray[np.float64]:
        if not step:
            return v[rows]
        out = np.full((rows.size,) + v.shape[1:], np.nan)
        out[held] = v[rows[held]]
        return out

    cols: dict[str, NDArray[np.float64]] = {"t": np.asarray(rows * dt, dtype=np.float64)}
    sources = {
        "q": (data.q, False),
        "qd": (data.qd, False),
        "tau": (data.tau, True),
        "i": (data.tau / arm.torque_per_amp, True),
        "phi_hat": (data.phi_hat, True),
        "saturated": (data.saturated.astype(np.float64), True),
    }
    for g in EXPORT_GROUPS:
        if g not in groups:
            continue
        if g == "reference":
            for name, v in (("q_d", data.q_d), ("qd_d", data.qd_d), ("qdd_d", data.qdd_d)):
                cols[f"{name}1"], cols[f"{name}2"] = at(v, False).T
            continue
        v, step = sources[g]
        a, b = COLUMN_GROUPS[g]
        cols[a], cols[b] = at(v, step).T
    units = ", ".join(f"{c}={next(iter(UNITS[LOG_COLUMNS[c][0]]))}" for c in cols)
    meta: dict[str, Any] = {
        "format": LOG_FORMAT,
        "source": source,
        "sample_rate_hz": repr(1.0 / (n * dt)),
        "hold_s": repr(dt),
        "units": units,
        "arm": arm.to_dict(),
        "estimator_lag": None if estimator_lag is None else [float(v) for v in estimator_lag],
    }
    meta.update(metadata or {})
    return _write_table(p, cols, meta, digits)


def write_excitation(
    path: str | os.PathLike[str], design: ExcitationDesign, duration: float, rate_hz: float = 1000.0, digits: int = 17
) -> Path:
    """Write an excitation (eq. 24) as a table to run on an arm: the reference and its feed-forward current.

    Columns (:data:`EXCITATION_COLUMNS`): ``t`` [s], the reference ``q_d1, q_d2`` [rad], ``qd_d1, qd_d2`` [rad/s],
    ``qdd_d1, qdd_d2`` [rad/s^2] (the log format's reference columns), and the feed-forward of the designer's
    nominal arm, ``tau_ff = M qdd + N + F qd (+ Coulomb)`` [N m] and ``i_ff = tau_ff / (n_r k_t)`` [A] (eq. 5),
    sampled at ``rate_hz`` over ``[0, duration]`` s. The metadata hold what the file must satisfy, so that it can
    be checked from the file alone: ``limits`` (``q_min``, ``q_max`` [rad], ``qd_max`` [rad/s],
    ``current_fraction`` and ``i_limit_a``: ``current_fraction i_max`` [A] per joint), ``usage`` (the use of each
    limit on these samples, at most 1), the ``nominal_arm``, the ``trajectory`` spec (``rfac_gym.make_trajectory``),
    ``condition_number`` and ``period_s``.

    Raises:
        ValueError: the file exists or its folder does not, a bad ``duration``/``rate_hz``, or a limit exceeded on
            these samples (the design was verified on another grid or a shorter window).
    """
    p = Path(path)
    _kind(p)
    if isinstance(duration, bool) or not (
        isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0
    ):
        raise ValueError(f"duration must be a positive time [s], got {duration!r}")
    if isinstance(rate_hz, bool) or not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz must be a positive rate [Hz], got {rate_hz!r}")
    n = int(math.floor(duration * rate_hz + 1e-9))
    t = np.arange(n + 1) / float(rate_hz)
    from rfac_gym.trajectories import evaluate_trajectory

    q, qd, qdd = evaluate_trajectory(design.trajectory, t)
    model = ArmModel(design.nominal)
    tau = model.inverse_dynamics(q, qd, qdd)
    cur = tau / design.nominal.torque_per_amp
    usage = limit_usage(design.trajectory, t, design.limits, model)
    over = {k: v for k, v in usage.items() if max(v) > 1.0}
    if over:
        raise ValueError(
            f"the excitation exceeds its limits on the {rate_hz:g} Hz samples of {duration:g} s (use per joint, 1 = at "
            f"the limit): {over}; it was verified over {design.checked_s:.3g} s: design it for this duration"
        )
    lim = design.limits.to_dict()
    lim["i_max_a"] = design.nominal.i_max.tolist()
    lim["i_limit_a"] = (design.limits.current_fraction * design.nominal.i_max).tolist()
    cols = {"t": t}
    for j in (0, 1):
        cols[f"q_d{j + 1}"] = q[:, j]
    for j in (0, 1):
        cols[f"qd_d{j + 1}"] = qd[:, j]
    for j in (0, 1):
        cols[f"qdd_d{j + 1}"] = qdd[:, j]
    for j in (0, 1):
        cols[f"tau_ff{j + 1}"] = tau[:, j]
    for j in (0, 1):
        cols[f"i_ff{j + 1}"] = cur[:, j]
    units = {"t": "s", "q_d": "rad", "qd_d": "rad/s", "qdd_d": "rad/s^2", "tau_ff": "N m", "i_ff": "A"}
    meta: dict[str, Any] = {
        "format": EXCITATION_FORMAT,
        "source": "rfac-bench identify --design-only (excitation of paper eq. 24, Swevers et al. 1997)",
        "sample_rate_hz": repr(float(rate_hz)),
        "duration_s": repr(float(t[-1])),
        "units": ", ".join(f"{c}={units[c.rstrip('12')]}" for c in cols),
        "limits": lim,
        "usage": usage,
        "condition_number": repr(float(design.condition_number)),
        "period_s": None if design.period is None else repr(float(design.period)),
        "nominal_arm": design.nominal.to_dict(),
        "trajectory": design.trajectory_spec(),
    }
    return _write_table(p, cols, meta, digits)

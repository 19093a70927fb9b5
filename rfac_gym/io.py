"""Small file helpers shared by every layer: atomic writes, plain-JSON conversion and the coefficient file.

Results and trained models must survive an interrupted run, so every file the project writes goes through
:func:`atomic_write_bytes` (a temporary file in the same folder, fsync, then ``os.replace``): a reader sees
either the old file or the new one, never half of one.
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .model import COEFFICIENTS, ArmParams

__all__ = [
    "atomic_write_bytes",
    "atomic_write_text",
    "to_jsonable",
    "COEFFICIENT_FILE_KEYS",
    "coefficients_dict",
    "read_coefficients",
    "read_json_file",
    "read_file_bytes",
    "read_table_file",
    "load_coefficients",
    "save_coefficients",
]

_UMASK = os.umask(0)
os.umask(_UMASK)


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temporary file in the same folder, then ``os.replace``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp creates 0600; give the file the usual permissions
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """Atomic UTF-8 text write, see :func:`atomic_write_bytes`."""
    atomic_write_bytes(path, text.encode("utf-8"))


def to_jsonable(value: Any, strict: bool = False) -> Any:
    """Plain JSON data: ``ArmParams`` -> dict, numpy -> Python, tuples -> lists, paths -> str, NaN/inf -> None.

    With ``strict=False`` a callable becomes the description ``"<callable name>"`` (code is never serialised)
    and other objects pass through; with ``strict=True`` (files that must be loaded back exactly, such as agent
    configurations) anything that is not plain data raises ``ValueError`` naming it.
    """
    if isinstance(value, ArmParams):
        return value.to_dict()
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v, strict) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v, strict) for v in value]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist(), strict)
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (np.floating, float)):
        v = float(value)
        return v if math.isfinite(v) else None
    if value is None or isinstance(value, str):
        return value
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if strict:
        raise ValueError(f"{value!r} ({type(value).__name__}) cannot be stored as plain JSON")
    if callable(value):
        return f"<callable {getattr(value, '__qualname__', type(value).__name__)}>"
    return value


# -- the coefficient file ---------------------------------------------------------------------------------
#: Top-level keys of a coefficient file: ``{"coefficients": {NAME: value}}`` is required; ``method``, ``arm``
#: (the ArmParams the data came from, for reference), ``base_parameters``, ``source`` and ``meta`` are optional.
COEFFICIENT_FILE_KEYS: tuple[str, ...] = ("coefficients", "method", "arm", "base_parameters", "source", "meta")


def coefficients_dict(values: ArrayLike | Mapping[str, Any], where: str = "coefficients") -> dict[str, float]:
    """The 12 lumped coefficients as ``{NAME: float}`` in the order of :data:`rfac_gym.COEFFICIENTS`.

    Accepts a mapping (every name exactly once) or a sequence of 12 numbers in that order.

    Raises:
        ValueError: naming the unknown, missing or non-finite coefficient.
    """
    if not isinstance(values, Mapping):
        v = np.asarray(values, dtype=np.float64)
        if v.shape != (12,):
            raise ValueError(f"expected 12 coefficients in the order {list(COEFFICIENTS)}, got shape {v.shape}")
        values = dict(zip(COEFFICIENTS, v.tolist()))
    unknown = [k for k in values if k not in COEFFICIENTS]
    if unknown:
        raise ValueError(f"{where}: unknown coefficient name(s) {unknown}; valid names: {list(COEFFICIENTS)}")
    missing = [k for k in COEFFICIENTS if k not in values]
    if missing:
        raise ValueError(f"{where}: missing coefficient(s) {missing}; all of {list(COEFFICIENTS)} are required")
    out: dict[str, float] = {}
    for k in COEFFICIENTS:
        v = values[k]
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.floating, np.integer)):
            raise ValueError(f"{where}: coefficient {k!r} must be a finite number, got {v!r}")
        try:
            f = float(v)
        except OverflowError:  # an integer beyond the float range
            f = math.inf
        if not math.isfinite(f):
            raise ValueError(f"{where}: coefficient {k!r} must be a finite number, got {v!r}")
        out[k] = f
    return out


def read_coefficients(doc: Any, where: str = "coefficient file") -> dict[str, float]:
    """Validate a parsed coefficient document: ``{"coefficients": {NAME: value}, ...}`` or flat ``{NAME: value}``.

    Raises:
        ValueError: not an object, an unknown top-level key, a missing ``coefficients``, an invalid ``arm``, or
            a bad coefficient (the message names it).
    """
    if not isinstance(doc, Mapping):
        raise ValueError(f"{where}: expected a JSON object with key 'coefficients', got {type(doc).__name__}")
    if "coefficients" not in doc and set(doc) & set(COEFFICIENTS):
        return coefficients_dict(doc, where)  # the flat form
    unknown = sorted(set(doc) - set(COEFFICIENT_FILE_KEYS))
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}; valid keys: {list(COEFFICIENT_FILE_KEYS)}")
    if "coefficients" not in doc:
        raise ValueError(
            f"{where}: missing key 'coefficients' (an object {{NAME: value}} with NAME in {list(COEFFICIENTS)})"
        )
    if "arm" in doc:
        if not isinstance(doc["arm"], Mapping):
            raise ValueError(f"{where}: 'arm' must be an object of ArmParams fields, got {doc['arm']!r}")
        try:
            ArmParams.from_dict(doc["arm"])  # validates field names and values
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{where}: 'arm': {exc}") from None
    if "method" in doc and not isinstance(doc["method"], str):
        raise ValueError(f"{where}: 'method' must be a string, got {doc['method']!r}")
    if not isinstance(doc["coefficients"], Mapping):
        raise ValueError(f"{where}: 'coefficients' must be an object {{NAME: value}} with NAME in {list(COEFFICIENTS)}")
    return coefficients_dict(doc["coefficients"], f"{where}: 'coefficients'")


def read_file_bytes(path: str | os.PathLike[str], label: str) -> bytes:
    """The bytes of a file, or ``ValueError`` naming ``label`` (e.g. ``"log 'x.csv'"``): missing, a directory,
    unreadable."""
    path = Path(path)
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise ValueError(f"{label} does not exist") from None
    except IsADirectoryError:
        raise ValueError(f"{label} is a directory, not a file") from None
    except OSError as exc:
        if path.is_dir():  # Windows reports a directory as PermissionError
            raise ValueError(f"{label} is a directory, not a file") from None
        raise ValueError(f"{label} cannot be read: {exc.strerror or exc}") from None


def read_json_file(path: str | os.PathLike[str], what: str = "file") -> Any:
    """Parse a UTF-8 JSON file (a UTF-8 byte-order mark is allowed).

    Raises:
        ValueError: naming ``what``, the file and the problem: missing, a directory, unreadable, not UTF-8
            (with the byte offset) or not valid JSON (with line and column).
    """
    import json

    path = Path(path)
    label = f"{what} {str(path)!r}"
    data = read_file_bytes(path, label)
    bom = 3 if data.startswith(b"\xef\xbb\xbf") else 0  # a UTF-8 byte-order mark (some editors write one)
    try:
        text = data[bom:].decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(
            f"{label} is not UTF-8 text (byte {data[bom + exc.start]:#04x} at offset {bom + exc.start}); it must be "
            "a UTF-8 JSON file"
        ) from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{label} is not valid JSON: {exc.msg} at line {exc.lineno}, column {exc.colno}") from None
    except RecursionError:
        raise ValueError(f"{label} is not usable JSON: nested too deeply") from None
    except ValueError as exc:  # e.g. an integer literal beyond Python's digit limit
        raise ValueError(f"{label} is not usable JSON: {exc}") from None


def load_coefficients(path: str | os.PathLike[str]) -> dict[str, float]:
    """Read and validate a coefficient file (plain UTF-8 JSON, never a pickle); see :func:`read_coefficients`.

    Raises:
        ValueError: naming the file and the problem: missing, a directory, unreadable, not UTF-8, not JSON, or
            a bad document (see :func:`read_coefficients`).
    """
    doc = read_json_file(path, "coefficient file")
    return read_coefficients(doc, f"coefficient file {str(Path(path))!r}")


def save_coefficients(
    path: str | os.PathLike[str],
    coefficients: ArrayLike | Mapping[str, Any],
    method: str | None = None,
    arm: ArmParams | Mapping[str, Any] | None = None,
    **extra: Any,
) -> Path:
    """Write a coefficient file atomically: ``{"coefficients": {...}, "method": ..., "arm": {...}, ...}``.

    ``extra`` may hold ``base_parameters``, ``source`` and ``meta``; any other key raises ``ValueError``.
    """
    import json

    unknown = sorted(set(extra) - set(COEFFICIENT_FILE_KEYS))
    if unknown:
        raise ValueError(f"unknown parameter-file key(s) {unknown}; valid: {list(COEFFICIENT_FILE_KEYS)}")
    doc: dict[str, Any] = {"coefficients": coefficients_dict(coefficients)}
    if method is not None:
        doc["method"] = str(method)
    if arm is not None:
        doc["arm"] = (arm if isinstance(arm, ArmParams) else ArmParams.from_dict(arm)).to_dict()
    doc.update(to_jsonable(extra))
    path = Path(path)
    atomic_write_text(path, json.dumps(doc, indent=2) + "\n")
    return path


def read_table_file(path: str | os.PathLike[str], what: str) -> dict[str, Any]:
    """The top-level table of a TOML (``tomllib``) or, for a ``.json`` name, JSON file.

    Args:
        path: the file; what: its kind for messages (``"sweep spec"``, ``"suite file"``).

    Raises:
        ValueError: the path is a directory or missing, unreadable, not UTF-8 (the byte offset is named), not valid
            TOML/JSON (with the parser's line and column), nested too deeply, or not a table at the top level.
    """
    import json
    import tomllib

    text = os.fspath(path)
    p = Path(text)
    kind = "JSON" if p.suffix.lower() == ".json" else "TOML"
    if p.is_dir():
        raise ValueError(f"{what} {text!r} is a directory, not a .toml/.json file")
    if not p.is_file():
        raise ValueError(f"{what} {text!r} does not exist")
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise ValueError(f"cannot read {what} {text!r}: {exc.strerror or exc}") from None
    try:
        body = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{what} {text!r} is not UTF-8 text (at byte offset {exc.start}); save it as UTF-8") from None
    try:
        raw = json.loads(body) if kind == "JSON" else tomllib.loads(body)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{what} {text!r} is not valid {kind}: {exc}") from None
    except RecursionError:
        raise ValueError(f"{what} {text!r} is not valid {kind}: nested too deeply") from None
    if not isinstance(raw, dict):
        raise ValueError(f"{what} {text!r} must hold a table/object at the top level")
    return raw

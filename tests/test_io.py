"""Coefficient files (rfac_gym.io): every bad file raises a ValueError naming the file and the problem."""

import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rfac_gym import COEFFICIENTS
from rfac_gym.io import load_coefficients, read_coefficients, read_json_file, save_coefficients

VALID = dict(zip(COEFFICIENTS, [0.4, 0.03, 0.2, 0.01, 0.01, 0.03, 0.001, 0.2, 0.01, 0.2, 0.01, 0.001]))


def test_valid_files_round_trip(tmp_path):
    path = save_coefficients(tmp_path / "c.json", VALID, method="phi_ls", arm={"payload": 0.1}, meta={"n": 1})
    assert load_coefficients(path) == VALID
    flat = tmp_path / "flat.json"
    flat.write_text(json.dumps(VALID))
    assert load_coefficients(str(flat)) == VALID
    bom = tmp_path / "bom.json"  # a UTF-8 byte-order mark (Windows editors) is still UTF-8
    bom.write_bytes(b"\xef\xbb\xbf" + json.dumps({"coefficients": VALID}).encode())
    assert load_coefficients(bom) == VALID


def test_missing_directory_non_utf8_and_non_json_files_name_the_file(tmp_path):
    cases = {
        "missing.json": (None, "does not exist"),
        "folder.json": ("dir", "is a directory"),
        "latin1.json": (
            '{"coefficients": {"m11": "\xe9"}}'.encode("latin-1"),
            r"not UTF-8 text \(byte 0xe9 at offset 26\)",
        ),
        "bom-latin1.json": (b'\xef\xbb\xbf["\xe9"]', r"byte 0xe9 at offset 5\)"),
        "utf16.json": (json.dumps(VALID).encode("utf-16"), "not UTF-8"),
        "binary.json": (bytes(range(256)), "not UTF-8"),
        "text.json": (b"coefficients = 1", "not valid JSON: Expecting value at line 1, column 1"),
        "empty.json": (b"", "not valid JSON"),
        "truncated.json": (json.dumps(VALID).encode()[:-3], "not valid JSON"),
        "deep.json": (b"[" * 100_000 + b"]" * 100_000, "nested too deeply"),
        "bigint.json": (b'{"m11": ' + b"1" * 5000 + b"}", "not usable JSON"),
    }
    for name, (content, match) in cases.items():
        path = tmp_path / name
        if content == "dir":
            path.mkdir()
        elif content is not None:
            path.write_bytes(content)
        with pytest.raises(ValueError, match=match) as exc:
            load_coefficients(path)
        assert name in str(exc.value) and "coefficient file" in str(exc.value), str(exc.value)


def test_unreadable_file_names_the_file(tmp_path, monkeypatch):
    path = tmp_path / "locked.json"
    path.write_text(json.dumps(VALID))

    def deny(self):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(type(path), "read_bytes", deny)
    with pytest.raises(ValueError, match=r"locked.json.*cannot be read: Permission denied"):
        load_coefficients(path)


@pytest.mark.parametrize(
    "doc, match",
    [
        ({"coefficients": {**VALID, "m11": 10**400}}, "'m11' must be a finite"),
        ({"coefficients": {**VALID, "m11": True}}, "'m11' must be a finite"),
        ({"coefficients": {**VALID, "m11": [0.4]}}, "'m11' must be a finite"),
        ({"coefficients": VALID, "arm": [1, 2]}, "'arm' must be an object"),
        ({"coefficients": VALID, "arm": "default"}, "'arm' must be an object"),
        ({"coefficients": VALID, "arm": {"l1": "long"}}, "'arm': ArmParams.l1"),
        ({"coefficients": VALID, "method": 3}, "'method' must be a string"),
        ({"coefficients": list(VALID.values())}, "'coefficients' must be an object"),
        ("m11", "expected a JSON object"),
    ],
)
def test_bad_documents_name_the_file_and_the_entry(tmp_path, doc, match):
    path = tmp_path / "doc.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=match) as exc:
        load_coefficients(path)
    assert "doc.json" in str(exc.value)


def test_read_json_file_names_what_it_reads(tmp_path):
    with pytest.raises(ValueError, match="arm file .*does not exist"):
        read_json_file(tmp_path / "arm.json", "arm file")
    (tmp_path / "ok.json").write_text('{"a": [1, 2]}')
    assert read_json_file(tmp_path / "ok.json") == {"a": [1, 2]}


# -- property-based: any file content either loads as 12 finite coefficients or raises ValueError naming the file
_json = st.recursive(
    st.none() | st.booleans() | st.floats(allow_nan=True, allow_infinity=True) | st.integers() | st.text(max_size=5),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=5), inner, max_size=4),
    max_leaves=12,
)
_coefficient_value = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.integers(), st.booleans(), st.none(), st.text(max_size=3)
)
_nearly_valid = st.fixed_dictionaries(
    {
        "coefficients": st.dictionaries(
            st.sampled_from([*COEFFICIENTS, "m99"]), _coefficient_value, min_size=10, max_size=13
        ).map(lambda d: {**{k: v for k, v in VALID.items() if k not in d and len(d) < 12}, **d})
    },
    optional={
        "method": st.text(max_size=4) | st.integers(),
        "arm": _json,
        "meta": _json,
        "extra": _json,
    },
)
_documents = st.one_of(
    _json,
    _nearly_valid,
    st.just({"coefficients": VALID}),
    st.dictionaries(st.sampled_from(COEFFICIENTS), _coefficient_value, min_size=1),
)


def _check_file(path, name):
    try:
        coeffs = load_coefficients(path)
    except ValueError as exc:
        assert name in str(exc), str(exc)
        return None
    assert list(coeffs) == list(COEFFICIENTS)
    assert all(isinstance(v, float) and math.isfinite(v) for v in coeffs.values())
    return coeffs


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(doc=_documents)
def test_any_json_document_loads_or_raises_naming_the_file(tmp_path, doc):
    path = tmp_path / "fuzz.json"
    path.write_text(json.dumps(doc, allow_nan=True))
    coeffs = _check_file(path, "fuzz.json")
    if coeffs is not None:  # accepted: it matches what the document said (nothing ignored or altered)
        src = doc.get("coefficients", doc)
        assert coeffs == {k: float(src[k]) for k in COEFFICIENTS}


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    data=st.binary(max_size=64)
    | _documents.map(lambda d: json.dumps(d).encode()).flatmap(
        lambda b: st.integers(0, max(len(b) - 1, 0)).map(lambda i: b[:i] + b"\xff" + b[i + 1 :])
    )
)
def test_any_bytes_load_or_raise_naming_the_file(tmp_path, data):
    path = tmp_path / "bytes.json"
    path.write_bytes(data)
    _check_file(path, "bytes.json")


def test_read_coefficients_accepts_numpy_numbers():
    doc = {"coefficients": {k: np.float32(v) for k, v in VALID.items()}}
    assert read_coefficients(doc)["m11"] == float(np.float32(0.4))

"""eval.policy_spec: one parser and one formatter of ``name:key=value`` policy specs (round trip, messages)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from eval.policy_spec import PolicySpec, toml_value

_SCALARS = st.one_of(
    st.booleans(),
    st.integers(-(2**62), 2**62),
    st.floats(allow_nan=False, allow_infinity=True, width=64),
    st.text(alphabet="abcxyz019 ._-/", max_size=6),
)
_VALUES = st.one_of(_SCALARS, st.lists(st.one_of(st.integers(-9, 9), st.floats(-1e3, 1e3)), max_size=3))
_KEYS = st.sampled_from(["kp", "kv", "a", "order", "net_arch", "lam", "x1"])


@settings(max_examples=200, deadline=None)
@given(name=st.sampled_from(["rfac", "pd", "mypkg.smc:SMC", "runs/agent.zip"]), kw=st.dictionaries(_KEYS, _VALUES))
def test_text_reads_back_to_the_same_spec(name, kw):
    spec = PolicySpec(name, kw)
    back = PolicySpec.parse(spec.text)
    assert back.name == name and list(back.kwargs) == list(kw)
    for k, v in kw.items():
        got = back.kwargs[k]
        if isinstance(v, float) and math.isnan(v):
            assert math.isnan(got)
        else:
            assert got == v and type(got) is type(v) or (isinstance(v, list) and got == v), (k, v, got)


def test_model_is_kept_as_written_and_true_is_the_oracle():
    assert PolicySpec("ctc", {"model": "true"}).text == "ctc:model=true"
    assert PolicySpec("ctc", {"model": True}).text == "ctc:model=true"
    assert PolicySpec.parse("ctc:model=runs/id.json").kwargs == {"model": "runs/id.json"}
    assert PolicySpec.parse("rfac:order=2:a=60.5").as_tuple() == ("rfac", {"order": 2, "a": 60.5})
    assert str(PolicySpec("rfac", {"kp": 400.0, "kv": 20})) == "rfac:kp=400.0:kv=20"


def test_bad_specs_are_named():
    with pytest.raises(ValueError, match="non-empty"):
        PolicySpec.parse("  ")
    with pytest.raises(ValueError, match=r"'order' must look like key=value"):
        PolicySpec.parse("rfac:order")
    with pytest.raises(ValueError, match="given twice"):
        PolicySpec.parse("rfac:kp=1:kp=2")
    with pytest.raises(ValueError, match="not a keyword name"):
        PolicySpec.parse("rfac:1x=2")
    with pytest.raises(TypeError, match="TOML"):
        toml_value(None)

"""Pareto fronts of eval.pareto: known sets, Hypothesis invariants, front relations, the table and the figure."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from eval.pareto import attainment, crossings, dominance, front, front_table, pareto_mask, plot_fronts


def _dominated_by(q: np.ndarray, p: np.ndarray) -> bool:
    """q dominates p (brute force, the definition)."""
    return bool(np.all(q <= p) and np.any(q < p))


def _brute(points: np.ndarray) -> np.ndarray:
    ok = ~np.any(np.isnan(points), axis=1)
    return np.array(
        [
            ok[i] and not any(ok[j] and _dominated_by(points[j], points[i]) for j in range(len(points)))
            for i in range(len(points))
        ],
        dtype=bool,
    )


# -- pareto_mask on hand-computed sets ---------------------------------------------------------------------
def test_mask_known_2d() -> None:
    pts = [(1, 5), (2, 3), (3, 4), (4, 1), (2, 6), (5, 1), (0.5, 9)]
    # (3,4) by (2,3); (2,6) by (2,3); (5,1) by (4,1)
    assert pareto_mask(pts).tolist() == [True, True, False, True, False, False, True]


def test_mask_ties_all_kept() -> None:
    pts = [(1, 2), (1, 2), (2, 1), (2, 1), (2, 2), (1, 3)]
    assert pareto_mask(pts).tolist() == [True, True, True, True, False, False]


def test_mask_equal_x_or_y() -> None:
    # same x: only the smallest y; same y: only the smallest x
    assert pareto_mask([(1, 3), (1, 2), (1, 4)]).tolist() == [False, True, False]
    assert pareto_mask([(3, 1), (2, 1), (4, 1)]).tolist() == [False, True, False]


def test_mask_nan_rows_never_on_front_nor_dominate() -> None:
    pts = [(np.nan, 0.0), (1.0, 1.0), (0.0, np.nan), (2.0, 2.0), (np.nan, np.nan)]
    assert pareto_mask(pts).tolist() == [False, True, False, False, False]
    assert pareto_mask([(np.nan, 1.0)]).tolist() == [False]


def test_mask_single_and_empty() -> None:
    assert pareto_mask([(3.0, 4.0)]).tolist() == [True]
    assert pareto_mask(np.zeros((0, 2))).tolist() == []
    assert pareto_mask(np.zeros((0, 3))).tolist() == []


def test_mask_infinities() -> None:
    assert pareto_mask([(0.0, np.inf)]).tolist() == [True]
    assert pareto_mask([(0.0, np.inf), (1.0, np.inf), (2.0, 5.0)]).tolist() == [True, False, True]
    assert pareto_mask([(-np.inf, 9.0), (1.0, 1.0)]).tolist() == [True, True]


def test_mask_three_objectives() -> None:
    pts = [
        (1, 1, 1),  # front
        (2, 2, 2),  # dominated by (1,1,1)
        (0, 5, 5),  # front (best first)
        (5, 0, 5),  # front
        (1, 1, 1),  # tie with the first: kept
        (1, 1, 2),  # dominated by (1,1,1)
        (5, 5, 0),  # front
        (np.nan, 0, 0),  # NaN
    ]
    assert pareto_mask(pts).tolist() == [True, False, True, True, True, False, True, False]


def test_mask_one_objective_and_bad_shape() -> None:
    assert pareto_mask([3.0, 1.0, 2.0, 1.0, np.nan]).tolist() == [False, True, False, True, False]
    with pytest.raises(ValueError, match="must be"):
        pareto_mask(np.zeros((2, 2, 2)))


# -- pareto_mask invariants (Hypothesis) -------------------------------------------------------------------
_coord = st.one_of(st.integers(-4, 4).map(float), st.just(math.nan), st.floats(-10, 10, allow_nan=False))


@st.composite
def _point_sets(draw: st.DrawFn) -> np.ndarray:
    k = draw(st.integers(1, 4))
    n = draw(st.integers(0, 40))
    rows = draw(st.lists(st.lists(_coord, min_size=k, max_size=k), min_size=n, max_size=n))
    return np.array(rows, dtype=np.float64).reshape(n, k)


@settings(max_examples=200, deadline=None)
@given(_point_sets())
def test_mask_invariants(points: np.ndarray) -> None:
    mask = pareto_mask(points)
    ok = ~np.any(np.isnan(points), axis=1)
    assert not np.any(mask & ~ok)
    on, off = points[mask], points[~mask & ok]
    # no front point is dominated by any point
    for p in on:
        assert not any(_dominated_by(q, p) for q in points[ok])
    # every (finite) non-front point is dominated by some front point
    for p in off:
        assert any(_dominated_by(q, p) for q in on)
    np.testing.assert_array_equal(mask, _brute(points))


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(2, 3))
def test_mask_matches_brute_force_on_larger_sets(seed: int, k: int) -> None:
    rng = np.random.default_rng(seed)
    pts = rng.integers(0, 8, size=(300, k)).astype(float)  # many ties and equal coordinates
    np.testing.assert_array_equal(pareto_mask(pts), _brute(pts))


def test_mask_2d_large_is_fast() -> None:
    rng = np.random.default_rng(0)
    pts = rng.random((200_000, 2))
    mask = pareto_mask(pts)
    on = pts[mask]
    on = on[np.argsort(on[:, 0])]
    assert np.all(np.diff(on[:, 1]) < 0)  # a strictly decreasing staircase (no ties with random floats)


# -- front of a table --------------------------------------------------------------------------------------
def _table() -> pd.DataFrame:
    return pd.DataFrame(
        {
            "policy": ["b", "a", "a", "a", "a", "b", "b", "a"],
            "kp": [1.0, 10.0, 20.0, 40.0, 80.0, 2.0, 3.0, 160.0],
            "chatter": [2.0, 1.0, 2.0, 3.0, 2.5, 1.0, 3.0, np.nan],
            "err": [2.0, 4.0, 2.0, 1.0, 3.0, 3.0, 2.5, 0.1],
        }
    )


def test_front_per_group_sorted_by_x() -> None:
    fr = front(_table(), "chatter", "err")
    assert list(fr) == ["b", "a"]  # order of first appearance
    assert fr["a"]["kp"].tolist() == [10.0, 20.0, 40.0]  # (2.5, 3) dominated by (2, 2); NaN row left out
    assert fr["a"]["chatter"].tolist() == [1.0, 2.0, 3.0]
    assert fr["b"]["kp"].tolist() == [2.0, 1.0]  # (3, 2.5) dominated by (2, 2)
    assert fr["b"].index.tolist() == [5, 0]  # original index kept
    assert list(fr["a"].columns) == ["policy", "kp", "chatter", "err"]


def test_front_whole_table_and_errors() -> None:
    allf = front(_table(), "chatter", "err", group=None)["all"]
    # (1, 3) [b], (2, 2) [a and b, a tie: both kept], (3, 1) [a]
    assert list(zip(allf["chatter"], allf["err"])) == [(1.0, 3.0), (2.0, 2.0), (2.0, 2.0), (3.0, 1.0)]
    with pytest.raises(KeyError, match="nope"):
        front(_table(), "nope", "err")
    with pytest.raises(KeyError, match="law"):
        front(_table(), "chatter", "err", group="law")
    empty = front(pd.DataFrame({"policy": ["x"], "c": [np.nan], "e": [1.0]}), "c", "e")
    assert len(empty["x"]) == 0


# -- relations between fronts ------------------------------------------------------------------------------
def _f(*pts: tuple[float, float]) -> pd.DataFrame:
    return pd.DataFrame({"c": [p[0] for p in pts], "e": [p[1] for p in pts]})


def test_attainment_curve() -> None:
    f = _f((1.0, 5.0), (2.0, 3.0), (4.0, 1.0))
    np.testing.assert_array_equal(
        attainment(f, [0.5, 1.0, 1.5, 2.0, 3.9, 4.0, 100.0], "c", "e"), [np.inf, 5, 5, 3, 3, 1, 1]
    )
    assert np.all(np.isinf(attainment(np.zeros((0, 2)), [1.0, 2.0])))


def test_dominance_a_dominates_b() -> None:
    a = _f((1.0, 4.0), (2.0, 2.0), (3.0, 1.0))
    b = _f((1.5, 4.0), (2.0, 3.0), (3.0, 1.0))  # each point weakly dominated by one of a (the last one equal)
    rel = dominance({"a": a, "b": b}, "c", "e")
    assert rel == {("a", "b"): "dominates", ("b", "a"): "dominated"}
    assert crossings(a, b, "c", "e") == []
    assert crossings(b, a, "c", "e") == []


def test_dominance_equal_and_empty() -> None:
    a = _f((1.0, 2.0), (2.0, 1.0))
    rel = dominance({"a": a, "a2": a.copy(), "none": _f()}, "c", "e")
    assert rel[("a", "a2")] == rel[("a2", "a")] == "equal"
    assert rel[("a", "none")] == "dominates" and rel[("none", "a")] == "dominated"
    assert len(rel) == 6
    assert crossings(a, a.copy(), "c", "e") == []


def test_crossing_at_known_x() -> None:
    # a: cheap but coarse; b: costs more, tracks better from effort 3 on
    a = _f((1.0, 5.0), (2.0, 4.0), (5.0, 3.0))
    b = _f((3.0, 2.0), (6.0, 1.0))
    assert dominance({"a": a, "b": b}, "c", "e") == {("a", "b"): "crosses", ("b", "a"): "crosses"}
    assert crossings(a, b, "c", "e") == [3.0]
    assert crossings(b, a, "c", "e") == [3.0]


def test_two_crossings_and_tie_skipped() -> None:
    # a better on [1, 2), tie on [2, 3), b better on [3, 5), a better again from 5
    a = _f((1.0, 5.0), (2.0, 4.0), (5.0, 0.5))
    b = _f((1.5, 6.0), (2.0, 4.0), (3.0, 2.0))
    assert dominance({"a": a, "b": b}, "c", "e")[("a", "b")] == "crosses"
    assert crossings(a, b, "c", "e") == [3.0, 5.0]


@settings(max_examples=100, deadline=None)
@given(
    st.lists(st.tuples(st.integers(0, 6), st.integers(0, 6)), max_size=8),
    st.lists(st.tuples(st.integers(0, 6), st.integers(0, 6)), max_size=8),
)
def test_dominance_agrees_with_crossings(pa: list[tuple[int, int]], pb: list[tuple[int, int]]) -> None:
    a = np.array(pa, dtype=float).reshape(-1, 2)
    b = np.array(pb, dtype=float).reshape(-1, 2)
    fa, fb = _f(*map(tuple, a)), _f(*map(tuple, b))
    rel = dominance({"a": fa, "b": fb}, "c", "e")[("a", "b")]
    cross = crossings(fa, fb, "c", "e")
    assert (rel == "crosses") == (len(cross) > 0)
    # weak domination of every b point by an a point, by brute force
    covers = all(any(np.all(q <= p) for q in a) for p in b)
    covered = all(any(np.all(q <= p) for q in b) for p in a)
    expect = {(True, True): "equal", (True, False): "dominates", (False, True): "dominated", (False, False): "crosses"}
    assert rel == expect[(covers, covered)]


# -- table and figure --------------------------------------------------------------------------------------
def test_front_table_lists_every_point() -> None:
    fr = front(_table(), "chatter", "err")
    fr["pd"] = pd.DataFrame({"chatter": [0.5], "err": [7.0], "kv": [3.0]})
    fr["empty"] = _table().iloc[:0]
    text = front_table(fr, "chatter", "err", extra_columns=("kp", "kv"))
    lines = text.strip().splitlines()
    assert lines[0] == "| law | chatter | err | kp | kv |"
    rows = [[c.strip() for c in ln.split("|")[1:-1]] for ln in lines[2:]]
    assert len(rows) == sum(len(f) for f in fr.values()) + 1  # the empty front has a row saying so
    body = [r for r in rows if r[0] != "empty"]
    assert [r[0] for r in body] == ["b", "b", "a", "a", "a", "pd"]  # grouped by law, in order
    assert ["1", "3", "2", ""] in [r[1:] for r in body]  # b's (1, 3) at kp = 2, no kv column
    assert ["0.5", "7", "", "3"] == body[-1][1:]
    for name, f in fr.items():
        for c, e in zip(f["chatter"], f["err"]):
            assert [name, f"{c:.4g}", f"{e:.4g}"] in [r[:3] for r in body]
    assert "(no finite point)" in text


def test_plot_fronts_writes_png(tmp_path) -> None:
    fr = front(_table(), "chatter", "err")
    fr["none"] = _table().iloc[:0]
    out = plot_fronts(fr, "chatter", "err", tmp_path / "sub" / "fronts.png", title="test", logx=True)
    assert out == tmp_path / "sub" / "fronts.png"
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert plot_fronts({}, "chatter", "err", tmp_path / "empty.png").stat().st_size > 0


def test_import_is_numpy_only() -> None:
    import subprocess
    import sys

    code = (
        "import sys, eval; before = set(sys.modules); import eval.pareto; "
        "print(sorted(m for m in set(sys.modules) - before if m.split('.')[0] in ('pandas', 'matplotlib')))"
    )
    assert (
        subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() == "[]"
    )

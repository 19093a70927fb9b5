"""Every interval the verdicts print: paired log ratios, stratified bootstrap intervals, robust summaries.

The numbers compared here (tracking errors [mm], chatter [A], saturated fractions [-]) are positive and heavy
tailed: one hard member can hold most of a mean, so a Student-t interval ``mean +- t s / sqrt(n)`` both misplaces
the interval and runs below zero. This module replaces it everywhere a verdict or a suite comparison prints an
interval (``rfac-bench compare --suite``, ``verdict``, ``train --seeds``'s ``seeds.md``, ``residual-verdict``).

**One law's values** (:func:`summarize`, a :class:`Summary`): over ``n`` members (or training seeds) the mean,
the median, the interquartile mean (IQM: the mean of the middle half, ``scipy.stats.trim_mean(x, 0.25)``, as in
Agarwal et al. 2021, "Deep RL at the edge of the statistical precipice"), the smallest and the largest value, and
a ``level`` (95 %) bootstrap interval of the mean: ``scipy.stats.bootstrap`` (BCa; the percentile method when BCa
is undefined), :data:`N_RESAMPLES` resamples from ``numpy.random.default_rng(seed)``. Every bound of a bootstrap
interval is a mean of resampled values, so the interval of a positive quantity is positive. The bootstrap is
*stratified* when strata are given (the members' suite families): each family is resampled within itself, so every
resample keeps the suite's composition. Families of one member are pooled into one stratum (a stratum of one never
varies); if that pool has one member it joins the largest family.

**Two laws on the same members** (:func:`paired`, a :class:`Paired`): per member ``i`` the log ratio ``d_i =
ln(a_i / b_i)`` of law A's error to law B's (negative: A is better there), clipped to ``+-ln`` :data:`RATIO_CAP`
(1000). A member where exactly one of the two diverged counts as that one being :data:`RATIO_CAP` times worse; a
member where either could not run (an error, a NaN) or both diverged is left out and named. From the ``d_i``:

* the *geometric-mean ratio* ``exp(mean d)`` [-] and its stratified bootstrap interval (of ``mean d``, then
  ``exp``): below 1, A's error is smaller;
* the *median ratio* ``exp(median d)`` [-];
* the *probability of improvement* ``P(A < B)``: the fraction of members where A's error is smaller (ties count
  one half), with its bootstrap interval, and the counts of wins, losses and ties;
* the *decision*: ``"better"`` if the interval of the ratio lies below 1, ``"worse"`` if above,
  ``"not distinguishable at this suite size"`` if it contains 1, and ``"too few to decide"`` below :data:`MIN_N`
  compared members (no interval is given then);
* the *smallest detectable ratio* ``exp(h)`` [-], ``h`` the half-width of the log-ratio interval: under the spread
  observed, a geometric-mean ratio farther from 1 than ``exp(h)`` (A ``exp(h)`` times better or worse) would have
  given an interval that excludes 1; at exactly that ratio the chance is about one half, so it is the suite's
  resolution, not a power guarantee.

**Too few values.** With fewer than :data:`MIN_N` (8) values no interval is computed: with so few, a bootstrap's
distinct resamples are few and its coverage falls well below its nominal level, and a t interval assumes a normal
law that these positive, skewed numbers do not follow. Tables then print the range of the values and say that the
set is too small (three training seeds: "too few to decide", never a fake interval).

Everything is deterministic: the same values, strata and ``seed`` give the same intervals.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "LEVEL",
    "N_RESAMPLES",
    "MIN_N",
    "RATIO_CAP",
    "BETTER",
    "WORSE",
    "UNDECIDED",
    "TOO_FEW",
    "Summary",
    "Paired",
    "summarize",
    "paired",
    "bootstrap_interval",
    "iqm",
    "decide",
    "strata_groups",
    "METHOD",
]

#: Confidence level of every interval.
LEVEL: float = 0.95
#: Bootstrap resamples per interval.
N_RESAMPLES: int = 9999
#: Fewest values that get an interval (and a decision); below it tables say the set is too small.
MIN_N: int = 8
#: Largest ratio a member counts for in a paired comparison (log ratios are clipped to +-ln of it) [-].
RATIO_CAP: float = 1000.0
#: Decisions of :func:`decide`.
BETTER = "better"
WORSE = "worse"
UNDECIDED = "not distinguishable at this suite size"
TOO_FEW = "too few to decide"
#: One line for table captions: how the intervals are made.
METHOD = (
    f"{100 * LEVEL:.0f} % bootstrap intervals (BCa, {N_RESAMPLES} resamples, stratified by suite family; "
    f"none below {MIN_N} values)"
)
_LOG_CAP = math.log(RATIO_CAP)


def _finite(values: ArrayLike) -> NDArray[np.float64]:
    a = np.asarray(values, dtype=np.float64).reshape(-1)
    return a[np.isfinite(a)]


def iqm(values: ArrayLike) -> float:
    """Interquartile mean: the mean of the middle half of the finite values (25 % trimmed from each end); NaN if
    there is none."""
    from scipy.stats import trim_mean

    a = _finite(values)
    return float(trim_mean(a, 0.25)) if a.size else math.nan


def strata_groups(strata: Sequence[Any] | None, n: int) -> list[NDArray[np.intp]]:
    """The index groups the stratified bootstrap resamples within: one per stratum label (first-seen order), the
    strata of one member pooled into one group, and a pool of one joined to the largest group (module docstring).

    Raises:
        ValueError: ``strata`` of another length than ``n``.
    """
    if strata is None:
        return [np.arange(n)]
    labels = list(strata)
    if len(labels) != n:
        raise ValueError(f"strata has {len(labels)} labels for {n} values; give one label per value")
    order: dict[Any, list[int]] = {}
    for i, s in enumerate(labels):
        order.setdefault(s, []).append(i)
    groups = [g for g in order.values() if len(g) >= 2]
    single = [g[0] for g in order.values() if len(g) < 2]
    if len(single) >= 2:
        groups.append(single)
    elif single:
        if groups:
            max(groups, key=len).append(single[0])
        else:
            groups.append(single)
    return [np.asarray(sorted(g), dtype=np.intp) for g in groups]


def _stat_mean(*samples: NDArray[np.float64], axis: int = -1) -> NDArray[np.float64]:
    return np.asarray(np.mean(np.concatenate(samples, axis=axis), axis=axis))


def bootstrap_interval(
    values: ArrayLike,
    strata: Sequence[Any] | None = None,
    *,
    statistic: Any = None,
    level: float = LEVEL,
    n_resamples: int = N_RESAMPLES,
    seed: int = 0,
) -> tuple[float, float] | None:
    """The ``level`` bootstrap interval of ``statistic`` (default: the mean) of ``values``, resampled within the
    strata (:func:`strata_groups`); None with fewer than :data:`MIN_N` values.

    Args:
        values: the values (one per member; all finite: drop NaN before, with the strata).
        strata: one label per value (the members' families), or None (plain bootstrap).
        statistic: a vectorised function of the pooled resample, ``f(x, axis=-1)``; default the mean.
        level: confidence level in (0, 1); n_resamples: resamples (>= 100); seed: of the generator.

    Raises:
        ValueError: non-finite values, a bad level or resample count, strata of the wrong length.
    """
    from scipy.stats import bootstrap

    a = np.asarray(values, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"bootstrap_interval needs finite values, got {a[~np.isfinite(a)][:3].tolist()} among them")
    if not 0.0 < float(level) < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level!r}")
    if isinstance(n_resamples, bool) or not isinstance(n_resamples, (int, np.integer)) or n_resamples < 100:
        raise ValueError(f"n_resamples must be an integer >= 100, got {n_resamples!r}")
    if a.size < MIN_N:
        return None
    groups = strata_groups(strata, a.size)
    if float(np.ptp(a)) == 0.0:
        v = float(statistic(a, axis=-1)) if statistic is not None else float(a[0])
        return v, v
    if statistic is None:
        fn = _stat_mean
    else:

        def fn(*samples: NDArray[np.float64], axis: int = -1) -> NDArray[np.float64]:
            return np.asarray(statistic(np.concatenate(samples, axis=axis), axis=axis))

    data = tuple(a[g] for g in groups)
    for method in ("BCa", "percentile"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = bootstrap(
                data,
                fn,
                n_resamples=int(n_resamples),
                vectorized=True,
                confidence_level=float(level),
                method=method,
                rng=np.random.default_rng(int(seed)),
            )
        lo, hi = float(res.confidence_interval.low), float(res.confidence_interval.high)
        if math.isfinite(lo) and math.isfinite(hi):
            return lo, hi
    return None  # pragma: no cover - the percentile method is always defined for finite data


# -- one law -----------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Summary:
    """A positive quantity over ``n`` members or seeds (:func:`summarize`; the module docstring).

    Attributes:
        n: finite values; mean, median, iqm: of them; low, high: the bootstrap interval of the mean (NaN below
        :data:`MIN_N` values); min, max: the range; level: of the interval. Units: the values'.
    """

    n: int
    mean: float
    median: float
    iqm: float
    low: float
    high: float
    min: float
    max: float
    level: float = LEVEL

    @property
    def has_interval(self) -> bool:
        """Whether an interval was computed (at least :data:`MIN_N` values)."""
        return math.isfinite(self.low) and math.isfinite(self.high)

    def cell(self, fmt: str = "{:.3g}", noun: str = "members") -> str:
        """``mean (low .. high)``; below :data:`MIN_N` values ``mean (n NOUN: min .. max, too few for an interval)``
        (one value: just the mean); ``n/a`` without values."""
        if self.n == 0 or not math.isfinite(self.mean):
            return "n/a"
        m = fmt.format(self.mean)
        if self.has_interval:
            return f"{m} ({fmt.format(self.low)} .. {fmt.format(self.high)})"
        if self.n == 1:
            return m
        return f"{m} ({self.n} {noun}: {fmt.format(self.min)} .. {fmt.format(self.max)}, too few for an interval)"

    def to_dict(self) -> dict[str, float]:
        """The fields as a dict (JSON-able with :func:`rfac_gym.io.to_jsonable`)."""
        return {k: (float(v) if k != "n" else int(v)) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Summary:
        """Back from :meth:`to_dict` (missing fields NaN)."""
        get = {k: data.get(k, math.nan) for k in ("mean", "median", "iqm", "low", "high", "min", "max")}
        return cls(
            int(data.get("n", 0)), **{k: float(v) for k, v in get.items()}, level=float(data.get("level", LEVEL))
        )


def summarize(
    values: ArrayLike,
    strata: Sequence[Any] | None = None,
    *,
    level: float = LEVEL,
    n_resamples: int = N_RESAMPLES,
    seed: int = 0,
) -> Summary:
    """Mean, median, IQM, range and the (stratified) bootstrap interval of the mean of the finite ``values``.

    Args:
        values: one value per member or seed (NaN values, with their strata, are left out).
        strata: one label per value (suite families) or None.
        level, n_resamples, seed: as :func:`bootstrap_interval`.
    """
    a = np.asarray(values, dtype=np.float64).reshape(-1)
    keep = np.isfinite(a)
    x = a[keep]
    s = None if strata is None else [lab for lab, k in zip(_labels(strata, a.size), keep) if k]
    if x.size == 0:
        nan = math.nan
        return Summary(0, nan, nan, nan, nan, nan, nan, nan, float(level))
    ci = bootstrap_interval(x, s, level=level, n_resamples=n_resamples, seed=seed)
    lo, hi = ci if ci is not None else (math.nan, math.nan)
    return Summary(
        int(x.size),
        float(np.mean(x)),
        float(np.median(x)),
        iqm(x),
        lo,
        hi,
        float(np.min(x)),
        float(np.max(x)),
        float(level),
    )


def _labels(strata: Sequence[Any], n: int) -> list[Any]:
    labels = list(strata)
    if len(labels) != n:
        raise ValueError(f"strata has {len(labels)} labels for {n} values; give one label per value")
    return labels


# -- two laws on the same members -------------------------------------------------------------------------------
def decide(low: float, high: float, n: int) -> str:
    """:data:`BETTER` if the ratio's interval ``[low, high]`` lies below 1, :data:`WORSE` if above, else
    :data:`UNDECIDED`; :data:`TOO_FEW` below :data:`MIN_N` members or without an interval."""
    if n < MIN_N or not (math.isfinite(low) and math.isfinite(high)):
        return TOO_FEW
    if high < 1.0:
        return BETTER
    if low > 1.0:
        return WORSE
    return UNDECIDED


@dataclass(frozen=True)
class Paired:
    """Law ``a`` against law ``b`` on the same members (:func:`paired`; definitions in the module docstring).

    Attributes:
        a, b: the labels; n: members compared; left_out: members left out (either could not run, or both
        diverged); ratio, low, high: the geometric-mean ratio of A's error to B's and its interval [-];
        median_ratio: ``exp(median log ratio)`` [-]; p_better, p_low, p_high: the probability of improvement and
        its interval [-]; wins, losses, ties: members where A's error is smaller, larger, equal; detectable: the
        smallest detectable ratio ``exp(h)`` [-] (NaN without an interval); decision: :func:`decide`.
    """

    a: str
    b: str
    n: int
    left_out: tuple[str, ...]
    ratio: float
    low: float
    high: float
    median_ratio: float
    p_better: float
    p_low: float
    p_high: float
    wins: int
    losses: int
    ties: int
    detectable: float
    decision: str
    level: float = LEVEL

    @property
    def has_interval(self) -> bool:
        """Whether the ratio has an interval (at least :data:`MIN_N` members compared)."""
        return math.isfinite(self.low) and math.isfinite(self.high)

    def cell(self, fmt: str = "{:.3g}") -> str:
        """``ratio (low .. high)``, or ``ratio (n members: too few to decide)``, or ``n/a``."""
        if self.n == 0 or not math.isfinite(self.ratio):
            return "n/a"
        r = fmt.format(self.ratio)
        if math.isfinite(self.low) and math.isfinite(self.high):
            return f"{r} ({fmt.format(self.low)} .. {fmt.format(self.high)})"
        return f"{r} ({self.n} members: {TOO_FEW})"

    def to_dict(self) -> dict[str, Any]:
        """The fields as a dict (``left_out`` a list)."""
        d = asdict(self)
        d["left_out"] = list(self.left_out)
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Paired:
        """Back from :meth:`to_dict`."""
        fields = {k: data[k] for k in cls.__dataclass_fields__ if k in data}
        fields["left_out"] = tuple(fields.get("left_out", ()))
        for k in ("ratio", "low", "high", "median_ratio", "p_better", "p_low", "p_high", "detectable", "level"):
            v = fields.get(k)
            fields[k] = math.nan if v is None else float(v)
        return cls(**fields)


def paired(
    a: ArrayLike,
    b: ArrayLike,
    strata: Sequence[Any] | None = None,
    *,
    names: Sequence[str] | None = None,
    broken_a: Sequence[bool] | None = None,
    broken_b: Sequence[bool] | None = None,
    labels: tuple[str, str] = ("a", "b"),
    level: float = LEVEL,
    n_resamples: int = N_RESAMPLES,
    seed: int = 0,
) -> Paired:
    """Compare law A's per-member errors ``a`` with law B's ``b`` on the same members (module docstring).

    Args:
        a, b: one error per member (> 0; same order and length); NaN: the law could not run there.
        strata: the members' families (stratified bootstrap) or None.
        names: member names (for ``left_out``; default their positions).
        broken_a, broken_b: per member, whether the law diverged there (counts as :data:`RATIO_CAP` times worse
            if the other did not).
        labels: the two laws' labels; level, n_resamples, seed: as :func:`bootstrap_interval`.

    Raises:
        ValueError: lengths that differ (named), a negative error.
    """
    x = np.asarray(a, dtype=np.float64).reshape(-1)
    y = np.asarray(b, dtype=np.float64).reshape(-1)
    n = x.size
    if y.size != n:
        raise ValueError(
            f"paired needs the same members for both laws: {n} values of {labels[0]!r}, {y.size} of {labels[1]!r}"
        )
    if np.any(x < 0) or np.any(y < 0):
        raise ValueError(f"paired compares positive errors; got a negative value of {labels[0]!r} or {labels[1]!r}")
    member = list(names) if names is not None else [str(i) for i in range(n)]
    ba = np.zeros(n, dtype=bool) if broken_a is None else np.asarray(broken_a, dtype=bool).reshape(-1)
    bb = np.zeros(n, dtype=bool) if broken_b is None else np.asarray(broken_b, dtype=bool).reshape(-1)
    fam = None if strata is None else _labels(strata, n)
    for what, arr in (("names", member), ("broken_a", ba), ("broken_b", bb)):
        if len(arr) != n:
            raise ValueError(f"{what} has {len(arr)} entries for {n} members")
    d: list[float] = []
    kept_strata: list[Any] = []
    left: list[str] = []
    with np.errstate(divide="ignore", invalid="ignore"):
        for i in range(n):
            if ba[i] and bb[i]:
                left.append(member[i])
                continue
            if ba[i] != bb[i]:
                v = _LOG_CAP if ba[i] else -_LOG_CAP
            elif not (math.isfinite(x[i]) and math.isfinite(y[i])):
                left.append(member[i])
                continue
            elif x[i] == y[i]:
                v = 0.0
            elif y[i] == 0.0:
                v = _LOG_CAP
            elif x[i] == 0.0:
                v = -_LOG_CAP
            else:
                v = float(np.clip(math.log(x[i] / y[i]), -_LOG_CAP, _LOG_CAP))
            d.append(v)
            if fam is not None:
                kept_strata.append(fam[i])
    arr = np.asarray(d, dtype=np.float64)
    m = int(arr.size)
    s = kept_strata if fam is not None else None
    nan = math.nan
    if m == 0:
        return Paired(
            labels[0], labels[1], 0, tuple(left), nan, nan, nan, nan, nan, nan, nan, 0, 0, 0, nan, TOO_FEW, float(level)
        )
    wins, losses = int(np.sum(arr < 0)), int(np.sum(arr > 0))
    ties = m - wins - losses
    win = np.where(arr < 0, 1.0, np.where(arr == 0, 0.5, 0.0))
    ci = bootstrap_interval(arr, s, level=level, n_resamples=n_resamples, seed=seed)
    pci = bootstrap_interval(win, s, level=level, n_resamples=n_resamples, seed=seed)
    lo, hi = (math.exp(ci[0]), math.exp(ci[1])) if ci is not None else (nan, nan)
    detect = math.exp((ci[1] - ci[0]) / 2.0) if ci is not None else nan
    return Paired(
        labels[0],
        labels[1],
        m,
        tuple(left),
        math.exp(float(np.mean(arr))),
        lo,
        hi,
        math.exp(float(np.median(arr))),
        float(np.mean(win)),
        pci[0] if pci is not None else nan,
        pci[1] if pci is not None else nan,
        wins,
        losses,
        ties,
        detect,
        decide(lo, hi, m),
        float(level),
    )

"""Scoring policies on every member of a suite, member by member: the numbers of the residual-RL verdict.

:func:`score_policies` runs each policy once on each member of a suite (:mod:`eval.suites`), with the member's own
scenario and env seed, through the benchmark harness (:func:`eval.lockstep.run_episode`), and returns one row per
(policy, member) pair with the metrics of :data:`SCORE_METRICS`. :func:`summarise` turns the rows into a mean over
the members with its 95 % bootstrap interval stratified by the members' families (:func:`eval.stats.summarize`; none
below :data:`eval.stats.MIN_N` members) per policy and metric;
:func:`markdown_table` writes that as a table; :func:`safety_check` compares a hybrid agent with its base controller
member by member on the maximum error (the safety check on the ``limits`` suite: the hybrid's ``ee_max_mm`` no worse
than the base's by more than 10 %).

The metrics (:data:`SCORE_METRICS`), all "smaller is better":

===========================  ========================================================================================
``ee_rms_mm``                RMS Cartesian end-effector error after the member's transient [mm] (the harness's key)
``ee_max_mm``                max Cartesian error after the transient [mm] (the harness's ``ee_max_mm``; the
                             whole-episode maximum is ``ee_max_mm_total``, not used here)
``current_chatter_a``        current chatter after the transient: RMS of the step-to-step change of the current
                             vector [A] (:func:`eval.metrics.current_chatter`)
``saturation_fraction``      fraction of control steps with at least one saturated motor [-]
``residual_bound_fraction``  fraction of control steps with the residual (for an agent learning from scratch, the
                             action) at its bound [-]: the attribute ``residual_bound_fraction`` of the policy object
                             read after the episode (:class:`policies.hybrid.HybridAgent`); NaN for plain controllers
                             and for any object without it
===========================  ========================================================================================

The rows are plain dicts (JSON-able once NaN is handled, e.g. with :func:`rfac_gym.io.to_jsonable`)::

    {"policy": "sac+rfac", "member": "paper-fast", "family": "paper-fast", "seed": 743945487, "diverged": False,
     "ee_rms_mm": 3.1, "ee_max_mm": 9.8, "current_chatter_a": 0.012, "saturation_fraction": 0.21,
     "residual_bound_fraction": 0.03}

This module imports only :mod:`eval.harness`, :mod:`eval.suites` and :mod:`eval.stats` (and numpy, scipy); torch and
Stable-Baselines3 are imported only when a policy needs them (an agent file), by the harness.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from ..harness import check_policy_specs, resolve_policy
from ..lockstep import run_episode
from ..stats import summarize
from ..suites import load_suite

__all__ = ["SCORE_METRICS", "METRIC_UNITS", "score_policies", "summarise", "safety_check", "markdown_table"]

#: The metrics of every row (module docstring): RMS and max Cartesian error after the transient [mm], current
#: chatter [A], saturated-step fraction [-], fraction of steps with the residual at its bound [-].
SCORE_METRICS: tuple[str, ...] = (
    "ee_rms_mm",
    "ee_max_mm",
    "current_chatter_a",
    "saturation_fraction",
    "residual_bound_fraction",
)
#: Unit of each metric of :data:`SCORE_METRICS` (table headers).
METRIC_UNITS: Mapping[str, str] = {
    "ee_rms_mm": "mm",
    "ee_max_mm": "mm",
    "current_chatter_a": "A",
    "saturation_fraction": "-",
    "residual_bound_fraction": "-",
}
#: Where each metric of :data:`SCORE_METRICS` comes from in the harness's ``EpisodeResult.metrics`` (None: read
#: from the policy object after the episode). The names are the same: the harness's ``ee_max_mm`` is the
#: after-transient maximum.
_HARNESS_KEYS: Mapping[str, str | None] = {
    "ee_rms_mm": "ee_rms_mm",
    "ee_max_mm": "ee_max_mm",
    "current_chatter_a": "current_chatter_a",
    "saturation_fraction": "saturation_fraction",
    "residual_bound_fraction": None,
}
#: Relative slack of the safety check's comparison (rounding only: 1.1 x the base's max passes at tolerance 0.1).
_ROUNDING = 1e-12


def _float(value: Any) -> float:
    """A metric value as a float (None: NaN)."""
    if value is None:
        return math.nan
    return float(value)


def _check_labels(policies: Any) -> list[str]:
    if not isinstance(policies, Mapping):
        raise TypeError(
            f"policies must be a mapping label -> policy spec (e.g. {{'rfac': 'rfac'}}), got {type(policies).__name__}"
        )
    if not policies:
        raise ValueError("no policies to score: give at least one label -> policy spec")
    labels = list(policies)
    for label in labels:
        if not isinstance(label, str) or not label.strip():
            raise ValueError(f"policy labels must be non-empty strings, got {label!r} (labels: {labels!r})")
    return labels


def _select(suite: Any, members: Sequence[str] | None) -> list[Any]:
    names = suite.names()
    if members is None:
        return list(suite.members)
    if isinstance(members, str):
        raise ValueError(f"members must be a sequence of member names, not the string {members!r}; valid: {names}")
    chosen = list(members)
    if not chosen:
        raise ValueError(f"members is empty: give at least one member of suite {suite.name!r} ({', '.join(names)})")
    seen: set[str] = set()
    for name in chosen:
        if not isinstance(name, str) or name not in names:
            raise ValueError(f"suite {suite.name!r} has no member {name!r}; valid member names: {', '.join(names)}")
        if name in seen:
            raise ValueError(f"member {name!r} is given twice in members")
        seen.add(name)
    return [suite.member(name) for name in chosen]


def score_policies(
    policies: Mapping[str, Any], suite: Any, *, members: Sequence[str] | None = None
) -> list[dict[str, Any]]:
    """Run every policy once on every member of a suite and score each episode.

    Args:
        policies: label -> anything :func:`eval.harness.resolve_policy` accepts: a spec string (``"rfac"``,
            ``"rfac:kp=200"``), a tuned policy file (``*.toml``), a hybrid agent file (``*.zip``), an object with
            ``predict`` or a factory ``env -> policy``. The label names the policy in the rows.
        suite: anything :func:`eval.suites.load_suite` accepts (a shipped name, a file, a dict, a ``Suite``).
        members: the names of the members to run, in this order (default: every member, in the suite's order).

    Returns:
        One row per (policy, member), policies in the mapping's order and members within each policy:
        ``{"policy", "member", "family", "seed", "diverged", **{m: float for m in SCORE_METRICS}}`` (module
        docstring; NaN where a metric is undefined). Each episode is ``run_episode(..., member.scenario,
        seed=member.seed, label=label, keep_trace=False)``, so it has the same numbers as that call.

    Raises:
        TypeError: ``policies`` is not a mapping.
        ValueError: before any episode runs: no policies, a label that is not a non-empty string, an unknown or
            repeated member name (the valid names listed), a string spec that does not build on the first
            member's scenario (:func:`eval.harness.check_policy_specs`: unknown name, bad keyword, missing file),
            or a suite that does not load.
    """
    labels = _check_labels(policies)
    s = load_suite(suite)
    chosen = _select(s, members)
    check_policy_specs([policies[label] for label in labels], chosen[0].scenario)

    rows: list[dict[str, Any]] = []
    for label in labels:
        spec = policies[label]
        for member in chosen:
            made: list[Any] = []

            def factory(env: Any, spec: Any = spec, scenario: Any = member.scenario, made: list[Any] = made) -> Any:
                made.append(resolve_policy(spec, env, scenario))
                return made[-1]

            ep = run_episode(factory, member.scenario, seed=member.seed, label=label, keep_trace=False)
            row: dict[str, Any] = {
                "policy": label,
                "member": member.name,
                "family": member.family,
                "seed": int(member.seed),
                "diverged": bool(_float(ep.metrics.get("diverged", 0.0)) > 0.0),
            }
            for metric in SCORE_METRICS:
                key = _HARNESS_KEYS[metric]
                if key is None:
                    obj = made[-1] if made else None
                    row[metric] = _float(getattr(obj, "residual_bound_fraction", math.nan))
                else:
                    row[metric] = _float(ep.metrics.get(key))
            rows.append(row)
    return rows


def summarise(
    rows: Sequence[Mapping[str, Any]], by: str = "policy", *, metrics: Sequence[str] = SCORE_METRICS
) -> dict[str, dict[str, dict[str, float]]]:
    """Mean over the members with its 95 % bootstrap interval, per group (policy) and metric.

    Args:
        rows: rows of :func:`score_policies`.
        by: the row key to group on (default ``"policy"``; ``"member"`` or ``"family"`` work too).
        metrics: the metrics to summarise (default :data:`SCORE_METRICS`).

    Returns:
        ``{group: {metric: {"mean", "low", "high", "worst", "n"}}}``, groups in the order they first appear:
        the mean over the group's rows (in the metric's unit), the 95 % bootstrap interval of the mean ``[low,
        high]`` (:func:`eval.stats.summarize`, resampled within the rows' ``family`` when the rows have one and
        ``by`` is not ``"family"``; NaN with fewer than :data:`eval.stats.MIN_N` finite values), the worst
        (largest) value, and ``n``, the number of finite values (NaN values, e.g. ``residual_bound_fraction`` of a
        plain controller, are left out; all NaN: mean NaN and ``n`` 0); also ``median``, ``iqm`` and ``min``.

    Raises:
        ValueError: no rows, a row without ``by`` or without one of the metrics.
    """
    if not rows:
        raise ValueError("no rows to summarise")
    groups: dict[str, list[Mapping[str, Any]]] = {}
    for i, row in enumerate(rows):
        if by not in row:
            raise ValueError(f"row {i} has no key {by!r} to group by (keys: {', '.join(map(str, row))})")
        missing = [m for m in metrics if m not in row]
        if missing:
            raise ValueError(f"row {i} has no metric {missing[0]!r} (keys: {', '.join(map(str, row))})")
        groups.setdefault(str(row[by]), []).append(row)
    out: dict[str, dict[str, dict[str, float]]] = {}
    for group, members in groups.items():
        per: dict[str, dict[str, float]] = {}
        strata = [r["family"] for r in members] if by != "family" and all("family" in r for r in members) else None
        for metric in metrics:
            values = [_float(r[metric]) for r in members]
            s = summarize(values, strata)
            per[metric] = {
                "mean": s.mean,
                "low": s.low,
                "high": s.high,
                "worst": s.max,
                "n": s.n,
                "median": s.median,
                "iqm": s.iqm,
                "min": s.min,
            }
        out[group] = per
    return out


def safety_check(
    rows: Sequence[Mapping[str, Any]], hybrid: str, base: str, tolerance: float = 0.10
) -> list[dict[str, Any]]:
    """Compare a hybrid with its base controller on the maximum error, member by member.

    Args:
        rows: rows of :func:`score_policies` holding both labels.
        hybrid, base: the two policies' labels.
        tolerance: allowed relative increase of the max error (0.10: the hybrid's max may be up to 1.1 x the
            base's).

    Returns:
        One dict per member, in the base's row order: ``{"member", "hybrid_max_mm", "base_max_mm", "ratio",
        "hybrid_diverged", "base_diverged", "ok"}``, with ``ratio = hybrid_max_mm / base_max_mm`` [-] (``inf`` if
        the base's max is 0 and the hybrid's is not, 1 if both are 0) and ``ok = hybrid_max_mm <= (1 +
        tolerance) * base_max_mm`` (up to rounding, 1e-12 relative). A diverged hybrid episode is never ok, and
        neither is a NaN max (no after-transient sample) on either side.

    Raises:
        ValueError: a label without rows, ``hybrid == base``, a bad tolerance, a member scored twice for one
            label, or members that differ between the two (named).
    """
    if not isinstance(tolerance, (int, float)) or not math.isfinite(tolerance) or tolerance < 0:
        raise ValueError(f"tolerance must be a finite number >= 0 (a fraction, e.g. 0.10), got {tolerance!r}")
    if hybrid == base:
        raise ValueError(f"hybrid and base must be different labels, got {hybrid!r} twice")
    labels = sorted({str(r.get("policy")) for r in rows})

    def by_member(label: str) -> dict[str, Mapping[str, Any]]:
        out: dict[str, Mapping[str, Any]] = {}
        for r in rows:
            if r.get("policy") != label:
                continue
            name = str(r.get("member"))
            if name in out:
                raise ValueError(f"policy {label!r} has two rows for member {name!r}")
            out[name] = r
        if not out:
            raise ValueError(f"no rows for policy {label!r}; labels in the rows: {', '.join(labels) or '(none)'}")
        return out

    h, b = by_member(hybrid), by_member(base)
    if set(h) != set(b):
        only_h = sorted(set(h) - set(b))
        only_b = sorted(set(b) - set(h))
        raise ValueError(
            f"policies {hybrid!r} and {base!r} were scored on different members: only {hybrid!r}: "
            f"{', '.join(only_h) or '(none)'}; only {base!r}: {', '.join(only_b) or '(none)'}"
        )
    out: list[dict[str, Any]] = []
    for name, rb in b.items():
        rh = h[name]
        hm, bm = _float(rh.get("ee_max_mm")), _float(rb.get("ee_max_mm"))
        if math.isnan(hm) or math.isnan(bm):
            ratio = math.nan
        elif bm == 0.0:
            ratio = 1.0 if hm == 0.0 else math.inf
        else:
            ratio = hm / bm
        h_div, b_div = bool(rh.get("diverged", False)), bool(rb.get("diverged", False))
        ok = (not h_div) and not math.isnan(ratio) and hm <= (1.0 + tolerance) * bm * (1.0 + _ROUNDING)
        out.append(
            {
                "member": name,
                "hybrid_max_mm": hm,
                "base_max_mm": bm,
                "ratio": ratio,
                "hybrid_diverged": h_div,
                "base_diverged": b_div,
                "ok": bool(ok),
            }
        )
    return out


def _cell(stats: Mapping[str, float]) -> str:
    mean, low, high = (_float(stats.get(k)) for k in ("mean", "low", "high"))
    if math.isnan(mean):
        return "n/a"
    if math.isnan(low) or math.isnan(high):
        nv = _float(stats.get("n"))
        n, lo, hi = (0 if math.isnan(nv) else int(nv)), _float(stats.get("min")), _float(stats.get("worst"))
        if n > 1 and not (math.isnan(lo) or math.isnan(hi)):  # too few for an interval: the range
            return f"{mean:.4g} ({n}: {lo:.4g} .. {hi:.4g}, too few for an interval)"
        return f"{mean:.4g}"
    return f"{mean:.4g} ({low:.4g} .. {high:.4g})"


def markdown_table(
    summary: Mapping[str, Mapping[str, Mapping[str, float]]],
    metrics: Sequence[str] = SCORE_METRICS,
    labels: Mapping[str, str] | None = None,
) -> str:
    """A Markdown table of a :func:`summarise` result: one row per policy, one column per metric.

    Args:
        summary: the output of :func:`summarise`.
        metrics: the columns (default :data:`SCORE_METRICS`), headed with their unit.
        labels: display name of each policy (default: the label in backticks).

    Returns:
        The table (ending in a newline): ``| policy | members | metric [unit] | ... |``, each cell ``mean (low ..
        high)`` with 4 significant digits, only the mean without an interval, ``n/a`` where the mean is NaN;
        ``members`` is the largest ``n`` of the row's metrics.

    Raises:
        ValueError: a metric missing from the summary (named, with the metrics it has).
    """
    metrics = list(metrics)
    header = ["policy", "members", *(f"{m} [{METRIC_UNITS.get(m, '-')}]" for m in metrics)]
    lines = ["| " + " | ".join(header) + " |", "|---|---:|" + "---:|" * len(metrics)]
    for policy, per in summary.items():
        missing = [m for m in metrics if m not in per]
        if missing:
            raise ValueError(
                f"the summary of {policy!r} has no metric {missing[0]!r}; it has: {', '.join(map(str, per))}"
            )
        n = max((int(per[m].get("n", 0)) for m in metrics), default=0)
        name = labels.get(policy, f"`{policy}`") if labels is not None else f"`{policy}`"
        lines.append("| " + " | ".join([name, str(n), *(_cell(per[m]) for m in metrics)]) + " |")
    return "\n".join(lines) + "\n"

"""Running policies on every member of a scenario suite through the sweep engine (``rfac-bench compare --suite``).

:func:`suite_sweep` builds the sweep spec (every policy on every member of :mod:`eval.suites`' suite),
:func:`run_suite` runs it with :func:`eval.sweep.engine.run_sweep`, :func:`suite_summary` and :func:`suite_markdown`
make the per-policy table: the mean over the members with its 95 % bootstrap interval stratified by the suite's
families, and the median and interquartile mean of the RMS error (:func:`eval.stats.summarize`; no interval below
:data:`eval.stats.MIN_N` members); :func:`suite_pairs` and :func:`pairs_markdown` compare every policy with the
first one on the same members (per-member log ratios of the RMS error, :func:`eval.stats.paired`).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from eval.suites import SUITE_METRICS, Suite, load_suite

__all__ = ["suite_sweep", "run_suite", "suite_summary", "suite_markdown", "suite_pairs", "pairs_markdown"]


# -- running policies on a suite -------------------------------------------------------------------------
def suite_sweep(
    suite: str | os.PathLike[str] | Mapping[str, Any] | Suite,
    policies: Sequence[str],
    overrides: Mapping[str, Any] | None = None,
) -> Any:
    """The sweep spec (:class:`~eval.sweep.spec.SweepSpec`, in memory, validated) that runs every policy on every
    member of a suite: one ``[[policies]]`` block per policy spec (its keywords fixed), ``suite`` the suite, and
    ``overrides`` as ``[scenarios] fixed`` (on top of every member).

    Args:
        suite: a suite name, file, dict or :class:`Suite`.
        policies: policy specs as ``rfac-bench compare --policies`` takes them (``"rfac:order=2"``,
            ``"ctc:model=true"``, a saved agent's path); a plain SB3 ``ALGO:PATH`` zip is refused.
        overrides: dotted scenario keys set on top of every member (``{"env.duration": 0.5}``).

    Raises:
        ValueError: a bad suite, policy spec or override (every bad policy listed).
    """
    from eval.harness import parse_agent_spec, parse_policy_spec
    from eval.sweep.spec import load_sweep

    s = load_suite(suite)
    blocks = []
    for text in policies:
        if parse_agent_spec(text) is not None:
            raise ValueError(f"policy {text!r}: plain SB3 zips (ALGO:PATH) cannot run on a suite; use a saved agent")
        pname, kwargs = parse_policy_spec(text)
        blocks.append({"name": pname, "fixed": dict(kwargs)})
    spec: dict[str, Any] = {
        "name": f"suite-{s.name}",
        "description": f"{', '.join(policies)} on every member of suite {s.name!r}",
        "suite": os.fspath(suite) if isinstance(suite, (str, os.PathLike)) else s.to_dict(),
        "policies": blocks,
    }
    if overrides:
        spec["scenarios"] = {"fixed": dict(overrides)}
    return load_sweep(spec)


def run_suite(
    suite: str | os.PathLike[str] | Mapping[str, Any] | Suite,
    policies: Sequence[str],
    out: str | os.PathLike[str],
    *,
    overrides: Mapping[str, Any] | None = None,
    jobs: int | None = None,
    engine: str | None = None,
    resume: bool = False,
    progress: bool = True,
    sweep: Any = None,
    command: str = "compare",
) -> tuple[Any, str]:
    """Run every policy on every member of a suite through the sweep engine (:func:`suite_sweep`, then
    :func:`eval.sweep.engine.run_sweep` into ``out``); return the sweep's result and the Markdown table of
    :func:`suite_markdown`, which is also written to ``out/suite-table.md``.

    Args:
        suite, policies, overrides: as for :func:`suite_sweep`; the table labels the rows by the policy specs as
            given, in this order.
        out: the sweep folder (see :func:`eval.sweep.engine.run_sweep`).
        jobs, engine, resume, progress: as for :func:`eval.sweep.engine.run_sweep`.
        sweep: the spec of :func:`suite_sweep` if already built (it is not built again).
        command: whose folder ``out`` is (``run.json``'s kind; ``rfac-bench compare --suite``: ``"compare"``).

    Raises:
        ValueError: a bad suite, policy spec, override or folder (before anything runs).
        KeyboardInterrupt: as :func:`eval.sweep.engine.run_sweep` (finished chunks are kept; ``resume``).
    """
    from eval.policy_spec import PolicySpec
    from eval.sweep.engine import run_sweep
    from rfac_gym.io import atomic_write_text

    spec = sweep if sweep is not None else suite_sweep(suite, policies, overrides)
    labels = {PolicySpec.parse(text).text: text for text in policies}
    result = run_sweep(spec, out, jobs=jobs, engine=engine, resume=resume, progress=progress, command=command)
    by_key = {c.key: labels.get(c.policy_spec(), c.policy_spec()) for c in spec.configs()}
    the_suite = load_suite(spec.suite)
    text = suite_markdown(suite_summary(result.table, by_key, list(policies)), the_suite)
    pairs = suite_pairs(result.table, by_key, list(policies))
    if pairs:
        text += "\n" + pairs_markdown(pairs, the_suite)
    atomic_write_text(Path(out) / "suite-table.md", text)
    return result, text


def _labelled(table: Any, labels: Mapping[str, str], order: Sequence[str]) -> Any:
    df = table.copy()
    df["policy"] = [labels.get(k, "?") for k in df["key"]]
    present = list(dict.fromkeys(df["policy"]))
    wanted = [p for p in order if p in present] + [p for p in present if p not in order]
    df["_order"] = [wanted.index(p) for p in df["policy"]]
    return df.sort_values("_order", kind="stable").drop(columns="_order"), wanted


def _failed_rows(df: Any) -> Any:
    err = df["error"] if "error" in df.columns else None
    if err is None:
        return [False] * len(df)
    return [isinstance(e, str) and bool(e) for e in err]


def suite_summary(table: Any, labels: Mapping[str, str], order: Sequence[str] = ()) -> Any:
    """Per policy (``labels``: row key -> policy label; rows in ``order``, then any other label): ``members``
    (rows), ``failed``, and per metric of :data:`SUITE_METRICS` ``<m>_mean``, ``<m>_ci_low``, ``<m>_ci_high``,
    ``<m>_median``, ``<m>_iqm``: over the finite values of the members that ran, the mean and its 95 % bootstrap
    interval stratified by the member's family (:func:`eval.stats.summarize`; NaN below
    :data:`eval.stats.MIN_N` values), the median and the interquartile mean."""
    import pandas as pd

    from eval.stats import summarize

    df, wanted = _labelled(table, labels, order)
    metrics = [m for m in SUITE_METRICS if m in df.columns]
    out = []
    for policy in wanted:
        part = df[df["policy"] == policy]
        failed = _failed_rows(part)
        rec: dict[str, Any] = {"policy": policy, "members": len(part), "failed": int(sum(failed))}
        fam = list(part["family"]) if "family" in part.columns else None
        for m in metrics:
            vals = [math.nan if f else float(v) for v, f in zip(part[m], failed)]
            s = summarize(vals, fam)
            rec.update(
                {
                    f"{m}_mean": s.mean,
                    f"{m}_ci_low": s.low,
                    f"{m}_ci_high": s.high,
                    f"{m}_median": s.median,
                    f"{m}_iqm": s.iqm,
                    f"{m}_n": s.n,
                }
            )
        out.append(rec)
    return pd.DataFrame(out)


def suite_markdown(summary: Any, suite: Suite | None = None) -> str:
    """The summary of :func:`suite_summary` as a Markdown table, each metric as ``mean [low, high]`` (the RMS error
    also with its median and IQM); a metric with fewer than :data:`eval.stats.MIN_N` values has no interval."""
    from eval.metrics import METRIC_UNITS
    from eval.stats import METHOD

    metrics = [c[: -len("_mean")] for c in summary.columns if c.endswith("_mean")]
    head = ["policy", "members", "failed"] + [f"{m} [{METRIC_UNITS.get(m, '-')}]" for m in metrics]
    if "ee_rms_mm" in metrics:
        head.insert(4, "ee_rms_mm median / IQM [mm]")
    lines = []
    if suite is not None:
        lines += [
            f"Suite `{suite.name}` ({len(suite.members)} members, seed {suite.seed}, digest {suite.digest()}): per "
            f"policy, the mean over the members [low, high]: {METHOD}.",
            "",
        ]
    lines += ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    for rec in summary.to_dict("records"):
        cells = [f"`{rec['policy']}`", str(rec["members"]), str(rec["failed"])]
        for m in metrics:
            mean, lo, hi = rec[f"{m}_mean"], rec[f"{m}_ci_low"], rec[f"{m}_ci_high"]
            text = "n/a" if math.isnan(mean) else f"{mean:.4g}"
            if not (math.isnan(lo) or math.isnan(hi)):
                text += f" [{lo:.4g}, {hi:.4g}]"
            elif not math.isnan(mean) and int(rec.get(f"{m}_n", 0)) > 1:
                text += " (too few for an interval)"
            cells.append(text)
            if m == "ee_rms_mm":
                med, q = rec.get("ee_rms_mm_median", math.nan), rec.get("ee_rms_mm_iqm", math.nan)
                cells.append("n/a" if math.isnan(med) else f"{med:.4g} / {q:.4g}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def suite_pairs(table: Any, labels: Mapping[str, str], order: Sequence[str] = ()) -> list[dict[str, Any]]:
    """Every policy after the first against the first on the same members (:func:`eval.stats.paired` on the RMS
    error, strata = families): a list of :class:`eval.stats.Paired` dicts (empty for one policy)."""
    from eval.stats import paired

    df, wanted = _labelled(table, labels, order)
    if len(wanted) < 2:
        return []

    def per_member(policy: str) -> dict[str, tuple[float, bool, str]]:
        part = df[df["policy"] == policy]
        out = {}
        for rec, failed in zip(part.to_dict("records"), _failed_rows(part)):
            err = math.nan if failed else float(rec.get("ee_rms_mm", math.nan))
            div = not failed and (float(rec.get("diverged") or 0) > 0 or not math.isfinite(err))
            out[str(rec.get("member"))] = (err, bool(div), str(rec.get("family", rec.get("member"))))
        return out

    first = per_member(wanted[0])
    members = list(first)
    result = []
    for other in wanted[1:]:
        mine = per_member(other)
        names = [m for m in members if m in mine]
        p = paired(
            [mine[m][0] for m in names],
            [first[m][0] for m in names],
            [first[m][2] for m in names],
            names=names,
            broken_a=[mine[m][1] for m in names],
            broken_b=[first[m][1] for m in names],
            labels=(other, wanted[0]),
        )
        result.append(p.to_dict())
    return result


def pairs_markdown(pairs: Sequence[Mapping[str, Any]], suite: Suite | None = None) -> str:
    """The comparisons of :func:`suite_pairs` as a Markdown table."""
    from eval.stats import METHOD, Paired

    if not pairs:
        return ""
    ref = pairs[0]["b"]
    where = f" of `{suite.name}`" if suite is not None else ""
    lines = [
        f"Paired on the same members{where}: each policy's RMS error over `{ref}`'s, per member; the geometric-mean "
        f"ratio [low, high] ({METHOD}), below 1 the policy is better; P(better): the fraction of members where its "
        "error is smaller; detectable: the smallest ratio this suite could have told from 1 (eval.stats).",
        "",
        "| policy | against | members | ratio | median ratio | P(better) | decision | detectable |",
        "|---|---|---:|---:|---:|---:|---|---:|",
    ]
    for d in pairs:
        p = Paired.from_dict(d)
        ratio = p.cell().replace("(", "[").replace(" .. ", ", ").replace(")", "]") if p.has_interval else p.cell()
        det = "n/a" if math.isnan(p.detectable) else f"{p.detectable:.3g}"
        lines.append(
            f"| `{p.a}` | `{p.b}` | {p.n} | {ratio} | {p.median_ratio:.3g} | {p.p_better:.2f} | {p.decision} | {det} |"
        )
    return "\n".join(lines) + "\n"

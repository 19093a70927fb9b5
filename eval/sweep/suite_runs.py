"""Running policies on every member of a scenario suite through the sweep engine (``rfac-bench compare --suite``).

:func:`suite_sweep` builds the sweep spec (every policy on every member of :mod:`eval.suites`' suite),
:func:`run_suite` runs it with :func:`eval.sweep.engine.run_sweep`, :func:`suite_summary` and :func:`suite_markdown`
make the per-policy table (mean over the members and its 95 % Student-t interval).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from eval.suites import SUITE_METRICS, Suite, load_suite

__all__ = ["suite_sweep", "run_suite", "suite_summary", "suite_markdown"]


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

    Raises:
        ValueError: a bad suite, policy spec, override or folder (before anything runs).
        KeyboardInterrupt: as :func:`eval.sweep.engine.run_sweep` (finished chunks are kept; ``resume``).
    """
    from eval.harness import parse_policy_spec
    from eval.sweep.engine import run_sweep
    from rfac_gym.io import atomic_write_text

    spec = sweep if sweep is not None else suite_sweep(suite, policies, overrides)
    labels = {_spec_text(*parse_policy_spec(text)): text for text in policies}
    result = run_sweep(spec, out, jobs=jobs, engine=engine, resume=resume, progress=progress)
    by_key = {c.key: labels.get(c.policy_spec(), c.policy_spec()) for c in spec.configs()}
    text = suite_markdown(suite_summary(result.table, by_key, list(policies)), load_suite(spec.suite))
    atomic_write_text(Path(out) / "suite-table.md", text)
    return result, text


def _spec_text(name: str, kwargs: Mapping[str, Any]) -> str:
    from eval.sweep.spec import format_policy_spec

    return format_policy_spec(name, {k: ("true" if k == "model" and v is True else v) for k, v in kwargs.items()})


def suite_summary(table: Any, labels: Mapping[str, str], order: Sequence[str] = ()) -> Any:
    """Per policy (``labels``: row key -> policy label; rows in ``order``, then any other label): ``members``
    (rows), ``failed``, and per metric of :data:`SUITE_METRICS` ``<m>_mean``, ``<m>_ci_low``, ``<m>_ci_high``: the
    mean over the members and its 95 % Student-t interval (over the finite values; NaN for fewer than two)."""
    from eval.sweep.table import summary_table

    df = table.copy()
    df["policy"] = [labels.get(k, "?") for k in df["key"]]
    present = list(dict.fromkeys(df["policy"]))
    wanted = [p for p in order if p in present] + [p for p in present if p not in order]
    df["_order"] = [wanted.index(p) for p in df["policy"]]
    df = df.sort_values("_order", kind="stable").drop(columns="_order")
    metrics = [m for m in SUITE_METRICS if m in df.columns]
    summary = summary_table(df, ["policy"], metrics)
    return summary.rename(columns={"n": "members"})


def suite_markdown(summary: Any, suite: Suite | None = None) -> str:
    """The summary of :func:`suite_summary` as a Markdown table, each metric as ``mean [low, high]``."""
    from eval.metrics import METRIC_UNITS

    metrics = [c[: -len("_mean")] for c in summary.columns if c.endswith("_mean")]
    head = ["policy", "members", "failed"] + [f"{m} [{METRIC_UNITS.get(m, '-')}]" for m in metrics]
    lines = []
    if suite is not None:
        lines += [
            f"Suite `{suite.name}` ({len(suite.members)} members, seed {suite.seed}, digest {suite.digest()}): per "
            "policy, the mean over the members and its 95 % Student-t interval [low, high].",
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
            cells.append(text)
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"

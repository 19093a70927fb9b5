"""Residual RL against tuned baselines on held-out scenarios: ``rfac-bench residual-verdict``.

:func:`residual_verdict` answers "does learning beat good tuning on motions it has not seen?" in one run:

1. **Training** (:func:`.seeds.train_many`, every run a task of the sweep engine: embedded Ray by default): for each
   seed, on the training part of the ``suite`` (a member drawn per episode, ``best.zip`` chosen on the validation
   members, :func:`.envs.split_suite`), with the same algorithm, step budget and hyperparameters:

   * ``hybrid``: the residual on the base law at its **tuned** gains (``TUNED/tuned-<base>.toml``);
   * ``scratch-100hz``: the whole action from scratch, decided at 100 Hz and held for 10 control steps;
   * ``scratch-1khz``: the whole action from scratch at the 1 kHz control rate (``scratch.rate = 1000``, ``gamma``
     raised to ``gamma ** (1 / 10)`` so that the discount horizon stays the same in seconds).

   "The same budget" is the same number of agent steps, i.e. the same number of gradient updates (the cost of
   SAC/TD3 on this CPU); the 1 kHz agent therefore sees 10x less simulated time.
2. **Baselines** on every member of ``test_suite`` (:func:`.scoring.score_policies`): the base law at the paper's
   gains (its defaults) and at its tuned gains, the oracle ``ctc`` (the true arm as its model) at ctc's tuned gains,
   and the best tuned law of any kind, chosen on the tuning suite (``tune.json``), never on the test suite.
3. **The learners** are scored on the same members by each run's own test (``seed-<s>/test.json``, written at the
   end of training): mean over the members per seed, then the mean over the seeds (:func:`eval.stats.summarize`:
   with three seeds their range, too few for an interval). The hybrid is compared with the tuned base **paired on
   the same members**, seed by seed (:func:`eval.stats.paired`: the geometric-mean ratio of the RMS errors with a
   95 % bootstrap interval stratified by family, the decision better / worse / not distinguishable); the reduction
   of the mean RMS error is also given per seed and as the mean over the seeds, without an interval over so few
   seeds.
4. **Safety** (:func:`.scoring.safety_check`): on every member of ``test_suite`` and of ``limits_suite``
   (references beyond the current limits), each seed's hybrid against the tuned base: the hybrid's maximum error
   after the transient may exceed the base's by at most ``tolerance`` (10 %). The same agents are also scored with
   their guards switched off (``saturation_guard``, ``error_guard``, :mod:`policies.residual`), to show what the
   guards do.

Everything goes to ``OUT``: ``runs/<learner>/seed-<s>/`` (training runs, resumed when repeated), ``verdict.json``
(every row and aggregate; ``rfac-bench report OUT --docs docs`` renders its tables ``residual-baselines`` and
``residual-safety``, ``residual-seen``) and ``verdict.md``. ``seen`` in ``verdict.json`` also scores the tuned base
and every hybrid on the training suite itself (training and validation members apart), which separates what the
residual can do at all from how it generalises.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rfac_gym.io import atomic_write_text, to_jsonable

__all__ = [
    "LEARNERS",
    "SCHEMA",
    "ResidualVerdict",
    "residual_verdict",
    "learner_configs",
    "best_tuned_law",
    "baseline_table",
    "safety_table",
    "seen_table",
]

#: The learners trained (module docstring).
LEARNERS: tuple[str, ...] = ("hybrid", "scratch-100hz", "scratch-1khz")
#: ``schema`` of ``verdict.json``.
SCHEMA = "rfac-bench-residual-verdict/1"
#: Columns of the baseline table: metric, header.
_COLUMNS: tuple[tuple[str, str], ...] = (
    ("ee_rms_mm", "RMS error [mm]"),
    ("ee_max_mm", "max error [mm]"),
    ("current_chatter_a", "chatter [A]"),
    ("saturation_fraction", "saturated"),
    ("residual_bound_fraction", "at bound"),
)


def best_tuned_law(tuned: Path) -> tuple[str, Path, float]:
    """The law with the lowest tuning objective in ``tuned/tune.json``: ``(law, its tuned file, objective [mm])``.

    The choice uses the tuning suite only (the objective ``rfac-bench tune`` minimised there).
    """
    data = _read_tune(tuned)
    laws = {k: v for k, v in data["laws"].items() if _finite(v.get("ee_rms_mm"))}
    if not laws:
        raise ValueError(f"{str(tuned / 'tune.json')!r} has no tuned law with a finite objective")
    law = min(laws, key=lambda k: float(laws[k]["ee_rms_mm"]))
    return law, tuned / str(laws[law]["tuned"]), float(laws[law]["ee_rms_mm"])


def learner_configs(
    tuned_base: Path,
    *,
    algo: str,
    suite: Any,
    test_suite: Any,
    timesteps: int,
    validation: int,
    split_seed: int,
    hyperparams: Mapping[str, Any] | None,
    eval_freq: int,
    learners: Sequence[str] = LEARNERS,
    max_error_tolerance: float | None = 0.10,
) -> dict[str, dict[str, Any]]:
    """The :func:`~.runner.train` keywords of every learner (module docstring), sharing suite, split and budget."""
    from .hyperparams import load_hyperparams

    common = dict(
        algo=algo,
        suite=suite,
        test_suite=test_suite,
        timesteps=int(timesteps),
        validation=validation,
        split_seed=split_seed,
        eval_freq=eval_freq,
        tensorboard=False,
        progress_bar=False,
        max_error_tolerance=max_error_tolerance,
    )
    hp = dict(hyperparams or {})
    gamma = float(hp.get("gamma", load_hyperparams(algo)["model"].get("gamma", 0.99)))
    out: dict[str, dict[str, Any]] = {}
    for name in learners:
        if name == "hybrid":
            out[name] = {**common, "base": str(tuned_base), "hyperparams": hp or None}
        elif name == "scratch-100hz":
            out[name] = {**common, "base": "none", "hyperparams": {**hp, "scratch.rate": 100.0}}
        elif name == "scratch-1khz":
            out[name] = {
                **common,
                "base": "none",
                "hyperparams": {**hp, "scratch.rate": 1000.0, "gamma": gamma ** (1.0 / 10.0)},
            }
        else:
            raise ValueError(f"unknown learner {name!r}; valid: {', '.join(LEARNERS)}")
    return out


@dataclass
class ResidualVerdict:
    """The result of :func:`residual_verdict` (also ``verdict.json``).

    Attributes:
        data: everything written to ``verdict.json``: ``baselines`` (rows per policy, mean over the test members
            with a 95 % interval), ``learners`` (per seed and aggregated over the seeds), ``reduction`` (the
            hybrid against the tuned base, paired per seed), ``target`` (met or not), ``safety`` (per member and
            seed, with and without the guards).
        out: the folder written.
    """

    data: dict[str, Any]
    out: Path = field(default_factory=Path)

    def markdown(self) -> str:
        """``verdict.md``: the baseline table, the target line, the safety table and the training-suite table."""
        return baseline_table(self.data) + "\n" + safety_table(self.data) + "\n" + seen_table(self.data)


def residual_verdict(
    tuned: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    base: str = "rfac",
    algo: str = "sac",
    suite: Any = "tune",
    test_suite: Any = "test",
    limits_suite: Any = "limits",
    seeds: Sequence[int] = (0, 1, 2),
    timesteps: int = 50_000,
    validation: int = 2,
    split_seed: int = 0,
    hyperparams: Mapping[str, Any] | None = None,
    eval_freq: int = 10_000,
    learners: Sequence[str] = LEARNERS,
    tolerance: float = 0.10,
    max_error_tolerance: float | None = 0.10,
    jobs: int | None = None,
    address: str | None = None,
    engine: str | None = None,
) -> ResidualVerdict:
    """Train the learners, score them and the tuned baselines on the held-out suites (module docstring).

    Args:
        tuned: a folder written by ``rfac-bench tune`` (``tune.json``, ``tuned-<law>.toml``) on ``suite``.
        out: the verdict folder (training runs inside are resumed when the command is repeated).
        base: the law under the residual (its tuned file must be in ``tuned``).
        algo: ``"sac"``, ``"td3"`` or ``"ppo"``.
        suite, test_suite, limits_suite: training suite (its validation split selects checkpoints), the held-out
            test suite, and the suite of references beyond the current limits (safety only); the last two must be
            disjoint from ``suite``.
        seeds: training seeds (one run per learner and seed).
        timesteps: agent steps per run (the budget, equal for every learner).
        validation, split_seed: the split of ``suite`` (:func:`.envs.split_suite`).
        hyperparams: overrides for every learner (``--hp`` keys).
        eval_freq: validation evaluations every this many steps.
        learners: a subset of :data:`LEARNERS` (``hybrid`` is needed for the reduction and the safety check).
        tolerance: the safety check's allowed increase of the max error (0.10 = 10 %).
        max_error_tolerance: the checkpoint rule of every run (:func:`~.runner.train`; None: RMS error alone).
        jobs, address, engine: as :func:`eval.sweep.engine.run_sweep`.

    Raises:
        ValueError: before any training: a missing tuned file or tune.json, overlapping suites, a bad learner,
            seeds or budget (also every training setting: the first configuration is resolved as ``train`` would).
    """
    from ..suites import check_disjoint, load_suite
    from .scoring import safety_check, score_policies, summarise
    from .seeds import train_many

    if "hybrid" not in learners:
        raise ValueError(f"learners must include 'hybrid' (the reduction and the safety check need it), got {learners}")
    bad = [x for x in learners if x not in LEARNERS]
    if bad:
        raise ValueError(f"unknown learner {bad[0]!r}; valid: {', '.join(LEARNERS)}")
    tuned_dir = Path(tuned)
    folder = Path(out)
    tune_info = _read_tune(tuned_dir)
    best_law, best_file, best_objective = best_tuned_law(tuned_dir)
    base_file = tuned_dir / f"tuned-{base}.toml"
    ctc_file = tuned_dir / "tuned-ctc.toml"
    for f in (base_file, ctc_file, best_file):
        if not f.is_file():
            raise ValueError(f"{str(f)!r} does not exist: give --tuned a folder written by rfac-bench tune ... all")
    train_suite, tests, limits = load_suite(suite), load_suite(test_suite), load_suite(limits_suite)
    if tune_info.get("suite_digest") not in (None, train_suite.digest()):
        raise ValueError(
            f"{str(tuned_dir)!r} was tuned on another suite (digest {tune_info.get('suite_digest')}) than "
            f"{train_suite.name!r} ({train_suite.digest()}): tune and train on the same suite"
        )
    check_disjoint(train_suite, tests)
    check_disjoint(train_suite, limits)
    if not 0 <= float(tolerance) < 10:
        raise ValueError(f"tolerance must be a fraction in [0, 10), got {tolerance!r}")
    configs = learner_configs(
        base_file,
        algo=algo,
        suite=train_suite.to_dict(),
        test_suite=tests.to_dict(),
        timesteps=timesteps,
        validation=validation,
        split_seed=split_seed,
        hyperparams=hyperparams,
        eval_freq=eval_freq,
        learners=learners,
        max_error_tolerance=max_error_tolerance,
    )
    _check_configs(configs, folder)
    from ..runs import claim_output_dir, config_digest

    # the folder is this verdict's: a repeated command resumes its training runs, another configuration is refused
    claim = {name: config_digest(cfg) for name, cfg in sorted(dict(configs).items())}
    claim_output_dir(folder, "residual-verdict", resume=True, digest=config_digest(claim), config=claim)
    runs = folder / "runs"
    trained = train_many(configs, seeds, runs, jobs=jobs, address=address, engine=engine)
    failed = {
        name: info["failures"]
        + [r["error"] for r in info["rows"] if r.get("error")]
        + [
            f"{r['out']} was interrupted (its checkpoint is saved; run the command again to resume)"
            for r in info["rows"]
            if r.get("interrupted")
        ]
        + [f"seed {s} has no result" for s in seeds if s not in {r["seed"] for r in info["rows"]}]
        for name, info in trained.items()
    }
    failed = {k: v for k, v in failed.items() if v}
    if failed:
        raise RuntimeError(f"training did not finish: {failed}")

    import policies

    from ..policy_files import load_tuned

    ctc_law, ctc_kw = load_tuned(ctc_file)

    def ctc_oracle(env: Any) -> Any:
        return policies.make(ctc_law, env, **{**ctc_kw, "model": "true"})

    baseline_specs: dict[str, Any] = {
        f"{base} (paper gains)": base,
        f"{base} (tuned)": str(base_file),
        "ctc oracle (tuned)": ctc_oracle,
        f"best tuned: {best_law}": str(best_file),
    }
    baseline_rows = score_policies(baseline_specs, tests)
    baselines = summarise(baseline_rows)

    learner_data: dict[str, Any] = {}
    for name, info in trained.items():
        per_seed = []
        for r in info["rows"]:
            test = json.loads((Path(r["out"]) / "test.json").read_text(encoding="utf-8"))
            label = next(k for k in test["summary"] if not k.endswith(" alone"))
            per_seed.append(
                {
                    "seed": r["seed"],
                    "out": r["out"],
                    "wall_s": r.get("wall_s"),
                    "num_timesteps": r.get("num_timesteps"),
                    "checkpoint": test["checkpoint"],
                    **{m: test["summary"][label][m]["mean"] for m, _ in _COLUMNS},
                    "rows": [x for x in test["rows"] if x["policy"] == label],
                }
            )
        learner_data[name] = {"seeds": per_seed, "aggregate": _over_seeds(per_seed)}

    tuned_label = f"{base} (tuned)"
    base_rms = baselines[tuned_label]["ee_rms_mm"]["mean"]
    base_chatter = baselines[tuned_label]["current_chatter_a"]["mean"]
    hyb = learner_data["hybrid"]["seeds"]
    reductions = [100.0 * (1.0 - s["ee_rms_mm"] / base_rms) for s in hyb]
    red_mean = float(sum(reductions) / len(reductions)) if reductions else math.nan
    chatter = learner_data["hybrid"]["aggregate"]["current_chatter_a"]["mean"]
    target = {
        "reduction_pct": red_mean,
        "reduction_low": math.nan,  # no interval over a few training seeds (eval.stats.MIN_N)
        "reduction_high": math.nan,
        "per_seed_pct": reductions,
        "paired": hybrid_pairs(hyb, baseline_rows, tuned_label),
        "required_pct": 30.0,
        "hybrid_chatter_a": chatter,
        "base_chatter_a": base_chatter,
        "met": bool(red_mean >= 30.0 and chatter <= base_chatter),
        "max_wall_s": max(float(s["wall_s"] or 0.0) for s in hyb),
    }

    safety = _safety(hyb, str(base_file), tuned_label, tests, limits, tolerance, score_policies, safety_check)
    validation_names = json.loads((Path(hyb[0]["out"]) / "config.json").read_text(encoding="utf-8"))["suite"][
        "validation"
    ]
    seen = _seen(hyb, str(base_file), tuned_label, train_suite, validation_names, score_policies, summarise)
    data = {
        "schema": SCHEMA,
        "algo": algo,
        "base": base,
        "tuned": str(tuned_dir),
        "suite": train_suite.name,
        "test_suite": tests.name,
        "limits_suite": limits.name,
        "seeds": [int(s) for s in seeds],
        "timesteps": int(timesteps),
        "validation": validation_names,
        "best_law": {"law": best_law, "file": str(best_file), "tune_objective_mm": best_objective},
        "baselines": baselines,
        "baseline_rows": baseline_rows,
        "learners": learner_data,
        "target": target,
        "safety": safety,
        "seen": seen,
        "tolerance": float(tolerance),
        "max_error_tolerance": max_error_tolerance,
    }
    data = to_jsonable(data)
    result = ResidualVerdict(data, folder)
    atomic_write_text(folder / "verdict.json", json.dumps(data, indent=1) + "\n")
    atomic_write_text(folder / "verdict.md", result.markdown())
    return result


def _check_configs(configs: Mapping[str, Mapping[str, Any]], folder: Path) -> None:
    """Resolve every learner's configuration as :func:`~.runner.train` would, without training or writing."""
    from .runner import _new_config, _new_split

    for name, kw in configs.items():
        split, tests = _new_split(kw["suite"], kw["validation"], kw["split_seed"], kw["test_suite"], None, None)
        try:
            _new_config(
                folder / "runs" / name / ".check",
                kw["algo"],
                kw["base"],
                None,
                kw["timesteps"],
                0,
                None,
                kw["hyperparams"],
                None,
                None,
                kw["eval_freq"],
                1,
                1000,
                "cpu",
                split,
                tests,
            )
        except ValueError as exc:
            raise ValueError(f"learner {name!r}: {exc}") from exc


def _safety(
    hybrids: Sequence[Mapping[str, Any]],
    base_file: str,
    base_label: str,
    tests: Any,
    limits: Any,
    tolerance: float,
    score_policies: Any,
    safety_check: Any,
) -> dict[str, Any]:
    """The safety check of every seed's hybrid on the test and limits suites, with the guards on and off."""
    from policies.hybrid import load_agent

    def unguarded(path: str) -> Any:
        def factory(env: Any) -> Any:
            agent = load_agent(path, env)
            agent.composer.saturation_guard = False
            agent.composer.error_guard = None
            return agent

        return factory

    specs: dict[str, Any] = {base_label: base_file}
    for s in hybrids:
        agent = str(Path(s["out"]) / s["checkpoint"])
        specs[f"hybrid seed {s['seed']}"] = agent
        specs[f"hybrid seed {s['seed']} (guards off)"] = unguarded(agent)
    out: dict[str, Any] = {"members": [], "summary": {}}
    for suite in (tests, limits):
        rows = score_policies(specs, suite)
        for label in specs:
            if label == base_label:
                continue
            for c in safety_check(rows, label, base_label, tolerance):
                out["members"].append({"suite": suite.name, "policy": label, **c})
    for label in specs:
        if label == base_label:
            continue
        mine = [m for m in out["members"] if m["policy"] == label]
        out["summary"][label] = {
            "ok": all(m["ok"] for m in mine),
            "failures": [f"{m['suite']}/{m['member']}" for m in mine if not m["ok"]],
            "worst_ratio": max(float(m["ratio"]) for m in mine),
        }
    return out


def _seen(
    hybrids: Sequence[Mapping[str, Any]],
    base_file: str,
    base_label: str,
    train_suite: Any,
    validation: Sequence[str],
    score_policies: Any,
    summarise: Any,
) -> dict[str, Any]:
    """The tuned base and every seed's hybrid on the training suite itself: its training members (seen in
    training) and its validation members (seen only in checkpoint selection), for telling generalisation apart
    from what the residual can do at all."""
    specs: dict[str, Any] = {base_label: base_file}
    for s in hybrids:
        specs[f"hybrid seed {s['seed']}"] = str(Path(s["out"]) / s["checkpoint"])
    rows = score_policies(specs, train_suite)
    out: dict[str, Any] = {}
    for part, keep in (("train", lambda m: m not in validation), ("validation", lambda m: m in validation)):
        mine = [r for r in rows if keep(r["member"])]
        out[part] = summarise(mine) if mine else {}
    return out


def _over_seeds(per_seed: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, float]]:
    """Per metric, :class:`eval.stats.Summary` fields over the seeds' means (no interval below
    :data:`eval.stats.MIN_N` seeds: the range instead)."""
    from ..stats import summarize

    agg = {}
    for m, _ in (*_COLUMNS, ("wall_s", "")):
        vals = [float(s[m]) if _finite(s.get(m)) else math.nan for s in per_seed]
        agg[m] = summarize(vals).to_dict()
    return agg


def hybrid_pairs(
    hybrids: Sequence[Mapping[str, Any]], baseline_rows: Sequence[Mapping[str, Any]], base_label: str
) -> list[dict[str, Any]]:
    """Each seed's hybrid against the tuned base on the same test members (:func:`eval.stats.paired` on the RMS
    error, strata = families): one :class:`eval.stats.Paired` dict per seed, with ``seed``."""
    from ..stats import paired

    base = {str(r["member"]): r for r in baseline_rows if r.get("policy") == base_label}
    out = []
    for s in hybrids:
        mine = {str(r["member"]): r for r in s.get("rows", [])}
        names = [m for m in base if m in mine]
        p = paired(
            [_num(mine[m].get("ee_rms_mm")) for m in names],
            [_num(base[m].get("ee_rms_mm")) for m in names],
            [str(base[m].get("family", m)) for m in names],
            names=names,
            broken_a=[bool(mine[m].get("diverged")) for m in names],
            broken_b=[bool(base[m].get("diverged")) for m in names],
            labels=(f"hybrid seed {s['seed']}", base_label),
        )
        out.append({**p.to_dict(), "seed": s["seed"]})
    return out


def _num(v: Any) -> float:
    return float(v) if _finite(v) else math.nan


def _cell(v: Mapping[str, Any] | None, fmt: str = "{:.4g}", noun: str = "") -> str:
    if not v or not _finite(v.get("mean")):
        return "n/a"
    text = fmt.format(float(v["mean"]))
    if _finite(v.get("low")) and _finite(v.get("high")):
        text += f" ({fmt.format(float(v['low']))} .. {fmt.format(float(v['high']))})"
    elif noun and _finite(v.get("min")) and _finite(v.get("max")) and int(v.get("n", 0)) > 1:
        text += f" ({int(v['n'])} {noun}: {fmt.format(float(v['min']))} .. {fmt.format(float(v['max']))})"
    return text


def baseline_table(data: Mapping[str, Any]) -> str:
    """The baseline table of a ``verdict.json``: every baseline and learner on the test suite, and the target.

    The statistics are computed here from the per-member rows the file keeps (``baseline_rows``, each seed's
    ``rows``), so a ``verdict.json`` of an older version renders with them too (:mod:`eval.stats`)."""
    from ..stats import METHOD, Paired
    from .scoring import summarise

    baselines = summarise(data["baseline_rows"]) if data.get("baseline_rows") else data["baselines"]
    n_members = max((int(v["ee_rms_mm"]["n"]) for v in baselines.values()), default=0)
    n_seeds = len(data["seeds"])
    lines = [
        f"Held-out suite `{data['test_suite']}` ({n_members} members; trained on `{data['suite']}` without its "
        f"validation members {', '.join(data['validation'])}, which chose the checkpoints). Baselines: mean over the "
        f"members ({METHOD}). Learners: the mean over the members per training seed, then the mean over seeds "
        f"{', '.join(map(str, data['seeds']))} "
        + (
            "(95 % bootstrap interval over the seeds); "
            if n_seeds >= 8
            else f"(and the seeds' range: {n_seeds} seeds are too few for an interval); "
        )
        + f"{data['algo']}, {data['timesteps']} agent steps each. "
        + (
            "Checkpoint rule: the lowest validation RMS error among checkpoints whose max error stays within "
            f"+{100 * float(data['max_error_tolerance']):.0f} % of the base's on every validation member."
            if data.get("max_error_tolerance") is not None
            else "Checkpoint rule: the lowest validation RMS error."
        ),
        "",
        "| policy | " + " | ".join(h for _, h in _COLUMNS) + " | training wall time [s] |",
        "|---|" + "---:|" * (len(_COLUMNS) + 1),
    ]
    for label, v in baselines.items():
        lines.append(f"| {label} | " + " | ".join(_cell(v.get(m)) for m, _ in _COLUMNS) + " | - |")
    names = {
        "hybrid": f"{data['algo']} residual on {data['base']} (tuned)",
        "scratch-100hz": f"{data['algo']} from scratch, 100 Hz",
        "scratch-1khz": f"{data['algo']} from scratch, 1 kHz",
    }
    for name, v in data["learners"].items():
        agg = _over_seeds(v["seeds"]) if v.get("seeds") else v["aggregate"]
        lines.append(
            f"| {names.get(name, name)} | "
            + " | ".join(_cell(agg.get(m), noun="seeds") for m, _ in _COLUMNS)
            + f" | {_cell(agg.get('wall_s'), '{:.0f}', noun='seeds')} |"
        )
    t = data["target"]
    tuned_label = f"{data['base']} (tuned)"
    pairs = t.get("paired")
    if pairs is None and data.get("baseline_rows") and data["learners"].get("hybrid", {}).get("seeds"):
        pairs = hybrid_pairs(data["learners"]["hybrid"]["seeds"], data["baseline_rows"], tuned_label)
    per_seed = []
    for d in pairs or []:
        p = Paired.from_dict(d)
        per_seed.append(f"seed {d.get('seed')}: {p.cell()}, {p.decision}")
    lines += [
        "",
        f"Hybrid against `{data['base']}` at its tuned gains: **{t['reduction_pct']:.1f} %** lower mean RMS error, "
        "the mean over the seeds (seeds: "
        + ", ".join(f"{x:.1f}" for x in t["per_seed_pct"])
        + f" %; {n_seeds} seeds are too few for an interval over training runs), chatter "
        f"{t['hybrid_chatter_a']:.4g} A against {t['base_chatter_a']:.4g} A. "
        + (
            "Paired on the same members, the hybrid's RMS error over the tuned base's (geometric mean, "
            f"{100 * 0.95:.0f} % bootstrap interval stratified by family): " + "; ".join(per_seed) + ". "
            if per_seed
            else ""
        )
        + f"Target (at least {t['required_pct']:.0f} % lower at no more chatter): "
        f"**{'met' if t['met'] else 'not met'}**. Longest training run: {t['max_wall_s']:.0f} s.",
    ]
    return "\n".join(lines) + "\n"


def safety_table(data: Mapping[str, Any]) -> str:
    """The safety table of a ``verdict.json``: per policy, members passed and the worst max-error ratio."""
    s = data["safety"]
    tol = 100.0 * float(data["tolerance"])
    n = {p: sum(1 for m in s["members"] if m["policy"] == p) for p in s["summary"]}
    lines = [
        f"Safety on `{data['test_suite']}` and `{data['limits_suite']}` (references beyond the current limits): the "
        f"hybrid's max error after the transient against the tuned base's, member by member (at most +{tol:.0f} %).",
        "",
        "| policy | members within +" + f"{tol:.0f} % | worst ratio | failing members |",
        "|---|---:|---:|---|",
    ]
    for p, v in s["summary"].items():
        ok = n[p] - len(v["failures"])
        lines.append(f"| {p} | {ok} / {n[p]} | {v['worst_ratio']:.3f} | {', '.join(v['failures']) or '-'} |")
    return "\n".join(lines) + "\n"


def seen_table(data: Mapping[str, Any]) -> str:
    """The tuned base and each seed's hybrid on the training suite: training and validation members apart."""
    seen = data.get("seen") or {}
    if not seen:
        return ""
    lines = [
        f"On the training suite `{data['suite']}` itself: mean RMS error after the transient [mm] (95 % bootstrap "
        "interval over the members, stratified by family; none below 8) on the members trained on, and on the "
        "validation members (only used to choose the checkpoint).",
        "",
        "| policy | training members | validation members |",
        "|---|---:|---:|",
    ]
    for label in seen.get("train", {}):
        cells = [_cell(seen.get(part, {}).get(label, {}).get("ee_rms_mm")) for part in ("train", "validation")]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _finite(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _read_tune(tuned: Path) -> dict[str, Any]:
    path = tuned / "tune.json"
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{str(path)!r}: not a tune.json written by rfac-bench tune ({exc})") from exc
    if not isinstance(data.get("laws"), Mapping):
        raise ValueError(f"{str(path)!r}: not a tune.json written by rfac-bench tune (no laws)")
    return data

"""The evaluation harness: run any policy on any scenario for a set of seeds and score it.

A *policy* is anything with Stable-Baselines3's ``predict`` signature (:class:`PolicyPredictor`): a controller
of :mod:`policies`, an SB3 agent, or a hybrid agent. :func:`eval.evaluation.evaluate` and :func:`run_episode` also accept controller names (built per
scenario with ``policies.make(name, env, model=<the scenario's nominal model>)``), names with keywords
(``"rfac:order=2:a=60"``, ``"ctc:model=true"``), paths to saved agents (``*.zip``, through the loader hook
:func:`register_agent_loader`), plain Stable-Baselines3 zips named with their algorithm (``"sac:path/agent.zip"``,
also ``td3``, ``ddpg``, ``ppo``, ``a2c``; :func:`policies.hybrid.load_sb3_agent`, tensors only) and factories
``env -> policy``. :func:`check_policy_specs` builds every such spec once on the scenario's env before a run, so a
bad name, keyword, value, ``model=`` file or agent file is reported at once (all of them, in one ``ValueError``).

Per control step the harness records the true state, the reference, the applied torque and current, the
saturation flags, the env's true ``phi = tau - qdd`` (paper eq. 19), the policy's estimate ``phi_hat`` and
model term (when it has them: ``policy.phi_hat`` / ``policy.model_term`` read after each ``predict``) and the
wall time of ``predict``; :func:`eval.metrics.episode_metrics` turns that into metrics. Laws that identify the
model are also scored online on their identification accuracy (:mod:`eval.identification.online`): their own
coefficient estimates (``regressor``, ``slotine-li``) or a streaming least squares on their ``phi_hat`` (paper
eq. 25; ``rfac``, ``tdc``, ``adrc``, hybrids), recorded every :data:`IDENT_RECORD_S` in ``Trace.ident_rel_err``
and summarised in the ``ident_*`` metrics.

:func:`eval.evaluation.evaluate` runs policies x seeds through the sweep engine into one run folder (its layout:
:mod:`eval.runs`); :func:`run_episode` runs one episode here.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from .identification.online import EpisodeIdentification
from .metrics import episode_metrics
from .policy_files import is_tuned_file, load_tuned
from .policy_spec import PolicySpec, parse_keywords
from .results import EpisodeResult, Trace
from .scenarios import Scenario, load_scenario

__all__ = [
    "PolicyPredictor",
    "policy_label",
    "seed_list",
    "resolve_policy",
    "parse_policy_spec",
    "parse_agent_spec",
    "policy_names",
    "default_policies",
    "register_agent_loader",
    "EpisodeError",
    "takes_model",
    "check_policy_specs",
    "SAVE_TRACES",
    "MAX_SEED",
    "MAX_SEEDS",
    "DEFAULT_CHUNK",
]

#: Values of ``evaluate(save_traces=...)`` (``rfac-bench compare --save-traces``).
SAVE_TRACES: tuple[str, ...] = ("figures", "all", "none")
#: Decimation of the recorded identification estimate [s] (``Trace.ident_rel_err``).
IDENT_RECORD_S = 0.01
#: Largest seed accepted (``env.reset(seed=...)`` takes any non-negative integer; this keeps seeds int64-safe).
MAX_SEED = 2**63 - 1
#: Episodes per lockstep batch by default (sweep specs' ``chunk``, ``compare --chunk``, :func:`eval.evaluation.evaluate`):
#: ``python -m eval.sweep.bench --parts lockstep`` measures a batch of 256 at about 0.6 of the per arm-step cost of a
#: batch of 64 (the per-step numpy work is shared by more arms); its recording of the metric fields holds about
#: 40 MB per 1,000 control steps.
DEFAULT_CHUNK = 256
#: Most seeds per policy a comparison or a sweep accepts (a typo such as --seeds 1000000 would run for days).
MAX_SEEDS = 10_000


@runtime_checkable
class PolicyPredictor(Protocol):
    """Anything with SB3's ``predict`` (``stable_baselines3.common.type_aliases.PolicyPredictor``)."""

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = False
    ) -> tuple[Any, Any]: ...


class EpisodeError(RuntimeError):
    """An episode failed; ``.policy``, ``.seed`` and ``.details`` (the traceback text) say which and why."""

    def __init__(self, policy: str, seed: int, details: str) -> None:
        super().__init__(f"episode {policy!r} seed {seed} failed:\n{details}")
        self.policy, self.seed, self.details = policy, seed, details


# -- policies ----------------------------------------------------------------------------------------
AgentLoader = Callable[..., PolicyPredictor]
_AGENT_LOADERS: dict[str, AgentLoader] = {}


def register_agent_loader(suffix: str, loader: AgentLoader) -> None:
    """Register ``loader(path, env, **kwargs) -> policy`` for saved agents whose file name ends in ``suffix``.

    Without a registered loader, ``*.zip`` paths go to ``policies.load_agent(path, env, **kwargs)`` (or
    ``policies.hybrid.load_agent``), the residual-RL agents' loader, which never unpickles the file.
    """
    if not suffix.startswith("."):
        raise ValueError(f"suffix must start with '.', got {suffix!r}")
    _AGENT_LOADERS[suffix.lower()] = loader


def _agent_loader(path: str) -> AgentLoader:
    suffix = Path(path).suffix.lower()
    if suffix in _AGENT_LOADERS:
        return _AGENT_LOADERS[suffix]
    if suffix == ".zip":
        import importlib

        for module in ("policies", "policies.hybrid"):  # the residual-RL work's safe (no-unpickling) loader
            try:
                loader = getattr(importlib.import_module(module), "load_agent", None)
            except ImportError:
                loader = None
            if loader is not None:
                return loader
        raise ValueError(
            f"cannot load saved agent {path!r}: this installation has no agent loader "
            f"(policies.load_agent is missing); valid controller names: {', '.join(policy_names())}"
        )
    raise ValueError(
        f"no loader for agent file {path!r} (known suffixes: "
        f"{', '.join(sorted({'.zip', *_AGENT_LOADERS}))}); valid controller names: "
        f"{', '.join(policy_names())}"
    )


def policy_names() -> tuple[str, ...]:
    """Every controller name of the registry (:func:`policies.names`: built-ins, registered laws, plugins)."""
    import policies

    return policies.names()


def default_policies() -> list[str]:
    """The policies of ``rfac-bench compare``'s (and ``soak``'s) default comparison: every built-in law at its
    defaults, then each law's ``default_variants`` (the oracle ``ctc:model=true``, the paper's ``rfac:order=2``)."""
    import policies
    from policies.registry import builtin_names

    out = list(builtin_names())
    for name in builtin_names():
        for variant in policies.get_class(name).default_variants:
            out.append(PolicySpec(name, dict(variant)).text)
    return out


def parse_policy_spec(spec: str) -> tuple[str, dict[str, Any]]:
    """Split ``"name:key=value:key=value"`` (or ``"module:Class:key=value"``, :func:`policies.registry.split_spec`)
    into ``(name, {key: value})``: :meth:`eval.policy_spec.PolicySpec.parse` (values are TOML values, ``2`` -> int,
    ``0.5`` -> float, ``true`` -> bool, ``[64,64]`` -> list, anything else stays a string; ``model=true`` is the
    string ``"true"`` for the ``model`` keyword, which ``policies.make`` reads as the oracle)."""
    return PolicySpec.parse(spec).as_tuple()


def _sb3_algos() -> tuple[str, ...]:
    try:
        from policies.hybrid import SB3_ALGOS
    except ImportError:
        return ()
    return tuple(SB3_ALGOS)


def parse_agent_spec(spec: Any) -> tuple[str, str, dict[str, Any]] | None:
    """``"ALGO:PATH[:key=value...]"`` (a plain SB3 zip, ALGO one of ``policies.hybrid.SB3_ALGOS``) ->
    ``(algo, path, kwargs)``; None for any other spec.

    Raises:
        ValueError: ``ALGO:`` without a path, or a malformed keyword.
    """
    if not isinstance(spec, str):
        return None
    parts = spec.strip().split(":")
    if len(parts) < 2 or parts[0].lower() not in _sb3_algos() or "=" in parts[1]:
        return None
    algo, path = parts[0].lower(), parts[1].strip()
    if not path:
        raise ValueError(f"policy {spec!r}: {algo}: needs the path of a saved SB3 model, e.g. {algo}:agent.zip")
    return algo, path, parse_keywords(spec, parts[2:])


def _is_agent_path(name: str) -> bool:
    return Path(name).suffix.lower() in {".zip", *_AGENT_LOADERS} or "/" in name or os.sep in name


def takes_model(name: str) -> bool:
    """Whether controller ``name`` (a registry name or ``module:Class``) accepts ``model=`` (model-based)."""
    from policies.registry import takes_model as _takes_model

    try:
        return _takes_model(name)
    except ValueError:
        return False


class _UnknownName(ValueError):
    """An unknown controller name (the valid names are listed once, after every problem)."""


def _valid_names_text() -> str:
    algos = _sb3_algos()
    return (
        f"valid controller names: {', '.join(policy_names())} (or module:Class, or a path to a saved agent, *.zip"
        + (f"; or a plain SB3 agent as ALGO:PATH, ALGO one of {', '.join(algos)}" if algos else "")
        + ")"
    )


def _check_name(name: str) -> None:
    """A known law (a registry name or ``module:Class``, whose declarations are checked), else :class:`_UnknownName`."""
    from policies.registry import get_class, is_class_path

    names = policy_names()
    if name in names or is_class_path(name):
        get_class(name)  # loads a plugin / imports the class and checks its declarations: ValueError naming it
        return
    import difflib

    close = difflib.get_close_matches(name, names, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    if name.lower() in _sb3_algos():
        hint = f" ({name} is an RL algorithm: give its saved model as {name.lower()}:path/to/agent.zip)"
    raise _UnknownName(f"unknown policy {name!r}{hint}")


def _check_syntax(spec: str) -> None:
    """The cheap checks of one spec string: syntax, a known name, an existing agent file with a loader."""
    if spec.strip().endswith(".toml"):  # a tuned policy file (eval.policy_files)
        if not Path(spec.strip()).is_file():
            raise ValueError(f"tuned policy file {spec.strip()!r} does not exist")
        load_tuned(spec.strip())
        return
    agent = parse_agent_spec(spec)
    if agent is not None:
        if not Path(agent[1]).is_file():
            raise ValueError(f"saved agent {agent[1]!r} does not exist")
        return
    name, _ = parse_policy_spec(spec)
    if _is_agent_path(name):
        if not Path(name).is_file():
            raise ValueError(f"saved agent {name!r} does not exist")
        _agent_loader(name)
        return
    _check_name(name)


def _problem(spec: str, exc: BaseException) -> str:
    text = str(exc).strip() if isinstance(exc, (ValueError, TypeError)) else f"{type(exc).__name__}: {exc}"
    text = text or type(exc).__name__
    return text if text.startswith(("policy ", "unknown policy ")) else f"policy {spec!r}: {text}"


def check_policy_specs(
    specs: Sequence[Any], scenario: Any = None, *, unsafe_pickle: bool = False, env: Any = None
) -> None:
    """Check every policy spec before a run; raise one ``ValueError`` listing every bad one.

    Always: the syntax (``name:key=value``), the name (unknown names get the valid ones listed) and that agent
    files exist. With ``scenario`` (anything :func:`load_scenario` accepts), each string spec is also *built*
    once, as the episodes will build it, on one env of the scenario (cheap: under 2 ms per controller), so a
    wrong keyword or value (``rfac:order=abc``, ``rfac:kp=-1``), a missing ``model=`` file and an agent file
    that does not load (corrupt, not an agent, tensors that do not fit) are caught before any episode runs.
    Objects and factories are not checked (they are built in the episode's process).

    Args:
        specs: the policies (strings are checked; other specs are skipped).
        scenario: build every string spec on this scenario's env (None: only the cheap checks).
        unsafe_pickle: as for :func:`resolve_policy` (``ALGO:PATH`` specs are then unpickled here too).
        env: an env of the scenario to build on (default: one made here, and closed).

    Raises:
        ValueError: one line per bad spec (the valid names listed once when a name is unknown).
    """
    scen = None
    if scenario is not None:
        scen = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    problems: list[str] = []
    unknown = False
    own_env = None
    try:
        for spec in specs:
            if not isinstance(spec, str):
                continue
            try:
                _check_syntax(spec)
                if scen is not None:
                    if env is None:
                        env = own_env = scen.make_env()
                    with warnings.catch_warnings():
                        warnings.filterwarnings("ignore", message="unsafe_pickle")
                        resolve_policy(spec, env, scen, unsafe_pickle=unsafe_pickle)
            except _UnknownName as exc:
                unknown = True
                problems.append(_problem(spec, exc))
            except KeyboardInterrupt:
                raise
            except Exception as exc:
                problems.append(_problem(spec, exc))
    finally:
        if own_env is not None:
            own_env.close()
    if not problems:
        return
    tail = f"; {_valid_names_text()}" if unknown else ""
    if len(problems) == 1:
        raise ValueError(problems[0] + tail)
    raise ValueError(f"{len(problems)} bad policies:\n  " + "\n  ".join(problems) + (f"\n{tail[2:]}" if tail else ""))


def resolve_policy(
    spec: Any, env: Any, scenario: Scenario | None = None, *, unsafe_pickle: bool = False
) -> PolicyPredictor:
    """Turn a policy spec into an object with ``predict``, built for ``env``.

    * an object with ``predict``: returned unchanged;
    * a callable without ``predict``: a factory, called as ``spec(env)``;
    * ``"name"`` / ``"name:key=value:..."``: ``policies.make(name, env, **kwargs)``, with
      ``model=scenario.nominal_model()`` added for model-based controllers unless ``model`` is given;
    * a path to a saved agent (``*.zip``): the registered loader (see :func:`register_agent_loader`);
    * a path to a tuned policy file (``*.toml``, :mod:`eval.policy_files`): its controller and keywords;
    * ``"ALGO:PATH[:key=value...]"``: a plain SB3 zip, :func:`policies.hybrid.load_sb3_agent` (tensors only;
      ``unsafe_pickle=True`` unpickles the file with ``ALGO.load`` instead: only for files you trust).

    Raises:
        ValueError: an unknown name (the message lists the valid ones) or an agent file with no loader.
    """
    if hasattr(spec, "predict"):
        return spec
    if callable(spec):
        policy = spec(env)
        if not hasattr(policy, "predict"):
            raise TypeError(f"policy factory {spec!r} returned {type(policy).__name__}, which has no predict()")
        return policy
    if not isinstance(spec, str):
        raise TypeError(
            f"a policy must be a name, a path, an object with predict() or a factory; got {type(spec).__name__}"
        )
    if is_tuned_file(spec.strip()):
        name, kwargs = load_tuned(spec.strip())
        return _make_controller(name, kwargs, env, scenario)
    agent = parse_agent_spec(spec)
    if agent is not None:
        from policies.hybrid import load_sb3_agent

        algo, path, kw = agent
        if not Path(path).is_file():
            raise ValueError(f"saved agent {path!r} does not exist")
        return load_sb3_agent(path, env, algo, unsafe_pickle=unsafe_pickle, name=spec.strip(), **kw)
    name, kwargs = parse_policy_spec(spec)
    if _is_agent_path(name):
        if not Path(name).is_file():
            raise ValueError(f"saved agent {name!r} does not exist")
        return _agent_loader(name)(name, env, **kwargs)
    try:
        _check_name(name)
    except _UnknownName as exc:
        raise ValueError(f"{exc}; {_valid_names_text()}") from None
    return _make_controller(name, kwargs, env, scenario)


def _make_controller(name: str, kwargs: dict[str, Any], env: Any, scenario: Scenario | None) -> PolicyPredictor:
    """``policies.make(name, env, **kwargs)`` with the scenario's nominal model for model-based laws."""
    import policies

    if scenario is not None and "model" not in kwargs and takes_model(name):
        kwargs["model"] = scenario.nominal_model()
    return policies.make(name, env, **kwargs)


# -- one episode -------------------------------------------------------------------------------------
def _estimate(policy: Any, attr: str) -> Any:
    v = getattr(policy, attr, None)
    if v is None:
        return None
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    return a[:2] if a.size >= 2 else None


#: Per-step fields every episode records (shape (steps,) or (steps, 2)); the trace adds ``q_d``, ``qd_d`` and
#: ``ident_rel_err``.
STEP_FIELDS: tuple[str, ...] = (
    "t",
    "q",
    "qd",
    "ee",
    "ee_d",
    "ee_error",
    "q_error",
    "action",
    "tau",
    "current",
    "saturated",
    "phi",
    "phi_hat",
    "model_term",
    "model_term_ref",
    "tau_cmd",
    "tau_disturbance",
    "reward",
    "compute_s",
)
#: The fields of :data:`STEP_FIELDS` the metrics and the online identification read (a run that keeps no trace
#: needs only these).
METRIC_FIELDS: tuple[str, ...] = (
    "t",
    "ee_error",
    "q_error",
    "tau",
    "current",
    "saturated",
    "phi",
    "phi_hat",
    "model_term",
    "model_term_ref",
    "compute_s",
)
#: The fields of :data:`STEP_FIELDS` that are one number per step (the rest are per joint).
SCALAR_STEP_FIELDS: tuple[str, ...] = ("t", "ee_error", "reward", "compute_s")


def finish_episode(
    data: dict[str, Any],
    scen: Scenario,
    arm_env: Any,
    info0: Mapping[str, Any],
    ident: EpisodeIdentification | None,
    diverged: bool,
    label: str,
    seed: int,
    keep_trace: bool,
) -> EpisodeResult:
    """Metrics and trace of one recorded episode (shared by :func:`run_episode` and :mod:`eval.lockstep`).

    Args:
        data: the fields of :data:`STEP_FIELDS` for the steps run (arrays of length ``steps``; with
            ``keep_trace=False`` those of :data:`METRIC_FIELDS` suffice).
        scen: the episode's scenario; arm_env: its ``RFACArm2Env`` (reads ``dt``, ``i_max``, ``tau_max``,
            ``period``, ``trajectory``); info0: the reset info (``q``, ``ee``, ``ee_d``); ident: the online
            identification fed during the episode, or None; diverged: the episode ended on divergence.
    """
    u = arm_env
    steps = int(len(data["t"]))
    ident_summary = None
    if ident is not None:
        ident_summary = ident.finish(steps, data["t"])
        data["ident_rel_err"] = ident.rel_err[:steps]
    from rfac_gym.trajectories import evaluate_trajectory

    if keep_trace:
        q_d, qd_d, _ = evaluate_trajectory(u.trajectory, data["t"])
        data["q_d"], data["qd_d"] = q_d, qd_d
    transient = scen.transient
    if transient >= scen.duration:
        warnings.warn(
            f"scenario {scen.name!r}: the after-transient window is empty (transient {transient:.4g} s >= "
            f"duration {scen.duration:.4g} s); after-transient metrics are NaN. Set [metrics] transient.",
            RuntimeWarning,
            stacklevel=2,
        )
    final = scen.period if scen.period is not None else 1.0
    metrics = episode_metrics(
        data["t"],
        data["ee_error"],
        data["q_error"],
        data["phi"],
        data["phi_hat"],
        data["current"],
        data["saturated"],
        data["compute_s"],
        transient=transient,
        final_window=final,
        diverged=diverged,
        model_term=data["model_term"],
        model_term_ref=data["model_term_ref"],
        identification=ident_summary,
    )
    meta = {
        "i_max": u.i_max,
        "tau_max": u.tau_max,
        "dt": u.dt,
        "period": u.period,
        "q0": info0["q"],
        "ee0": info0["ee"],
        "ee_d0": info0["ee_d"],
        "diverged": diverged,
        "transient": transient,
        "policy": label,
        "seed": seed,
        "scenario": scen.name,
        "has_phi_hat": bool(np.any(np.isfinite(data["phi_hat"]))),
        "ident_mode": None if ident is None else ident.mode,
        "ident_true": None if ident is None else ident.true.tolist(),
        "ident_identifiable": None if ident_summary is None else ident_summary["identifiable"].tolist(),
    }
    trace = Trace(data=data, meta=meta) if keep_trace else None
    return EpisodeResult(policy=label, seed=seed, metrics=metrics, steps=steps, wall_s=0.0, trace=trace)


def policy_label(policy: Any) -> str:
    """A policy's name in the results: the spec string, the object's ``name``, or its class name."""
    if isinstance(policy, str):
        return policy.strip()
    name = getattr(policy, "name", None)
    if isinstance(name, str) and name:
        return name
    return getattr(policy, "__name__", type(policy).__name__)


def seed_list(seeds: int | Iterable[int]) -> list[int]:
    """The seeds of ``seeds``: a count ``N`` (``0 .. N-1``) or distinct integers in ``0 .. MAX_SEED``."""
    if isinstance(seeds, bool):
        raise TypeError(f"seeds must be a count or a list of seeds, got {seeds!r}")
    if isinstance(seeds, (int, np.integer)):
        if seeds < 1:
            raise ValueError(f"seeds must be >= 1 (a count) or a list of seeds, got {seeds}")
        return list(range(int(seeds)))
    out = []
    for s in seeds:
        if isinstance(s, bool) or not isinstance(s, (int, np.integer)):
            raise ValueError(f"seeds must be integers, got {s!r}")
        out.append(int(s))
    if not out:
        raise ValueError("seeds must not be empty")
    bad = [s for s in out if not 0 <= s <= MAX_SEED]
    if bad:
        raise ValueError(f"seeds must be integers in 0 .. 2**63 - 1 (numpy SeedSequence seeds), got {bad[:5]}")
    if len(set(out)) != len(out):
        raise ValueError(f"seeds must be distinct, got {out}")
    return out

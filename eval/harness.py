"""The evaluation harness: run any policy on any scenario for a set of seeds and score it.

A *policy* is anything with Stable-Baselines3's ``predict`` signature (:class:`PolicyPredictor`): a controller
of :mod:`policies`, an SB3 agent, or a hybrid agent. :func:`evaluate` also accepts controller names (built per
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

With an output folder every finished episode is written at once, atomically (``episodes/<policy>.s<seed>
.npz`` then ``.json``), so an interrupted or crashed run loses nothing already computed, and ``resume=True``
skips the episodes already on disk (after checking they were computed for the same scenario). The folder's
layout and the resume check live in :mod:`eval.runs`. Which traces go to disk is ``save_traces``: by default
(``"figures"``) only the episode each figure draws (the first seed of every policy), as a light float32 trace
(:data:`eval.results.FIGURE_FIELDS`); ``"all"`` writes the full float64 trace of every episode, ``"none"`` none.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import os
import signal
import sys
import time
import traceback
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from . import runs
from .identification.online import EpisodeIdentification
from .metrics import episode_metrics
from .policy_files import is_tuned_file, load_tuned
from .results import EpisodeResult, PolicyResult, Results, Trace
from .scenarios import Scenario, load_scenario

__all__ = [
    "PolicyPredictor",
    "evaluate",
    "run_episode",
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
]

#: Values of ``evaluate(save_traces=...)`` (``rfac-bench compare --save-traces``).
SAVE_TRACES: tuple[str, ...] = ("figures", "all", "none")
#: Decimation of the recorded identification estimate [s] (``Trace.ident_rel_err``).
IDENT_RECORD_S = 0.01
#: Largest seed accepted (``env.reset(seed=...)`` takes any non-negative integer; this keeps seeds int64-safe).
MAX_SEED = 2**63 - 1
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
            out.append(":".join([name, *(f"{k}={_format_value(v)}" for k, v in variant.items())]))
    return out


def _format_value(v: Any) -> str:
    """A keyword value as :func:`parse_policy_spec` reads it back (TOML for numbers, lists and booleans)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ",".join(_format_value(x) for x in v) + "]"
    return str(v)


def _parse_value(raw: str) -> Any:
    import tomllib

    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw


def _parse_kwargs(spec: str, parts: Sequence[str]) -> dict[str, Any]:
    kwargs: dict[str, Any] = {}
    for part in parts:
        if "=" not in part:
            raise ValueError(f"policy {spec!r}: {part!r} must look like key=value (e.g. rfac:order=2)")
        k, v = part.split("=", 1)
        k = k.strip()
        if not k.isidentifier():
            raise ValueError(f"policy {spec!r}: {k!r} is not a keyword name")
        if k in kwargs:
            raise ValueError(f"policy {spec!r}: keyword {k!r} is given twice")
        kwargs[k] = v.strip() if k == "model" else _parse_value(v.strip())
    return kwargs


def parse_policy_spec(spec: str) -> tuple[str, dict[str, Any]]:
    """Split ``"name:key=value:key=value"`` (or ``"module:Class:key=value"``, :func:`policies.registry.split_spec`)
    into ``(name, {key: value})``; values are read as TOML values
    (``2`` -> int, ``0.5`` -> float, ``true`` -> bool, ``[64,64]`` -> list), anything else stays a string
    (``model=true`` is the string ``"true"`` for the ``model`` keyword, which ``policies.make`` reads as the
    oracle)."""
    if not isinstance(spec, str) or not spec.strip():
        raise ValueError(f"a policy must be a non-empty name or path, got {spec!r}")
    from policies.registry import split_spec

    name, parts = split_spec(spec)
    return name, _parse_kwargs(spec, parts)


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
    return algo, path, _parse_kwargs(spec, parts[2:])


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


def _episode_identification(
    pol: Any, u: Any, scen: Scenario, n: int, phi_hat0: Any, no_reference_term: bool
) -> EpisodeIdentification | None:
    """The online identification of this episode (:mod:`eval.identification.online`), or None.

    ``"params"`` for laws with their own coefficient estimates (``"coefficients"`` in their ``identification``); ``"phi"`` for laws
    whose ``phi_hat`` is an estimate of ``phi`` itself (finite ``phi_hat`` and no ``reference_model_term``: rfac,
    tdc, adrc, hybrids on them), with the estimator lag of a regressor-free law (``acoef``, rfac) when known.
    Everything else (pd, ctc's fixed model, fat's time-domain Fourier weights) identifies nothing.
    """
    true = u.model.coefficients()
    dt = float(u.dt)
    every = max(1, int(round(IDENT_RECORD_S / dt)))
    from policies.batch import coefficient_law

    law = coefficient_law(pol)
    if law is not None:
        from rfac_gym.lumped import COEFFICIENTS

        def param_fn() -> Any:
            est = law.param_estimate()
            return np.array([np.reshape(est[c], -1)[0] for c in COEFFICIENTS])

        return EpisodeIdentification(n, dt, true, scen.transient, "params", param_fn=param_fn, record_every=every)
    if no_reference_term and np.all(np.isfinite(phi_hat0)):
        from .identification.experiment import lag_filter_for

        lag = lag_filter_for(pol, dt)
        return EpisodeIdentification(n, dt, true, scen.transient, "phi", lag=lag, record_every=every)
    return None


def run_episode(
    policy: Any,
    scenario: Any = "paper",
    seed: int = 0,
    label: str | None = None,
    keep_trace: bool = True,
    *,
    unsafe_pickle: bool = False,
) -> EpisodeResult:
    """Run one episode of ``policy`` on ``scenario`` with env seed ``seed`` and compute its metrics.

    Args:
        policy: anything :func:`resolve_policy` accepts.
        scenario: a :class:`Scenario` or anything :func:`eval.scenarios.load_scenario` accepts.
        seed: passed to ``env.reset(seed=seed)`` (sensor noise and initial noise are drawn from it).
        label: the policy's name in the results (default: the spec string or the class name).
        keep_trace: keep the recorded arrays in the result (needed for figures).
        unsafe_pickle: let ``ALGO:PATH`` specs unpickle their file (see :func:`resolve_policy`).
    """
    scen = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    label = label or _label(policy)
    start = time.perf_counter()
    env = scen.make_env()
    try:
        pol = resolve_policy(policy, env, scen, unsafe_pickle=unsafe_pickle)
        u = env.unwrapped
        obs, info0 = env.reset(seed=int(seed))
        if hasattr(pol, "reset") and callable(pol.reset):
            try:
                pol.reset()
            except TypeError:
                pass
        n = int(getattr(u, "n_steps", round(u.duration / u.dt)))
        rec = {
            k: np.full(n, np.nan)
            if k in SCALAR_STEP_FIELDS
            else (np.zeros((n, 2), dtype=bool) if k == "saturated" else np.full((n, 2), np.nan))
            for k in STEP_FIELDS
        }
        t_a, q_a, qd_a, ee_a, eed_a = rec["t"], rec["q"], rec["qd"], rec["ee"], rec["ee_d"]
        eee_a, qe_a, act_a, tau_a, cur_a = rec["ee_error"], rec["q_error"], rec["action"], rec["tau"], rec["current"]
        sat_a, phi_a, phih_a, mt_a, tc_a = (
            rec["saturated"],
            rec["phi"],
            rec["phi_hat"],
            rec["model_term"],
            rec["tau_cmd"],
        )
        dist_a, rew_a, cs_a = rec["tau_disturbance"], rec["reward"], rec["compute_s"]
        mtr_a = rec["model_term_ref"]
        # the "real" model term of Fig. 4-7 a, c: the law's term with the TRUE model (scoring only; the
        # controller never sees it). Laws whose model term estimates phi return None.
        ref_fn = getattr(pol, "reference_model_term", None)
        true_model = u.model
        state = None
        first = np.array([True])
        later = np.array([False])
        # online identification (eval.identification.online): the mode is known after the first predict
        layout = u.observation_layout
        lq, lqd = layout["q"], layout["qd"]
        ident: EpisodeIdentification | None = None
        obs0 = np.asarray(obs, dtype=np.float64)
        perf = time.perf_counter
        step = env.step
        predict = pol.predict
        diverged = False
        k = 0
        for k in range(n):
            t0 = perf()
            action, state = predict(obs, state=state, episode_start=first if k == 0 else later, deterministic=True)
            cs_a[k] = perf() - t0
            # read after every predict (an attribute may appear only after the first call)
            v = getattr(pol, "phi_hat", None)
            if v is not None:
                phih_a[k] = np.reshape(v, -1)[:2]
            v = getattr(pol, "model_term", None)
            if v is not None:
                mt_a[k] = np.reshape(v, -1)[:2]
            v = getattr(pol, "tau_cmd", None)
            if v is not None:
                tc_a[k] = np.reshape(v, -1)[:2]
            if ref_fn is not None:
                v = ref_fn(true_model)
                if v is None:
                    ref_fn = None
                else:
                    mtr_a[k] = np.reshape(v, -1)[:2]
            act_a[k] = np.reshape(action, -1)[:2]
            if k == 0:
                ident = _episode_identification(pol, u, scen, n, phih_a[0], ref_fn is None)
                if ident is not None:
                    ident.start(obs0[lq], obs0[lqd])
            obs, reward, terminated, truncated, info = step(action)
            if ident is not None:
                ident.push(k, obs[lq], obs[lqd], info["tau"], phih_a[k])
            t_a[k] = info["t"]
            q_a[k] = info["q"]
            qd_a[k] = info["qd"]
            ee_a[k] = info["ee"]
            eed_a[k] = info["ee_d"]
            eee_a[k] = info["ee_error"]
            qe_a[k] = info["q_error"]
            tau_a[k] = info["tau"]
            cur_a[k] = info["current"]
            sat_a[k] = info["saturated"]
            phi_a[k] = info["phi"]
            dist_a[k] = info["tau_disturbance"]
            rew_a[k] = reward
            if terminated or truncated:
                diverged = bool(info.get("diverged", False))
                break
        steps = k + 1
        data = {key: arr[:steps] for key, arr in rec.items()}
        info0_single = {key: info0[key] for key in ("q", "ee", "ee_d")}
        result = finish_episode(data, scen, u, info0_single, ident, diverged, label, int(seed), keep_trace)
    finally:
        env.close()
    result.wall_s = time.perf_counter() - start
    return result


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


def _label(policy: Any) -> str:
    if isinstance(policy, str):
        return policy.strip()
    name = getattr(policy, "name", None)
    if isinstance(name, str) and name:
        return name
    return getattr(policy, "__name__", type(policy).__name__)


# -- files (layout and resume: eval.runs) -------------------------------------------------------------
def _save_episode(folder: Path, ep: EpisodeResult, digest: str, trace: str | None = "full") -> None:
    """Write one episode; ``trace`` = ``"full"``, ``"light"`` (:data:`eval.results.FIGURE_FIELDS`, float32) or
    None (no trace file)."""
    npz = None
    if ep.trace is not None and trace is not None:
        npz = ep.trace.to_npz_bytes(light=trace == "light")
    trace_path = runs.save_episode(
        folder,
        ep.policy,
        ep.seed,
        digest,
        metrics=ep.metrics,
        steps=ep.steps,
        wall_s=ep.wall_s,
        trace_npz=npz,
    )
    if trace_path is not None:
        ep.trace_path = str(trace_path)


def _episode_from_record(rec: Mapping[str, Any]) -> EpisodeResult:
    return EpisodeResult(
        policy=rec["policy"],
        seed=rec["seed"],
        metrics=rec["metrics"],
        steps=rec["steps"],
        wall_s=rec["wall_s"],
        trace_path=rec["trace_path"],
    )


def _task(
    policy: Any,
    scenario: Scenario,
    seed: int,
    folder: str | None,
    digest: str,
    keep_trace: bool,
    trace: str | None = "full",
    unsafe_pickle: bool = False,
) -> tuple[str, int, EpisodeResult | None, str | None]:
    """Run one episode and save it (in a worker process or in-process) with a ``trace`` file of that kind
    (``"full"``, ``"light"`` or None). Never raises for episode errors."""
    label = _label(policy)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            warnings.filterwarnings("ignore", message="unsafe_pickle")  # said once, by the caller
            ep = run_episode(
                policy,
                scenario,
                seed,
                label=label,
                keep_trace=keep_trace or (folder is not None and trace is not None),
                unsafe_pickle=unsafe_pickle,
            )
        if folder is not None:
            _save_episode(Path(folder), ep, digest, trace)
            if not keep_trace:
                ep.trace = None
        return label, seed, ep, None
    except KeyboardInterrupt:
        raise
    except Exception:
        details = traceback.format_exc()
        if folder is not None:
            with contextlib.suppress(OSError):
                runs.save_error(folder, label, seed, details)
        return label, seed, None, details


def _worker_init() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and stops the pool
    os.environ.setdefault("MPLBACKEND", "Agg")


def _seeds(seeds: int | Iterable[int]) -> list[int]:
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


def evaluate(
    policy: Any | Sequence[Any],
    scenario: Any = "paper",
    seeds: int | Iterable[int] = 1,
    *,
    jobs: int = 1,
    out: str | os.PathLike[str] | None = None,
    resume: bool = False,
    overrides: Sequence[str] | Mapping[str, Any] | None = None,
    progress: bool = False,
    on_policy_done: Callable[[PolicyResult], None] | None = None,
    keep_traces: bool = True,
    stream: Any = None,
    save_traces: str = "figures",
    unsafe_pickle: bool = False,
    check: bool = True,
) -> Results:
    """Evaluate one policy or a list of policies on a scenario over seeds.

    Args:
        policy: a policy or a list of them (see :func:`resolve_policy`: names, ``name:key=value``, agent paths,
            objects with ``predict``, factories).
        scenario: a shipped name, a TOML/JSON path, a dict or a :class:`Scenario`.
        seeds: a number ``N`` (seeds ``0 .. N-1``) or an explicit list.
        jobs: parallel episodes across processes (``concurrent.futures.ProcessPoolExecutor``); policies that
            are objects rather than names always run in this process.
        out: folder to write every episode into as it finishes (atomically) and the run's ``scenario.json`` /
            ``run.json``; None keeps everything in memory.
        resume: skip the episodes already in ``out`` (they must have been computed for the same scenario).
        overrides: dotted scenario overrides (``["env.duration=0.5"]``).
        progress: show a tqdm progress bar over episodes.
        on_policy_done: called with each :class:`PolicyResult` as soon as all its seeds are finished.
        keep_traces: keep per-step arrays in memory (False: the figures read the traces saved in ``out``).
        stream: file for the progress bar (default standard error).
        save_traces: which per-step traces go to ``out``: ``"figures"`` (default) only those the figures draw
            (the first seed of every policy), light (:data:`eval.results.FIGURE_FIELDS`, float32); ``"all"``
            the full float64 trace of every episode; ``"none"`` none. Metrics never depend on it. On resume, a
            finished first-seed episode without a trace file is run again (unless ``"none"``).
        unsafe_pickle: let ``ALGO:PATH`` specs unpickle their file with ``ALGO.load`` (runs code from the file).
        check: build every string spec once before the run (:func:`check_policy_specs` with the scenario);
            False when the caller already did.

    Returns:
        :class:`Results`. Failed episodes are listed in ``PolicyResult.failed_seeds`` (their traceback in
        ``results.info["errors"]`` and in ``episodes/*.error.txt``).

    Raises:
        ValueError: bad scenario, seeds or ``save_traces``, a policy spec that does not build (every bad one
            listed, see :func:`check_policy_specs`), ``resume`` without ``out``, a folder holding a different
            scenario's results.
        KeyboardInterrupt: after writing what was finished (partial ``results.json``) and stopping workers.
    """
    scen = scenario if isinstance(scenario, Scenario) and not overrides else load_scenario(scenario, overrides)
    specs = list(policy) if isinstance(policy, (list, tuple)) else [policy]
    if not specs:
        raise ValueError("no policies to evaluate")
    labels = [_label(p) for p in specs]
    if len(set(labels)) != len(labels):
        raise ValueError(f"policy labels must be distinct, got {labels}")
    if save_traces not in SAVE_TRACES:
        raise ValueError(f"save_traces must be one of {', '.join(SAVE_TRACES)}, got {save_traces!r}")
    seed_list = _seeds(seeds)
    check_policy_specs(specs, scen if check else None, unsafe_pickle=unsafe_pickle)
    if not isinstance(jobs, int) or jobs < 1:
        raise ValueError(f"jobs must be an integer >= 1, got {jobs!r}")
    if resume and out is None:
        raise ValueError("resume needs an output folder (out=...)")
    digest = scen.digest()
    folder = Path(out) if out is not None else None
    if folder is not None:
        runs.start_run(
            folder,
            scenario=scen.name,
            digest=digest,
            policies=labels,
            seeds=seed_list,
            scenario_json=scen.to_json(),
            argv=sys.argv,
        )

    done: dict[tuple[str, int], EpisodeResult] = {}
    if resume and folder is not None:
        done = {
            k: _episode_from_record(rec) for k, rec in runs.finished_episodes(folder, labels, seed_list, digest).items()
        }
    fig_seed = min(seed_list)  # the seed the figures draw (Results.plot: the first seed of every policy)

    def trace_kind(s: int) -> str | None:
        if folder is None or save_traces == "none":
            return None
        if save_traces == "all":
            return "full"
        return "light" if s == fig_seed else None

    if save_traces != "none":
        for label in labels:  # a resumed first-seed episode saved without its trace: run it again for the figures
            rec = done.get((label, fig_seed))
            if rec is not None and rec.trace_path is None:
                del done[(label, fig_seed)]
    failed: dict[tuple[str, int], str] = {}
    todo = [(spec, label, s) for spec, label in zip(specs, labels) for s in seed_list if (label, s) not in done]

    reported: set[str] = set()

    def policy_result(label: str) -> PolicyResult:
        eps = [done[(label, s)] for s in seed_list if (label, s) in done]
        return PolicyResult(label, eps, [s for s in seed_list if (label, s) in failed])

    def maybe_report(label: str) -> None:
        if label in reported:
            return
        if all((label, s) in done or (label, s) in failed for s in seed_list):
            reported.add(label)
            if on_policy_done is not None:
                on_policy_done(policy_result(label))

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(
            total=len(specs) * len(seed_list),
            initial=len(done),
            unit="episode",
            desc=scen.name,
            file=stream or sys.stderr,
            dynamic_ncols=True,
        )
    write = bar.write if bar is not None else (lambda s: None)

    def record(label: str, s: int, ep: EpisodeResult | None, err: str | None) -> None:
        if ep is not None:
            done[(label, s)] = ep
        else:
            failed[(label, s)] = err or "unknown error"
            write(f"episode {label} seed {s} FAILED: {(err or '').strip().splitlines()[-1]}")
        if bar is not None:
            bar.update(1)
            bar.set_postfix_str(f"{label} s{s}", refresh=False)
        maybe_report(label)

    for label in labels:  # policies finished entirely by resume
        maybe_report(label)

    remote = [t for t in todo if isinstance(t[0], str)]
    local = [t for t in todo if not isinstance(t[0], str)]
    interrupted = False
    try:
        if jobs > 1 and len(remote) > 1:
            pool = cf.ProcessPoolExecutor(max_workers=min(jobs, len(remote)), initializer=_worker_init)
            try:
                # with a folder the worker saves the trace and the parent reloads it lazily (no pickling)
                futs = [
                    pool.submit(
                        _task,
                        spec,
                        scen,
                        s,
                        str(folder) if folder else None,
                        digest,
                        keep_traces and folder is None,
                        trace_kind(s),
                        unsafe_pickle,
                    )
                    for spec, _, s in remote
                ]
                for fut in cf.as_completed(futs):
                    record(*fut.result())
                pool.shutdown(wait=True)
            except BaseException:
                procs = list((getattr(pool, "_processes", None) or {}).values())
                for p in procs:  # stop the running episodes now (finished ones are already on disk)
                    with contextlib.suppress(Exception):
                        p.terminate()
                pool.shutdown(wait=False, cancel_futures=True)
                for p in procs:
                    with contextlib.suppress(Exception):
                        p.join(timeout=5)
                raise
            local_run = local
        else:
            local_run = remote + local
        for spec, label, s in local_run:
            record(
                *_task(
                    spec, scen, s, str(folder) if folder else None, digest, keep_traces, trace_kind(s), unsafe_pickle
                )
            )
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        if bar is not None:
            bar.close()
        results = Results(
            scenario=scen.resolved(),
            policies=[policy_result(lb) for lb in labels],
            seeds=seed_list,
            out_dir=str(folder) if folder else None,
            info={
                "scenario_digest": digest,
                "interrupted": interrupted,
                "errors": {f"{k[0]} seed {k[1]}": v for k, v in failed.items()},
            },
        )
        if folder is not None and (interrupted or sys.exc_info()[0] is not None):
            with contextlib.suppress(Exception):  # save what was finished; never mask the original error
                files = runs.results_paths(folder)
                results.to_json(files["json"])
                results.to_markdown(files["markdown"])
    return results

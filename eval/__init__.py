"""Evaluation harness, scenarios, metrics and the ``rfac-bench`` command line of rfac-gym.

Score any policy (a controller of :mod:`policies`, an SB3 agent, anything with SB3's ``predict``) on any
scenario::

    from eval import evaluate, load_scenario
    res = evaluate(["rfac", "slotine-li"], "paper", seeds=3, out="runs/demo")
    print(res.format_table()); res.plot()

Modules: :mod:`eval.metrics` (metric definitions), :mod:`eval.scenarios` (scenarios as TOML/dict data),
:mod:`eval.harness` (episodes, policies, parallel runs), :mod:`eval.runs` (the run folder's layout and
resume), :mod:`eval.results` (result objects and files), :mod:`eval.plots` (the paper's figures),
:mod:`eval.cli` (``rfac-bench``), :mod:`eval.perf` (``rfac-bench perf``), :mod:`eval.soak` (``rfac-bench soak``),
:mod:`eval.report` (``rfac-bench report``); the packages :mod:`eval.identification` (``rfac-bench identify``) and
:mod:`eval.training` (``rfac-bench train``).
"""

from .evaluation import evaluate
from .harness import PolicyPredictor, parse_policy_spec, register_agent_loader, resolve_policy
from .lockstep import run_episode
from .metrics import METRICS, aggregate, episode_metrics
from .results import EpisodeResult, PolicyResult, Results, Trace
from .scenarios import Scenario, list_scenarios, load_scenario, scenario_names

__all__ = [
    "evaluate",
    "run_episode",
    "resolve_policy",
    "parse_policy_spec",
    "register_agent_loader",
    "PolicyPredictor",
    "load_scenario",
    "list_scenarios",
    "scenario_names",
    "Scenario",
    "Results",
    "PolicyResult",
    "EpisodeResult",
    "Trace",
    "METRICS",
    "episode_metrics",
    "aggregate",
]

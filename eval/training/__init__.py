"""Training residual RL agents on top of a controller: :func:`train` and ``rfac-bench train``.

``rfac-bench train --algo sac|td3|ppo --base rfac|ctc|pd|none --scenario NAME --timesteps N --seed S --out DIR``
trains a Stable-Baselines3 agent on :class:`policies.residual.ResidualEnv` (the base controller runs inside the env,
the agent learns the residual; ``--base none`` learns the whole action from scratch, the baseline) and writes into
``DIR``:

==========================  ===============================================================================
``config.json``             the resolved configuration (algorithm, every hyperparameter, residual settings,
                            base keywords, the fully expanded scenario, seed, versions, status)
``last.zip`` / ``best.zip``  agent files (:func:`policies.hybrid.save_agent`; load with
                            :func:`policies.hybrid.load_agent` or ``rfac-bench compare --policies DIR/best.zip``);
                            ``best`` = lowest after-transient RMS Cartesian error in the periodic evaluations
``evaluations.csv``         one row per evaluation (timesteps, wall time, the harness's metrics)
``logs/runK/``              SB3's logger: ``progress.csv`` and TensorBoard events (``tensorboard --logdir DIR/logs``),
                            with per-episode ``episode/ee_rms_mm``, ``episode/phi_tilde_rms_1/2``,
                            ``episode/saturation_fraction`` (a callback) and ``eval/*``; K counts resumes
``last.replay.npz``         the replay buffer (SAC, TD3) as plain arrays, for ``--resume``
``trainer_state.json``      step and episode counters, evaluations, wall time, for ``--resume``
==========================  ===============================================================================

``rfac-bench train --suite tune [--validation 2] [--test-suite test]`` trains on a suite instead of one scenario
(:mod:`eval.suites`): every training episode runs on a member drawn at random from the training part of a seeded
split (:func:`~.envs.split_suite`; domain randomisation), the periodic evaluations (and so ``best.zip``) use the
held-out validation members, and at the end ``best.zip`` and the base alone are scored on every member of the test
suite, which must be disjoint from the training suite (``test.json``, ``test.md``; the base is also written as the
policy file ``base.toml``). With a base, a checkpoint becomes ``best.zip`` only if its max error on every validation
member stays within ``--max-error-tolerance`` (default 10 %) of the base alone's. ``--base FILE.toml`` takes a law
at its tuned gains (a file of ``rfac-bench tune``).
``rfac-bench residual-verdict`` (:mod:`.baselines`) puts such runs beside tuned baselines in one table.

Periodic evaluation runs the *current* policy as a :class:`policies.hybrid.HybridAgent` through the benchmark harness
(:func:`eval.lockstep.run_episode`) on a fresh env of the same scenario seeded ``eval_seed, eval_seed + 1, ...``
(separate from the training env), before training (the base controller alone, since the residual starts at zero)
and every ``eval_freq`` steps. Ctrl-C (or SIGTERM) stops training and saves ``last.zip`` with the replay buffer;
``--resume`` continues from it: weights, optimiser states, entropy coefficient, replay buffer and step count are
restored (the episode in progress restarts and the random streams are reseeded, so a resumed run is not
bit-identical to an uninterrupted one).

Hyperparameters come from ``eval/hyperparams/<algo>.toml`` (``[default]``, then ``[scenario.<name>]``), overridable
with ``--hp KEY=VALUE`` (dotted keys; values read as TOML) and the shortcuts ``--scale``, ``--rate``, ... An unknown
key, a value of the wrong type or out of range is an error naming the key, raised before anything is trained or
written (``rfac-bench train`` exits with code 2).

The budget is honest: exactly ``timesteps`` steps are trained (and SB3's progress bar counts them). SB3 collects
whole rollouts, so PPO's ``n_steps`` (times the one env) and SAC/TD3's ``train_freq`` must divide the steps to
train; otherwise :func:`train` refuses before training, naming ``--timesteps``, the rollout size and values that
fit (``--hp n_steps=...``), rather than training more or changing a hyperparameter behind the user's back.
SAC/TD3 with ``learning_starts >= timesteps`` (no gradient step would ever be taken) and an empty after-transient
window (no ``best.zip``) are warned about before training.

The run folder is locked (:func:`eval.runs.lock_output_dir`) for the whole run, so a second ``train`` on the same
folder (a new run or ``--resume``) fails at once with :class:`eval.runs.RunFolderError` instead of writing into
it; a new run into a folder that already holds one (``config.json``) is refused with the ``--resume`` command to
use instead.

"Timesteps" are steps of the training env, i.e. residual decisions: at ``rate = 100 Hz`` one step is 10 control
steps of the 1 kHz simulation.

Modules (within the package each imports only modules listed before it; of the project's other modules only
:mod:`eval.harness`, :mod:`eval.runs`, :mod:`eval.scenarios`, :mod:`eval.suites`, :mod:`eval.metrics`,
:mod:`eval.policy_files`, :mod:`policies` and :mod:`rfac_gym.io`, none of which imports :mod:`eval.training`;
:mod:`.seeds` also uses :mod:`eval.sweep.engine`):

* :mod:`.hyperparams`: the TOML files, overrides and validation (:func:`load_hyperparams`), the step budget
  (:func:`~.hyperparams.check_budget`);
* :mod:`.envs`: the residual training env from a scenario, the evaluation agent; a suite's split and the
  domain-randomised training env (:class:`~.envs.SuiteResidualEnv`);
* :mod:`.state`: :class:`~.state.RunState`, the bookkeeping of one run;
* :mod:`.scoring`: policies scored member by member on a suite, the safety check, Markdown tables;
* :mod:`.checkpoints`: ``last.zip``, ``best.zip``, replay buffer, ``trainer_state.json``, ``config.json``, resume;
* :mod:`.evaluation`: harness evaluations and ``evaluations.csv``; the test-suite score of a suite run;
* :mod:`.callbacks`: the SB3 callbacks (per-episode logging, periodic evaluation);
* :mod:`.runner`: :func:`train` and :class:`TrainResult`;
* :mod:`.seeds`: :func:`~.seeds.train_seeds` / :func:`~.seeds.train_many`, several seeds (and configurations) as
  tasks of the sweep engine, aggregated;
* :mod:`.baselines`: :func:`~.baselines.residual_verdict`, learners against tuned baselines on held-out suites;
* :mod:`.cli`: ``rfac-bench train`` (:func:`add_arguments`, :func:`run`).

Heavy dependencies (torch, Stable-Baselines3) are imported only when a run starts. :func:`train` looks up the
callback factory as ``eval.training.runner._callbacks`` when it runs: patch it there (not here) to change the
callbacks of every run.
"""

from __future__ import annotations

from .cli import BASES, add_arguments, run
from .hyperparams import ALGOS, HYPERPARAM_SECTIONS, hyperparams_path, load_hyperparams
from .runner import TrainResult, train

__all__ = [
    "train",
    "TrainResult",
    "load_hyperparams",
    "hyperparams_path",
    "add_arguments",
    "run",
    "ALGOS",
    "BASES",
    "HYPERPARAM_SECTIONS",
]

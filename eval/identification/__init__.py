"""Model identification from the regressor-free adaptive controller (paper Section IV, eq. 24-25, Table I).

The paper's procedure: run the regressor-free adaptive controller (``rfac``) on a rich excitation (a Fourier
series, eq. 24, superposed on the circle), take ``phi_hat`` at the samples where the closed loop satisfies
``X = e'' + Kv e' + Kp e ~ 0`` (then ``phi_hat ~ phi = tau - qdd``), and solve the least-squares problem of
eq. 25 for the 12 lumped coefficients of Section V. Since ``phi = tau - qdd`` and the model is
``M qdd + N + F qd = Y(q, qd, qdd) p``, the regression is ``Y p = phi_hat + qdd``.

The package, from the bottom up (each module imports only the ones above it):

* :mod:`~eval.identification.signals`: :class:`LowPass` (zero-phase or causal Butterworth),
  :func:`estimate_acceleration` (low-pass + differentiation of sampled velocities), and
  :class:`DiscreteFilter` / :func:`estimator_lag_filter` (the transfer function ``phi -> phi_hat`` of the
  adaptation law, used to filter the regressor the same way and so remove the estimator lag);
* :mod:`~eval.identification.estimators`: estimators on stacked data ``Y (N, 2, 12)``, ``B (N, 2)``:
  :func:`per_row_ls` (eq. 25, one problem per joint row), :func:`weighted_ls`, :func:`total_ls` (the paper's
  suggested improvement), :func:`base_ls` (the physically minimal parameter set, with Gautier-Khalil
  per-joint weighting), :func:`instrumental_ls`, :func:`consistent_ls` (the base form constrained to a physically
  consistent model), and :func:`estimate` dispatching by name; :func:`physical_consistency` checks a model;
* :mod:`~eval.identification.excitation`: the excitation of eq. 24, optimised for the regressor's condition
  number under angle, speed and current limits (Swevers et al. 1997) that hold over the whole run (periodic by
  default: ``omega_f`` = a third of the circle's rate): :func:`design_excitation`;
* :mod:`~eval.identification.data`: :class:`ExperimentData`, what an experiment records;
* :mod:`~eval.identification.logs`: the log format of a recorded experiment (CSV or Parquet, one row per sample:
  ``t``, ``q1, q2``, ``tau1, tau2`` or ``i1, i2``, ...): :func:`read_log` with every check (:class:`LogError` naming
  the column and the rows), :meth:`Log.to_experiment`, :func:`write_log` and :func:`write_excitation` (the
  excitation with its feed-forward current, to run on a real arm);
* :mod:`~eval.identification.regression`: :func:`build_regression` (midpoint alignment, filtering, regime
  mask) returning a :class:`Regression`;
* :mod:`~eval.identification.report`: :func:`identify` (several methods on one experiment; warns with
  :class:`IdentificationWarning` when the samples are too few or the regression badly conditioned) returning an
  :class:`IdentificationResult` that prints Table I as text and Markdown and writes JSON and parameter files
  (:func:`save_parameters` / :func:`load_parameters`: plain JSON, never pickle, read by
  ``policies.make("ctc", env, model=FILE)``);
* :mod:`~eval.identification.experiment`: :func:`collect_data` (runs a controller in ``RFAC-Arm2-v0`` and
  records everything a real experiment would have), :func:`run_identification` (the whole pipeline) and
  :func:`identify_log` (the same estimators on a recorded log, with :func:`cross_validate` on a second one);
* :mod:`~eval.identification.cli`: the ``rfac-bench identify`` subcommand, :func:`add_arguments` and
  :func:`run`.

What the numbers say (measured with ``rfac-bench identify``, see the README): ``phi_hat`` is a *filtered*
``phi``: with ``X = phi_hat - phi`` (eq. 20) the update law (22) gives ``phi_hat = H(s) phi`` with
``H = 1 - s^m / A(s)`` (first-order low-pass ``a / (s + a)`` for m = 1), so on a rich excitation the
estimator lags (measured ``|X|`` RMS 0.6-0.9 N m for m = 1, a = 80, against torques of 2.4-3.8 N m RMS). Because
``phi = tau - qdd`` and ``M < I`` on this arm, ``phi`` is dominated by ``-qdd`` and the lag on ``qdd`` is
what biases the paper's plain regression (``phi_*`` methods: tens of percent on inertia, thousands of
percent on friction). Filtering the regressor with the same ``H`` (``phi_lag_*``) removes most of it; what
is left is a sampled-data effect (the zero-order hold of the torque over a step, about ``dt/2`` times the
reference jerk) that this continuous-time lag model does not describe. Modelling the sampled law
*exactly* is possible but is algebraically the torque method: ``phi_hat - X + qdd = tau``. The
torque-based IDIM (``torque_*``) is therefore both the anchor and the best the phi route can reach.

Units: angles rad, velocities rad/s, accelerations rad/s^2, torques N m, time s, frequencies Hz unless a
name says ``omega`` (rad/s). The lumped coefficients are in kg m^2 (inertial) and N m s/rad (viscous).
"""

from rfac_gym.io import coefficients_dict

from .cli import DEFAULT_OUT, PAPER_NOISY_SENSORS, RESULT_FILE, add_arguments, default_output_dir, run
from .data import ExperimentData
from .estimators import (
    ESTIMATORS,
    INERTIAL,
    ROW_COLUMNS,
    VISCOUS,
    base_ls,
    consistent_ls,
    estimate,
    instrumental_ls,
    per_row_ls,
    physical_consistency,
    relative_error,
    total_ls,
    weighted_ls,
)
from .excitation import ExcitationDesign, ExcitationLimits, default_omega_f, design_excitation, excitation_period
from .experiment import (
    PreparedLog,
    collect_data,
    estimator_lag_coefficients,
    identify_log,
    identify_scenario,
    lag_filter_for,
    load_arm_file,
    log_methods,
    prepare_log,
    run_identification,
)
from .logs import LOG_COLUMNS, Log, LogError, LogWarning, load_log, read_log, write_excitation, write_log
from .regression import SOURCES, Regression, build_regression
from .report import (
    COND_WARN,
    DEFAULT_METHODS,
    METHODS,
    MIN_SAMPLES_PER_UNKNOWN,
    TARGETS,
    IdentificationResult,
    IdentificationWarning,
    cross_validate,
    identify,
    load_parameters,
    parse_method,
    regression_diagnostics,
    save_parameters,
)
from .signals import DiscreteFilter, LowPass, estimate_acceleration, estimator_lag_filter

__all__ = [
    "ROW_COLUMNS",
    "INERTIAL",
    "VISCOUS",
    "ESTIMATORS",
    "SOURCES",
    "METHODS",
    "DEFAULT_METHODS",
    "TARGETS",
    "PAPER_NOISY_SENSORS",
    "DEFAULT_OUT",
    "RESULT_FILE",
    "default_output_dir",
    "MIN_SAMPLES_PER_UNKNOWN",
    "COND_WARN",
    "IdentificationWarning",
    "regression_diagnostics",
    "LowPass",
    "DiscreteFilter",
    "estimator_lag_filter",
    "lag_filter_for",
    "estimate_acceleration",
    "per_row_ls",
    "weighted_ls",
    "total_ls",
    "base_ls",
    "instrumental_ls",
    "consistent_ls",
    "physical_consistency",
    "estimate",
    "parse_method",
    "relative_error",
    "coefficients_dict",
    "save_parameters",
    "load_parameters",
    "load_arm_file",
    "ExperimentData",
    "Regression",
    "build_regression",
    "collect_data",
    "IdentificationResult",
    "identify",
    "run_identification",
    "identify_scenario",
    "identify_log",
    "prepare_log",
    "PreparedLog",
    "log_methods",
    "estimator_lag_coefficients",
    "cross_validate",
    "LOG_COLUMNS",
    "Log",
    "LogError",
    "LogWarning",
    "read_log",
    "load_log",
    "write_log",
    "write_excitation",
    "ExcitationLimits",
    "ExcitationDesign",
    "design_excitation",
    "default_omega_f",
    "excitation_period",
    "add_arguments",
    "run",
]

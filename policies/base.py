"""The one base class of every controller, and what controllers share.

A :class:`Controller` is a deterministic policy with Stable-Baselines3's ``predict`` signature, so a
controller and a trained agent are interchangeable in ``evaluate_policy``, VecEnvs and the benchmark.

What a controller reads from the environment
--------------------------------------------
Only what a real controller would know (``env.unwrapped.<attr>``, or ``VecEnv.get_attr``):

============================  ==========================================================================
``dt``                        control step [s]; every discrete update law is built for it.
``tau_max``                   joint torque per unit action [N m] (``n_r k_t i_max``); the controller
                              computes a torque ``tau`` and emits the normalised current
                              ``action = clip(tau / tau_max, -1, 1)``.
``observation_layout``        dict name -> slice of the observation vector (``q``, ``qd``, ``q_d``,
                              ``qd_d``, ``qdd_d``, ``t``, ``phase``).
``period``                    trajectory period [s] (only the FAT Fourier basis uses it).
============================  ==========================================================================

A model-based controller gets its *nominal* model from the user (``model=``, see :func:`resolve_model`);
``env.unwrapped.model`` (the true arm) is read only for ``model="true"``, the oracle.

Conventions
-----------
Error ``e = q - q_d`` [rad], ``e' = qd - qd_d`` [rad/s] (the only sign convention under which the paper's
update laws are consistent). ``phi = tau - qdd`` [N m] (paper eq. 19: with ``phi = M qdd + N + F qd - qdd + tau_a`` and the plant below). Plant
``M qdd + N + F qd + tau_a = tau``.

Per-env state and resets
------------------------
``predict`` accepts one observation ``(obs_dim,)`` or a batch ``(n_envs, obs_dim)``. The controller keeps
independent adaptive state per env (row ``k`` of every state array belongs to env ``k``); env ``k``'s state
is re-initialised where ``episode_start[k]`` is true, on the first call, and whenever the batch size
changes. The state is initialised from the first observation of the episode (for example the integrator
chain of ``rfac`` starts at zero mismatch-integral for the measured initial error).

Anti-windup
-----------
Every law with internal states keeps them bounded while the current saturates; each law's docstring
states which mechanism it uses (back-calculation, conditional integration, leakage, projection). The helpers
here return the saturated torque and the *saturation deficit* ``delta = tau_applied - tau_cmd`` [N m]
(back-calculation) and the per-env saturation flag (conditional integration, leakage while saturated).

Sampled-loop stability checks
-----------------------------
Gains that predictably violate a known stability bound of the zero-order-hold loop are reported when the
controller is made (keyword ``check_stability``: ``"warn"`` (default) issues a :class:`StabilityWarning`,
``"raise"`` refuses with ``ValueError``, ``"off"`` skips the check); the problems found are also kept in
``controller.stability_problems``. The checks use only what the controller knows: its nominal model if it has
one, otherwise the inertia bound ``inertia_min`` (default :data:`DEFAULT_INERTIA_MIN`).

After every ``predict`` these attributes hold arrays shaped like the returned action ((2,) for a single
observation, (n_envs, 2) for a batch):

* ``phi_hat``: the law's estimate of ``phi = tau - qdd`` during the step the action is applied [N m],
  comparable with ``info["phi"]`` of that step; NaN for laws without a model (``pd``). For model-based laws
  it is ``tau - qdd_pred`` where ``qdd_pred`` is the acceleration the law's current model predicts for
  the applied torque, so ``phi_hat - phi = qdd - qdd_pred`` for every law.
* ``model_term``: the estimated model term the paper plots in Figs. 4-7 a/c (``Y p_hat``,
  ``Y(q, qd, v, vd) p_hat``, ``W^T Z``, ``phi_hat``; see each law) [N m];
* ``tau_cmd``: the torque command before saturation [N m].

Per-env keyword values
----------------------
One controller can serve N configurations at once: a keyword given as :class:`PerEnv` (``kp=PerEnv([100, 400,
1600])``) has one value per env, in env order, each value anything the keyword accepts alone. Which keywords may
be per env is each law's ``per_env_keywords`` (gains, poles, nominal models; not structural choices such as
``order`` or ``realisation``: run one controller per structure, as :class:`policies.batch.PolicyBatch` does). A
controller with per-env values serves batches of exactly that many observations (a VecEnv's ``num_envs`` must
match), and env ``i`` behaves as the controller built with the ``i``-th values alone (tested to 1e-12).
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rfac_gym.io import load_coefficients, read_coefficients
from rfac_gym.lumped import COEFFICIENTS, LumpedModel
from rfac_gym.model import ArmModel, ArmParams

__all__ = [
    "Controller",
    "EnvSpec",
    "NominalModel",
    "read_env",
    "resolve_model",
    "resolve_models",
    "gain_vector",
    "positive_scalar",
    "guarded_inverse",
    "FiniteDifference",
    "REQUIRED_LAYOUT",
    "IDENTIFICATION_OUTPUTS",
    "DISTRIBUTIONS",
    "StabilityWarning",
    "DEFAULT_INERTIA_MIN",
    "STABILITY_MODES",
    "stability_mode",
    "report_stability",
    "inertia_matrices",
    "mean_inertia_diagonal",
    "check_bandwidth",
    "velocity_loop_ratio",
    "leak_factor",
    "check_cutoff",
    "PerEnv",
    "per_env_size",
    "per_env_split",
    "gain_array",
    "scalar_array",
    "feedback_gains",
    "feedback",
    "env_value",
    "per_env_problems",
]

#: The identification outputs a law may declare in ``Controller.identification``.
IDENTIFICATION_OUTPUTS: frozenset[str] = frozenset({"phi_hat", "coefficients", "estimator_lag"})

#: The distributions of a ``search_space`` entry (the vocabulary of sweep specs), each with its value form.
DISTRIBUTIONS: dict[str, str] = {
    "log_uniform": "[lo, hi] with 0 < lo < hi",
    "uniform": "[lo, hi] with lo < hi",
    "int_uniform": "[lo, hi], integers with lo < hi",
    "choice": "[v, ...], one or more values",
}

#: Observation entries every controller needs.
REQUIRED_LAYOUT: tuple[str, ...] = ("q", "qd", "q_d", "qd_d", "qdd_d")

_F64 = np.float64


# ---------------------------------------------------------------------------------------------------------
# reading the environment
# ---------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class EnvSpec:
    """What a controller knows about the environment.

    Attributes:
        dt: control step [s].
        tau_max: joint torque per unit action [N m], shape (2,), or (num_envs, 2) for a VecEnv whose envs
            have different motor constants.
        observation_layout: dict name -> slice.
        obs_dim: length of one observation.
        period: trajectory period [s] or None.
        num_envs: number of envs of a VecEnv, None for a single env.
    """

    dt: float
    tau_max: NDArray[np.float64]
    observation_layout: Mapping[str, slice]
    obs_dim: int
    period: float | None
    num_envs: int | None


def _is_vec_env(env: Any) -> bool:
    """An SB3 ``VecEnv`` or a Gymnasium vector env with per-env attribute access (``get_attr``, as
    ``SyncVectorEnv``, ``AsyncVectorEnv`` and :class:`rfac_gym.vector.RFACArm2VectorEnv` have)."""
    if not (hasattr(env, "get_attr") and hasattr(env, "num_envs")):
        return False
    if getattr(env, "is_vector_env", False) is True:  # a view of some envs (policies.batch)
        return True
    import gymnasium

    return hasattr(env, "step_async") or isinstance(env, gymnasium.vector.VectorEnv)


def _get(env: Any, name: str, vec: bool, required: bool = True) -> list[Any]:
    """Attribute ``name`` of every env (VecEnv) or of ``env.unwrapped`` (one-element list)."""
    try:
        if vec:
            return list(env.get_attr(name))
        base = getattr(env, "unwrapped", env)
        return [getattr(base, name)]
    except AttributeError:
        if not required:
            return [None]
        raise TypeError(
            f"the environment has no attribute {name!r}; a controller needs env.unwrapped.dt, tau_max, "
            f"observation_layout (and period for 'fat'), as provided by RFAC-Arm2-v0"
        ) from None


def read_env(env: Any) -> EnvSpec:
    """Read dt, tau_max, observation_layout, period from a gymnasium Env (wrapped or not) or an SB3 VecEnv.

    Raises:
        TypeError: if an attribute is missing.
        ValueError: if a value is invalid, or the envs of a VecEnv disagree on dt or the layout.
    """
    vec = _is_vec_env(env)
    dts = _get(env, "dt", vec)
    taus = _get(env, "tau_max", vec)
    layouts = _get(env, "observation_layout", vec)
    periods = _get(env, "period", vec, required=False)
    dt = float(dts[0])
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"env dt must be a finite positive step [s], got {dts[0]!r}")
    if any(float(d) != dt for d in dts):
        raise ValueError(f"all envs of a VecEnv must share the control step dt; got {sorted(set(dts))}")
    layout = dict(layouts[0])
    if any(dict(lay) != layout for lay in layouts):
        raise ValueError("all envs of a VecEnv must share the same observation_layout")
    missing = [k for k in REQUIRED_LAYOUT if k not in layout]
    if missing:
        raise ValueError(f"observation_layout lacks {missing}; it must define {list(REQUIRED_LAYOUT)}")
    for k in REQUIRED_LAYOUT:
        sl = layout[k]
        if not isinstance(sl, slice) or len(range(*sl.indices(10**6))) != 2:
            raise ValueError(f"observation_layout[{k!r}] must be a slice of length 2, got {sl!r}")
    tau = np.array([np.asarray(t, dtype=_F64).reshape(-1) for t in taus])
    if tau.shape[1:] != (2,) or not np.all(np.isfinite(tau)) or np.any(tau <= 0):
        raise ValueError(f"env tau_max must be two positive torques [N m] per env, got {taus!r}")
    tau_max = tau[0] if np.all(tau == tau[0]) else tau
    space = getattr(env, "observation_space", None)
    shape = getattr(space, "shape", None)
    if shape is not None and len(shape) == 1:
        obs_dim = int(shape[0])
    else:
        obs_dim = max(sl.indices(10**6)[1] for sl in layout.values())
    p = periods[0]
    period = None if p is None else float(p)
    if period is not None and not (math.isfinite(period) and period > 0):
        period = None
    return EnvSpec(dt, tau_max, layout, obs_dim, period, int(env.num_envs) if vec else None)


def _columns(layout: Mapping[str, slice], names: Sequence[str]) -> slice | NDArray[np.intp]:
    """Columns of ``names`` concatenated: a slice when contiguous (cheap view), else an index array."""
    idx = np.concatenate([np.arange(*layout[n].indices(10**6)) for n in names]).astype(np.intp)
    if np.all(np.diff(idx) == 1):
        return slice(int(idx[0]), int(idx[-1]) + 1)
    return idx


# ---------------------------------------------------------------------------------------------------------
# nominal models
# ---------------------------------------------------------------------------------------------------------
class NominalModel(LumpedModel):
    """A controller's nominal model: a :class:`rfac_gym.lumped.LumpedModel` (the paper's 12 lumped coefficients,
    Section V, plus optional Coulomb levels) with a label saying where it came from.

    Identified coefficients need not be physically consistent (``m12 != m21`` is allowed).

    Args:
        coefficients: 12 values in the order of :data:`rfac_gym.COEFFICIENTS` [kg m^2, N m s/rad].
        coulomb: Coulomb friction levels [N m] (default zero).
        source: a label (for ``repr``).
    """

    def __init__(self, coefficients: ArrayLike, coulomb: ArrayLike = (0.0, 0.0), source: str = "") -> None:
        c = np.asarray(coefficients, dtype=_F64)
        if c.size == 12:
            c = c.reshape(12)
        if not (c.shape == (12,) or (c.ndim == 2 and c.shape[1] == 12 and c.shape[0] > 0)) or not np.all(
            np.isfinite(c)
        ):
            raise ValueError(f"a nominal model needs 12 finite coefficients {COEFFICIENTS}, got {coefficients!r}")
        super().__init__(c, coulomb)
        self.source = source

    def __repr__(self) -> str:
        if self.coefficients.ndim == 2:
            return f"NominalModel(<{self.coefficients.shape[0]} per-env coefficient sets>, source={self.source!r})"
        return f"NominalModel({dict(zip(COEFFICIENTS, np.round(self.coefficients, 6)))}, source={self.source!r})"

    @property
    def per_env(self) -> bool:
        """True when the model holds one coefficient set per env (:meth:`stack`)."""
        return self.coefficients.ndim == 2

    @classmethod
    def stack(cls, models: Sequence[NominalModel]) -> NominalModel:
        """One model per env: coefficients ``(n, 12)``, Coulomb levels ``(n, 2)`` (env ``i`` is ``models[i]``)."""
        if not models or any(m.coefficients.ndim != 1 for m in models):
            raise ValueError("NominalModel.stack needs a non-empty list of single (12-coefficient) models")
        coulomb = np.array([np.broadcast_to(m.coulomb, (2,)) for m in models])
        sources = sorted({m.source for m in models})
        return cls(
            np.array([m.coefficients for m in models]),
            coulomb if np.any(coulomb) else (0.0, 0.0),
            source=sources[0] if len(sources) == 1 else "per-env",
        )

    @classmethod
    def from_arm_model(cls, model: ArmModel, source: str = "ArmModel") -> NominalModel:
        """The arm's own coefficients and Coulomb levels."""
        return cls(model.lumped.coefficients, model.lumped.coulomb, source)

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], source: str = "mapping") -> NominalModel:
        """From ``{"coefficients": {NAME: value}, ...}`` or ``{NAME: value}`` (:func:`rfac_gym.io.read_coefficients`).

        Raises:
            ValueError: on unknown or missing coefficient names, or non-numeric / non-finite values.
        """
        coeffs = read_coefficients(data, source)
        return cls([coeffs[n] for n in COEFFICIENTS], source=source)

    @classmethod
    def from_json(cls, path: str | os.PathLike[str]) -> NominalModel:
        """Load identified coefficients from a JSON file (see :meth:`from_mapping`)."""
        coeffs = load_coefficients(path)
        return cls([coeffs[n] for n in COEFFICIENTS], source=os.fspath(path))


def resolve_model(model: Any, env: Any, name: str, required: bool = False) -> NominalModel | None:
    """Turn the user's ``model=`` into a :class:`NominalModel`.

    Args:
        model: ``None`` (no model), an ``ArmModel``, an ``ArmParams`` (or a dict of its fields), a path to a
            JSON coefficient file (``{"coefficients": {NAME: value}}`` or ``{NAME: value}`` with every name of
            ``rfac_gym.COEFFICIENTS``), a :class:`NominalModel`, or ``"true"`` for the oracle (the env's true
            model, ``env.unwrapped.model``).
        env: the environment (only read for ``"true"``).
        name: controller name (for messages).
        required: raise if ``model`` is None.

    Raises:
        ValueError: bad file, bad coefficient names/values, or a missing required model.
        TypeError: an unsupported type.
    """
    if model is None:
        if required:
            raise ValueError(
                f"{name} needs a nominal model: model= an ArmModel, an ArmParams, a path to a JSON file of "
                f"identified coefficients, or 'true' for the oracle (the env's true model)"
            )
        return None
    if isinstance(model, NominalModel):
        return model
    if isinstance(model, ArmModel):
        return NominalModel.from_arm_model(model)
    if isinstance(model, ArmParams):
        return NominalModel.from_arm_model(ArmModel(model), source="ArmParams")
    if isinstance(model, str) and model == "true":
        true = _get(env, "model", _is_vec_env(env))
        if not isinstance(true[0], ArmModel):
            raise TypeError(f"env.unwrapped.model must be an ArmModel for model='true', got {type(true[0]).__name__}")
        if any(t.params != true[0].params for t in true):
            raise ValueError("model='true' needs all envs of the VecEnv to share one true arm")
        return NominalModel.from_arm_model(true[0], source="true")
    if isinstance(model, (str, os.PathLike)):
        return NominalModel.from_json(model)
    if isinstance(model, Mapping):
        keys = set(model)
        if keys and keys <= set(ArmParams.__dataclass_fields__):
            return NominalModel.from_arm_model(ArmModel(ArmParams.from_dict(model)), source="ArmParams dict")
        return NominalModel.from_mapping(model)
    raise TypeError(
        f"model must be None, an ArmModel, an ArmParams, a path to a JSON coefficient file or 'true'; "
        f"got {type(model).__name__}"
    )


# ---------------------------------------------------------------------------------------------------------
# per-env keyword values
# ---------------------------------------------------------------------------------------------------------
class PerEnv(tuple[Any, ...]):
    """One value of a controller keyword per env (module docstring, "Per-env keyword values").

    ``PerEnv([v0, v1, ...])``: env ``i`` gets ``v_i`` (any value the keyword accepts alone: a number, two numbers
    per joint, a nominal model, ...). A plain list is not per env (``kp=[100, 200]`` is one gain per joint).

    Raises:
        ValueError: an empty sequence, or a string.
    """

    def __new__(cls, values: Sequence[Any]) -> PerEnv:
        if isinstance(values, (str, bytes)) or not isinstance(values, (Sequence, np.ndarray)):
            raise ValueError(f"PerEnv needs a sequence of values, one per env; got {values!r}")
        if len(values) == 0:
            raise ValueError("PerEnv needs at least one value (one per env)")
        return super().__new__(cls, tuple(values))

    def __repr__(self) -> str:
        return f"PerEnv({list(self)!r})"


def per_env_size(law: str, allowed: Sequence[str], values: Mapping[str, Any], num_envs: int | None) -> int | None:
    """The number of envs of the :class:`PerEnv` values among ``values`` (keyword -> value), or None if none.

    Raises:
        ValueError: a per-env value for a keyword not in ``allowed`` (the message lists them), per-env values of
            different lengths, or a length different from the VecEnv's ``num_envs``.
    """
    per = {k: v for k, v in values.items() if isinstance(v, PerEnv)}
    if not per:
        return None
    bad = [k for k in per if k not in allowed]
    if bad:
        ok = ", ".join(allowed) if allowed else "none"
        raise ValueError(f"{law}: keyword {bad[0]!r} cannot take per-env values (PerEnv); per-env keywords: {ok}")
    sizes = {k: len(v) for k, v in per.items()}
    n = next(iter(sizes.values()))
    if any(s != n for s in sizes.values()):
        raise ValueError(f"{law}: per-env values must all have one value per env; got lengths {sizes}")
    if num_envs is not None and n != num_envs:
        raise ValueError(f"{law}: per-env values have {n} entries {sizes} but the VecEnv has num_envs = {num_envs}")
    return n


def per_env_split(values: Mapping[str, Any], n: int) -> list[dict[str, Any]]:
    """``values`` for each of ``n`` envs: a :class:`PerEnv` value gives its ``i``-th entry, the rest repeat."""
    return [{k: (v[i] if isinstance(v, PerEnv) else v) for k, v in values.items()} for i in range(n)]


def gain_array(name: str, value: Any, positive: bool = True, allow_zero: bool = False) -> NDArray[np.float64]:
    """:func:`gain_vector` of a value or of each entry of a :class:`PerEnv` value: shape (2,) or (n, 2)."""
    if isinstance(value, PerEnv):
        return np.array([gain_vector(name, v, positive, allow_zero) for v in value])
    return gain_vector(name, value, positive, allow_zero)


def scalar_array(name: str, value: Any, allow_zero: bool = False) -> float | NDArray[np.float64]:
    """:func:`positive_scalar` of a value, or of each entry of a :class:`PerEnv` value: a float or shape (n, 1)
    (a column that broadcasts over the per-env rows of the laws' state arrays)."""
    if isinstance(value, PerEnv):
        return np.array([[positive_scalar(name, v, allow_zero)] for v in value])
    return positive_scalar(name, value, allow_zero)


def resolve_models(model: Any, env: Any, name: str, required: bool = False) -> NominalModel | None:
    """:func:`resolve_model`, also for a :class:`PerEnv` value: each entry resolved alone (``"true"`` is that
    env's own true arm, read with ``get_attr("model")`` on a VecEnv) and stacked with :meth:`NominalModel.stack`."""
    if not isinstance(model, PerEnv):
        return resolve_model(model, env, name, required)
    vec = _is_vec_env(env)
    trues: list[Any] | None = None
    out = []
    for i, m in enumerate(model):
        if isinstance(m, str) and m == "true":
            if trues is None:
                trues = _get(env, "model", vec)
            true = trues[i] if vec else trues[0]
            if not isinstance(true, ArmModel):
                raise TypeError(f"env.unwrapped.model must be an ArmModel for model='true', got {type(true).__name__}")
            out.append(NominalModel.from_arm_model(true, source="true"))
        else:
            r = resolve_model(m, env, name, required)
            if r is None:
                raise ValueError(f"{name}: model=PerEnv([...]) entry {i} is None; every env needs a model")
            if r.per_env:
                raise ValueError(f"{name}: model=PerEnv([...]) entry {i} is itself a per-env model")
            out.append(r)
    return NominalModel.stack(out)


# ---------------------------------------------------------------------------------------------------------
# per-env helpers of the laws
# ---------------------------------------------------------------------------------------------------------
def feedback_gains(kp: NDArray, kv: NDArray, n: int | None = None) -> NDArray[np.float64]:
    """The matrix ``K`` of the error feedback ``[e1, e2, e1', e2'] @ K = -Kp e - Kv e'`` (:func:`feedback`).

    Args:
        kp, kv: per-joint gains, (2,) or (n, 2) (one row per env).
        n: the number of envs, to get one matrix per env even from uniform gains (default: per env exactly when a
            gain is).

    Returns:
        ``K``, (4, 2), or one per env, (n, 4, 2).
    """
    lead = np.broadcast_shapes(kp.shape, kv.shape)[:-1] if n is None else (n,)
    K = np.zeros(lead + (4, 2))
    K[..., [0, 1], [0, 1]] = -kp
    K[..., [2, 3], [0, 1]] = -kv
    return K


def feedback(E: NDArray, K: NDArray) -> NDArray[np.float64]:
    """``E @ K`` for the errors ``E = [e1, e2, e1', e2']`` (n, 4) and a matrix ``K`` (4, m), or per env (n, 4, m)
    (env ``i``'s row times its own matrix): (n, m).

    The per-env product is numpy's stacked matmul, which evaluates each env's row with the same kernel as a single
    row times one matrix; so env ``i`` gets bit for bit what the controller built with its values alone computes (an
    elementwise ``-kp e - kv e'`` rounds differently, and a last-bit difference flips float32 actions at ties).
    """
    if K.ndim == 2:
        return E @ K
    return np.matmul(E[:, None, :], K)[:, 0]


def env_value(value: Any, i: int) -> Any:
    """Env ``i``'s entry of a validated keyword value: row ``i`` of per-env gains (n, 2), the float of per-env scalars
    (n, 1) (:func:`policies.base.scalar_array`), env ``i``'s model of a per-env :class:`NominalModel`; any other value
    (one for every env) unchanged."""
    if isinstance(value, NominalModel) and value.per_env:
        coulomb = value.coulomb[i] if value.coulomb.ndim == 2 else value.coulomb
        return NominalModel(value.coefficients[i], coulomb, value.source)
    if isinstance(value, np.ndarray) and value.ndim == 2:
        return float(value[i, 0]) if value.shape[1] == 1 else value[i]
    return value


def per_env_problems(n: int | None, check: Callable[..., list[str]], **values: Any) -> list[str]:
    """``check(**values)`` (a law's stability check of one configuration); with ``n`` envs, ``check`` of every env's
    values (:func:`env_value`), each problem prefixed with ``env i: ``."""
    if n is None:
        return check(**values)
    return [f"env {i}: {p}" for i in range(n) for p in check(**{k: env_value(v, i) for k, v in values.items()})]


# ---------------------------------------------------------------------------------------------------------
# small helpers
# ---------------------------------------------------------------------------------------------------------
def gain_vector(name: str, value: Any, positive: bool = True, allow_zero: bool = False) -> NDArray[np.float64]:
    """A per-joint gain: a scalar or two numbers -> array (2,). Raises ValueError naming the bad value."""
    try:
        arr = np.asarray(value, dtype=_F64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number or two numbers (one per joint), got {value!r}") from None
    if arr.size == 1:
        arr = np.repeat(arr, 2)
    if arr.shape != (2,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be a finite number or two finite numbers (one per joint), got {value!r}")
    if positive and (np.any(arr < 0) or (not allow_zero and np.any(arr == 0))):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be {bound}, got {value!r}")
    return arr


def positive_scalar(name: str, value: Any, allow_zero: bool = False) -> float:
    """A finite positive float; raises ValueError naming the bad value."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise ValueError(f"{name} must be a finite number {'>= 0' if allow_zero else '> 0'}, got {value!r}")
    return v


def guarded_inverse(
    m11: NDArray, m12: NDArray, m21: NDArray, m22: NDArray, m_min: float
) -> tuple[NDArray, NDArray, NDArray]:
    """Inverse of an estimated 2x2 inertia matrix, guarded against singularity.

    The estimate is symmetrised, ``S = (M + M^T)/2``, and shifted by ``max(0, m_min - lambda_min(S)) I`` so that
    its smallest eigenvalue is at least ``m_min`` [kg m^2]; the closed-form inverse of the result is returned as
    ``(i11, i12, i22)`` (symmetric). Exact (no shift) whenever the estimate is symmetric with
    ``lambda_min >= m_min``.
    """
    b = 0.5 * (m12 + m21)
    half_tr = 0.5 * (m11 + m22)
    lam_min = half_tr - np.sqrt((0.5 * (m11 - m22)) ** 2 + b * b)
    shift = np.maximum(m_min - lam_min, 0.0)
    a = m11 + shift
    d = m22 + shift
    det = a * d - b * b
    inv_det = 1.0 / det
    return d * inv_det, -b * inv_det, a * inv_det


# ---------------------------------------------------------------------------------------------------------
# construction-time checks of the sampled loop, leakage
# ---------------------------------------------------------------------------------------------------------
class StabilityWarning(UserWarning):
    """The gains of a controller predictably violate a known stability bound of the sampled loop (issued when the
    controller is made; see the module docstring)."""


#: ``lambda_min(M)`` [kg m^2] assumed by the construction-time checks of laws without a nominal model: the smallest
#: eigenvalue of the default (paper-like) arm's inertia matrix over the paper's circle (0.080 kg m^2; the reflected
#: rotor inertias ``n_r^2 J`` dominate it). It is a property of *this* arm, not a universal bound: pass
#: ``inertia_min=`` for another arm (a light link 2 can have 0.01 kg m^2).
DEFAULT_INERTIA_MIN = 0.08

#: Values of the ``check_stability`` keyword (``True`` means ``"warn"``, ``False`` means ``"off"``).
STABILITY_MODES: tuple[str, ...] = ("warn", "raise", "off")


def stability_mode(value: Any) -> str:
    """Validate ``check_stability``: ``"warn"``, ``"raise"``, ``"off"``, ``True`` (= ``"warn"``) or ``False``."""
    if value is True or (isinstance(value, np.bool_) and bool(value)):
        return "warn"
    if value is False or (isinstance(value, np.bool_) and not bool(value)):
        return "off"
    if isinstance(value, str) and value in STABILITY_MODES:
        return value
    raise ValueError(
        f"check_stability must be one of {STABILITY_MODES}, True (= 'warn') or False (= 'off'), got {value!r}"
    )


def report_stability(name: str, problems: Sequence[str], mode: str) -> None:
    """Warn (:class:`StabilityWarning`) or raise ``ValueError`` listing ``problems``; nothing if there are none."""
    if not problems or mode == "off":
        return
    text = (
        f"{name}: predictably unstable sampled loop: "
        + "; ".join(problems)
        + ". Change the gains, or pass check_stability='off' to skip this check ('raise' refuses such settings)"
    )
    if mode == "raise":
        raise ValueError(text)
    warnings.warn(text, StabilityWarning, stacklevel=4)


def inertia_matrices(model: LumpedModel, n: int = 73) -> NDArray[np.float64]:
    """The symmetrised inertia matrix ``(M + M^T) / 2`` of ``model`` at ``n`` elbow angles ``q2`` in [-pi, pi]
    (the inertia of the paper's model depends on ``q2`` only), shape (n, 2, 2) [kg m^2]."""
    c2 = np.cos(np.linspace(-math.pi, math.pi, n))
    m11, m12, m21, m22 = model.mass_elements(c2)
    M = np.stack([np.stack([m11, m12], -1), np.stack([m21, m22], -1)], -2)
    return np.asarray(0.5 * (M + np.swapaxes(M, -1, -2)), dtype=_F64)


def mean_inertia_diagonal(nominal: Any = None) -> NDArray[np.float64]:
    """The diagonal of a nominal inertia matrix averaged over the elbow angle, ``(M_11, M_22)`` [kg m^2].

    ``nominal``: anything :func:`resolve_model` accepts as a model (an ``ArmParams``, a :class:`NominalModel`, a
    coefficient file), or None for the default arm ``ArmParams()``. Used by the laws whose feedback gains are torques
    to match a target error bandwidth (``matched_gains``).
    """
    model = resolve_model(ArmParams() if nominal is None else nominal, None, "matched gains")
    assert isinstance(model, NominalModel)
    M = inertia_matrices(model)
    return np.asarray(np.mean(np.diagonal(M, axis1=1, axis2=2), axis=0), dtype=np.float64)


def check_bandwidth(law: str, omega: float, zeta: float, real_poles: bool = False) -> None:
    """Validate a target error dynamics ``s^2 + 2 zeta omega s + omega^2`` for ``law.matched_gains``.

    Raises:
        ValueError: ``omega`` [rad/s] or ``zeta`` [-] not finite and > 0, or ``zeta != 1`` for a law whose structure
            has two real closed-loop poles (``real_poles``).
    """
    if not (math.isfinite(omega) and omega > 0 and math.isfinite(zeta) and zeta > 0):
        raise ValueError(f"omega [rad/s] and zeta must be finite and > 0, got omega={omega!r}, zeta={zeta!r}")
    if real_poles and zeta != 1.0:
        raise ValueError(f"{law} has two real closed-loop poles: only zeta = 1 can be matched, got zeta={zeta!r}")


def velocity_loop_ratio(
    gains: ArrayLike, dt: float, model: LumpedModel | None = None, inertia_min: float = DEFAULT_INERTIA_MIN
) -> float:
    """Largest eigenvalue of ``M^-1 G dt`` for diagonal velocity gains ``G`` [N m s/rad] at step ``dt`` [s].

    A torque ``-G e'`` held for one step changes the velocity error by ``-M^-1 G dt e'``: the zero-order-hold loop
    is unstable once an eigenvalue of ``M^-1 G dt`` exceeds 2 (``docs/environment.md``). With a nominal ``model`` the
    maximum is taken over every elbow angle (:func:`inertia_matrices`); without one ``M = inertia_min I`` (the
    smallest inertia, the worst case). ``inf`` if the nominal inertia is not positive definite somewhere.
    """
    G = np.diag(np.asarray(gains, dtype=_F64).reshape(2))
    if model is None:
        return float(np.max(np.diag(G)) * dt / inertia_min)
    M = inertia_matrices(model)
    if np.min(np.linalg.eigvalsh(M)) <= 0:
        return math.inf
    return float(np.max(np.linalg.eigvals(np.linalg.solve(M, G[None])).real) * dt)


def leak_factor(rate: float, dt: float) -> float:
    """``1 - exp(-rate dt)``: the fraction of ``theta - theta_0`` that the leakage ``theta' = -rate (theta -
    theta_0)`` (sigma-modification with rate ``rate`` [1/s]) removes in one step of ``dt`` [s] (exact)."""
    return -math.expm1(-rate * dt)


# ---------------------------------------------------------------------------------------------------------
# the base class
# ---------------------------------------------------------------------------------------------------------
class Controller:
    """Base class of every controller: SB3 ``predict``, per-env state, resets, saturation, outputs.

    Subclasses implement :meth:`_allocate` (state arrays for ``n`` envs), :meth:`_start` (initialise the
    state of the envs flagged in a boolean mask from their first observation) and :meth:`_act` (one control
    step for the whole batch; returns the action and sets ``_phi_hat``, ``_model_term``, ``_tau_cmd``).

    Args:
        env: a gymnasium Env (wrapped or not) or an SB3 VecEnv; only ``dt``, ``tau_max``,
            ``observation_layout`` and ``period`` are read (and ``model`` for ``model="true"``).
    """

    #: name used by :func:`policies.make`, the command line and the results (lowercase, no ``:`` or ``=``).
    name: ClassVar[str] = "controller"
    #: keywords that accept :class:`PerEnv` values (one per env).
    per_env_keywords: ClassVar[tuple[str, ...]] = ()
    #: the tuning search space (``rfac-bench tune``): keyword -> distribution, in the vocabulary of sweep specs,
    #: ``{"log_uniform": [lo, hi]}``, ``{"uniform": [lo, hi]}``, ``{"int_uniform": [lo, hi]}`` or
    #: ``{"choice": [v, ...]}`` (plain data; a scalar applies to both joints). Empty: the law is not tuned.
    search_space: ClassVar[Mapping[str, Mapping[str, Any]]] = {}
    #: keywords the speed benchmark (``policies.bench``, ``rfac-bench perf``) and the conformance checks build the
    #: law with, e.g. ``{"model": "true"}`` for a law whose ``model=`` is required (the cost does not depend on it).
    bench_kwargs: ClassVar[Mapping[str, Any]] = {}
    #: identification outputs the law offers (:data:`IDENTIFICATION_OUTPUTS`): ``"phi_hat"`` (a finite estimate of
    #: ``phi`` every step), ``"coefficients"`` (:meth:`param_estimate` returns the 12 lumped coefficients of
    #: ``rfac_gym.lumped.COEFFICIENTS``), ``"estimator_lag"`` (:meth:`estimator_lag` returns the coefficients of
    #: its ``phi -> phi_hat`` filter, eqs. 21-22).
    identification: ClassVar[frozenset[str]] = frozenset()
    #: the values of keywords whose default is ``None`` (derived from other keywords) at the law's defaults, e.g.
    #: ``{"a": 80.0}`` for ``rfac`` (order 1): where the law's defaults lie in its search space (tuning's trial 0).
    derived_defaults: ClassVar[Mapping[str, Any]] = {}
    #: keyword sets that ``rfac-bench compare``'s default comparison runs beside the law's defaults (a built-in law's
    #: notable configurations, e.g. ``({"model": "true"},)`` for the oracle computed torque).
    default_variants: ClassVar[tuple[Mapping[str, Any], ...]] = ()
    # Optional: ``matched_gains(cls, omega, zeta, nominal) -> dict`` (a classmethod), the law's keywords for the
    # error dynamics ``s^2 + 2 zeta omega s + omega^2``; its docstring's first paragraph is the mapping the verdict
    # prints. A law without it has no matched gain point ("n/a"). See :func:`policies.registry.matched_gains`.

    def __init__(self, env: Any) -> None:
        spec = read_env(env)
        self.spec = spec
        self.dt: float = spec.dt
        self.observation_layout = spec.observation_layout
        self.period = spec.period
        self.obs_dim = spec.obs_dim
        self.tau_max = np.array(spec.tau_max)
        self._inv_tau_max = 1.0 / self.tau_max
        #: one tau_max for every env: linear laws fold 1/tau_max into their gain matrix (fast path)
        self._uniform_tau = self.tau_max.ndim == 1
        lay = spec.observation_layout
        # [q, qd] and [q_d, qd_d] as (n, 4) blocks: e = x - r gives [e1, e2, e1', e2'] in one subtraction.
        self._cx = _columns(lay, ("q", "qd"))
        self._cr = _columns(lay, ("q_d", "qd_d"))
        self._cq = lay["q"]
        self._cqd = lay["qd"]
        self._cqdes = lay["q_d"]
        self._cqd_des = lay["qd_d"]
        self._cqdd_des = lay["qdd_d"]
        self._ct = lay.get("t")
        self._n = 0
        self._single = False
        self._fresh = np.zeros(0, dtype=bool)
        self._any_fresh = False
        nan = np.full((0, 2), np.nan)
        self._phi_hat: NDArray = nan
        self._model_term: NDArray = nan
        self._tau_cmd: NDArray = nan
        #: problems found by the construction-time stability check (see the module docstring); empty if none
        self.stability_problems: list[str] = []
        #: number of envs fixed by per-env keyword values (:meth:`_bind_per_env`), or None
        self.per_env_n: int | None = None

    def _bind_per_env(self, **values: Any) -> int | None:
        """Check the :class:`PerEnv` values among this construction's keywords (:func:`per_env_size`) and fix the
        batch size to their length; returns it (None without per-env values). Call it before using the values."""
        n = per_env_size(self.name, self.per_env_keywords, values, self.spec.num_envs)
        tm = self.spec.tau_max
        if n is not None and tm.ndim == 2 and tm.shape[0] != n:
            raise ValueError(f"{self.name}: per-env values have {n} entries but tau_max has {tm.shape[0]} rows")
        self.per_env_n = n
        return n

    # -- public API -------------------------------------------------------------------------------
    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, dt={self.dt}, n_envs={self._n})"

    @property
    def n_envs(self) -> int:
        """Number of envs the current state is allocated for (0 before the first predict)."""
        return self._n

    def _view(self, arr: NDArray) -> NDArray:
        """A copy of a per-env output array, squeezed to (2,) after a single-observation predict (internal buffers
        are reused between steps, so outputs are always copied on access)."""
        return (arr[0] if self._single and arr.shape[0] == 1 else arr).copy()

    @property
    def phi_hat(self) -> NDArray:
        """Estimate of ``phi = tau - qdd`` for the step just commanded [N m] (NaN: the law has no model)."""
        return self._view(self._phi_hat)

    @property
    def model_term(self) -> NDArray:
        """The estimated model term the paper plots (Figs. 4-7 a/c) [N m]."""
        return self._view(self._model_term)

    @property
    def tau_cmd(self) -> NDArray:
        """Torque command before saturation [N m]."""
        return self._view(self._tau_cmd)

    def param_estimate(self) -> dict[str, NDArray] | None:
        """Current parameter estimates (name -> array with a leading env axis, dropped after a single-observation
        predict), or None for laws without parameters."""
        return None

    def estimator_lag(self) -> NDArray[np.float64] | None:
        """The coefficients ``a_0 .. a_{m-1}`` of the law's ``phi -> phi_hat`` estimator (eqs. 21-22: ``H(s) = 1 -
        s^m / A(s)``), shape (m,) or per env (n, m), for laws that declare ``"estimator_lag"`` in
        :attr:`identification`; None for the others."""
        return None

    def reference_model_term(self, model: ArmModel) -> NDArray | None:
        """``model_term`` re-evaluated with ``model``'s coefficients at the signals of the last predict.

        With the true model this is the "real" curve of the paper's Figs. 4-7 a/c, and
        ``model_term - reference_model_term(true)`` the mismatch of Fig. 8. None for laws whose model term
        estimates ``phi`` itself (compare those with ``info["phi"]``).
        """
        return None

    def reset(self, n_envs: int | None = None) -> None:
        """Forget all state; the next predict starts a fresh episode in every env."""
        n = self._n if n_envs is None else int(n_envs)
        if n < 0:
            raise ValueError(f"n_envs must be >= 0, got {n_envs!r}")
        if self.per_env_n is not None and n not in (0, self.per_env_n):
            raise ValueError(
                f"this controller was built with per-env keyword values for {self.per_env_n} envs; it cannot control "
                f"a batch of {n}"
            )
        tm = self.spec.tau_max
        if tm.ndim == 2 and n not in (0, tm.shape[0]):
            raise ValueError(
                f"this controller was built for a VecEnv of {tm.shape[0]} envs with different motor constants "
                f"(tau_max per env); it cannot control a batch of {n}"
            )
        self._n = n
        self._fresh = np.ones(n, dtype=bool)
        self._any_fresh = n > 0
        self._allocate(n)

    def predict(
        self,
        observation: ArrayLike,
        state: Any = None,
        episode_start: ArrayLike | None = None,
        deterministic: bool = True,
    ) -> tuple[NDArray[np.float32], Any]:
        """One control step (Stable-Baselines3 signature).

        Args:
            observation: ``(obs_dim,)`` or ``(n_envs, obs_dim)``, laid out as ``observation_layout``.
            state: passed through unchanged (controllers keep their state internally, per env).
            episode_start: bool per env; where true, that env's state is re-initialised from this observation.
            deterministic: ignored (controllers are deterministic).

        Returns:
            ``(action, state)``: normalised currents in [-1, 1], float32, shape (2,) or (n_envs, 2).

        Raises:
            ValueError: wrong observation shape, non-finite observation values, bad ``episode_start``.
        """
        obs = np.array(observation, dtype=_F64)  # always a private copy: laws keep views of it
        if obs.ndim == 1:
            single = True
            obs = obs.reshape(1, -1)
        elif obs.ndim == 2:
            single = False
        else:
            raise ValueError(
                f"observation must have shape ({self.obs_dim},) or (n_envs, {self.obs_dim}); got {obs.shape}"
            )
        if obs.shape[1] != self.obs_dim or obs.shape[0] == 0:
            raise ValueError(
                f"observation must have shape ({self.obs_dim},) or (n_envs, {self.obs_dim}); got {obs.shape}"
            )
        if not math.isfinite(np.add.reduce(obs, axis=None)):
            bad = np.argwhere(~np.isfinite(obs))
            if bad.size:  # (the sum can also overflow on absurd but finite values; those pass here)
                names = {i: k for k, sl in self.observation_layout.items() for i in range(*sl.indices(self.obs_dim))}
                r, c = bad[0]
                raise ValueError(
                    f"observation contains non-finite values ({len(bad)} entries, first: env {r}, index {c} "
                    f"{names.get(int(c), '?')!r} = {obs[r, c]})"
                )
        n = obs.shape[0]
        if n != self._n:
            self.reset(n)
        if episode_start is not None:
            es = np.asarray(episode_start)
            if es.dtype != bool:
                if not np.issubdtype(es.dtype, np.number):
                    raise ValueError(f"episode_start must be booleans, got {episode_start!r}")
                es = es != 0
            if es.shape == () or es.shape == (n,):
                if es.any():
                    self._fresh |= es
                    self._any_fresh = True
            else:
                raise ValueError(f"episode_start must have shape ({n},) for a batch of {n}, got {es.shape}")
        if self._any_fresh:
            self._start(obs, self._fresh)
        action = self._act(obs)
        if self._any_fresh:
            self._fresh[:] = False
            self._any_fresh = False
        self._single = single
        return (action[0] if single else action), state

    # -- helpers for subclasses -----------------------------------------------------------------
    def _error(self, obs: NDArray, out: NDArray | None = None) -> NDArray:
        """``[e1, e2, e1', e2'] = [q, qd] - [q_d, qd_d]``, shape (n, 4)."""
        return np.subtract(obs[:, self._cx], obs[:, self._cr], out=out)

    @staticmethod
    def _clip_inplace(u: NDArray) -> NDArray[np.float32]:
        """Clip a normalised command to [-1, 1] in place; returns it as a float32 action."""
        np.maximum(u, -1.0, out=u)
        np.minimum(u, 1.0, out=u)
        return u.astype(np.float32)

    def _action(self, tau: NDArray) -> NDArray[np.float32]:
        """Normalised action ``clip(tau / tau_max, -1, 1)`` (float32)."""
        u = tau * self._inv_tau_max
        np.maximum(u, -1.0, out=u)
        np.minimum(u, 1.0, out=u)
        return u.astype(np.float32)

    def _saturate(self, tau: NDArray) -> tuple[NDArray[np.float32], NDArray, NDArray]:
        """Action (float32), the applied torque ``clip(tau, -tau_max, tau_max)`` and the saturation deficit
        ``delta = tau_applied - tau`` [N m], exactly zero where the current does not saturate."""
        applied = np.maximum(tau, -self.tau_max)
        np.minimum(applied, self.tau_max, out=applied)
        return (applied * self._inv_tau_max).astype(np.float32), applied, applied - tau

    # -- to implement -----------------------------------------------------------------------------
    def _allocate(self, n: int) -> None:
        """Allocate state arrays for ``n`` envs (values are set by :meth:`_start`)."""

    def _start(self, obs: NDArray, mask: NDArray[np.bool_]) -> None:
        """Initialise the state of the envs where ``mask`` is true from their observation ``obs[mask]``."""

    def _act(self, obs: NDArray) -> NDArray[np.float32]:  # pragma: no cover - abstract
        raise NotImplementedError


def check_cutoff(
    name: str, cutoff_hz: float, dt: float, why: str = "at or above it the filter does nothing; use None for no filter"
) -> None:
    """Raise ``ValueError`` unless ``cutoff_hz < 1 / (2 dt)`` [Hz], the Nyquist frequency of the control step ``dt``
    [s]; ``why`` says in the message what a frequency at or above it means (default: a low-pass cutoff, which then
    filters nothing)."""
    nyquist = 0.5 / dt
    if not cutoff_hz < nyquist:
        raise ValueError(
            f"{name} must be below the Nyquist frequency 1 / (2 dt) = {nyquist:g} Hz of the control step "
            f"({why}), got {float(cutoff_hz)!r}"
        )


class FiniteDifference:
    """Joint acceleration estimate ``(qd_k - qd_{k-1}) / dt`` [rad/s^2], optionally low-pass filtered.

    This is the acceleration during the previous control step (the step of the previous action). The
    first-order filter ``y_k = y_{k-1} + beta (x_k - y_{k-1})``, ``beta = 1 - exp(-2 pi f_c dt)``, has cutoff
    ``f_c`` [Hz] (None: no filter). At an episode start the estimate is zero (the controller's ``_fresh``
    mask tells which envs have no valid estimate in this step).
    """

    def __init__(self, dt: float, cutoff_hz: float | None) -> None:
        self.dt = dt
        self.inv_dt = 1.0 / dt
        if cutoff_hz is None:
            self.beta = 1.0
        else:
            fc = positive_scalar("accel_cutoff", cutoff_hz)
            check_cutoff("accel_cutoff", fc, dt)
            self.beta = 1.0 - math.exp(-2.0 * math.pi * fc * dt)
        self.prev = np.zeros((0, 2))
        self.value = np.zeros((0, 2))

    def allocate(self, n: int) -> None:
        self.prev = np.zeros((n, 2))
        self.value = np.zeros((n, 2))

    def start(self, qd: NDArray, mask: NDArray[np.bool_]) -> None:
        self.prev[mask] = qd[mask]
        self.value[mask] = 0.0

    def update(self, qd: NDArray) -> NDArray:
        """Feed ``qd`` of this step; returns the (filtered) acceleration estimate, shape (n, 2)."""
        raw = (qd - self.prev) * self.inv_dt
        if self.beta == 1.0:
            self.value = raw
        else:
            self.value += self.beta * (raw - self.value)
        self.prev[...] = qd
        return self.value

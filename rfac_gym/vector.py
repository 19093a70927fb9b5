"""``RFACArm2VectorEnv``: N ``RFAC-Arm2-v0`` arms stepping in lockstep, as one native Gymnasium vector env.

``gymnasium.make_vec("RFAC-Arm2-v0", num_envs=N, vectorization_mode="vector_entry_point", **kwargs)`` builds it
(after ``import rfac_gym``); :func:`to_sb3` adapts it to Stable-Baselines3's ``VecEnv`` API.

Design: :class:`~rfac_gym.env.RFACArm2Env` stays the only place the task is defined. The vector env builds one
``RFACArm2Env`` per arm (so every keyword is validated, and every trajectory table, disturbance function and noise
generator is built, by the single env's own code) and resets arms with the single env's own ``reset``. Arms with
the same reference (the same trajectory spec, link lengths and episode length: in a sweep, usually all the arms)
share one set of tables, which ``RFACArm2Env`` computes once and caches, and one slab of the vector env's per-step
table. The physics of all arms runs in one pymunk Space per group of arms with the same ``substeps``
(:class:`~rfac_gym.batch_sim.BatchArmSimulation`; usually one group): each arm's ``RFACArm2Env.sim`` (which the
single env builds only on first use, so never here) is a view of its arm in the batch
(:class:`~rfac_gym.batch_sim.BatchArm`), so the single env's reset rebuilds that arm there, and a control step
makes, per substep, one batched read of all angular velocities, the friction and joint torques of all arms in
numpy, one batched write of all torques and one ``cpSpaceStep`` for all arms (instead of one ``cpSpaceStep`` call,
with its per-call overhead, per arm). Everything else of the step is computed for the whole
batch with numpy too: action clipping, actuator dynamics, the divergence test (every 50 steps the pivot separations
from one batched read of the bodies' positions and angles, recomputed exactly near the limit), rewards, observation
and info assembly. That batched part mirrors ``RFACArm2Env.step`` line by line and ``tests/test_vector.py`` checks
it bitwise against single-env runs (``tests/test_batch_sim.py`` checks the batched physics against
``ArmSimulation``).

Per-arm Python work left in a step, and why: the disturbance functions ``tau_a(t)`` of the arms that have one
(a user callable cannot be batched; arms without one cost nothing); ``math.tanh`` per velocity of the arms with
Coulomb friction (numpy's tanh rounds differently from libm's, which the single env uses); and, once per block
of up to 128 steps per noisy arm, drawing that arm's sensor noise from its own generator (each arm keeps its
``np_random``; ``normal(size=(B, 4))`` gives the numbers of ``B`` successive ``normal(size=4)`` calls, so the
draws are prefetched, and the generator is put back in sync, its state restored and only the used draws redrawn,
before its arm resets and whenever ``envs``, ``get_attr``, ``set_attr``, ``call`` or ``render`` expose the
per-arm envs). Resets are per arm (the single env's ``reset`` and the arm's new bodies and joints in the batch).
"""

from __future__ import annotations

import functools
import inspect
import warnings
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_differing_spaces, batch_space
from numpy.typing import NDArray

from .actuator import BatchActuator
from .batch_sim import BatchArm, BatchArmSimulation
from .env import OBSERVATION_BOUNDS, ResetNeededError, RFACArm2Env
from .sim import ArmSimulation

__all__ = ["RFACArm2VectorEnv", "to_sb3", "COMMON_KEYWORDS"]

#: ``RFACArm2Env`` keywords that must be the same for every arm (the arms step in lockstep).
COMMON_KEYWORDS: tuple[str, ...] = ("dt", "render_mode")

_F64 = np.float64
#: Angle bound [rad] of the single env: measured angles saturate at it, an arm winding past it has diverged.
_Q_MAX = float(OBSERVATION_BOUNDS["q"])
#: Solver iterations of an ``ArmSimulation`` built by ``RFACArm2Env`` (its default)
_SIM_ITERATIONS: int = int(inspect.signature(ArmSimulation).parameters["iterations"].default)
#: Sensor-noise draws prefetched per arm and block (control steps; fewer when the episode ends sooner).
_NOISE_BLOCK = 128


class _Group(NamedTuple):
    """Arms sharing one pymunk space: the batch simulation and the vector-env rows of its arms (ascending)."""

    sim: BatchArmSimulation
    arms: NDArray[np.intp]


def _env_keywords() -> tuple[str, ...]:
    """The keywords ``RFACArm2Env`` accepts (read from its signature, so new keywords work here unchanged)."""
    return tuple(p for p in inspect.signature(RFACArm2Env.__init__).parameters if p != "self")


def _per_env_configs(
    num_envs: int | None, per_env: Sequence[Mapping[str, Any] | None] | Mapping[str, Sequence[Any]] | None, common: dict
) -> list[dict[str, Any]]:
    """One ``RFACArm2Env`` keyword dict per arm: ``common`` overridden by the arm's ``per_env`` entries."""
    valid = _env_keywords()
    rows: list[dict[str, Any]]
    if per_env is None:
        n = 1 if num_envs is None else num_envs
        rows = [{} for _ in range(n)]
    elif isinstance(per_env, Mapping):  # columnar: {keyword: [value of arm 0, value of arm 1, ...]}
        lengths = {}
        for key, values in per_env.items():
            if isinstance(values, (str, bytes)) or not isinstance(values, (Sequence, np.ndarray)):
                raise ValueError(f"per_env[{key!r}] must be a list with one value per env, got {type(values).__name__}")
            lengths[key] = len(values)
        n = num_envs if num_envs is not None else (next(iter(lengths.values())) if lengths else 1)
        bad = {k: v for k, v in lengths.items() if v != n}
        if bad:
            raise ValueError(f"per_env lists must have one value per env (num_envs={n}); got lengths {bad}")
        rows = [{k: per_env[k][i] for k in per_env} for i in range(n)]
    elif isinstance(per_env, Sequence) and not isinstance(per_env, (str, bytes)):  # rows: [{...}, {...}]
        rows = []
        for i, row in enumerate(per_env):
            if row is None:
                row = {}
            if not isinstance(row, Mapping):
                raise ValueError(f"per_env[{i}] must be a dict of RFACArm2Env keywords, got {type(row).__name__}")
            rows.append(dict(row))
        if num_envs is not None and len(rows) != num_envs:
            raise ValueError(f"per_env has {len(rows)} entries but num_envs={num_envs}; pass num_envs={len(rows)}")
    else:
        raise ValueError(
            "per_env must be a list of dicts (one per env) or a dict of lists (keyword -> one value per env), "
            f"got {type(per_env).__name__}"
        )
    if not rows:
        raise ValueError("num_envs must be >= 1")
    for where, keys in [("", common)] + [(f"per_env[{i}]", r) for i, r in enumerate(rows)]:
        unknown = sorted(set(keys) - set(valid))
        if unknown:
            raise TypeError(f"{where or 'RFACArm2VectorEnv'}: unknown keyword(s) {unknown}; valid: {list(valid)}")
        if where:
            fixed = sorted(set(keys) & set(COMMON_KEYWORDS))
            if fixed:
                raise ValueError(f"{where}: {fixed} must be common to all envs (lockstep); pass it once as a keyword")
    return [{**common, **row} for row in rows]


class RFACArm2VectorEnv(VectorEnv[NDArray[np.float32], NDArray[np.float32], NDArray[Any]]):
    """
    ## Description

    ``num_envs`` independent ``RFAC-Arm2-v0`` arms (see :class:`~rfac_gym.env.RFACArm2Env` for the plant, the
    task and every unit) stepping in lockstep with one common control step ``dt``. Each arm has its own scenario:
    trajectory, arm parameters, noise, disturbance, initial state, episode length, reward weights. Arm ``k`` of a
    lockstep run equals a single ``RFACArm2Env`` built with arm ``k``'s keywords and reset with seed ``s + k``
    (the vector env reuses that single env's tables and generator, builds its arm with the single env's own
    simulation code in a pymunk space shared by the arms, and mirrors its ``step``).

    ## Action Space

    ``Box(-1, 1, (num_envs, 2), float32)``: each row is one arm's normalised current command (as the single env;
    clipped, flagged in ``info["saturated"]``; a non-finite entry raises ``ValueError`` before any arm moves).

    ## Observation Space

    ``(num_envs, 13)`` float32, row ``k`` laid out as ``observation_layout`` (q [rad], qd [rad/s], q_d [rad],
    qd_d [rad/s], qdd_d [rad/s^2], t [s], phase [-]). ``single_observation_space`` is the single env's
    (``Box`` of shape (13,)); the batched space is ``batch_space`` of it, or ``batch_differing_spaces`` of the arms'
    spaces when the arms' bounds differ (``duration`` and ``max_speed`` set the bounds), in which case
    ``single_observation_space`` is arm 0's.

    ## Rewards

    Per arm, as the single env: ``r = -(w_ee |x - x_d|^2 + w_q |q - q_d|^2 + w_current |action|^2)``, float64
    array of shape (num_envs,).

    ## Starting State

    ``reset(seed=s)`` resets arm ``k`` exactly as ``RFACArm2Env.reset(seed=s + k)`` (a list of seeds gives one
    per arm; ``None`` continues each arm's generator). ``options={"reset_mask": mask}`` resets only the arms
    where the boolean ``mask`` (shape (num_envs,)) is true; the other rows of the returned observation are the
    last observations. Other options are passed to every reset arm.

    ## Episode End and Autoreset

    An arm is truncated as the single env truncates it (after its ``duration``, or early on divergence with
    ``info["diverged"]``), or after ``max_episode_steps`` steps if given (as ``gymnasium.wrappers.TimeLimit``);
    it never terminates. ``autoreset_mode`` (``metadata["autoreset_mode"]``) follows Gymnasium 1.x
    ``AutoresetMode``, exactly as ``SyncVectorEnv`` does:

    * ``NEXT_STEP`` (default): the step after an arm's episode ends resets that arm and ignores its action;
      that arm's row is the reset observation with reward 0, terminated and truncated False.
    * ``SAME_STEP``: the ending step resets the arm at once; the returned row is the reset observation and the
      last one is in ``info["final_obs"]`` (object array) with the last info in ``info["final_info"]``.
    * ``DISABLED``: no autoreset; call ``reset(options={"reset_mask": terminated | truncated})``.

    ## Info

    A dict of arrays with a leading env axis (Gymnasium's vector convention, as ``SyncVectorEnv`` builds it with
    ``VectorEnv._add_info``): every key of the single env's ``info`` (``t`` [s], ``q`` [rad], ``qd`` [rad/s],
    ``tau`` [N m], ``current`` [A], ``saturated``, ``ee`` [m], ``ee_d`` [m], ``ee_error`` [m], ``q_error`` [rad],
    ``phi`` [N m], ``tau_disturbance`` [N m], ``reward_ee``, ``reward_q``, ``reward_current``, ``diverged``),
    shape (num_envs,) or (num_envs, 2), and beside each key ``_key``, a boolean mask of the arms that have it (all
    true except on autoreset: a resetting arm has only the reset-info keys ``t, q, qd, ee, ee_d``).

    ## Arguments

    ``RFACArm2VectorEnv(num_envs=None, per_env=None, *, autoreset_mode=NEXT_STEP, max_episode_steps=None,
    **kwargs)``, or ``gymnasium.make_vec("RFAC-Arm2-v0", num_envs=N, vectorization_mode="vector_entry_point",
    per_env=..., **kwargs)``:

    * ``num_envs``: number of arms (default: ``len(per_env)``, or 1). ``make_vec`` always passes it (default
      1), so give it there whenever ``per_env`` is used.
    * ``**kwargs``: any ``RFACArm2Env`` keyword, common to every arm (``arm``, ``trajectory``, ``omega``,
      ``circle_center``, ``circle_radius``, ``elbow``, ``substeps``, ``duration``, ``start_xy``, ``initial_q``,
      ``initial_qd``, ``initial_noise``, ``q_noise_std``, ``qd_noise_std``, ``encoder_resolution``,
      ``disturbance``, ``w_ee``, ``w_q``, ``w_current``, ``max_speed``, ``max_joint_separation``,
      ``trajectory_speed``, ``action_delay``, ``current_bandwidth``, ``dt``, ``render_mode``), same units and
      defaults as the single env (each arm's input delay and current-loop lag run in the batch, per arm:
      :class:`rfac_gym.actuator.BatchActuator`).
    * ``per_env``: per-arm keywords overriding the common ones, either a list of ``num_envs`` dicts
      (``[{"omega": 2.0}, {"trajectory": "fourier", "arm": {"payload": 0.1}}]``; ``None`` or ``{}`` entries keep
      the common values), or a dict of lists, one value per arm (``{"omega": [2.0, 4.0], "q_noise_std": [0,
      1e-4]}``). Every key except ``dt`` and ``render_mode`` (:data:`COMMON_KEYWORDS`) may vary per arm,
      including callables (trajectory, disturbance) and ``substeps``.
    * ``autoreset_mode``: an ``AutoresetMode`` or its value (``"NextStep"``, ``"SameStep"``, ``"Disabled"``).
    * ``max_episode_steps``: optional ``TimeLimit``-style step limit for every arm (None: the arm's duration).

    ``render_mode`` may be None or ``"rgb_array"`` (``render()`` returns one frame per arm).

    ## Attributes (what controllers and oracles read)

    ``dt`` [s] (common), ``observation_layout`` (common), ``tau_max`` [N m] and ``i_max`` [A], arrays of shape
    (num_envs, 2), ``period`` [s] and ``model`` (``ArmModel``), ``arm`` (``ArmParams``), tuples with one entry per
    arm, ``n_steps`` and ``duration`` [s], arrays of shape (num_envs,). ``get_attr(name)`` / ``set_attr(name,
    values)`` / ``call(name)`` reach the per-arm ``RFACArm2Env`` objects as ``SyncVectorEnv``'s do (after
    ``set_attr`` the batch re-reads the arms' parameters), so ``policies.make(name, vec_env)`` reads the per-arm
    values as it reads an SB3 VecEnv's.
    ``envs`` is the tuple of per-arm ``RFACArm2Env`` objects (their state and noise generator are synchronised
    on access; their ``sim`` is a view of the arm in the batched pymunk space,
    :class:`~rfac_gym.batch_sim.BatchArm`); they hold the configuration and must not be stepped or reset
    directly. After ``set_attr`` of ``substeps`` (or of ``sim``) the batched spaces are rebuilt: each arm keeps
    its exact state (an arm given a new ``ArmSimulation`` starts from its ``joint_state()``).

    ## Version History

    * v0: initial version.
    """

    metadata: dict[str, Any] = {
        "render_modes": ["rgb_array"],
        "render_fps": RFACArm2Env.metadata["render_fps"],
        "autoreset_mode": AutoresetMode.NEXT_STEP,
    }

    def __init__(
        self,
        num_envs: int | None = None,
        per_env: Sequence[Mapping[str, Any] | None] | Mapping[str, Sequence[Any]] | None = None,
        *,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        max_episode_steps: int | None = None,
        **kwargs: Any,
    ) -> None:
        if num_envs is not None and not (isinstance(num_envs, (int, np.integer)) and num_envs >= 1):
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        mode = autoreset_mode if isinstance(autoreset_mode, AutoresetMode) else AutoresetMode(autoreset_mode)
        if max_episode_steps is not None and not (
            isinstance(max_episode_steps, (int, np.integer)) and max_episode_steps >= 1
        ):
            raise ValueError(f"max_episode_steps must be None or an integer >= 1, got {max_episode_steps!r}")
        if kwargs.get("render_mode") not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array' for a vector env, got {kwargs['render_mode']!r}")
        configs = _per_env_configs(None if num_envs is None else int(num_envs), per_env, dict(kwargs))
        envs = []
        for i, cfg in enumerate(configs):
            try:
                envs.append(RFACArm2Env(**cfg))
            except (ValueError, TypeError) as exc:
                raise type(exc)(f"env {i}: {exc}") from exc
        self._envs: tuple[RFACArm2Env, ...] = tuple(envs)
        self.configs: tuple[dict[str, Any], ...] = tuple(configs)
        self.num_envs = len(envs)
        self.autoreset_mode = mode
        self.max_episode_steps = None if max_episode_steps is None else int(max_episode_steps)
        self.metadata = {**type(self).metadata, "autoreset_mode": mode}
        self.render_mode = envs[0].render_mode
        self.observation_layout: dict[str, slice] = dict(envs[0].observation_layout)
        self.single_action_space = envs[0].action_space
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.single_observation_space = envs[0].observation_space
        spaces_ = [e.observation_space for e in envs]
        if all(s == spaces_[0] for s in spaces_):
            self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        else:
            self.observation_space = batch_differing_spaces(spaces_)
        n = self.num_envs
        self._arange = np.arange(n)
        self._all = list(range(n))
        self._state = np.zeros((n, 4))  # true (q1, q2, qd1, qd2) of every arm [rad, rad/s]
        self._k = np.zeros(n, dtype=np.int64)  # control steps since each arm's reset
        self._last_tau = np.zeros((n, 2))
        self._obs = np.zeros((n, gym.spaces.flatdim(envs[0].observation_space)), dtype=np.float32)
        self._autoreset = np.zeros(n, dtype=bool)
        self._needs_reset = True
        self._dirty = False  # per-arm RFACArm2Env objects lag behind the batch state
        self._groups: list[_Group] = []
        self._noise_slot = np.full(n, -1, dtype=np.intp)
        self._noise_saved: list[tuple[np.random.Generator, dict[str, Any]] | None] = []
        self._collect()

    # -- per-arm configuration, read from the single envs ----------------------------------------------
    def _collect(self) -> None:
        """(Re)read every per-arm parameter, table and object from the arms' ``RFACArm2Env`` objects."""
        envs = self._envs
        dts = {e.dt for e in envs}
        if len(dts) != 1:
            raise ValueError(f"all envs must share the control step dt (lockstep); got {sorted(dts)}")
        self.dt: float = envs[0].dt
        self.tau_max: NDArray[np.float64] = np.array([e.tau_max for e in envs], dtype=_F64)
        self.i_max: NDArray[np.float64] = np.array([e.i_max for e in envs], dtype=_F64)
        self.period: tuple[float | None, ...] = tuple(e.period for e in envs)
        self.model = tuple(e.model for e in envs)
        self.arm = tuple(e.arm for e in envs)
        self.n_steps: NDArray[np.int64] = np.array([e.n_steps for e in envs], dtype=np.int64)
        self.duration: NDArray[np.float64] = np.array([e.duration for e in envs], dtype=_F64)

        def col(name: str) -> NDArray[np.float64]:
            return np.array([float(getattr(e, name)) for e in envs], dtype=_F64)

        max_speed, q_std, qd_std = col("max_speed"), col("q_noise_std"), col("qd_noise_std")
        limit = self.n_steps if self.max_episode_steps is None else np.minimum(self.n_steps, self.max_episode_steps)
        bounds = np.stack([np.full(len(envs), _Q_MAX), np.full(len(envs), _Q_MAX), max_speed, max_speed], axis=1)
        #: per-arm parameters, one row per arm (``_step_arms`` takes the rows of the arms it steps)
        self._p: dict[str, NDArray[Any]] = {
            "tau_max": self.tau_max,
            "i_max": self.i_max,
            "links": np.array([[e.arm.l1, e.arm.l2] for e in envs], dtype=_F64),
            # reward weights, negated: r = (-w) * squared error, as RFACArm2Env's ``-self.w * err2``
            "neg_w": -np.stack([col("w_ee"), col("w_q"), col("w_current")], axis=1),
            "bounds": bounds,  # |q| <= angle bound, |qd| <= max_speed (divergence test, measurement clamp)
            "neg_bounds": -bounds,
            "max_joint_separation": col("max_joint_separation"),
            "noise_std": np.stack([q_std, q_std, qd_std, qd_std], axis=1),
            "encoder_resolution": col("encoder_resolution"),
            "limit": limit,  # truncation step: the episode's n_steps (or max_episode_steps, as TimeLimit)
        }
        self._noisy = (q_std > 0.0) | (qd_std > 0.0)
        self._noisy_pos = np.flatnonzero(self._noisy)
        self._encoded = self._p["encoder_resolution"] > 0.0
        self._encoded_pos = np.flatnonzero(self._encoded)
        # Per-step table, one row per control step k and reference (time-major: the rows of the references at
        # the same step are adjacent in memory): the observation's reference columns where observation_layout puts
        # them (q_d, qd_d, qdd_d, t = k dt, phase; the measured q, qd columns, NaN here, are filled per step) and
        # ee_d in the last two columns. Built from the single env's own tables (_ref, _phase_table, _ee_d_table);
        # arms holding the same table objects (RFACArm2Env caches them: arms that differ only in gains, weights,
        # noise, ... share them) and episode length share one reference, ``_slab[i]`` is arm i's. A reference of a
        # shorter episode is padded with NaN, never read. Row (k, u) is row ``k * n_refs + u`` of ``_rows``.
        lay = self.observation_layout
        n_obs = gym.spaces.flatdim(envs[0].observation_space)
        length = int(self.n_steps.max()) + 1
        slab_of: dict[tuple[int, int, int, int], int] = {}
        firsts: list[RFACArm2Env] = []
        slab = np.empty(self.num_envs, dtype=np.intp)
        for i, e in enumerate(envs):  # (the envs hold the tables, so their ids are unique while this runs)
            u = slab_of.setdefault((id(e._ref), id(e._phase_table), id(e._ee_d_table), int(e.n_steps)), len(firsts))
            if u == len(firsts):
                firsts.append(e)
            slab[i] = u
        n_refs = len(firsts)
        table = np.empty((length, n_refs, n_obs + 2))
        block = np.full((length, n_obs + 2), np.nan)  # one reference's rows, assembled contiguously
        block[:, lay["t"]] = (np.arange(length) * self.dt)[:, None]  # k * dt, as the single env computes it
        for u, e in enumerate(firsts):
            m = e.n_steps + 1
            ref = e._ref  # (m, 6): q_d, qd_d, qdd_d
            b = block[:m]
            b[:, lay["q_d"]] = ref[:, 0:2]
            b[:, lay["qd_d"]] = ref[:, 2:4]
            b[:, lay["qdd_d"]] = ref[:, 4:6]
            b[:, lay["phase"]] = e._phase_table
            b[:, n_obs : n_obs + 2] = e._ee_d_table
            table[:m, u] = b
            table[m:, u] = np.nan
        self._table = table
        self._rows = table.reshape(length * n_refs, n_obs + 2)
        self._slab = slab
        self._n_refs = n_refs
        self._n_obs = n_obs
        meas = np.r_[np.arange(*lay["q"].indices(n_obs)), np.arange(*lay["qd"].indices(n_obs))]
        self._c_meas: slice | NDArray[np.intp] = (
            slice(int(meas[0]), int(meas[-1]) + 1) if np.all(np.diff(meas) == 1) else meas
        )
        c_qd = range(*lay["q_d"].indices(n_obs))
        #: columns of q_d (joints 1, 2) and ee_d (x, y) in the table rows
        self._c_ref = (c_qd[0], c_qd[1], n_obs, n_obs + 1)
        self._c_t = int(lay["t"].indices(n_obs)[0])
        #: whether the pivot separation is checked after control step k (every 50 steps)
        self._check_at = np.arange(length + 1) % 50 == 0
        #: per arm: the disturbance function tau_a(t) [N m] or None
        self._dist_fns = [e._disturbance for e in envs]
        self._disturbed = np.array([fn is not None for fn in self._dist_fns])
        self._disturbed_pos = np.flatnonzero(self._disturbed)
        self._any_disturbed = bool(self._disturbed.any())
        self._build_physics()
        self._build_noise()
        # every arm's input delay and current-loop lag (None when no arm has one: the plain batched step)
        # (kept across a set_attr: the dynamics are fixed at construction, the state belongs to the episode)
        dynamics = [e.actuator_dynamics for e in envs]
        old = getattr(self, "_actuator", None)
        if old is None or old.dynamics != dynamics:
            actuator = BatchActuator(dynamics)
            self._actuator: BatchActuator | None = actuator if actuator.active else None

    # -- physics: the arms in one pymunk space per (substeps, iterations) ----------------------------------
    def _build_physics(self) -> None:
        """Put every arm's simulation into a :class:`~rfac_gym.batch_sim.BatchArmSimulation` (one per group of
        arms with the same ``substeps`` and solver iterations) and give each ``RFACArm2Env`` a view of its arm
        (:class:`~rfac_gym.batch_sim.BatchArm`) as its ``sim``, so the single env's own ``reset`` rebuilds the arm
        in the batch.

        Kept as it is when every arm is already in the right batch; else rebuilt: an arm already in a batch
        moves with its bodies and joints (its exact state and solver state; the new space's previous step is
        the old one's when the group's arms share it, so the warm start continues), an arm with its own
        ``ArmSimulation`` (a ``sim`` set with ``set_attr``, or one built by using it) starts from that simulation's
        ``joint_state()``, and an arm whose env has not built its simulation yet (at construction) is the new
        batch's arm as built, at rest at ``q = (0, 0)`` (what a new ``ArmSimulation`` holds).
        """
        envs = self._envs
        sims = [e._built_sim() for e in envs]  # None: not built yet (an arm at rest at q = (0, 0), as a new one is)
        keys = [(int(e.substeps), _SIM_ITERATIONS if s is None else int(s.iterations)) for e, s in zip(envs, sims)]
        if self._groups and all(
            isinstance(sims[i], BatchArm)
            and sims[i].batch is g.sim
            and sims[i].index == j
            and keys[i] == (g.sim.substeps, g.sim.iterations)
            for g in self._groups
            for j, i in enumerate(g.arms.tolist())
        ):
            return
        members: dict[tuple[int, int], list[int]] = {}
        for i, key in enumerate(keys):
            members.setdefault(key, []).append(i)
        n = self.num_envs
        groups = []
        self._arm_group = np.zeros(n, dtype=np.intp)
        self._arm_local = np.zeros(n, dtype=np.intp)
        for gi, ((substeps, iterations), arms) in enumerate(members.items()):
            previous = {s.batch.space.current_time_step for s in (sims[i] for i in arms) if isinstance(s, BatchArm)}
            warm = previous.pop() if len(previous) == 1 else 0.0
            params = [envs[i].arm if (s := sims[i]) is None else s.params for i in arms]
            batch = BatchArmSimulation(params, substeps, iterations, warm_dt=warm)
            for j, i in enumerate(arms):
                s = sims[i]
                if s is None:  # the new batch built it at rest at q = (0, 0), time 0: as a new ArmSimulation
                    envs[i].sim = batch.arm(j, model=envs[i].model)
                    continue
                if isinstance(s, BatchArm):
                    batch.adopt(j, s.batch, s.index)
                else:
                    q1, q2, w1, w2 = s.joint_state()
                    batch.reset_arm(j, (q1, q2), (w1, w2))
                    batch.time[j] = s.time
                envs[i].sim = batch.arm(j, model=s.model)
            groups.append(_Group(batch, np.array(arms, dtype=np.intp)))
            self._arm_group[arms] = gi
            self._arm_local[arms] = np.arange(len(arms))
        self._groups = groups
        self._one_space = len(groups) == 1  # then its arms are rows 0..n-1 in order

    def _physics(
        self, idx: NDArray[np.intp] | None, tau: NDArray[np.float64], dist: NDArray[np.float64] | None
    ) -> NDArray[np.float64]:
        """One control step of every arm's pymunk simulation; the new states ``(q1, q2, qd1, qd2)`` [rad, rad/s]
        of the arms ``idx`` (None: all), whose torques ``tau`` and disturbances ``dist`` [N m] are given.

        Every batch steps all of its arms: an arm outside ``idx`` (one that ``step`` resets right after) gets
        zero torque and is rebuilt by its reset."""
        dt = self.dt
        if self._one_space and idx is None:
            sim = self._groups[0].sim
            sim.step(tau, dt, dist)
            return sim.joint_states()
        n = self.num_envs
        if idx is None:
            tau_all, dist_all = tau, dist
        else:
            tau_all = np.zeros((n, 2))
            tau_all[idx] = tau
            dist_all = None
            if dist is not None:
                dist_all = np.zeros((n, 2))
                dist_all[idx] = dist
        states = np.empty((n, 4))
        for g in self._groups:
            g.sim.step(tau_all[g.arms], dt, None if dist_all is None else dist_all[g.arms])
            states[g.arms] = g.sim.joint_states()
        return states if idx is None else states[idx]

    def _separation_exceeds(self, arms: NDArray[np.intp], limit: NDArray[np.float64]) -> NDArray[np.bool_]:
        """``joint_separation() > limit`` [m] for the arms ``arms`` (numpy over each batch's bodies)."""
        if self._one_space:
            return self._groups[0].sim.separation_exceeds(arms, limit)
        out = np.zeros(len(arms), dtype=bool)
        group, local = self._arm_group[arms], self._arm_local[arms]
        for gi, g in enumerate(self._groups):
            mask = group == gi
            if mask.any():
                out[mask] = g.sim.separation_exceeds(local[mask], limit[mask])
        return out

    # -- sensor noise: each arm's own generator, prefetched in blocks ------------------------------------
    def _build_noise(self) -> None:
        """(Re)allocate the prefetch buffers of the noisy arms (every generator is in sync afterwards)."""
        self._sync_noise()
        m = len(self._noisy_pos)
        self._noise_slot = np.full(self.num_envs, -1, dtype=np.intp)
        self._noise_slot[self._noisy_pos] = np.arange(m)
        self._noise_buf = np.empty((m, _NOISE_BLOCK, 4))
        self._noise_next = np.zeros(m, dtype=np.intp)  # next unused row of each arm's block
        self._noise_end = np.zeros(m, dtype=np.intp)  # rows drawn into the block
        #: per slot: (the generator, its state before the block was drawn), None when it is in sync
        self._noise_saved = [None] * m

    def _noise_draws(self, arms: NDArray[np.intp], k1: NDArray[np.int64]) -> NDArray[np.float64]:
        """The next ``normal(size=4)`` draw of each noisy arm ``arms`` (at control step ``k1``), shape (len, 4).

        Equal to ``envs[i].np_random.normal(size=4)``: ``normal(size=(B, 4))`` yields the numbers of ``B``
        successive ``normal(size=4)`` calls, so each arm's draws are prefetched ``B`` at a time (at most the
        steps left in its episode) and handed out one row per step; the generator is put back in sync (its
        state before the block restored, the used rows redrawn) whenever anything else may use it."""
        slots = self._noise_slot[arms]
        nxt = self._noise_next[slots]
        empty = nxt >= self._noise_end[slots]
        if empty.any():
            limit = self._p["limit"]
            for s, i, k in zip(slots[empty].tolist(), arms[empty].tolist(), k1[empty].tolist()):
                rng = self._envs[i].np_random
                size = int(min(_NOISE_BLOCK, max(1, limit[i] - k + 1)))  # this draw and the episode's later ones
                self._noise_saved[s] = (rng, rng.bit_generator.state)
                self._noise_buf[s, :size] = rng.normal(size=(size, 4))
                self._noise_next[s], self._noise_end[s] = 0, size
            nxt = self._noise_next[slots]
        self._noise_next[slots] = nxt + 1
        return self._noise_buf[slots, nxt]

    def _sync_noise(self, arms: Sequence[int] | None = None) -> None:
        """Put the generators of ``arms`` (None: all) back in sync: as if only the used draws were made."""
        saved = self._noise_saved
        slots = range(len(saved)) if arms is None else [int(self._noise_slot[i]) for i in arms]
        for s in slots:
            if s < 0 or saved[s] is None:
                continue
            rng, state = saved[s]  # type: ignore[misc]
            used = int(self._noise_next[s])
            if used < int(self._noise_end[s]):
                rng.bit_generator.state = state
                if used:
                    rng.normal(size=(used, 4))
            saved[s] = None
            self._noise_next[s] = self._noise_end[s] = 0

    def _sync(self) -> None:
        """Write the batch state back into the arms' ``RFACArm2Env`` objects (for render, get_attr, call) and put
        their generators in sync (the unused prefetched noise draws are given back)."""
        self._sync_noise()
        self._sync_state()

    def _sync_state(self) -> None:
        """Write the batch state (step count, state, last torque, ended flag) into the ``RFACArm2Env`` objects."""
        if not self._dirty:
            return
        for i, e in enumerate(self._envs):
            e._k = int(self._k[i])
            e._state = tuple(self._state[i].tolist())
            e._last_tau = tuple(self._last_tau[i].tolist())
            e._needs_reset = bool(self._autoreset[i])  # an ended, not yet reset arm
        self._dirty = False

    @property
    def envs(self) -> tuple[RFACArm2Env, ...]:
        """The per-arm ``RFACArm2Env`` objects (synchronised with the batch; do not step or reset them)."""
        self._sync()
        return self._envs

    # -- Gymnasium API -------------------------------------------------------------------------------
    def reset(
        self,
        *,
        seed: int | Sequence[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """Reset every arm (or those of ``options["reset_mask"]``); arm ``k`` gets seed ``seed + k``."""
        n = self.num_envs
        if seed is None:
            seeds: list[int | None] = [None] * n
        elif isinstance(seed, (int, np.integer)):
            super().reset(seed=int(seed))
            seeds = [int(seed) + i for i in range(n)]
        else:
            seeds = list(seed)
            if len(seeds) != n:
                raise ValueError(f"a list of seeds must have one seed per env (num_envs={n}), got {len(seeds)}")
        options = dict(options) if options is not None else {}
        if "reset_mask" in options:
            mask = options.pop("reset_mask")
            if not isinstance(mask, np.ndarray) or mask.dtype != np.bool_ or mask.shape != (n,):
                raise ValueError(f"options['reset_mask'] must be a bool numpy array of shape ({n},), got {mask!r}")
            if not mask.any():
                raise ValueError("options['reset_mask'] must contain at least one True value")
            arms = np.flatnonzero(mask).tolist()
        else:
            arms = self._all
        if self._needs_reset and len(arms) != n:
            raise ResetNeededError("the first reset must reset every env (no reset_mask)")
        self._sync_state()  # (each reset arm's generator is synchronised by _reset_arm)
        infos: dict[str, Any] = {}
        obs = self._obs.copy()
        for i in arms:
            infos = self._reset_arm(i, obs, infos, seed=seeds[i], options=options or None)
        self._obs = obs
        self._needs_reset = False
        return obs.copy(), infos

    def _reset_arm(
        self, i: int, obs: NDArray[np.float32], infos: dict[str, Any], seed: int | None, options: Any = None
    ) -> dict[str, Any]:
        """Reset arm ``i`` with the single env's own ``reset``; writes its row of ``obs`` and adds its info.

        (Its generator is put in sync first; its ``sim``, a view of the batch, rebuilds the arm in the batch.)"""
        self._sync_noise((i,))
        e = self._envs[i]
        o, info = e.reset(seed=seed, options=options)
        obs[i] = o
        self._state[i, 0:2] = info["q"]
        self._state[i, 2:4] = info["qd"]
        self._k[i] = 0
        self._last_tau[i] = 0.0
        if self._actuator is not None:
            self._actuator.reset(i)
        self._autoreset[i] = False
        return self._add_info(infos, info, i)

    def step(
        self, actions: Any
    ) -> tuple[NDArray[np.float32], NDArray[np.float64], NDArray[np.bool_], NDArray[np.bool_], dict[str, Any]]:
        """Step every arm with its row of ``actions`` (shape (num_envs, 2)); see the class docstring."""
        if self._needs_reset:
            raise ResetNeededError("cannot call step() before reset(): call reset() first")
        n = self.num_envs
        arr = np.asarray(actions)
        if arr.shape != (n, 2) or arr.dtype.kind not in "fiu":  # as RFACArm2Env.step: real numbers only
            raise ValueError(
                f"actions must be real numbers of shape ({n}, 2) (one row per env), got shape {arr.shape} "
                f"and dtype {arr.dtype}"
            )
        a = arr.astype(_F64)  # a private copy
        if not np.isfinite(a).all():
            bad = np.argwhere(~np.isfinite(a))[0]
            raise ValueError(f"actions must be finite; env {bad[0]} has {a[bad[0]]!r}")
        mode = self.autoreset_mode
        resetting = self._autoreset if mode == AutoresetMode.NEXT_STEP else None
        if mode == AutoresetMode.DISABLED and self._autoreset.any():
            raise ResetNeededError(
                f"envs {np.flatnonzero(self._autoreset).tolist()} ended their episode and autoreset is disabled; "
                "call reset(options={'reset_mask': terminated | truncated}) first"
            )
        self._dirty = True
        if resetting is None or not resetting.any():
            obs, reward, truncated, info = self._step_arms(None, a)
            terminated = np.zeros(n, dtype=bool)
            keys = list(info)
            for key, mask in zip(keys, np.ones((len(keys), n), dtype=bool)):
                info["_" + key] = mask
        else:  # NEXT_STEP with some arms ending last step: those reset, the others step
            stepping = ~resetting
            obs = self._obs.copy()
            reward = np.zeros(n)
            truncated = np.zeros(n, dtype=bool)
            terminated = np.zeros(n, dtype=bool)
            info = {}
            if stepping.any():
                idx = np.flatnonzero(stepping)
                o, r, tr, inf = self._step_arms(idx, a[idx])
                obs[idx], reward[idx], truncated[idx] = o, r, tr
                for key, v in inf.items():
                    full = np.zeros((n,) + v.shape[1:], dtype=v.dtype)
                    full[idx] = v
                    info[key], info["_" + key] = full, stepping.copy()
            for i in np.flatnonzero(resetting).tolist():
                info = self._reset_arm(i, obs, info, seed=None)
        if mode == AutoresetMode.SAME_STEP:
            done = terminated | truncated
            if done.any():
                step_keys = [key for key in info if not key.startswith("_")]
                for i in np.flatnonzero(done).tolist():
                    arm_info = {key: _item(info[key], i) for key in step_keys}
                    # As SyncVectorEnv: the final observation and info, then the reset arm's own reset info only.
                    info = self._add_info(info, {"final_obs": obs[i].copy(), "final_info": arm_info}, i)
                    for key in step_keys:
                        info[key][i] = 0
                        info["_" + key][i] = False
                    info = self._reset_arm(i, obs, info, seed=None)
                for key in step_keys:  # a key no arm has any more is absent, as in SyncVectorEnv
                    if not info["_" + key].any():
                        del info[key], info["_" + key]
        else:
            self._autoreset = terminated | truncated
        self._obs = obs
        return obs.copy(), reward, terminated, truncated, info

    def _step_arms(
        self, idx: NDArray[np.intp] | None, a: NDArray[np.float64]
    ) -> tuple[NDArray[np.float32], NDArray[np.float64], NDArray[np.bool_], dict[str, Any]]:
        """One control step of the arms ``idx`` (None: all), mirroring ``RFACArm2Env.step`` for a batch.

        Every float operation is the single env's, in the same order (so the results are bitwise equal where
        numpy's cos/sin are libm's). ``a`` is a private float64 copy of the actions. Returns the observations,
        rewards, truncations and the info arrays of those arms.
        """
        if idx is None:
            p, k, old, rows = self._p, self._k, self._state, self._arange
            noisy, encoded, disturbed = self._noisy_pos, self._encoded_pos, self._disturbed_pos
        else:
            p = {key: v[idx] for key, v in self._p.items()}
            k, old, rows = self._k[idx], self._state[idx], idx
            noisy, encoded = np.flatnonzero(self._noisy[idx]), np.flatnonzero(self._encoded[idx])
            disturbed = np.flatnonzero(self._disturbed[idx])
        n, dt = len(rows), self.dt
        # action: saturation flag, clip to [-1, 1], torque
        saturated = np.abs(a) >= 1.0
        np.maximum(a, -1.0, out=a)
        np.minimum(a, 1.0, out=a)
        # the applied current [fraction of i_max]: the clipped command, or after each arm's delay and lag
        applied = a if self._actuator is None else self._actuator.apply(rows, k, a)
        tau = applied * p["tau_max"]
        # disturbance: the single env's function at t = k dt, called per arm that has one (a user callable)
        dist = np.zeros((n, 2))
        if disturbed.size:
            fns = self._dist_fns
            for j, t in zip(disturbed.tolist(), (k[disturbed] * dt).tolist()):
                dist[j] = fns[int(rows[j])](t)  # type: ignore[misc]
        # physics: every arm of a pymunk space in one batched step (rfac_gym.batch_sim)
        new = self._physics(idx, tau, dist if disturbed.size else None)  # (n, 4): q1, q2, qd1, qd2
        k1 = k + 1
        # divergence: a non-finite state, a speed beyond max_speed, an angle beyond the bound, and every 50 steps
        # the pivot separation; a diverged arm keeps its last good state. Fast path: every |value| within its
        # bound (so finite, and so is their sum).
        any_div = not bool((np.abs(new) <= p["bounds"]).all())
        if any_div:
            with np.errstate(invalid="ignore", over="ignore"):
                diverged = ~np.isfinite(new[:, 0] + new[:, 1] + new[:, 2] + new[:, 3])
                diverged |= (np.abs(new) > p["bounds"]).any(axis=1)
        else:
            diverged = np.zeros(n, dtype=bool)
        check = self._check_at[k1]  # k1 % 50 == 0
        if check.any():
            js = np.flatnonzero(check & ~diverged)
            if js.size:
                exceed = self._separation_exceeds(rows[js], p["max_joint_separation"][js])
                if exceed.any():
                    diverged[js[exceed]] = any_div = True
        if any_div:
            new[diverged] = old[diverged]
        # (below, the (n, 2) quantities are computed column by column or component-major: numpy then runs each
        # operation as one loop over the arms, rather than n loops of 2; the float operations are the same)
        q1, q2, w1, w2 = new[:, 0], new[:, 1], new[:, 2], new[:, 3]
        phi = np.empty((n, 2))  # tau - (qd - qd_old) / dt
        np.subtract(w1, old[:, 2], out=phi[:, 0])
        np.subtract(w2, old[:, 3], out=phi[:, 1])
        phi *= 1.0 / dt
        np.subtract(tau, phi, out=phi)
        # (n, n_obs + 2): the observation's reference columns and ee_d of each arm's step k1 (a new array)
        if self._n_refs == 1:
            ref = self._rows.take(k1, axis=0)
        else:
            ref = self._rows.take(k1 * self._n_refs + (self._slab if idx is None else self._slab[idx]), axis=0)
        n_obs = self._n_obs
        c_q1, c_q2, c_x, c_y = self._c_ref
        # end effector: l1 cos q1 + l2 cos(q1 + q2), l1 sin q1 + l2 sin(q1 + q2); ang and trig component-major
        ang = np.empty((2, n))
        ang[0] = q1
        np.add(q2, q1, out=ang[1])
        trig = np.empty((2, 2, n))
        np.cos(ang, out=trig[0])
        np.sin(ang, out=trig[1])
        links = p["links"]
        trig[:, 0] *= links[:, 0]
        trig[:, 1] *= links[:, 1]
        ee = trig[:, 0] + trig[:, 1]  # (2, n): x, y
        # errors x - x_d, q - q_d and the action, component-major (3, 2, n); their squares and the reward terms
        err = np.empty((3, 2, n))
        np.subtract(ee[0], ref[:, c_x], out=err[0, 0])
        np.subtract(ee[1], ref[:, c_y], out=err[0, 1])
        np.subtract(q1, ref[:, c_q1], out=err[1, 0])
        np.subtract(q2, ref[:, c_q2], out=err[1, 1])
        err[2, 0] = a[:, 0]
        err[2, 1] = a[:, 1]
        sq = err * err
        err2 = sq[:, 0] + sq[:, 1]  # (3, n): |x - x_d|^2, |q - q_d|^2, |action|^2
        terms = err2 * p["neg_w"].T  # reward_ee, reward_q, reward_current
        reward = terms[0] + terms[1] + terms[2]
        truncated = k1 >= p["limit"]
        if any_div:
            truncated |= diverged
        # batch state (copied in: the arrays returned below are the caller's)
        if idx is None:
            self._state[...] = new
            self._k = k1
            self._last_tau[...] = tau
        else:
            self._state[idx] = new
            self._k[idx] = k1
            self._last_tau[idx] = tau
        info = {
            "t": ref[:, self._c_t].copy(),
            "q": new[:, 0:2],
            "qd": new[:, 2:4],
            "tau": tau,
            "current": applied * p["i_max"],
            "saturated": saturated,
            "ee": ee.T,
            "ee_d": ref[:, n_obs:],
            "ee_error": np.sqrt(err2[0]),
            "q_error": err[1].T,
            "phi": phi,
            "tau_disturbance": dist,
            "reward_ee": terms[0],
            "reward_q": terms[1],
            "reward_current": terms[2],
            "diverged": diverged,
        }
        # observation (RFACArm2Env._observe): the arm's own noise draws, quantisation, then the measurements
        # saturate at the observation bounds
        x = new.copy()
        if noisy.size:
            draws = self._noise_draws(rows[noisy], k1[noisy])  # each arm's own generator, prefetched
            x[noisy] += p["noise_std"][noisy] * draws
        if encoded.size:
            res = p["encoder_resolution"][encoded, None]
            x[encoded, 0:2] = res * np.floor(x[encoded, 0:2] / res + 0.5)
        np.minimum(x, p["bounds"], out=x)
        np.maximum(x, p["neg_bounds"], out=x)
        ref[:, self._c_meas] = x
        return ref[:, :n_obs].astype(np.float32), reward, truncated, info

    # -- per-arm access (as SyncVectorEnv) -----------------------------------------------------------
    def get_attr(self, name: str) -> tuple[Any, ...]:
        """Attribute ``name`` of every arm's ``RFACArm2Env`` (e.g. ``tau_max``, ``period``, ``model``)."""
        return tuple(getattr(e, name) for e in self.envs)

    def set_attr(self, name: str, values: list[Any] | tuple[Any, ...] | Any) -> None:
        """Set ``name`` on every arm (a list/tuple: one value per arm); the batch then re-reads the arms."""
        if not isinstance(values, (list, tuple)):
            values = [values] * self.num_envs
        if len(values) != self.num_envs:
            raise ValueError(f"values must have one entry per env (num_envs={self.num_envs}), got {len(values)}")
        for e, v in zip(self.envs, values):
            setattr(e, name, v)
        self._collect()

    def call(self, name: str, *args: Any, **kwargs: Any) -> tuple[Any, ...]:
        """Call method ``name`` of every arm (or read the attribute); ``reset`` and ``step`` are refused."""
        if name in ("reset", "step"):
            raise ValueError(f"call({name!r}) would break the lockstep; use the vector env's own {name}()")
        results = []
        for e in self.envs:
            fn = getattr(e, name)
            results.append(fn(*args, **kwargs) if callable(fn) else fn)
        return tuple(results)

    def render(self) -> tuple[Any, ...] | None:
        """One frame per arm (``render_mode="rgb_array"``: 400x400x3 uint8 arrays)."""
        return tuple(e.render() for e in self.envs)

    def close_extras(self, **kwargs: Any) -> None:
        for e in self._envs:
            e.close()
        for g in self._groups:
            g.sim.close()


def _item(value: Any, i: int) -> Any:
    """Entry ``i`` of a batched info value, typed as the single env's (Python scalar or array copy)."""
    if isinstance(value, dict):
        return {k: _item(v, i) for k, v in value.items() if not k.startswith("_")}
    v = value[i]
    if isinstance(v, np.ndarray):
        return v.copy()
    return v.item() if isinstance(v, np.generic) else v


def _info_list(info: dict[str, Any], n: int, skip: tuple[str, ...] = ()) -> list[dict[str, Any]]:
    """Gymnasium's dict-of-arrays info -> one dict per env (only the keys each env has, per the ``_key`` masks)."""
    out: list[dict[str, Any]] = [{} for _ in range(n)]
    for key, value in info.items():
        if key.startswith("_") or key in skip:
            continue
        mask = info.get("_" + key)
        for i in range(n) if mask is None else np.flatnonzero(mask).tolist():
            out[i][key] = _item(value, i)
    return out


def to_sb3(venv: VectorEnv) -> Any:
    """A Stable-Baselines3 ``VecEnv`` view of a Gymnasium vector env (e.g. :class:`RFACArm2VectorEnv`).

    The adapter follows SB3's conventions as ``DummyVecEnv`` does with single envs: ``reset()`` returns the
    observations (seeds from ``seed()``, options from ``set_options()``), ``step_wait`` returns float32 rewards,
    ``dones = terminated | truncated`` and one info dict per env with ``"TimeLimit.truncated"``, and an ended env
    is reset at once, its last observation in ``info["terminal_observation"]`` and its reset info in
    ``reset_infos``. A NEXT_STEP or DISABLED vector env is reset with ``options={"reset_mask": dones}``; a
    SAME_STEP one has already reset (its ``final_obs`` / ``final_info`` are used).
    ``get_attr`` / ``set_attr`` / ``env_method`` reach the per-arm envs, so ``policies.make(name, adapter)`` works.
    Stable-Baselines3 is imported on the first call.
    """
    return _sb3_adapter_class()(venv)


@functools.cache
def _sb3_adapter_class() -> type[Any]:
    from stable_baselines3.common.env_util import is_wrapped
    from stable_baselines3.common.vec_env import VecEnv

    class RFACArm2SB3VecEnv(VecEnv):
        """SB3 ``VecEnv`` adapter of a Gymnasium vector env (see :func:`rfac_gym.vector.to_sb3`)."""

        def __init__(self, venv: VectorEnv) -> None:
            self.venv: Any = venv  # a Gymnasium VectorEnv with get_attr / set_attr (and envs for env_method)
            self._actions: Any = None
            super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)

        def _sub_envs(self, indices: Any) -> list[Any]:
            envs = self.venv.unwrapped.envs
            return [envs[i] for i in self._get_indices(indices)]

        def reset(self) -> NDArray[np.float32]:
            seeds = self._seeds
            opts = self._options
            options: dict[str, Any] | None = None
            if any(opts):
                if any(o != opts[0] for o in opts):
                    raise ValueError("this adapter passes one options dict to every env; got different ones")
                options = dict(opts[0])
            seed = None if all(s is None for s in seeds) else list(seeds)
            obs, info = self.venv.reset(seed=seed, options=options)
            self.reset_infos = _info_list(info, self.num_envs)
            self._reset_seeds()
            self._reset_options()
            return obs

        def step_async(self, actions: NDArray[Any]) -> None:
            self._actions = actions

        def step_wait(self) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.bool_], list[dict]]:
            obs, rew, term, trunc, info = self.venv.step(self._actions)
            n = self.num_envs
            dones = np.logical_or(term, trunc)
            same_step = self.venv.metadata.get("autoreset_mode") == AutoresetMode.SAME_STEP
            infos = _info_list(info, n, skip=("final_obs", "final_info"))
            done_idx = np.flatnonzero(dones).tolist()
            if same_step:
                for i in done_idx:
                    self.reset_infos[i] = infos[i]
                    infos[i] = _item(info["final_info"], i)
                    infos[i]["terminal_observation"] = info["final_obs"][i]
            elif done_idx:
                for i in done_idx:
                    infos[i]["terminal_observation"] = obs[i].copy()
                obs, reset_info = self.venv.reset(options={"reset_mask": dones})
                reset_list = _info_list(reset_info, n)
                for i in done_idx:
                    self.reset_infos[i] = reset_list[i]
            for i in range(n):
                infos[i]["TimeLimit.truncated"] = bool(trunc[i] and not term[i])
            return obs, rew.astype(np.float32), dones, infos

        def close(self) -> None:
            self.venv.close()

        def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
            values = self.venv.get_attr(attr_name)
            return [values[i] for i in self._get_indices(indices)]

        def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
            values = list(self.venv.get_attr(attr_name))
            for i in self._get_indices(indices):
                values[i] = value
            self.venv.set_attr(attr_name, values)

        def env_method(self, method_name: str, *method_args: Any, indices: Any = None, **method_kwargs: Any) -> list:
            if method_name in ("reset", "step"):
                raise ValueError(f"env_method({method_name!r}) would break the lockstep of the vector env")
            return [getattr(e, method_name)(*method_args, **method_kwargs) for e in self._sub_envs(indices)]

        def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: Any = None) -> list[bool]:
            return [is_wrapped(e, wrapper_class) for e in self._sub_envs(indices)]

        def get_images(self) -> Sequence[NDArray[Any] | None]:
            if self.render_mode != "rgb_array":
                warnings.warn(
                    f"The render mode is {self.render_mode}, but this method assumes it is `rgb_array` to obtain images.",
                    stacklevel=2,
                )
                return [None] * self.num_envs
            return list(self.venv.render() or [])

    return RFACArm2SB3VecEnv

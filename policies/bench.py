"""Per-step cost of every controller, and the paper-scenario tracking check.

``python -m policies.bench`` prints microseconds per ``predict`` per env at n_envs = 1 and 64 (the numbers of
:func:`benchmark_predict`, which ``rfac-bench perf`` calls). ``python -m policies.bench --tracking`` runs every
controller for one episode of the paper's scenario (circle at 4 rad/s, 10 s at 1 kHz, from rest at (0.5, 0) m) and
prints the post-transient RMS Cartesian error and the model mismatches (:func:`tracking_table`).

Timing uses pre-generated observations near the paper's circle (the env is not stepped, so the numbers are the
controller alone, including observation checking and conversion) and reports the best of ``repeats`` runs.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import numpy as np

from rfac_gym.model import ArmParams

from . import make
from .registry import get_class
from .registry import names as registered_names

__all__ = [
    "vector_steps_per_second",
    "benchmark_predict",
    "tracking_table",
    "TRACKING_CONFIGS",
    "nominal_arm",
    "main",
]


def nominal_arm(arm: ArmParams | None = None) -> ArmParams:
    """The imperfect nominal model of the tracking check: link-2 mass +30 %, hub inertias -20 % / +20 %,
    viscous friction x10 (of ``arm``, default the default arm)."""
    a = arm if arm is not None else ArmParams()
    return a.replace(
        m2=1.3 * a.m2,
        rotor_inertia1=0.8 * a.rotor_inertia1,
        rotor_inertia2=1.2 * a.rotor_inertia2,
        viscous1=10 * a.viscous1 + 1e-3,
        viscous2=10 * a.viscous2 + 1e-3,
    )


def _make_env(**kwargs: Any) -> Any:
    import gymnasium

    import rfac_gym  # noqa: F401  (registers RFAC-Arm2-v0)

    return gymnasium.make("RFAC-Arm2-v0", **kwargs)


def _observations(env: Any, steps: int, n: int, seed: int = 0) -> np.ndarray:
    """(steps, n, obs_dim) float32 observations: the reference along the circle plus small tracking errors."""
    u = env.unwrapped
    lay = u.observation_layout
    dim = env.observation_space.shape[0]
    rng = np.random.default_rng(seed)
    t = np.arange(steps) * u.dt
    obs = np.zeros((steps, n, dim), dtype=np.float32)
    from rfac_gym.trajectories import evaluate_trajectory

    q_d, qd_d, qdd_d = evaluate_trajectory(u.trajectory, t)
    for name, val in (("q_d", q_d), ("qd_d", qd_d), ("qdd_d", qdd_d)):
        obs[:, :, lay[name]] = val[:, None, :]
    obs[:, :, lay["q"]] = q_d[:, None, :] + 1e-3 * rng.standard_normal((steps, n, 2))
    obs[:, :, lay["qd"]] = qd_d[:, None, :] + 1e-2 * rng.standard_normal((steps, n, 2))
    if "t" in lay:
        obs[:, :, lay["t"]] = t[:, None, None]
    if "phase" in lay and u.period:
        w = 2 * math.pi / u.period
        obs[:, :, lay["phase"]] = np.stack([np.sin(w * t), np.cos(w * t)], -1)[:, None, :]
    return obs


def benchmark_predict(
    names: Sequence[str] | None = None,
    n_envs: Iterable[int] = (1, 64),
    steps: int = 2000,
    repeats: int = 3,
    env: Any = None,
    controller_kwargs: dict[str, dict[str, Any]] | None = None,
) -> dict[str, dict[int, float]]:
    """Microseconds per ``predict`` call per env, for each controller and batch size.

    Args:
        names: controller names or ``module:Class`` (default every registered law, :func:`policies.names`).
        n_envs: batch sizes.
        steps: predict calls per measurement (each on a new observation).
        repeats: measurements per case; the best (lowest) is reported.
        env: the env the controllers are built for (default ``gymnasium.make("RFAC-Arm2-v0")``).
        controller_kwargs: name -> keywords, over each class's ``bench_kwargs`` (e.g. ``{"rfac": {"order": 2}}``).

    Returns:
        ``{name: {n: us_per_predict_per_env}}``; the cost of one call is ``n * value``.
    """
    names = list(registered_names() if names is None else names)
    classes = {n: get_class(n) for n in names}  # an unknown name: ValueError listing the valid ones
    sizes = [int(n) for n in n_envs]
    if not sizes or min(sizes) < 1:
        raise ValueError(f"n_envs must be positive batch sizes, got {n_envs!r}")
    if steps < 1 or repeats < 1:
        raise ValueError(f"steps and repeats must be >= 1, got {steps}, {repeats}")
    env = env if env is not None else _make_env()
    obs_by_n = {n: _observations(env, steps, n) for n in sizes}
    out: dict[str, dict[int, float]] = {}
    for name in names:
        out[name] = {}
        for n in sizes:
            kw = {**classes[name].bench_kwargs, **(controller_kwargs or {}).get(name, {})}
            ctrl = make(name, env, **kw)
            obs = obs_by_n[n]
            ctrl.predict(obs[0])  # allocate state
            best = math.inf
            for _ in range(repeats):
                ctrl.reset()
                t0 = time.perf_counter()
                for k in range(steps):
                    ctrl.predict(obs[k])
                best = min(best, time.perf_counter() - t0)
            out[name][n] = 1e6 * best / (steps * n)
    return out


#: (label, controller name, keywords) of the tracking check; "nominal" stands for :func:`nominal_arm`.
TRACKING_CONFIGS: tuple[tuple[str, str, dict[str, Any]], ...] = (
    ("pd", "pd", {}),
    ("ctc (oracle)", "ctc", {"model": "true"}),
    ("ctc (nominal)", "ctc", {"model": "nominal"}),
    ("regressor (nominal)", "regressor", {"model": "nominal"}),
    ("regressor (nominal, paper P2=I)", "regressor", {"model": "nominal", "p2": 1.0}),
    ("slotine-li (from zero)", "slotine-li", {}),
    ("slotine-li (nominal)", "slotine-li", {"model": "nominal"}),
    ("slotine-li (kd=100,75)", "slotine-li", {"kd": (100.0, 75.0)}),
    ("fat (huang)", "fat", {}),
    ("fat (kai, eq. 18)", "fat", {"variant": "kai"}),
    ("rfac m=1 (a=80)", "rfac", {}),
    ("rfac m=1 acceleration", "rfac", {"realisation": "acceleration"}),
    ("rfac m=2 (a=50)", "rfac", {"order": 2}),
    ("rfac m=3 (a=50)", "rfac", {"order": 3}),
    ("tdc", "tdc", {}),
    ("adrc", "adrc", {}),
)


def _rms(x: np.ndarray) -> float:
    x = np.asarray(x, dtype=np.float64)
    return float(np.sqrt(np.mean(x * x))) if x.size else float("nan")


def tracking_table(
    configs: Sequence[tuple[str, str, dict[str, Any]]] = TRACKING_CONFIGS, t_transient: float = 2.0, **env_kwargs: Any
) -> list[dict[str, Any]]:
    """One episode per controller on ``RFAC-Arm2-v0`` (default: the paper's scenario).

    For each row: ``rms_mm`` / ``max_mm`` Cartesian error after ``t_transient`` [s]; ``phi_tilde`` = RMS over both
    joints of ``phi_hat - info["phi"]`` [N m] in [0.5, 1.5] s (``early``) and after ``t_transient`` (``late``); the
    paper's Fig. 8 mismatch ``model_term - reference_model_term(true)`` (``fig8_*``, for laws with a parametric model
    term; for the others it is ``phi_tilde``); ``saturated_until`` [s], the last step with a saturated current;
    ``diverged``.
    """
    rows = []
    for label, name, kw in configs:
        env = _make_env(**env_kwargs)
        true = env.unwrapped.model
        kwargs = {k: (nominal_arm(env.unwrapped.arm) if v == "nominal" else v) for k, v in kw.items()}
        ctrl = make(name, env, **kwargs)
        obs, _ = env.reset(seed=0)
        n = env.unwrapped.n_steps
        t = np.zeros(n)
        ee = np.zeros(n)
        phit = np.full((n, 2), np.nan)
        fig8 = np.full((n, 2), np.nan)
        sat_last = 0.0
        diverged = False
        k = -1
        for k in range(n):
            a, _ = ctrl.predict(obs)
            obs, _, terminated, truncated, info = env.step(a)
            t[k], ee[k] = info["t"], info["ee_error"]
            phit[k] = ctrl.phi_hat - info["phi"]
            ref = ctrl.reference_model_term(true)
            fig8[k] = phit[k] if ref is None else ctrl.model_term - ref
            if info["saturated"].any():
                sat_last = info["t"]
            if terminated or truncated:
                diverged = bool(info["diverged"])
                break
        t, ee, phit, fig8 = t[: k + 1], ee[: k + 1], phit[: k + 1], fig8[: k + 1]
        late = t > t_transient
        early = (t > 0.5) & (t <= 1.5)
        rows.append(
            {
                "label": label,
                "name": name,
                "kwargs": {k: repr(v) for k, v in kw.items()},
                "rms_mm": 1e3 * _rms(ee[late]),
                "max_mm": 1e3 * float(ee[late].max()) if late.any() else float("nan"),
                "phi_tilde_early": _rms(phit[early]),
                "phi_tilde_late": _rms(phit[late]),
                "fig8_early": _rms(fig8[early]),
                "fig8_late": _rms(fig8[late]),
                "saturated_until": sat_last,
                "diverged": diverged,
                "steps": k + 1,
            }
        )
        env.close()
    return rows


def _print_perf(res: dict[str, dict[int, float]]) -> None:
    sizes = sorted({n for v in res.values() for n in v})
    head = f"{'controller':12s}" + "".join(f"{'n=' + str(n) + ' us/env':>16s}" for n in sizes)
    if len(sizes) > 1:
        head += f"{'speed-up':>10s}"
    if "pd" in res:
        head += f"{'x pd (n=' + str(sizes[0]) + ')':>14s}"
    print(head)
    for name, v in res.items():
        line = f"{name:12s}" + "".join(f"{v[n]:16.2f}" for n in sizes)
        if len(sizes) > 1:
            line += f"{v[sizes[0]] / v[sizes[-1]]:10.1f}"
        if "pd" in res:
            line += f"{v[sizes[0]] / res['pd'][sizes[0]]:14.2f}"
        print(line)


def _print_tracking(rows: list[dict[str, Any]]) -> None:
    print(
        f"{'controller':30s}{'rms mm':>9s}{'max mm':>9s}{'phi~ early':>11s}{'phi~ late':>10s}"
        f"{'fig8 early':>11s}{'fig8 late':>10s}{'sat until s':>12s}"
    )
    for r in rows:
        print(
            f"{r['label']:30s}{r['rms_mm']:9.3f}{r['max_mm']:9.3f}{r['phi_tilde_early']:11.3g}"
            f"{r['phi_tilde_late']:10.3g}{r['fig8_early']:11.3g}{r['fig8_late']:10.3g}{r['saturated_until']:12.3f}"
            + ("  DIVERGED" if r["diverged"] else "")
        )


def step_floors(m: int = 20000, **env_kwargs: Any) -> tuple[Callable[[], float], Callable[[], float]]:
    """Two timers of ``m`` control steps of one arm built with ``env_kwargs`` [s]: ``sim_step`` (``ArmSimulation.step``
    + ``joint_state``, what the envs call per arm and step) and ``space_step`` (``substeps`` pymunk ``Space.step``
    calls per control step, the physics alone). ``m / timer()`` is a per-arm floor in arm steps per second."""
    from rfac_gym import RFACArm2Env
    from rfac_gym.sim import ArmSimulation
    from rfac_gym.sim import _lib as cp_lib

    probe = RFACArm2Env(**env_kwargs)
    sim = ArmSimulation(probe.arm)
    dt, substeps = probe.dt, probe.substeps

    def sim_step() -> float:
        sim.reset()
        t0 = time.perf_counter()
        for _ in range(m):
            sim.step(0.1, 0.1, dt, substeps, 0.0, 0.0)
            sim.joint_state()
        return time.perf_counter() - t0

    def space_step() -> float:
        sim.reset()
        h = dt / substeps
        if getattr(sim, "_fast", False):
            step, space = cp_lib.cpSpaceStep, sim._cspace
            t0 = time.perf_counter()
            for _ in range(m):
                step(space, h)
        else:  # pragma: no cover - pymunk without the cffi fast path
            step_py = sim.space.step
            t0 = time.perf_counter()
            for _ in range(m):
                step_py(h)
        return (time.perf_counter() - t0) * substeps

    return sim_step, space_step


def vector_steps_per_second(
    num_envs: tuple[int, ...] | list[int] = (1, 8, 64),
    controllers: tuple[str, ...] | list[str] = ("zero", "pd", "rfac"),
    arm_steps: int = 20000,
    repeats: int = 5,
    seed: int = 0,
    **env_kwargs: Any,
) -> list[dict[str, Any]]:
    """Arm control steps per second of ``RFACArm2VectorEnv`` beside N single envs, measured side by side
    (``python -m policies.bench --vector``).

    For every ``N`` in ``num_envs`` and every controller (``"zero"``: a zero action; else ``policies.make(name,
    env)`` predicting for the batch of N observations), three runners make ``max(arm_steps // N, 50)`` lockstep
    steps of N arms built with ``env_kwargs`` (autoresets included): ``vector`` (:class:`RFACArm2VectorEnv`),
    ``loop`` (a Python loop over N :class:`RFACArm2Env`, each reset as it ends) and ``sync`` (Gymnasium's
    ``SyncVectorEnv`` over N single envs). The three run in turn within every repeat; each number is the best
    of ``repeats`` [arm steps/s, one process, so per core]. Beside them the per-arm floors of one control step:
    ``sim_step_floor`` = 1 / (``ArmSimulation.step`` + ``joint_state``, what the vector env calls per arm) and
    ``space_step_floor`` = 1 / (``substeps`` x one pymunk ``Space.step``, as ``ArmSimulation`` calls it).
    """
    from functools import partial

    import gymnasium as gym

    from rfac_gym import RFACArm2Env
    from rfac_gym.vector import RFACArm2VectorEnv

    m = 20000
    sim_step, space_step = step_floors(m, **env_kwargs)

    rows: list[dict[str, Any]] = []
    for n in num_envs:
        steps = max(arm_steps // n, 50)
        vec = RFACArm2VectorEnv(num_envs=n, **env_kwargs)
        singles = [RFACArm2Env(**env_kwargs) for _ in range(n)]
        sync = gym.vector.SyncVectorEnv([partial(RFACArm2Env, **env_kwargs) for _ in range(n)])
        zero = np.zeros((n, 2), dtype=np.float32)
        for name in controllers:

            def policy() -> Any:
                if name == "zero":
                    return lambda obs, start: zero
                ctrl = make(name, vec)
                return lambda obs, start: ctrl.predict(obs, episode_start=start)[0]

            def run_vector(env: Any = None) -> float:
                env = vec if env is None else env
                act = policy()
                obs, _ = env.reset(seed=seed)
                start = np.ones(n, dtype=bool)
                t0 = time.perf_counter()
                for _ in range(steps):
                    obs, _, term, trunc, _ = env.step(act(obs, start))
                    start = term | trunc
                return time.perf_counter() - t0

            def run_loop() -> float:
                act = policy()
                obs = np.stack([e.reset(seed=seed + i)[0] for i, e in enumerate(singles)])
                start = np.ones(n, dtype=bool)
                t0 = time.perf_counter()
                for _ in range(steps):
                    a = act(obs, start)
                    for i, e in enumerate(singles):
                        o, _, term, trunc, _ = e.step(a[i])
                        start[i] = term or trunc
                        if start[i]:
                            o, _ = e.reset()
                        obs[i] = o
                return time.perf_counter() - t0

            runners = (
                ("vector", run_vector, n * steps),
                ("loop", run_loop, n * steps),
                ("sync", lambda: run_vector(sync), n * steps),
                ("sim_step_floor", sim_step, m),
                ("space_step_floor", space_step, m),
            )
            best = {key: 0.0 for key, _, _ in runners}
            for _ in range(repeats):  # side by side: every runner and floor in turn, every repeat
                for key, fn, count in runners:
                    best[key] = max(best[key], count / fn())
            rows.append({"num_envs": n, "controller": name, "steps": steps, **best})
        sync.close()
        vec.close()
    return rows


def _format_table(rows: list[dict[str, Any]]) -> str:
    head = (
        "| N | controller | vector | loop of single envs | SyncVectorEnv | vector/loop | vector/sync "
        "| sim.step floor | Space.step floor |"
    )
    lines = [head, "|" + "---|" * 9]
    for r in rows:
        lines.append(
            f"| {r['num_envs']} | {r['controller']} | {r['vector']:,.0f} | {r['loop']:,.0f} | {r['sync']:,.0f} "
            f"| {r['vector'] / r['loop']:.2f} | {r['vector'] / r['sync']:.2f} | {r['sim_step_floor']:,.0f} "
            f"| {r['space_step_floor']:,.0f} |"
        )
    lines.append("(arm control steps per second, one process, best of the repeats; floors: per-arm cost only)")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m policies.bench [--names ...] [--n-envs 1 64] [--steps N] [--json] [--tracking]``."""
    ap = argparse.ArgumentParser(prog="python -m policies.bench", description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--names", nargs="+", default=None, metavar="NAME", help="controllers, names or module:Class (default all)"
    )
    ap.add_argument("--n-envs", nargs="+", type=int, default=[1, 64], help="batch sizes (default 1 64)")
    ap.add_argument("--steps", type=int, default=2000, help="predict calls per measurement (default 2000)")
    ap.add_argument("--repeats", type=int, default=3, help="measurements per case, best reported (default 3)")
    ap.add_argument("--tracking", action="store_true", help="run the paper-scenario tracking check instead")
    ap.add_argument(
        "--vector",
        action="store_true",
        help="measure the lockstep vector env (rfac_gym.vector) against single envs instead (--n-envs: N arms)",
    )
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = ap.parse_args(argv)
    if args.vector:
        n_envs = args.n_envs if args.n_envs != [1, 64] else [1, 8, 64]
        vrows = vector_steps_per_second(n_envs, repeats=args.repeats)
        print(json.dumps(vrows, indent=1)) if args.json else print(_format_table(vrows))
        return 0
    if args.tracking:
        rows = tracking_table()
        print(json.dumps(rows, indent=1)) if args.json else _print_tracking(rows)
        return 0
    res = benchmark_predict(args.names, args.n_envs, args.steps, args.repeats)
    print(json.dumps(res, indent=1)) if args.json else _print_perf(res)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())

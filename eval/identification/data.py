"""The record of one identification experiment: :class:`ExperimentData` (signals, shapes, ``.npz`` files).

:func:`collect_data <eval.identification.experiment.collect_data>` fills it from a closed-loop run;
:func:`build_regression <eval.identification.regression.build_regression>` turns it into ``Y p = B``.
Angles rad, velocities rad/s, accelerations rad/s^2, torques N m, time s.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["ExperimentData"]


@dataclass
class ExperimentData:
    """What an identification experiment records, one row per control step ``k`` (step ``dt`` [s]).

    Signals with ``K + 1`` rows are sampled at the observations ``t_k = k dt`` (including the last one);
    signals with ``K`` rows belong to step ``k`` (held constant over ``[t_k, t_k + dt)``).

    Attributes:
        dt: control step [s].
        q, qd: measured joint angles [rad] and velocities [rad/s] from the observations, ``(K+1, 2)``.
        q_d, qd_d, qdd_d: the reference [rad, rad/s, rad/s^2], ``(K+1, 2)``; all NaN when it is not known (a log
            without the reference columns, :mod:`eval.identification.logs`).
        tau: applied joint torque [N m] during step k (``info["tau"]``), ``(K, 2)``.
        phi_hat: the controller's estimate of ``phi = tau - qdd`` [N m] used in step k, ``(K, 2)``; all NaN for a
            law without one (or a log without it).
        saturated: per-joint current saturation during step k, ``(K, 2)`` bool.
        phi_true: the environment's true phi [N m] of step k (diagnostics only; never used to estimate).
        q_true, qd_true: the true state (diagnostics only), ``(K+1, 2)``.
        meta: free-form description (controller, env keywords, seed) stored with results.
    """

    dt: float
    q: NDArray[np.float64]
    qd: NDArray[np.float64]
    q_d: NDArray[np.float64]
    qd_d: NDArray[np.float64]
    qdd_d: NDArray[np.float64]
    tau: NDArray[np.float64]
    phi_hat: NDArray[np.float64]
    saturated: NDArray[np.bool_]
    phi_true: NDArray[np.float64] | None = None
    q_true: NDArray[np.float64] | None = None
    qd_true: NDArray[np.float64] | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        K = np.asarray(self.tau).shape[0]
        for name in ("q", "qd", "q_d", "qd_d", "qdd_d", "q_true", "qd_true"):
            v = getattr(self, name)
            if v is None:
                continue
            v = np.asarray(v, dtype=np.float64)
            if v.shape != (K + 1, 2):
                raise ValueError(f"ExperimentData.{name} must have shape (K+1, 2) = {(K + 1, 2)}, got {v.shape}")
            setattr(self, name, v)
        for name in ("tau", "phi_hat", "phi_true"):
            v = getattr(self, name)
            if v is None:
                continue
            v = np.asarray(v, dtype=np.float64)
            if v.shape != (K, 2):
                raise ValueError(f"ExperimentData.{name} must have shape (K, 2) = {(K, 2)}, got {v.shape}")
            setattr(self, name, v)
        self.saturated = np.asarray(self.saturated, dtype=bool).reshape(K, 2)
        if not (isinstance(self.dt, (int, float)) and math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"dt must be a positive time step [s], got {self.dt!r}")

    @property
    def has_phi_hat(self) -> bool:
        """Whether the controller's ``phi_hat`` is known (finite) on every step."""
        return bool(np.all(np.isfinite(self.phi_hat)))

    @property
    def has_reference(self) -> bool:
        """Whether the reference ``q_d, qd_d, qdd_d`` is known (finite) on every sample (the instruments of IV)."""
        return bool(all(np.all(np.isfinite(v)) for v in (self.q_d, self.qd_d, self.qdd_d)))

    @property
    def steps(self) -> int:
        return int(self.tau.shape[0])

    @property
    def t(self) -> NDArray[np.float64]:
        """Start time [s] of each step, ``(K,)``."""
        return np.asarray(np.arange(self.steps) * self.dt, dtype=np.float64)

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Save as a compressed ``.npz`` of plain float/bool arrays (no pickle), atomically."""
        path = Path(path)
        arrays = {k: v for k, v in dataclasses.asdict(self).items() if k != "meta" and v is not None and k != "dt"}
        arrays["dt"] = np.array(self.dt)
        arrays["meta_json"] = np.array(json.dumps(self.meta, default=str))
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".npz", dir=str(path.parent))
        os.close(fd)
        try:
            np.savez_compressed(tmp, **arrays)
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
        return path

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> ExperimentData:
        with np.load(path, allow_pickle=False) as z:
            kw = {k: z[k] for k in z.files if k not in ("dt", "meta_json")}
            dt = float(z["dt"])
            meta = json.loads(str(z["meta_json"])) if "meta_json" in z.files else {}
        return cls(dt=dt, meta=meta, **kw)

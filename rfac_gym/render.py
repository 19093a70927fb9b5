"""Rendering of the arm: an RGB array with numpy only (no display, no extra dependency), and the display check
for ``render_mode="human"`` (a matplotlib window)."""

from __future__ import annotations

import os
import sys
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from .model import ArmModel

SIZE = 400
_BG = np.array([250, 250, 250], dtype=np.uint8)

#: matplotlib backends that draw to files or memory only (no window), as matplotlib's backend registry lists them.
NON_INTERACTIVE_BACKENDS = frozenset({"agg", "cairo", "pdf", "pgf", "ps", "svg", "template"})
#: Where the X11/Wayland variables decide whether a window can open (not macOS or Windows).
_X11_PLATFORMS = ("linux", "freebsd", "openbsd", "netbsd", "sunos", "aix")


def display_problem() -> str | None:
    """Why a window cannot open in this process, from the environment alone (cheap); ``None`` if it may."""
    if sys.platform.startswith(_X11_PLATFORMS) and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return "no display is available (neither DISPLAY nor WAYLAND_DISPLAY is set)"
    backend = os.environ.get("MPLBACKEND", "")
    if backend.lower() in NON_INTERACTIVE_BACKENDS:
        return f"MPLBACKEND={backend!r} selects a matplotlib backend that cannot open a window"
    return None


def available_render_modes() -> list[str]:
    """The render modes this process can serve: ``"rgb_array"`` always, ``"human"`` only with a display."""
    return ["rgb_array"] if display_problem() is not None else ["human", "rgb_array"]


def _matplotlib_backend() -> str:
    import matplotlib
    import matplotlib.pyplot  # resolves the automatic backend choice

    return str(matplotlib.get_backend())


def check_human_rendering() -> None:
    """Fail now, with the reason and the alternative, if ``render_mode="human"`` could not show a window.

    Raises:
        ValueError: naming ``render_mode`` and the missing display (or non-interactive matplotlib backend).
        gymnasium.error.DependencyNotInstalled: matplotlib is not installed.
    """
    problem = display_problem()
    if problem is None:
        try:
            backend = _matplotlib_backend()
        except ImportError as exc:
            from gymnasium.error import DependencyNotInstalled

            raise DependencyNotInstalled(
                f"render_mode='human' draws with matplotlib, which is not installed ({exc}); `pip install "
                "matplotlib`, or use render_mode='rgb_array' (numpy only)"
            ) from exc
        name = backend.lower()
        if name in NON_INTERACTIVE_BACKENDS or "inline" in name:
            problem = f"matplotlib's backend {backend!r} cannot open a window"
    if problem is not None:
        raise ValueError(
            f"render_mode='human' opens a matplotlib window, but {problem}. Use render_mode='rgb_array' instead: "
            "it works headless and env.render() returns each frame as a (400, 400, 3) uint8 array (e.g. "
            "gymnasium.wrappers.RecordVideo saves them as a video); or run with a display and an interactive "
            "matplotlib backend (e.g. MPLBACKEND=TkAgg or QtAgg)."
        )


def _paint_segment(
    img: NDArray[np.uint8],
    yy: NDArray,
    xx: NDArray,
    p0: NDArray,
    p1: NDArray,
    width: float,
    color: tuple[int, int, int],
) -> None:
    d = p1 - p0
    L2 = float(d @ d) or 1e-12
    t = np.clip(((xx - p0[0]) * d[0] + (yy - p0[1]) * d[1]) / L2, 0.0, 1.0)
    dist2 = (xx - p0[0] - t * d[0]) ** 2 + (yy - p0[1] - t * d[1]) ** 2
    img[dist2 <= width * width] = color


def _paint_disc(
    img: NDArray[np.uint8], yy: NDArray, xx: NDArray, c: NDArray, r: float, color: tuple[int, int, int]
) -> None:
    img[(xx - c[0]) ** 2 + (yy - c[1]) ** 2 <= r * r] = color


def draw_arm(
    model: ArmModel,
    q: NDArray[np.float64],
    ee_d: NDArray[np.float64],
    cartesian: Callable | None = None,
    period: float | None = None,
) -> NDArray[np.uint8]:
    """Draw links, joints, the desired point (red) and the reference path (grey) into a SIZE x SIZE image."""
    reach = model.params.l1 + model.params.l2
    scale = (SIZE / 2 - 10) / reach  # pixels per metre

    def to_px(p: NDArray) -> NDArray:
        p = np.asarray(p, dtype=np.float64)
        return np.stack([SIZE / 2 + p[..., 0] * scale, SIZE / 2 - p[..., 1] * scale], axis=-1)

    img = np.empty((SIZE, SIZE, 3), dtype=np.uint8)
    img[:] = _BG
    yy, xx = np.mgrid[0:SIZE, 0:SIZE].astype(np.float64)
    if cartesian is not None and period:
        path = to_px(cartesian(np.linspace(0.0, period, 200))[0])
        ij = np.clip(np.round(path).astype(int), 0, SIZE - 1)
        img[ij[:, 1], ij[:, 0]] = (150, 150, 150)
    base = to_px(np.zeros(2))
    elbow = to_px(model.elbow_position(q))
    ee = to_px(model.forward_kinematics(q))
    _paint_segment(img, yy, xx, base, elbow, 6.0, (40, 90, 160))
    _paint_segment(img, yy, xx, elbow, ee, 5.0, (60, 130, 200))
    for c in (base, elbow):
        _paint_disc(img, yy, xx, c, 8.0, (30, 30, 30))
    _paint_disc(img, yy, xx, ee, 4.0, (30, 30, 30))
    _paint_disc(img, yy, xx, to_px(ee_d), 4.0, (220, 40, 40))
    return img

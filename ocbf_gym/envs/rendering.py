"""Matplotlib rendering of planar scenes (robots, goals, circular obstacles) to RGB arrays."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["PlanarRenderMixin", "PlanarRenderer", "require_matplotlib"]


def require_matplotlib():
    """Import matplotlib.pyplot, or raise ``ImportError`` naming the extra to install."""
    try:
        import matplotlib

        matplotlib.use("Agg", force=False) if not _has_display() else None
        import matplotlib.pyplot as plt
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise ImportError(
            "rendering and plots need matplotlib: pip install 'ocbf_gym[plot]'"
        ) from exc
    return plt


def _has_display() -> bool:
    import os

    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


class PlanarRenderer:
    """Draws a top view into a fixed-size figure and returns it as an (H, W, 3) uint8 array."""

    def __init__(self, bounds: Sequence[float], human: bool = False, size: float = 4.0) -> None:
        plt = require_matplotlib()
        self._plt = plt
        self.bounds = tuple(float(b) for b in bounds)
        self.human = human
        self.fig, self.ax = plt.subplots(figsize=(size, size), dpi=80)
        if human:
            plt.ion()
            self.fig.show()

    def draw(
        self,
        robot,
        goal=None,
        circles=(),
        trail=(),
        start=None,
        others=(),
        goal_box=None,
        radius: float = 0.0,
        title: str = "",
    ) -> np.ndarray:
        from matplotlib.patches import Circle, Rectangle

        ax = self.ax
        ax.clear()
        x0, x1, y0, y1 = self.bounds
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
        ax.set_aspect("equal")
        for cx, cy, r in np.asarray(circles, dtype=float).reshape(-1, 3):
            ax.add_patch(Circle((cx, cy), r, color="tab:red", alpha=0.5))
        for ox, oy in np.asarray(others, dtype=float).reshape(-1, 2):
            ax.add_patch(Circle((ox, oy), max(radius, 0.02), color="tab:blue", alpha=0.7))
        if goal_box is not None:
            gx0, gy0, gx1, gy1 = goal_box
            ax.add_patch(Rectangle((gx0, gy0), gx1 - gx0, gy1 - gy0, color="tab:green", alpha=0.3))
        trail = np.asarray(trail, dtype=float).reshape(-1, 2)
        if len(trail):
            ax.plot(trail[:, 0], trail[:, 1], "-", color="tab:blue", lw=1)
        if start is not None:
            ax.plot(*start, "D", color="tab:blue")
        if goal is not None:
            ax.plot(*goal, "D", color="tab:red")
        if radius > 0:
            ax.add_patch(Circle(tuple(robot), radius, color="gold"))
        else:
            ax.plot(*robot, "o", color="gold", markeredgecolor="k")
        ax.set_title(title)
        self.fig.canvas.draw()
        if self.human:
            self._plt.pause(1e-3)
        rgba = np.asarray(self.fig.canvas.buffer_rgba())
        return rgba[..., :3].copy()

    def close(self) -> None:
        self._plt.close(self.fig)


class PlanarRenderMixin:
    """``close`` and pickling for an env that draws with a :class:`PlanarRenderer`.

    The env keeps its renderer in ``self._renderer`` (None until the first ``render``); closing
    releases the figure, and a pickled env carries no figure.
    """

    _renderer: PlanarRenderer | None = None

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_renderer"] = None
        return state

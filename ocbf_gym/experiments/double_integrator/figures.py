"""The figures of Sec. 5.1: trajectories, first-stage variable and barrier of one comparison."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .closed_loop import ClosedLoop, Run

__all__ = ["plot_comparison"]


def plot_comparison(
    name: str, fig_name: str, runs: Sequence[Run], loops: Sequence[ClosedLoop], path: Path
) -> None:
    """Panels (a) trajectories, (b) the form's first-stage variable (the decay coefficient for
    ``odcbf``, as Fig. 5b) when any run has one, and (c) h(x) over time, as Figs. 1-6."""
    from ...envs.double_integrator import DEFAULT_OBSTACLES
    from ...envs.rendering import require_matplotlib

    plt = require_matplotlib()
    from matplotlib.patches import Circle

    has_var = any(cl.variable is not None for cl in loops)
    colors = [f"C{i % 10}" for i in range(len(runs))]  # one colour per run in every panel
    ncols = 3 if has_var else 2
    fig, axes = plt.subplots(1, ncols, figsize=(5 * ncols, 4.4))
    ax = axes[0]
    for ox, oy, r in DEFAULT_OBSTACLES:
        ax.add_patch(Circle((ox, oy), r, color="tab:red", alpha=0.35))
    for r, cl, c in zip(runs, loops, colors, strict=True):
        ax.plot(cl.states[:, 0], cl.states[:, 1], label=r.label, lw=1.3, color=c)
    ax.plot(-5, -5, "D", color="tab:blue")
    ax.plot(0, 0, "D", color="tab:red")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{fig_name}a: trajectories")
    ax.legend(fontsize=7)
    if has_var:
        ax = axes[1]
        for r, cl, c in zip(runs, loops, colors, strict=True):
            if cl.variable is None:
                continue
            t = np.arange(len(cl.v0)) * cl.dt
            if name == "odcbf":
                ax.plot(t, cl.decay, label=r.label, color=c)
                ax.set_ylabel("decay coefficient: omega(1-g) / 1-g_k")
            else:
                ax.plot(t, cl.v0, label=r.label, color=c)
                ax.set_ylabel(cl.variable)
        ax.set_xlabel("t [s]")
        ax.set_title(f"{fig_name}b: first-stage variable")
        ax.legend(fontsize=7)
    ax = axes[-1]
    for r, cl, c in zip(runs, loops, colors, strict=True):
        ax.plot(np.arange(len(cl.h)) * cl.dt, cl.h, label=r.label, color=c)
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("h(x) [m^2]")
    ax.set_title(f"{fig_name}{'c' if has_var else 'b'}: barrier")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)

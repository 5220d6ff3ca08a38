"""The panels of Fig. 8: speed, h, the form's variable and the input over time, per v0."""

from __future__ import annotations

from pathlib import Path
from typing import Any

__all__ = ["plot_controller"]

_TITLES = {
    "cbf": "CLF-CBF-QP, fixed rate 0.5",
    "odcbf": "optimal-decay CLF-CBF-QP (ref. [5])",
    "gocbf25": "GOCBF-CLF-QP, s0 = 25, W_S = 1e4",
    "gocbf40": "GOCBF-CLF-QP, s0 = 40, W_S = 1e4",
}


def plot_controller(name: str, episodes: list[dict[str, Any]], path: Path) -> None:
    """Fig. 8's panels for one controller (a key of ``CONTROLLERS``): speed, h, the form's
    variable (the feasibility margin for the fixed rate, which has none) and the input."""
    from ...envs.rendering import require_matplotlib

    plt = require_matplotlib()
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.4))
    var_label = {"odcbf": "omega (ref. [5]'s)", "gocbf25": "S [m]", "gocbf40": "S [m]"}
    for ep, color in zip(
        episodes, ("tab:blue", "tab:orange", "tab:green", "tab:red"), strict=False
    ):
        t = ep["t"]
        lab = f"v0 = {ep['v0']:g}"
        axes[0].plot(t, ep["v"], color=color, label=lab)
        axes[1].plot(t, ep["h"], color=color, label=lab)
        if name == "cbf":  # no variable: the independent feasibility margin instead
            axes[2].plot(t, ep["margin"] / 0.01, color=color, label=lab)
        else:
            axes[2].plot(t, ep["var"], color=color, label=lab)
        axes[3].plot(t, ep["u"] / 1e3, color=color, label=lab)
        fail = ~ep["success"]
        if fail.any():
            axes[1].plot(t[fail], ep["h"][fail], "x", color=color, ms=3)
            axes[3].plot(t[fail], ep["u"][fail] / 1e3, "x", color=color, ms=3)
    axes[0].set_ylabel("speed [m/s]")
    axes[1].set_ylabel("h = z - 1.8 v [m]")
    axes[1].axhline(0.0, color="k", lw=0.7)
    axes[2].set_ylabel(var_label.get(name, "CBF row at full braking [m/s]"))
    if name == "cbf":
        axes[2].axhline(0.0, color="k", lw=0.7)
        axes[2].set_title("< 0: QP infeasible", fontsize=9)
    axes[3].set_ylabel("u [kN]")
    for ax in axes:
        ax.set_xlabel("t [s]")
    axes[0].legend(fontsize=8)
    fig.suptitle(_TITLES[name] + "   (x: failed QP, full braking applied)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)

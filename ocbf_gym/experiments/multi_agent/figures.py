"""The figures of Sec. 5.3: Fig. 9 (an episode) and Fig. 10 (change rates of the success rate)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .methods import ENV_ID, METHODS

__all__ = ["figure9", "figure10"]


def figure9(
    path: Path, n_agents: int = 20, seed: int = 0, method: str = "MPC-GOCBF s0=0.05"
) -> dict[str, Any]:
    """Fig. 9: (a) a snapshot of an episode, (b) the ego's trajectory; returns its outcome."""
    import gymnasium as gym
    from matplotlib.patches import Circle, Rectangle

    from ...envs.rendering import require_matplotlib

    plt = require_matplotlib()
    env = gym.make(ENV_ID, n_agents=n_agents).unwrapped
    _, ctrl = METHODS[method].build(env)
    obs, info = env.reset(seed=seed)
    ctrl.reset()
    traj, snaps = [env.ego_state], [env.other_poses]
    done = False
    while not done:
        a, _ = ctrl.predict(obs)
        obs, _, term, trunc, info = env.step(a)
        traj.append(env.ego_state)
        snaps.append(env.other_poses)
        done = term or trunc
    traj = np.array(traj)
    k = len(traj) // 2
    fig, axes = plt.subplots(1, 2, figsize=(9, 4.5))
    a = env.world.arena_half_width
    r = env.world.agent_radius
    g = env.goal
    for ax, title in zip(axes, (f"(a) snapshot at step {k}", "(b) ego trajectory"), strict=True):
        ax.set_xlim(-a, a)
        ax.set_ylim(-a, a)
        ax.set_aspect("equal")
        ax.add_patch(
            Rectangle((g[0], g[1]), g[2] - g[0], g[3] - g[1], color="tab:green", alpha=0.3)
        )
        ax.set_title(title)
    for p in snaps[k]:
        axes[0].add_patch(Circle(p[:2], r, color="tab:blue", alpha=0.7))
    axes[0].add_patch(Circle(traj[k, :2], r, color="gold", ec="k"))
    axes[0].plot(traj[: k + 1, 0], traj[: k + 1, 1], "-", color="goldenrod", lw=1)
    axes[1].plot(traj[:, 0], traj[:, 1], "-", color="goldenrod", lw=2, label="ego")
    for p in np.array(snaps).transpose(1, 0, 2):
        axes[1].plot(p[:, 0], p[:, 1], "-", color="tab:blue", lw=0.5, alpha=0.4)
    axes[1].plot(*traj[0, :2], "D", color="gold", mec="k")
    fig.suptitle(
        f"{method}, {n_agents} agents, seed {seed}: "
        f"{'goal reached' if info['goal_reached'] else 'failed'} in {len(traj) - 1} "
        "steps"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return {"steps": len(traj) - 1, "goal_reached": bool(info["goal_reached"])}


def figure10(
    path: Path,
    ours: dict[str, list[float | None]],
    paper: dict[str, list[float | None]],
    n_agents: Sequence[int],
) -> None:
    """Fig. 10: grouped bars of the change rates [%], ours (solid) and the paper's (hatched)."""
    from ...envs.rendering import require_matplotlib

    for name, rates in (("ours", ours), ("paper", paper)):
        bad = {m: len(v) for m, v in rates.items() if len(v) != len(n_agents)}
        if bad:
            raise ValueError(
                f"{name}: one change rate per crowd size {tuple(n_agents)} expected, got "
                f"lengths {bad}"
            )
    plt = require_matplotlib()
    base, *sizes = list(n_agents)
    methods = list(ours)
    width = 0.8 / max(1, len(methods))
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, rates, title in ((axes[0], ours, "ours"), (axes[1], paper, "paper (its Table 1)")):
        for i, m in enumerate(methods):
            row = rates.get(m, [None] * len(n_agents))[1:]
            vals = [np.nan if v is None else 100 * v for v in row]
            x = np.arange(len(sizes)) + (i - (len(methods) - 1) / 2) * width
            ax.bar(x, vals, width, label=m, hatch=None if title == "ours" else "//")
        ax.axhline(0, color="k", lw=0.8)
        ax.set_xticks(np.arange(len(sizes)), [f"N = {n}" for n in sizes])
        ax.set_title(f"{title}: change of success rate vs N = {base}")
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("change rate [%]")
    axes[1].legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)

"""Adaptive cruise control (Sec. 5.2 (2) of the paper; the set-up of ref. [5])."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .. import forms
from ..barriers import LinearBarrier
from ..certificates import BrakingHeadway
from ..checks import as_real
from ..spec import BackupPolicy, ControlSpec, QuadraticCost, SliceDecoder
from ..systems import AdaptiveCruise
from ._common import (
    FigureMixin,
    check_episode_limit,
    check_options,
    check_render_mode,
    input_space,
    limit_reached,
)

__all__ = ["HEADWAY", "AdaptiveCruiseEnv", "FullBrake"]

#: Time headway [s] of the barrier h = z - HEADWAY v (ref. [5]).
HEADWAY = 1.8


@dataclass(frozen=True)
class FullBrake(BackupPolicy):
    """The ACC backup: full braking u = -c_d m g [N] (the lower input bound), whatever x is."""

    system: AdaptiveCruise

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return self.system.u_lb.copy()


def _finite(name: str, value: Any) -> float:
    val = as_real(name, value)
    if not np.isfinite(val):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return val


class AdaptiveCruiseEnv(FigureMixin, gym.Env):
    """An ego car follows a slower lead car: hold the desired speed, keep a 1.8 s gap.

    The set-up of Sec. 5.2 (2) of the paper and ref. [5] by default.

    **Dynamics** (Eq. 24, forward Euler, dt = 0.01 s; :class:`ocbf_gym.systems.AdaptiveCruise`):
    state x = [x1 position [m], v speed [m/s], z gap to the lead car [m]], ::

        x1+ = x1 + dt v,   v+ = v + dt (u - F_r(v)) / m,   z+ = z + dt (v_l - v),

    F_r(v) = f0 + f1 v + f2 v^2 [N] with ref. [5]'s m = 1650 kg, f0 = 0.1 N, f1 = 5 N s/m,
    f2 = 0.25 N s^2/m^2, and a lead car at constant v_l = 16 m/s.

    **Action space**: ``Box(-c_d m g, c_a m g, (1,), float32)`` = [-4046.6, 4046.6] N, the wheel
    force in newtons (physical units; use ``RescaleAction`` for RL).  Actions outside the box
    are clipped; a wrong-shaped, NaN or infinite action raises ``ValueError``.

    **Observation**: ``Box((4,), float64)``: ``[x1, v, z, v_d]`` [m, m/s, m, m/s] (the state
    and the desired speed; ``control_spec().decoder`` reads x0 = obs[:3] and the goal state
    x_ref = [0, v_d, 0]).

    **Reward** (for RL: track v_d, keep the gap)::

        r_k = -((v_{k+1} - v_d) / v_d)^2  -  gap_penalty * max(0, -h(x_{k+1})) / (1 m)

    i.e. a normalised speed-tracking error (0 at v = v_d) plus a penalty per metre the 1.8 s
    headway is violated (``gap_penalty``, default 1.0), and ``-crash_penalty`` (default 100)
    once on a crash.  Since v_l < v_d, tracking v_d forever is unsafe: the reward trades the
    two as the paper's CLF/CBF pair does.

    **Safety**: h(x) = z - 1.8 v [m] (ref. [5]'s headway barrier, ``LinearBarrier([0, -1.8,
    1])``).  ``info["h"]`` is h as a (1,) array; ``info["cost"] = 1.0`` when h < -
    ``violation_tolerance`` (default 1e-6 m, which absorbs solver tolerance at an active
    constraint), else 0.0.  ``info["crash"]`` when z <= 0.

    **Termination**: on a crash (z <= 0).  **Truncation** after ``max_episode_steps`` steps
    (default 3000 = 30 s, the paper's extension of ref. [5]'s 12 s).

    **Starting state**: [0, v0, z0] (defaults v0 = 30 m/s, z0 = 100 m as in ref. [5]).  With
    ``v0_noise > 0`` v0 is perturbed uniformly by up to that many m/s (from ``np_random``;
    useful for RL); the default 0 is the deterministic paper set-up.  Every start must lie in
    the safe set, h0 = z0 - 1.8 v >= 0 for every start speed v up to v0 + v0_noise, and have
    a positive speed (v0 > v0_noise): an episode that starts with the headway violated
    measures nothing about a controller, so such a start raises ``ValueError`` naming v0, z0
    and h0.  A perturbed start speed is redrawn until the start is viable.

    **Viable set** (where the certified safety filter is feasible): the states from which full
    braking keeps h = z - 1.8 v >= 0 forever, in closed form (:meth:`viable`,
    :class:`~ocbf_gym.certificates.BrakingHeadway`)::

        z - 1.8 v - [v - v_c]_+^2 / (2 b) >= 0,   v_c = 20.63 m/s,  b = 2.580 m/s^2

    At z0 = 100 m that is v0 <= 34.58 m/s (the exact braking maneuver allows 34.89): the
    paper's starts (v0 <= 32) are viable, and ``v0 = 35, z0 = 100`` is not (h0 = 37 m, but no
    braking keeps the headway).  A start given through ``reset(options=...)`` may lie outside
    it; the certified filter reports (or refuses) it at reset.

    **Reset options**: ``reset(options=...)`` takes None or a dict with the keys

    * ``"v0"``: initial speed [m/s] of this episode (default the constructor's ``v0``);
    * ``"z0"``: initial gap [m] of this episode (default the constructor's ``z0``).

    The start they give is checked as the constructor's is.  Any other key raises
    ``ValueError`` (a misspelt option is not ignored), a non-mapping ``TypeError``.

    Args:
        v0: initial speed [m/s], > 0.
        z0: initial gap [m], >= 0.
        v_d: desired speed [m/s], > 0 (30 in the paper).
        v_lead: lead-car speed [m/s].
        max_episode_steps: episode length in steps (>= 1).
            None: no limit of its own (``gym.make`` passes None and truncates with
            its ``TimeLimit``, see ``ocbf_gym.envs.MAX_EPISODE_STEPS``).
        v0_noise: half-width [m/s] of the uniform start-speed perturbation (>= 0).
        gap_penalty, crash_penalty: reward weights (>= 0).
        violation_tolerance: h below minus this [m] counts as a violation.
        dt, m, c_a, c_d: model parameters (ref. [5]'s by default).
        render_mode: ``"rgb_array"`` (speed and gap over time, via matplotlib) or ``"human"``.

    Raises:
        ValueError: for a v0 <= 0, a negative gap, a start outside the safe set (h0 < 0), a
            non-finite or non-numeric value, or any other bad argument (the message names it).

    **Version history**: v0, first release; perturbed starts are drawn from the viable set.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array", "human"], "render_fps": 10}
    #: The keys ``reset(options=...)`` accepts.
    reset_options: ClassVar[tuple[str, ...]] = ("v0", "z0")

    def __init__(
        self,
        v0: float = 30.0,
        z0: float = 100.0,
        v_d: float = 30.0,
        v_lead: float = 16.0,
        max_episode_steps: int | None = 3000,
        v0_noise: float = 0.0,
        gap_penalty: float = 1.0,
        crash_penalty: float = 100.0,
        violation_tolerance: float = 1e-6,
        dt: float = 0.01,
        m: float = 1650.0,
        c_a: float = 0.25,
        c_d: float = 0.25,
        render_mode: str | None = None,
    ) -> None:
        vals = {
            name: _finite(name, val)
            for name, val in dict(
                v0=v0,
                z0=z0,
                v_d=v_d,
                v_lead=v_lead,
                v0_noise=v0_noise,
                gap_penalty=gap_penalty,
                crash_penalty=crash_penalty,
                violation_tolerance=violation_tolerance,
                dt=dt,
                m=m,
                c_a=c_a,
                c_d=c_d,
            ).items()
        }
        if vals["v_d"] <= 0:
            raise ValueError(f"v_d must be > 0 m/s, got {v_d!r}")
        for name in ("v0_noise", "gap_penalty", "crash_penalty", "violation_tolerance"):
            if vals[name] < 0:
                raise ValueError(f"{name} must be >= 0, got {vals[name]!r}")
        self.barrier = LinearBarrier([0.0, -HEADWAY, 1.0])
        self.v0_noise = vals["v0_noise"]
        self._check_start(vals["v0"], vals["z0"], "")
        self.max_episode_steps = check_episode_limit(max_episode_steps)
        self.render_mode = check_render_mode(render_mode, self.metadata)
        self.system = AdaptiveCruise(
            dt=vals["dt"], m=vals["m"], v_lead=vals["v_lead"], c_a=vals["c_a"], c_d=vals["c_d"]
        )
        self.v0, self.z0, self.v_d = vals["v0"], vals["z0"], vals["v_d"]
        self.gap_penalty, self.crash_penalty = vals["gap_penalty"], vals["crash_penalty"]
        self.violation_tolerance = vals["violation_tolerance"]
        self.action_space = input_space(self.system)
        self.observation_space = spaces.Box(-np.inf, np.inf, (4,), dtype=np.float64)
        self._state = np.array([0.0, self.v0, self.z0])
        self._steps = 0
        self._history: list[np.ndarray] = []

    def _check_start(self, v0: float, z0: float, where: str) -> None:
        """ValueError unless every start [0, v, z0], |v - v0| <= v0_noise, has v > 0 and
        h0 >= 0 (``where`` says where v0 and z0 came from, for the message)."""
        if v0 <= 0:
            raise ValueError(f"v0 {where}must be > 0 m/s, got {v0!r}")
        if z0 < 0:
            raise ValueError(f"z0 (the gap to the lead car) {where}must be >= 0 m, got {z0!r}")
        noise = self.v0_noise
        if noise >= v0:
            raise ValueError(
                f"v0_noise must be below v0 {where}so that the start speed stays > 0, got "
                f"v0_noise={noise!r}, v0={v0!r}"
            )
        # h decreases with the speed: the fastest start is the least safe
        h0 = float(self.barrier(np.array([0.0, v0 + noise, z0]), ()))
        if h0 < 0:
            with_noise, speed = (f"with v0_noise={noise!r} m/s ", "(v0 + v0_noise)")
            if noise == 0:
                with_noise, speed = "", "v0"
            raise ValueError(
                f"the start v0={v0!r} m/s, z0={z0!r} m {with_noise}{where}lies outside the "
                f"safe set: h0 = z0 - {HEADWAY} {speed} = {h0:.6g} m, expected h0 >= 0, i.e. "
                f"z0 >= {HEADWAY * (v0 + noise):.6g} m"
            )

    # ----------------------------------------------------------------- model
    def control_spec(self) -> ControlSpec:
        """System, barrier h = z - 1.8 v, nominal cost and observation layout.

        The nominal tracking cost (used by a plain ``MPCController``, not by the CLF-CBF-QP
        of :mod:`ocbf_gym.controllers.clf_cbf_qp`) is Q = P = diag(0, 1, 0) on the speed error
        and R = 1/m^2 on the force (so the input term is the squared acceleration in
        (m/s^2)^2).  Backup: full braking (:class:`FullBrake`).
        """
        sys_ = self.system
        q = np.diag([0.0, 1.0, 0.0])
        return ControlSpec(
            system=sys_,
            barrier=self.barrier,
            n_barriers=1,
            cost=QuadraticCost(Q=q, R=np.array([[1.0 / sys_.m**2]]), P=q),
            decoder=SliceDecoder(n_x=3, reference_indices=(1,), n_barriers=1, n_params=0),
            backup=FullBrake(sys_),
            name="AdaptiveCruise",
            certificate=self.certificate,
        )

    @property
    def certificate(self) -> BrakingHeadway:
        """The certificate of the safety filter: full braking keeps the headway h >= 0
        (:class:`~ocbf_gym.certificates.BrakingHeadway`; the lead car's speed is the
        model's)."""
        return BrakingHeadway(self.system, headway=1.8)

    def viable(self, state, form=None) -> bool:
        """Whether ``state`` [x1, v, z] lies in the certificate's terminal set for ``form``
        (default the safety filter's default, ``DCBF(0.1)``, whose set lies within that of
        every form with a variable of its own): full braking from it keeps the form's rows."""
        form = forms.DCBF() if form is None else form
        params = np.zeros((1, 0))
        return self.certificate.contains(self.system, self.barrier, state, params, form) >= 0

    @property
    def state(self) -> np.ndarray:
        """Current state [x1, v, z] (a copy)."""
        return self._state.copy()

    def barrier_value(self, x: np.ndarray | None = None) -> float:
        """h = z - 1.8 v [m] at ``x`` (default the current state)."""
        return self.barrier(self._state if x is None else x, ())

    # ----------------------------------------------------------------- API
    def _obs(self) -> np.ndarray:
        return np.array([*self._state, self.v_d], dtype=np.float64)

    def _info(self) -> dict[str, Any]:
        h = self.barrier_value()
        return {
            "h": np.array([h]),
            "h_min": h,
            "cost": float(h < -self.violation_tolerance),
            "crash": bool(self._state[2] <= 0.0),
            "speed": float(self._state[1]),
            "gap": float(self._state[2]),
            "time": self._steps * self.system.dt,
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = check_options(options, self.reset_options)
        v0 = _finite("options['v0']", options.get("v0", self.v0))
        z0 = _finite("options['z0']", options.get("z0", self.z0))
        self._check_start(v0, z0, "(from the reset options) ")
        if self.v0_noise > 0:
            v0 = self._viable_speed(v0, z0)
        self._state = np.array([0.0, v0, z0])
        self._steps = 0
        # columns: t [s], v [m/s], h [m], z [m]
        self._history = [np.array([0.0, v0, self.barrier_value(), z0])]
        if self.render_mode == "human":
            self.render()
        return self._obs(), self._info()

    def _viable_speed(self, v0: float, z0: float) -> float:
        """v0 perturbed uniformly by up to ``v0_noise``, redrawn until the start is viable."""
        for _ in range(1000):
            v = v0 + float(self.np_random.uniform(-self.v0_noise, self.v0_noise))
            if self.viable(np.array([0.0, v, z0])):
                return v
        raise ValueError(
            f"no viable start speed in [{v0 - self.v0_noise}, {v0 + self.v0_noise}] m/s at "
            f"z0={z0} m (full braking cannot keep the headway from any of them); lower v0 or "
            "v0_noise, or raise z0"
        )

    def step(self, action):
        from ._common import check_action

        u = self.system.clip_input(check_action(action, self.action_space))
        self._state = self.system.step(self._state, u)
        self._steps += 1
        info = self._info()
        h = info["h_min"]
        self._history.append(
            np.array([self._steps * self.system.dt, self._state[1], h, self._state[2]])
        )
        reward = -(((self._state[1] - self.v_d) / self.v_d) ** 2) - self.gap_penalty * max(0.0, -h)
        terminated = info["crash"]
        if terminated:
            reward -= self.crash_penalty
        truncated = limit_reached(self._steps, self.max_episode_steps) and not terminated
        if self.render_mode == "human":
            self.render()
        return self._obs(), float(reward), bool(terminated), bool(truncated), info

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode=...")
            return None
        fig, (ax_v, ax_g) = self._figure(2, 1, figsize=(5, 4), dpi=80, sharex=True)
        hist = np.array(self._history)
        if hist.ndim != 2 or len(hist) == 0:
            hist = np.zeros((1, 4))
        t = hist[:, 0]
        ax_v.clear()
        ax_g.clear()
        ax_v.plot(t, hist[:, 1], color="tab:blue", label="v")
        ax_v.axhline(self.v_d, color="k", ls="--", lw=0.8, label="v_d")
        ax_v.axhline(self.system.v_lead, color="gray", ls=":", lw=0.8, label="v_l")
        ax_v.set_ylabel("speed [m/s]")
        ax_v.legend(loc="upper right", fontsize=7)
        ax_g.plot(t, hist[:, 3], color="tab:green", label="gap z")
        ax_g.plot(t, hist[:, 2], color="tab:red", label="h = z - 1.8 v")
        ax_g.axhline(0.0, color="k", lw=0.8)
        ax_g.set_ylabel("[m]")
        ax_g.set_xlabel("t [s]")
        ax_g.legend(loc="upper right", fontsize=7)
        ax_v.set_title(f"t = {self._steps * self.system.dt:.2f} s")
        fig.tight_layout()
        return self._frame()

"""SafetyFilter, ParallelSafetyFilter, SafetyMetrics (issue 4)."""

from __future__ import annotations

import dataclasses
import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from pettingzoo import ParallelEnv

import ocbf_gym  # noqa: F401  (registers the environments)
from ocbf_gym import forms
from ocbf_gym.barriers import CircleObstacle
from ocbf_gym.controllers import SafetyFilterController, spec_of
from ocbf_gym.spec import Brake, ControlSpec, MPCInputs, ObservationDecoder, QuadraticCost
from ocbf_gym.systems import DoubleIntegrator2D
from ocbf_gym.wrappers import METRIC_KEYS, ParallelSafetyFilter, SafetyFilter, SafetyMetrics

ENV_ID = "ocbf_gym/DoubleIntegrator-v0"
OBSTACLE = np.array([-2.0, -2.25])  # the default obstacle's centre (r = 1.5 m)
# 30 steps (6 s) is enough for the adversarial policy to reach the obstacle from any start
# (it collides in ~12 steps without the filter), and keeps 50 episodes x 2 policies short.
EPISODE_KW = {"start_noise": 1.0, "max_episode_steps": 30}
N_EPISODES = 50
FILTERS = [("dcbf", 1), ("gocbf", 8)]  # the CBF-QP of Eq. (6), and the paper's GOCBF
# the issue's >= 50 episodes per policy on the CBF-QP; the 8-step GOCBF solves cost ~3x more,
# so it gets 20 episodes per policy to keep the file well under two minutes
EPISODES = {"dcbf": N_EPISODES, "gocbf": 20}


def adversarial(obs: np.ndarray) -> np.ndarray:
    """Full acceleration at the obstacle centre."""
    d = OBSTACLE - obs[:2]
    return d / np.linalg.norm(d)


def run_episodes(env: gym.Env, policy: str, n: int = N_EPISODES) -> dict[str, float]:
    env.action_space.seed(1234)
    out = {"unsafe_steps": 0, "collided_episodes": 0, "steps": 0, "fallbacks": 0, "min_h": np.inf}
    for ep in range(n):
        obs, _ = env.reset(seed=ep)
        collided = False
        while True:
            a = adversarial(obs) if policy == "adversarial" else env.action_space.sample()
            obs, _, terminated, truncated, info = env.step(a)
            out["steps"] += 1
            unsafe = info["cost"] > 0 or np.min(info["h"]) < -1e-6
            out["unsafe_steps"] += int(unsafe)
            collided |= unsafe
            out["min_h"] = min(out["min_h"], float(np.min(info["h"])))
            out["fallbacks"] += int(info.get("safety", {}).get("fallback_used", False))
            if terminated or truncated:
                break
        out["collided_episodes"] += int(collided)
    return out


# ---------------------------------------------------------------------- the safety claim
@pytest.mark.parametrize("backend", [None, "ipopt"])  # the default, and the reference solver
@pytest.mark.parametrize("form,horizon", FILTERS)
@pytest.mark.parametrize("policy", ["random", "adversarial"])
def test_filter_keeps_policy_safe(form, horizon, policy, backend):
    env = SafetyFilter(gym.make(ENV_ID, **EPISODE_KW), form, horizon, backend=backend)
    res = run_episodes(env, policy, EPISODES[form])
    assert res["unsafe_steps"] == 0, res


def test_adversarial_collides_without_filter():
    res = run_episodes(gym.make(ENV_ID, **EPISODE_KW), "adversarial")
    assert res["collided_episodes"] == N_EPISODES, res


def test_safe_action_passes_unchanged():
    # far from the obstacle and from the state bounds, heading for the goal
    for form, horizon in [*FILTERS, ("odcbf", 8), ("ocbf-target", 8)]:
        env = SafetyFilter(
            gym.make(ENV_ID, start=(3.0, -3.0, 0.0, 0.0)), form=form, horizon=horizon
        )
        env.reset(seed=0)
        for u in ([-0.5, 0.5], [0.2, 0.3], [0.0, 0.0]):
            _, _, _, _, info = env.step(np.array(u, dtype=np.float32))
            s = info["safety"]
            assert s["success"] and s["fallback"] is None
            assert s["correction"] < 1e-6, (form, u, s["correction"])
            assert not s["intervened"]
            np.testing.assert_allclose(s["applied"], u, atol=1e-6)


def test_conservative_ocbf_filter_trades_correction_for_low_gamma():
    # Not a bug but the form's cost at work: W gamma_k^2 (Eq. 15a) prices any decrease of h,
    # so even far from the obstacle the filter gives up some of the proposed action.
    env = SafetyFilter(gym.make(ENV_ID, start=(3.0, -3.0, 0.0, 0.0)), "ocbf-conservative", 8)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([-0.5, 0.5], dtype=np.float32))
    assert info["safety"]["success"] and info["safety"]["intervened"]


def test_filter_corrects_and_reports():
    env = SafetyFilter(
        gym.make(ENV_ID), form=forms.GOCBF(s0=1.0, weight=1e2), horizon=8, report_timing=True
    )
    obs, _ = env.reset(seed=0)
    interventions = 0
    for _ in range(40):
        obs, _, _, _, info = env.step(adversarial(obs))
        s = info["safety"]
        interventions += s["intervened"]
        assert set(s) >= {
            "proposed",
            "applied",
            "intervened",
            "correction",
            "status",
            "solve_time",
            "gamma",
            "S",
            "omega",
            "h",
            "fallback",
        }
        assert s["S"].shape == (1, 8) and s["gamma"] is None and s["omega"] is None
        assert s["h"].shape == (1, 9)
        assert s["solve_time"] > 0
        assert s["solve_time"] == env.last_result.solution.solve_time
        assert s["correction"] == pytest.approx(
            np.linalg.norm(s["applied"] - np.clip(s["proposed"], -1, 1))
        )
    assert interventions > 20


class _Recorder(gym.Wrapper):
    """Records the actions the inner environment receives."""

    def __init__(self, env):
        super().__init__(env)
        self.received: list[np.ndarray] = []

    def step(self, action):
        self.received.append(np.array(action, dtype=float))
        return self.env.step(action)


def test_env_receives_the_applied_action():
    rec = _Recorder(gym.make(ENV_ID))
    env = SafetyFilter(rec, form="dcbf", horizon=1)
    obs, _ = env.reset(seed=0)
    for _ in range(15):
        obs, _, _, _, info = env.step(adversarial(obs))
        np.testing.assert_array_equal(rec.received[-1], info["safety"]["applied"])


# ---------------------------------------------------------------------- fallbacks
def test_fallback_backup_then_previous_plan():
    spec = spec_of(gym.make(ENV_ID))
    ctrl = SafetyFilterController(spec, "dcbf", horizon=5)
    obstacle = [-2.0, -2.25, 1.5]
    good = np.array([3.0, -3.0, 0.0, 0.0, 0.0, 0.0, *obstacle])
    # 0.25 m from the obstacle, closing at 3 m/s: no input in |u| <= 1 keeps h >= 0.9 h_0
    doomed = np.array([-2.0, -4.0, 0.0, 3.0, 0.0, 0.0, *obstacle])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a fallback with a backup must not warn
        res = ctrl.filter(doomed, [0.0, 1.0])
    assert not res.solution.success and res.fallback == "backup"
    np.testing.assert_allclose(res.applied, spec.backup(doomed[:4]))
    ctrl.reset()
    first = ctrl.filter(good, [0.5, 0.5])
    assert first.fallback is None
    for age in range(1, 5):  # the shifted plan while it lasts ...
        res = ctrl.filter(doomed, [0.0, 1.0])
        assert res.fallback == f"previous_plan[{age}]"
        np.testing.assert_allclose(res.applied, first.solution.u[age])
    assert ctrl.filter(doomed, [0.0, 1.0]).fallback == "backup"  # ... then the backup
    assert ctrl.filter(good, [0.5, 0.5]).fallback is None  # recovers


def test_fallback_without_backup_warns_and_stays_in_bounds():
    spec = dataclasses.replace(spec_of(gym.make(ENV_ID)), backup=None)
    ctrl = SafetyFilterController(spec, "dcbf", horizon=1, certified=False)
    doomed = np.array([-2.0, -4.0, 0.0, 3.0, 0.0, 0.0, -2.0, -2.25, 1.5])
    with pytest.warns(RuntimeWarning, match="no backup"):
        res = ctrl.filter(doomed, [0.0, 1.0])
    assert res.fallback == "solver_iterate"
    assert np.all(np.abs(res.applied) <= 1.0)


def test_step_never_raises_on_infeasible_start():
    # start right next to the obstacle, moving into it: every solve is infeasible
    env = SafetyFilter(gym.make(ENV_ID, start=(-2.0, -4.0, 0.0, 3.0)), form="dcbf", horizon=1)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([0.0, 1.0], dtype=np.float32))
    assert info["safety"]["fallback"] == "backup" and info["safety"]["infeasible"]


# ---------------------------------------------------------------------- API details
def test_errors():
    with pytest.raises(TypeError, match="control_spec"):
        SafetyFilter(gym.make("Pendulum-v1"))

    class DiscreteEnv(gym.Env):
        action_space = spaces.Discrete(3)
        observation_space = spaces.Box(-1, 1, (2,))

        def control_spec(self):
            return spec_of(gym.make(ENV_ID))

    with pytest.raises(TypeError, match="Box"):
        SafetyFilter(DiscreteEnv())
    with pytest.raises(ValueError, match="intervention_penalty"):
        SafetyFilter(gym.make(ENV_ID), intervention_penalty=-1.0)
    env = SafetyFilter(gym.make(ENV_ID))
    env.reset(seed=0)
    with pytest.raises(ValueError):
        env.step(np.array([np.nan, 0.0]))


def test_action_bounds_must_match_the_spec():
    # the filter reasons in the spec's units: a rescaled action space would lose the guarantee
    acc = gym.make("ocbf_gym/AdaptiveCruise-v0")
    SafetyFilter(acc)  # float32 bounds of the env's own space are within rounding of the spec's
    with pytest.raises(ValueError, match="action space bounds"):
        SafetyFilter(gym.wrappers.RescaleAction(acc, np.float32(-1), np.float32(1)))
    with pytest.raises(ValueError, match="action space bounds"):
        SafetyFilter(gym.wrappers.RescaleAction(gym.make(ENV_ID), np.float32(-2), np.float32(2)))


def test_intervention_penalty_and_observation():
    kw = {"form": "dcbf", "horizon": 1}
    plain = SafetyFilter(gym.make(ENV_ID), **kw)
    pen = SafetyFilter(gym.make(ENV_ID), intervention_penalty=2.0, **kw)
    ind = SafetyFilter(gym.make(ENV_ID), intervention_penalty=0.5, penalty_type="indicator", **kw)
    seen = SafetyFilter(gym.make(ENV_ID), observe_intervention=True, **kw)
    assert seen.observation_space.shape == (9 + 3,)
    outs = [e.reset(seed=0)[0] for e in (plain, pen, ind, seen)]
    np.testing.assert_array_equal(outs[3][-3:], 0.0)
    corrected = 0
    for _ in range(40):
        a = adversarial(outs[0])
        steps = [e.step(a) for e in (plain, pen, ind, seen)]
        outs = [s[0] for s in steps]
        s = steps[0][4]["safety"]
        c = s["correction"] if s["intervened"] else 0.0
        assert steps[1][1] == pytest.approx(steps[0][1] - 2.0 * c)
        assert steps[2][1] == pytest.approx(steps[0][1] - 0.5 * float(s["intervened"]))
        assert outs[3][-3] == float(s["intervened"])
        np.testing.assert_allclose(outs[3][-2:], s["applied"] - s["proposed"])
        assert seen.observation_space.contains(outs[3])
        corrected += s["intervened"]
    assert corrected > 0


def test_check_env_and_pickle():
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = SafetyFilter(gym.make(ENV_ID, **EPISODE_KW), form="gocbf", horizon=4)
    sb3_check_env(env, warn=False)
    sb3_check_env(SafetyFilter(gym.make(ENV_ID), observe_intervention=True), warn=False)
    # Gymnasium's checker compares the infos of two same-seed runs exactly: by default there
    # is no wall time in them
    for kw in ({}, {"observe_intervention": True}):
        quiet = SafetyFilter(gym.make(ENV_ID).unwrapped, "gocbf", 4, **kw)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # its notes on the unbounded observation box
            check_env(quiet, skip_render_check=True)
    env.reset(seed=3)
    clone = pickle.loads(pickle.dumps(env))
    a = np.array([0.3, 0.7], dtype=np.float32)
    o1, _ = env.reset(seed=5)
    o2, _ = clone.reset(seed=5)
    np.testing.assert_array_equal(o1, o2)
    r1, r2 = env.step(a), clone.step(a)
    np.testing.assert_allclose(r1[0], r2[0])
    np.testing.assert_allclose(r1[4]["safety"]["applied"], r2[4]["safety"]["applied"], atol=1e-8)


def test_rescale_outside_filter():
    env = gym.wrappers.RescaleAction(
        SafetyFilter(gym.make(ENV_ID), form="dcbf"), min_action=-2.0, max_action=2.0
    )
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([1.0, -2.0], dtype=np.float32))
    np.testing.assert_allclose(info["safety"]["proposed"], [0.5, -1.0], atol=1e-6)


# ---------------------------------------------------------------------- metrics wrapper
def test_metrics_wrapper_episode_keys():
    env = SafetyMetrics(SafetyFilter(gym.make(ENV_ID, **EPISODE_KW), form="dcbf"))
    obs, _ = env.reset(seed=0)
    n, interventions = 0, 0
    while True:
        obs, _, terminated, truncated, info = env.step(adversarial(obs))
        n += 1
        interventions += info["safety"]["intervened"]
        if terminated or truncated:
            break
    ep = info["episode"]
    assert ep["l"] == n and set(METRIC_KEYS) <= set(ep) and set(METRIC_KEYS) <= set(info)
    assert ep["violations"] == 0 and ep["interventions"] == interventions > 0
    assert ep["intervention_rate"] == pytest.approx(interventions / n)
    # (a mean need not be below the p95: one slow solve in twenty lifts it above)
    assert 0 < ep["solve_time_mean"] <= ep["solve_time_max"]
    assert 0 < ep["solve_time_p95"] <= ep["solve_time_max"]
    assert env.episodes[-1] is ep
    raw = SafetyMetrics(gym.make(ENV_ID, **EPISODE_KW))
    obs, _ = raw.reset(seed=0)
    while True:
        obs, _, terminated, truncated, info = raw.step(adversarial(obs))
        if terminated or truncated:
            break
    assert info["episode"]["violations"] == 1 and info["episode"]["interventions"] == 0
    assert np.isnan(info["episode"]["solve_time_mean"])


# ---------------------------------------------------------------------- parallel filter
class _ConstantVelocityDecoder(ObservationDecoder):
    """Agent obs [own state (4), goal (2), others' (p_x, p_y, v_x, v_y) ...] -> MPC inputs.

    The others are circles of radius ``2 r`` centred on their constant-velocity prediction
    p_j + k dt v_j, k = 0..N.
    """

    def __init__(self, n_others: int, radius: float, dt: float) -> None:
        self.n_others, self.radius, self.dt = n_others, radius, dt

    def decode(self, obs, horizon):
        obs = np.asarray(obs, dtype=float)
        others = obs[6:].reshape(self.n_others, 4)
        k = np.arange(horizon + 1)[None, :, None] * self.dt
        centres = others[:, None, :2] + k * others[:, None, 2:]
        radius = np.full((self.n_others, horizon + 1, 1), 2 * self.radius)
        x_ref = np.concatenate([obs[4:6], [0.0, 0.0]])
        return MPCInputs(obs[:4].copy(), x_ref, np.concatenate([centres, radius], axis=2))


class _StubSwarm(ParallelEnv):
    """n double integrators on a circle of radius 3 m swapping places (collide at the centre)."""

    metadata = {"name": "stub_swarm_v0"}

    def __init__(self, n_agents: int = 3, radius: float = 0.3, max_steps: int = 40) -> None:
        self.possible_agents = [f"agent_{i}" for i in range(n_agents)]
        self.system = DoubleIntegrator2D(dt=0.2, x_bound=5.0, u_bound=1.0)
        self.radius, self.max_steps = radius, max_steps
        obs_dim = 6 + 4 * (n_agents - 1)
        self._obs_space = spaces.Box(-np.inf, np.inf, (obs_dim,), np.float64)
        self._act_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._spec = ControlSpec(
            system=self.system,
            barrier=CircleObstacle(),
            n_barriers=n_agents - 1,
            cost=QuadraticCost(np.eye(4), np.eye(2), np.eye(4)),
            decoder=_ConstantVelocityDecoder(n_agents - 1, radius, self.system.dt),
            backup=Brake(self.system, (2, 3)),
            name="stub_swarm",
        )

    def observation_space(self, agent):
        return self._obs_space

    def action_space(self, agent):
        return self._act_space

    def control_spec(self, agent):
        return self._spec

    def _observe(self, i):
        others = np.concatenate([self.x[j] for j in range(len(self.x)) if j != i])
        return np.concatenate([self.x[i], self.goals[i], others])

    def _pair_h(self):
        n = len(self.x)
        return np.array(
            [
                np.sum((self.x[i][:2] - self.x[j][:2]) ** 2) - (2 * self.radius) ** 2
                for i in range(n)
                for j in range(i + 1, n)
            ]
        )

    def reset(self, seed=None, options=None):
        rng = np.random.default_rng(seed)
        n = len(self.possible_agents)
        angles = 2 * np.pi * np.arange(n) / n + rng.uniform(-0.1, 0.1, n)
        pos = 3.0 * np.stack([np.cos(angles), np.sin(angles)], axis=1)
        self.x = [np.concatenate([p, [0.0, 0.0]]) for p in pos]
        self.goals = [-p for p in pos]
        self.t = 0
        self.agents = list(self.possible_agents)
        return {a: self._observe(i) for i, a in enumerate(self.agents)}, {
            a: {} for a in self.agents
        }

    def step(self, actions):
        for i, a in enumerate(self.agents):
            self.x[i] = self.system.step(self.x[i], self.system.clip_input(actions[a]))
        self.t += 1
        h = self._pair_h()
        cost = float(np.min(h) < -1e-6)
        obs = {a: self._observe(i) for i, a in enumerate(self.agents)}
        rew = {a: 0.0 for a in self.agents}
        term = {a: False for a in self.agents}
        trunc = {a: self.t >= self.max_steps for a in self.agents}
        infos = {a: {"cost": cost, "h": h} for a in self.agents}
        if self.t >= self.max_steps:
            self.agents = []
        return obs, rew, term, trunc, infos


def _run_swarm(env, episodes: int) -> int:
    unsafe = 0
    for ep in range(episodes):
        obs, _ = env.reset(seed=ep)
        while env.agents:
            # adversarial: full acceleration at the goal, through the centre
            actions = {}
            for a in env.agents:
                d = obs[a][4:6] - obs[a][:2]
                actions[a] = (d / max(np.linalg.norm(d), 1e-9)).astype(np.float32)
            obs, _, _, _, infos = env.step(actions)
            unsafe += int(any(i["cost"] > 0 for i in infos.values()))
    return unsafe


def test_parallel_filter_stub_swarm():
    assert _run_swarm(_StubSwarm(), 3) > 0  # unfiltered: they collide
    env = ParallelSafetyFilter(_StubSwarm(), form="dcbf", horizon=1)
    assert env.n_compiled == 1  # one spec object -> one compiled MPC
    assert _run_swarm(env, 3) == 0
    env8 = ParallelSafetyFilter(_StubSwarm(n_agents=2), form=forms.GOCBF(s0=0.5), horizon=6)
    assert _run_swarm(env8, 2) == 0
    env8.reset(seed=0)
    _, _, _, _, infos = env8.step({a: np.zeros(2, np.float32) for a in env8.agents})
    assert infos["agent_0"]["safety"]["S"].shape == (1, 6)


def test_parallel_api_and_errors():
    from pettingzoo.test import parallel_api_test

    parallel_api_test(ParallelSafetyFilter(_StubSwarm(), form="dcbf"), num_cycles=10)

    class NoSpec(_StubSwarm):
        control_spec = None

    with pytest.raises(TypeError, match="control_spec"):
        ParallelSafetyFilter(NoSpec())
    with pytest.raises(TypeError, match="ParallelEnv"):
        ParallelSafetyFilter(gym.make(ENV_ID))


def test_parallel_action_bounds_must_match_the_spec():
    class WideSwarm(_StubSwarm):
        def action_space(self, agent):
            return spaces.Box(-2.0, 2.0, (2,), np.float32)

    with pytest.raises(ValueError, match="agent 'agent_0': action space bounds"):
        ParallelSafetyFilter(WideSwarm())


def test_parallel_unknown_agent_and_none_action_like_the_swarm():
    swarm = pytest.importorskip("ocbf_gym.envs.unicycle_swarm_v0")
    raw = swarm.parallel_env(n_agents=3)
    env = ParallelSafetyFilter(swarm.parallel_env(n_agents=3), form="dcbf", horizon=1)
    raw.reset(seed=0)
    env.reset(seed=0)
    for e in (raw, env):
        with pytest.raises(ValueError, match="unknown agent 'bogus' in actions"):
            e.step({"bogus": [0.0, 0.0]})
    # None: the agent stands still, as in the unwrapped swarm; no filter result for it
    before = env.unwrapped._poses.copy()
    actions = {"agent_0": None, "agent_1": np.array([0.3, 0.1])}
    _, _, _, _, infos = env.step(actions)
    raw.step(actions)
    np.testing.assert_array_equal(env.unwrapped._poses[0], before[0])
    np.testing.assert_array_equal(env.unwrapped._poses[0], raw._poses[0])
    assert "safety" not in infos["agent_0"] and "safety" in infos["agent_1"]
    assert set(env.last_results) == {"agent_1"}
    # an agent that has left the world: its action is ignored, as by the unwrapped swarm
    env.unwrapped._poses[2, :2] = 10.0  # outside the arena: terminates on the next step
    _, _, terms, _, _ = env.step({a: np.array([0.1, 0.0]) for a in env.agents})
    assert terms["agent_2"] and "agent_2" not in env.agents
    env.step({})  # everyone stands still; agent_2's terminal observation is gone now
    _, _, _, _, infos = env.step({"agent_2": np.array([0.1, 0.0])})
    assert "agent_2" not in infos and "agent_2" not in env.last_results


def _greedy_unicycle(obs: np.ndarray) -> np.ndarray:
    """Full speed, turning towards the centre of the agent's goal rectangle (obs[3:7])."""
    x, y, theta = obs[:3]
    gx, gy = (obs[3] + obs[5]) / 2, (obs[4] + obs[6]) / 2
    err = (np.arctan2(gy - y, gx - x) - theta + np.pi) % (2 * np.pi) - np.pi
    return np.array([np.inf, 3.0 * err])


def test_parallel_filter_on_swarm_env_if_present():
    swarm = pytest.importorskip("ocbf_gym.envs.unicycle_swarm_v0")
    env = ParallelSafetyFilter(swarm.parallel_env(n_agents=4), form="dcbf", horizon=1)
    assert env.n_compiled == 1
    for seed in range(2):
        obs, _ = env.reset(seed=seed)
        for _ in range(30):
            if not env.agents:
                break
            actions = {}
            for a in env.agents:
                space = env.action_space(a)
                actions[a] = np.clip(_greedy_unicycle(obs[a]), space.low, space.high)
            obs, _, _, _, infos = env.step(actions)
            for info in infos.values():
                assert "safety" in info
                assert info["cost"] == 0.0


def test_wrappers_that_change_observations_or_actions_must_sit_outside_the_filter():
    """Underneath the filter they would make it decode a state that does not exist or change
    its safe action afterwards (found: NormalizeObservation let the robot collide)."""
    start = {"start": (-4.0, -4.0, 0.0, 0.0)}
    same_shape = [
        lambda e: gym.wrappers.NormalizeObservation(e),
        lambda e: gym.wrappers.TransformAction(e, lambda a: -np.asarray(a), e.action_space),
        lambda e: gym.wrappers.TimeAwareObservation(e),
    ]
    for wrap in same_shape:
        with pytest.raises(ValueError, match="between the safety filter and the environment"):
            SafetyFilter(wrap(gym.make(ENV_ID, **start)), form="dcbf")
    # outside the filter they are fine, and so are plain wrappers underneath
    env = gym.wrappers.NormalizeObservation(
        SafetyFilter(gym.wrappers.RecordEpisodeStatistics(gym.make(ENV_ID, **start)), form="dcbf")
    )
    env.reset(seed=0)
    for _ in range(60):
        _, _, term, trunc, info = env.step(np.array([1.0, 1.0]))  # straight at the obstacle
        assert not info["collision"]
        if term or trunc:
            break


@pytest.mark.parametrize(
    "bad",
    [{"a": 1.0}, np.array([object(), object()]), np.array([0.5 + 1j, 0.0]), "0.5", [0.5], None],
)
def test_a_malformed_proposal_is_a_value_error_naming_the_action(bad):
    """A dict, an object or complex array (whose imaginary part would be dropped), a string,
    a wrong size: each is a caller's bug, refused at once with the action named."""
    env = SafetyFilter(gym.make(ENV_ID))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="proposed action must be 2"):
        env.step(bad)


def test_a_previous_plan_fallback_stays_inside_the_action_box():
    """A plan's input may sit a rounding error outside its bound (IPOPT relaxes bounds by
    1e-8 relative); the applied fallback input is clipped into the box."""
    from ocbf_gym.controllers import PlanMemory
    from ocbf_gym.mpc import MPC

    spec = gym.make(ENV_ID).unwrapped.control_spec()
    mpc = MPC.filter(spec, "dcbf", 4)
    good = mpc.solve([-5.0, -5.0, 0.0, 0.0], [1.0, 1.0], [[-2.0, -2.25, 1.5]])
    assert good.success
    u = good.u.copy()
    u[1] = spec.system.u_ub + 1e-8  # the plan's next input, just outside its bound
    object.__setattr__(good, "u", u)
    mem = PlanMemory()
    mem.record(good)
    failed = mpc.solve([-5.0, -5.0, 0.0, 0.0], [1.0, 1.0], [[-2.0, -2.25, 1.5]])
    object.__setattr__(failed, "success", False)
    mem.record(failed)
    u, how = mem.fallback(failed, spec, np.zeros(4))
    assert how == "previous_plan[1]"
    assert np.all(u <= spec.system.u_ub) and np.all(u >= spec.system.u_lb)


def test_mpcs_lists_every_mpc_the_filter_solves_with():
    spec = gym.make("ocbf_gym/DoubleIntegrator-v0").unwrapped.control_spec()
    plain = SafetyFilterController(spec, horizon=1, certified=False)
    assert plain.mpcs == (plain.mpc,)
    cert = SafetyFilterController(spec, horizon=1)
    assert cert.certified and cert.mpc in cert.mpcs
    assert cert.mpcs == tuple(cert._certified.mpcs)
    twin = cert.twin()
    assert twin.mpcs == cert.mpcs  # twins share the compiled problems

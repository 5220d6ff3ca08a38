"""ocbf_gym.evaluation: episodes, summaries, resumable sweeps, executors, ANOVA."""

from __future__ import annotations

import importlib
import json

import gymnasium as gym
import numpy as np
import pytest

import ocbf_gym  # noqa: F401
from ocbf_gym import MPCController, forms
from ocbf_gym.evaluation import (
    EpisodeRecord,
    Method,
    evaluate,
    load_results,
    one_way_anova,
    summarize,
    summarize_by,
    sweep,
)
from ocbf_gym.wrappers import SafetyFilter

CROWD = "ocbf_gym/UnicycleCrowd-v0"
ENV_ID = "ocbf_gym/DoubleIntegrator-v0"
RANDOM = [Method("random-a", policy="random"), Method("random-b", policy="random")]


# ------------------------------------------------------------------ evaluate
def test_evaluate_random_policy_records_and_summary():
    res = evaluate(CROWD, "random", seeds=[3, 4, 5], env_kwargs={"n_agents": 10})
    assert [r.seed for r in res.records] == [3, 4, 5]
    for r in res.records:
        assert isinstance(r, EpisodeRecord) and r.error is None
        assert r.time >= 1 and np.isfinite(r.path_length) and r.path_length >= 0
        assert r.n_solves == 0 and np.isnan(r.solve_time_median)
        assert r.path_length <= 0.04 * r.time + 1e-9  # v_max dt per step
    s = res.summary
    assert s["n"] == 3 and 0 <= s["success_rate"] <= 1
    # same seeds, same episodes (the random policy is seeded with the episode seed)
    again = evaluate(CROWD, "random", seeds=[3, 4, 5], env_kwargs={"n_agents": 10})
    np.testing.assert_equal(
        [r.to_dict() for r in again.records], [r.to_dict() for r in res.records]
    )


def test_evaluate_mpc_controller_solve_stats():
    res = evaluate(
        CROWD,
        lambda env: MPCController.from_env(env, horizon=8, form=forms.GOCBF(s0=0.05, weight=1e4)),
        seeds=[0],
        env_kwargs={"n_agents": 5},
    )
    r = res.records[0]
    assert r.success and not r.collision and r.min_h > -1e-6
    assert r.n_solves == r.time
    assert 0 < r.solve_time_median <= r.solve_time_p95 <= r.solve_time_max
    # bounds of the set-up: at least the distance from the start to the nearest point of the
    # goal rectangle, at most the top speed times the episode's duration
    u = gym.make(CROWD, n_agents=5).unwrapped
    nearest = np.clip(u.start[:2], u.goal[:2], u.goal[2:])
    v_max, dt = u.system.u_ub[0], u.system.dt
    assert np.linalg.norm(nearest - u.start[:2]) <= r.path_length <= v_max * dt * r.time + 1e-9
    assert res.summary["time_mean"] == r.time and res.summary["time_std"] == 0.0


def test_evaluate_other_registered_env():
    res = evaluate("ocbf_gym/DoubleIntegrator-v0", "random", n_episodes=2)
    assert len(res.records) == 2 and res.summary["n"] == 2


def test_evaluate_records_errors_and_goes_on():
    class Exploding:
        def predict(self, obs, state=None, episode_start=None, deterministic=True):
            raise RuntimeError("boom")

    res = evaluate(CROWD, Exploding(), seeds=[0, 1], env_kwargs={"n_agents": 2})
    assert [r.error for r in res.records] == ["RuntimeError: boom"] * 2
    assert res.summary["errors"] == 2 and res.summary["success_rate"] == 0
    with pytest.raises(RuntimeError, match="boom"):
        evaluate(CROWD, Exploding(), seeds=[0], env_kwargs={"n_agents": 2}, catch_errors=False)


def test_summarize_uses_successful_episodes_only():
    recs = [
        {
            "success": True,
            "collision": False,
            "time": 100,
            "path_length": 3.0,
            "infeasible_steps": 0,
            "interventions": 0,
            "solve_time_median": 0.01,
        },
        {
            "success": True,
            "collision": False,
            "time": 120,
            "path_length": 4.0,
            "infeasible_steps": 2,
            "interventions": 0,
            "solve_time_median": 0.02,
        },
        {
            "success": False,
            "collision": True,
            "time": 30,
            "path_length": 1.0,
            "infeasible_steps": 5,
            "interventions": 0,
            "solve_time_median": None,
        },
    ]
    s = summarize(recs)
    assert s["success_rate"] == pytest.approx(2 / 3)
    assert s["collision_rate"] == pytest.approx(1 / 3)
    assert s["time_mean"] == 110 and s["time_std"] == pytest.approx(np.std([100, 120], ddof=1))
    assert s["distance_mean"] == 3.5
    assert s["infeasible_steps_mean"] == pytest.approx(7 / 3)


# ------------------------------------------------------------------ sweeps
def _table(records):
    return {
        k: {f: v for f, v in s.items() if f != "solve_time_median"}
        for k, s in summarize_by(records, ("method", "n_agents")).items()
    }


def _strip(rec):
    # wall and solve times are measurements, not outcomes
    return {k: v for k, v in rec.items() if k != "wall_time" and not k.startswith("solve_time")}


def test_interrupted_sweep_resumes_to_the_same_table(tmp_path):
    methods = [RANDOM[0], Method("gocbf", "gocbf", {"s0": 0.05, "weight": 1e4})]
    kwargs = dict(grid={"n_agents": [3, 6]}, seeds=range(3), executor="serial", progress=False)
    full = sweep(CROWD, methods, out=tmp_path / "full.jsonl", **kwargs)
    assert full.n_run == 12 and full.n_skipped == 0
    assert summarize_by(full.records)[("gocbf",)]["success_rate"] > 0

    out = tmp_path / "part.jsonl"
    seen = []

    def stop_after_five(rec):
        seen.append(rec["key"])
        if len(seen) == 5:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        sweep(CROWD, methods, out=out, on_record=stop_after_five, **kwargs)
    assert len(load_results(out)) == 5
    ran = []
    resumed = sweep(CROWD, methods, out=out, on_record=lambda r: ran.append(r["key"]), **kwargs)
    assert resumed.n_skipped == 5 and resumed.n_run == 7
    assert not set(ran) & set(seen)  # no episode ran twice
    keys = [r["key"] for r in load_results(out)]
    assert len(keys) == len(set(keys)) == 12
    np.testing.assert_equal(_table(resumed.records), _table(full.records))
    np.testing.assert_equal([_strip(r) for r in resumed.records], [_strip(r) for r in full.records])
    # a third run does nothing
    assert sweep(CROWD, methods, out=out, **kwargs).n_run == 0


def test_torn_last_line_is_skipped_and_rerun(tmp_path):
    out = tmp_path / "r.jsonl"
    kwargs = dict(grid={"n_agents": [2]}, seeds=range(3), executor="serial", progress=False)
    first = sweep(CROWD, RANDOM[:1], out=out, **kwargs)
    lines = out.read_text().splitlines()
    out.write_text("\n".join(lines[:2]) + "\n" + lines[2][:20])  # crash mid-write
    with pytest.warns(RuntimeWarning, match="malformed"):
        again = sweep(CROWD, RANDOM[:1], out=out, **kwargs)
    assert again.n_run == 1
    np.testing.assert_equal([_strip(r) for r in again.records], [_strip(r) for r in first.records])


def test_process_executor_matches_serial(tmp_path):
    kwargs = dict(grid={"n_agents": [4]}, seeds=range(3), progress=False)
    a = sweep(CROWD, RANDOM, executor="serial", **kwargs)
    b = sweep(CROWD, RANDOM, executor="process", jobs=2, out=tmp_path / "p.jsonl", **kwargs)
    np.testing.assert_equal([_strip(r) for r in a.records], [_strip(r) for r in b.records])
    assert len(load_results(tmp_path / "p.jsonl")) == 6


def test_ray_executor_local(tmp_path):
    ray = pytest.importorskip("ray", reason="ray is not installed (extra 'ray')")
    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        kwargs = dict(grid={"n_agents": [3]}, seeds=range(2), progress=False)
        a = sweep(CROWD, RANDOM[:1], executor="serial", **kwargs)
        b = sweep(CROWD, RANDOM[:1], executor="ray", out=tmp_path / "ray.jsonl", **kwargs)
        np.testing.assert_equal([_strip(r) for r in a.records], [_strip(r) for r in b.records])
    finally:
        if started:
            ray.shutdown()


def test_sweep_records_controller_errors_and_goes_on(tmp_path):
    # an MPC method on an env without control_spec(): the controller raises in every episode
    methods = [Method("mpc-on-cartpole", "dcbf"), Method("random", policy="random")]
    res = sweep(
        "CartPole-v1",
        methods,
        seeds=range(2),
        executor="serial",
        progress=False,
        out=tmp_path / "e.jsonl",
    )
    errs = [r for r in res.records if r["method"] == "mpc-on-cartpole"]
    assert len(errs) == 2 and all("control_spec" in r["error"] for r in errs)
    ok = [r for r in res.records if r["method"] == "random"]
    assert len(ok) == 2 and all(r["error"] is None for r in ok)
    assert summarize(errs)["errors"] == 2


def test_sweep_validation():
    with pytest.raises(ValueError, match="unknown method name 'odcbf-fast'"):
        sweep(CROWD, ["odcbf-fast"], seeds=[0], executor="serial")
    with pytest.raises(ValueError, match="unknown CBF form"):
        Method("mine", "not-a-form")
    with pytest.raises(ValueError, match="unknown policy"):
        Method("mine", policy="telepathy")
    with pytest.raises(ValueError, match="unique"):
        sweep(CROWD, [RANDOM[0], RANDOM[0]], seeds=[0], executor="serial")
    with pytest.raises(ValueError, match="unknown environment"):
        sweep("nope/Nothing-v0", RANDOM, seeds=[0], executor="serial")
    with pytest.raises(ValueError, match="unknown executor"):
        sweep(CROWD, RANDOM, seeds=[0], executor="mpi", progress=False)


TRIPLE = "ocbf_gym/TripleIntegrator-v0"


def test_sweep_list_and_dict_kwargs_share_one_cached_controller(monkeypatch):
    sweep_mod = importlib.import_module("ocbf_gym.evaluation.sweep")
    builds = []
    real_build = Method.build

    def counting_build(self, env):
        builds.append(self.label)
        return real_build(self, env)

    monkeypatch.setattr(Method, "build", counting_build)
    monkeypatch.setattr(sweep_mod, "_CACHE", {})
    methods = [
        Method("rnd", policy="random"),
        # a nested solver option ("qpsol_options" of the SQP backends) holds a dict
        Method(
            "m",
            "dcbf",
            backend="sqp-qrqp",
            settings={"solver_options": {"qpsol_options": {"max_iter": 30}}},
        ),
    ]
    res = sweep(
        TRIPLE,
        methods,
        seeds=[0, 1],
        env_kwargs={"start": [-2.0, 0, 0]},
        max_steps=3,
        executor="serial",
        progress=False,
    )
    assert [r["error"] for r in res.records] == [None] * 4
    assert sorted(builds) == ["m", "rnd"]  # one build per method, reused over the seeds
    assert res.records[0]["start"] == [-2.0, 0, 0]


def test_sweep_numpy_grid_values_are_written_and_resumed(tmp_path):
    out = tmp_path / "np.jsonl"
    kwargs = dict(seeds=[0], executor="serial", progress=False, out=out)
    first = sweep(
        CROWD,
        RANDOM[:1],
        grid={"n_agents": np.array([2, 3])},
        env_kwargs={"max_episode_steps": np.int64(5)},
        **kwargs,
    )
    assert first.n_run == 2 and [r["error"] for r in first.records] == [None, None]
    rec = load_results(out)[0]
    assert rec["n_agents"] == 2 and rec["max_episode_steps"] == 5
    # plain Python values name the same episodes: nothing runs again
    again = sweep(
        CROWD, RANDOM[:1], grid={"n_agents": [2, 3]}, env_kwargs={"max_episode_steps": 5}, **kwargs
    )
    assert again.n_run == 0 and again.n_skipped == 2
    assert len(load_results(out)) == 2
    with pytest.raises(ValueError, match=r"env_kwargs\['x'\] must be JSON-serialisable"):
        sweep(CROWD, RANDOM[:1], env_kwargs={"x": object()}, **kwargs)


def test_sweep_rejects_bad_grid_values():
    ok = dict(seeds=[0], executor="serial", progress=False)
    with pytest.raises(ValueError, match=r"grid\['barrier'\] must be a non-string sequence"):
        sweep(TRIPLE, RANDOM[:1], grid={"barrier": "ball"}, **ok)
    with pytest.raises(ValueError, match=r"grid\['n_agents'\] must be a non-string sequence"):
        sweep(CROWD, RANDOM[:1], grid={"n_agents": 3}, **ok)
    with pytest.raises(ValueError, match=r"grid\['n_agents'\] must hold at least one value"):
        sweep(CROWD, RANDOM[:1], grid={"n_agents": []}, **ok)
    with pytest.raises(ValueError, match=r"grid\['n_agents'\] must hold distinct values"):
        sweep(CROWD, RANDOM[:1], grid={"n_agents": [3, np.int64(3)]}, **ok)


def test_sweep_rejects_repeated_seeds(tmp_path):
    out = tmp_path / "dup.jsonl"
    with pytest.raises(ValueError, match=r"seeds must be distinct, got \[0\]"):
        sweep(CROWD, RANDOM[:1], seeds=[0, 1, 0], executor="serial", progress=False, out=out)
    assert load_results(out) == []  # raised before any episode ran


@pytest.mark.parametrize("max_steps", [0, -3, 2.5, True, "5", float("inf")])
def test_bad_max_steps_is_rejected(max_steps):
    with pytest.raises(ValueError, match=r"max_steps must be an integer >= 1"):
        evaluate(TRIPLE, "random", seeds=[0], max_steps=max_steps)
    with pytest.raises(ValueError, match=r"max_steps must be an integer >= 1"):
        sweep(TRIPLE, RANDOM[:1], seeds=[0], max_steps=max_steps, executor="serial")


@pytest.mark.parametrize("seeds", [[1.7], [True], [-1], ["0"], [None]])
def test_bad_seeds_are_rejected(seeds):
    with pytest.raises(ValueError, match=r"every seed must be an integer >= 0"):
        evaluate(TRIPLE, "random", seeds=seeds)
    with pytest.raises(ValueError, match=r"every seed must be an integer >= 0"):
        sweep(TRIPLE, RANDOM[:1], seeds=seeds, executor="serial")


def test_empty_seeds_and_bad_n_episodes_are_rejected():
    with pytest.raises(ValueError, match="seeds must hold at least one seed"):
        evaluate(TRIPLE, "random", seeds=[])
    with pytest.raises(ValueError, match="seeds must hold at least one seed"):
        sweep(TRIPLE, RANDOM[:1], seeds=[], executor="serial")
    for n in (float("inf"), float("nan"), 0, 2.5, True, "3"):
        with pytest.raises(ValueError, match="n_episodes must be an integer >= 1"):
            evaluate(TRIPLE, "random", n_episodes=n)


def test_max_steps_caps_the_episode_and_integral_values_are_accepted():
    res = evaluate(TRIPLE, "random", seeds=np.array([0, 1]), max_steps=2.0, n_episodes=1)
    assert [r.seed for r in res.records] == [0, 1]
    assert [r.time for r in res.records] == [2, 2]
    assert all(isinstance(r.seed, int) for r in res.records)


def test_results_file_is_json_lines(tmp_path):
    out = tmp_path / "r.jsonl"
    sweep(
        CROWD,
        RANDOM[:1],
        grid={"n_agents": [2]},
        seeds=[0],
        executor="serial",
        progress=False,
        out=out,
    )
    rec = json.loads(out.read_text().splitlines()[0])
    for field in (
        "key",
        "method",
        "n_agents",
        "seed",
        "success",
        "collision",
        "time",
        "path_length",
        "min_h",
        "infeasible_steps",
        "interventions",
        "solve_time_median",
        "wall_time",
    ):
        assert field in rec


# ------------------------------------------------------------------ ANOVA
def test_anova_matches_scipy_and_decomposes():
    stats = pytest.importorskip("scipy.stats")
    rng = np.random.default_rng(1)
    groups = {f"g{i}": rng.normal(i * 0.3, 1.0, size=20 + 5 * i) for i in range(4)}
    tab = one_way_anova(groups)
    ref = stats.f_oneway(*groups.values())
    assert tab.F == pytest.approx(ref.statistic, rel=1e-12)
    assert tab.p_value == pytest.approx(ref.pvalue, rel=1e-9)
    assert tab.ss_total == pytest.approx(
        np.sum(
            (np.concatenate(list(groups.values())) - np.concatenate(list(groups.values())).mean())
            ** 2
        )
    )
    assert tab.ss_between + tab.ss_within == pytest.approx(tab.ss_total)
    assert (tab.df_between, tab.df_within, tab.df_total) == (3, 4 * 20 + 30 - 4, 109)
    assert tab.F_crit == pytest.approx(stats.f.ppf(0.95, 3, 106))
    assert "Between Group" in tab.to_markdown()


def test_anova_reproduces_paper_table2_f_crit():
    # Table 2, N = 20: DF (3, 346) -> F crit 2.631; N = 50: DF (3, 299) -> 2.635
    g = {str(i): np.arange(i, i + 87.5, 1.0)[: 88 if i < 2 else 87] for i in range(4)}
    tab = one_way_anova(g)
    assert tab.df_within == 346 and tab.F_crit == pytest.approx(2.631, abs=1e-3)


def test_anova_validation():
    with pytest.raises(ValueError, match="two non-empty groups"):
        one_way_anova({"a": [1.0, 2.0], "b": []})
    with pytest.raises(ValueError, match="more observations"):
        one_way_anova({"a": [1.0], "b": [2.0]})


def test_resumed_sweep_with_other_settings_is_an_error(tmp_path):
    """Records are reused only with the settings they were made with: a sweep asked with
    another max_steps or another form must not get the old episodes back."""
    out = tmp_path / "r.jsonl"
    kw = dict(seeds=[0, 1], out=out, executor="serial", progress=False)
    first = sweep(ENV_ID, [Method("rand", policy="random")], max_steps=3, **kw)
    assert first.n_run == 2
    again = sweep(ENV_ID, [Method("rand", policy="random")], max_steps=3, **kw)
    assert again.n_run == 0 and again.n_skipped == 2  # same settings: resumed
    with pytest.raises(ValueError, match="made with other settings"):
        sweep(ENV_ID, [Method("rand", policy="random")], max_steps=5, **kw)
    with pytest.raises(ValueError, match="made with other settings"):
        sweep(ENV_ID, [Method("rand", "dcbf", horizon=2)], max_steps=3, seeds=[0], out=out,
              executor="serial", progress=False)  # fmt: skip
    # settings a random policy does not use, the backend and NumPy/int-vs-float forms of the
    # same numbers do not count
    assert sweep(ENV_ID, [Method("rand", policy="random", horizon=4, backend="ipopt")],
                 max_steps=np.int64(3), **kw).n_run == 0  # fmt: skip
    # a record that stores no settings is refused too: tests/test_sweep.py


def test_infeasible_steps_count_a_step_once_behind_a_filter():
    """An MPC policy behind a safety filter: a step where both solves fail counts once."""
    env = gym.make(ENV_ID)
    from ocbf_gym.mpc import MPCSettings

    settings = MPCSettings(backend="ipopt", solver_options={"ipopt.max_iter": 1})
    fenv = SafetyFilter(env, form="dcbf", horizon=4, settings=settings)
    ctrl = MPCController.from_env(env, horizon=4, form="dcbf", settings=settings)
    rec = evaluate(fenv, ctrl, seeds=[0], max_steps=10).records[0]
    assert rec.time == 10 and 0 < rec.infeasible_steps <= 10


def test_evaluate_refuses_a_vector_env():
    venv = gym.make_vec(ENV_ID, num_envs=2, vectorization_mode="sync")
    with pytest.raises(TypeError, match="single environment"):
        evaluate(venv, "random", seeds=[0])


def test_evaluate_refuses_a_controller_built_for_another_task():
    """A crowd controller built for radius-0.1 agents is refused on radius-0.15 agents, whose
    observation has the same size: its barrier would not be the env's."""
    big = gym.make(CROWD, n_agents=30, agent_radius=0.15, spawn_clearance=0.6)
    small = gym.make(CROWD, n_agents=30)
    ctrl = MPCController.from_env(small, horizon=8, form=forms.GOCBF(0.05, 1e4))
    with pytest.raises(ValueError, match="decoder differ"):
        evaluate(big, ctrl, seeds=[0])
    other = gym.make(ENV_ID, obstacles=[])
    with pytest.raises(ValueError, match="number of barriers"):
        evaluate(other, MPCController.from_env(gym.make(ENV_ID)), seeds=[0])
    # a deliberate mismatch (an inflated safety radius) is allowed on request
    res = evaluate(big, ctrl, seeds=[0], max_steps=2, check_task=False)
    assert res.records[0].error is None

"""Sec. 5.3 experiment (Table 1-3, Fig. 9) and the safety filters on the unicycle envs."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from ocbf_gym import forms
from ocbf_gym.evaluation import Method, load_results, sweep
from ocbf_gym.experiments import get_section, multi_agent
from ocbf_gym.experiments.report import read_verdicts


def test_methods_are_the_papers():
    m = multi_agent.METHODS
    assert list(m) == [
        "MPC-ODCBF gamma=0.1",
        "MPC-ODCBF gamma=0.9",
        "MPC-GOCBF s0=0.01",
        "MPC-GOCBF s0=0.05",
    ]
    made = [forms.make(x.form, **dict(x.form_kwargs)) for x in m.values()]
    assert [type(f).__name__ for f in made] == ["ODCBF", "ODCBF", "GOCBF", "GOCBF"]
    assert [made[0].gamma, made[1].gamma, made[2].s0, made[3].s0] == [0.1, 0.9, 0.01, 0.05]
    assert get_section("multi-agent") is multi_agent.run


def test_run_writes_tables_and_resumes(tmp_path):
    pytest.importorskip("matplotlib")
    pytest.importorskip("scipy")
    out = tmp_path / "ma"
    summary = multi_agent.run(out, episodes=2, n_agents=(4,), executor="serial", progress=False)
    assert summary == out / "summary.md" and summary.exists()
    for name in (
        "table1.md",
        "table1.csv",
        "anova_time.md",
        "anova_time.csv",
        "anova_distance.md",
        "anova_distance.csv",
        "fig9.png",
        "fig10.csv",
        "results.jsonl",
    ):
        assert (out / name).exists(), name
    recs = load_results(out / "results.jsonl")
    assert len(recs) == 8
    # paired: the same seeds for every method
    seeds = {m: sorted(r["seed"] for r in recs if r["method"] == m) for m in multi_agent.METHODS}
    assert all(s == [0, 1] for s in seeds.values())
    with (out / "table1.csv").open() as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["Metric", "Method", "4"] and len(rows) == 1 + 12
    text = summary.read_text()
    assert "## Verdicts" in text and "Table 1, ours (paper)" in text and "MPC-GOCBF s0=0.05" in text
    assert "multi_agent.run(out_dir, episodes=2, n_agents=(4,), executor='serial')" in text
    # one crowd size the paper did not run: none of its claims is tested, and that is said
    verdicts = read_verdicts(out / "verdicts.json")
    assert len(verdicts) == 5 and {c.verdict for c in verdicts} == {"not tested"}
    multi_agent.run(out, episodes=2, n_agents=(4,), executor="serial", progress=False)
    assert len(load_results(out / "results.jsonl")) == 8  # nothing ran twice


def test_errored_episodes_are_retried_and_all_errors_raise(tmp_path):
    """A results file poisoned by a broken run: reported loudly, and re-run by default."""
    import json

    pytest.importorskip("matplotlib")
    pytest.importorskip("scipy")
    out = tmp_path / "ma"
    kw = {"episodes": 1, "n_agents": (4,), "executor": "serial", "progress": False}
    multi_agent.run(out, **kw)
    path = out / "results.jsonl"
    recs = [json.loads(line) for line in path.read_text().splitlines()]
    good = [r["success"] for r in recs]
    path.write_text(
        "".join(json.dumps({**r, "success": False, "error": "ImportError: x"}) + "\n" for r in recs)
    )
    with pytest.raises(RuntimeError, match="all 4 episodes errored"):
        multi_agent.run(out, retry_errors=False, **kw)
    assert "4 episodes errored" in (out / "summary.md").read_text()
    multi_agent.run(out, **kw)  # retry_errors=True by default: the 4 episodes run again
    latest = {r["key"]: r for r in load_results(path)}
    assert len(latest) == 4 and not any(r.get("error") for r in latest.values())
    assert sorted(r["success"] for r in latest.values()) == sorted(good)
    assert "errored**" not in (out / "summary.md").read_text()


def test_table1_rows_and_anova_from_records():
    pytest.importorskip("scipy")
    rng = np.random.default_rng(0)
    recs = []
    for i, m in enumerate(multi_agent.METHODS):
        for s in range(10):
            ok = s < 8 - i
            recs.append(
                {
                    "method": m,
                    "n_agents": 20,
                    "seed": s,
                    "success": ok,
                    "collision": not ok,
                    "time": float(100 + 10 * i + rng.normal()),
                    "path_length": float(3.5 + rng.normal(0, 0.1)),
                    "infeasible_steps": 0,
                    "interventions": 0,
                    "solve_time_median": 0.01,
                }
            )
    rows, _ = multi_agent.table1_rows(recs, list(multi_agent.METHODS), [20])
    assert rows[0] == ["Success Rate", "MPC-ODCBF gamma=0.1", "80%"]
    assert rows[3] == ["Success Rate", "MPC-GOCBF s0=0.05", "50%"]
    assert rows[4][0] == "Average Time" and abs(float(rows[4][2].split("/")[0]) - 100) < 2
    tabs = multi_agent.anova_tables(recs, list(multi_agent.METHODS), [20], "time")
    t = tabs[20]
    assert t.df_between == 3 and t.df_within == (8 + 7 + 6 + 5) - 4
    assert t.p_value < 1e-6  # means 10 steps apart with unit noise


def test_change_rates_of_fig10(tmp_path):
    """(SR_n - SR_20) / SR_20 per method, from records and from the paper's Table 1."""
    from ocbf_gym.evaluation import summarize_by

    methods = list(multi_agent.METHODS)
    extra = {"time": 100.0, "path_length": 3.5, "infeasible_steps": 0, "interventions": 0}
    recs = [
        {"method": m, "n_agents": n, "seed": s, "success": s < k, "collision": s >= k, **extra}
        for m in methods[:2]
        for n, k in ((20, 8), (30, 6), (50, 0))
        for s in range(10)
    ]
    summ = summarize_by(recs, ("method", "n_agents"))
    rates = multi_agent.change_rates(summ, methods, (20, 30, 50))
    assert rates[methods[0]] == pytest.approx([0.0, -0.25, -1.0])
    assert rates[methods[2]] == [None, None, None]  # no records: no rate, never a made-up 0
    paper = multi_agent.paper_change_rates(methods, (20, 30, 40, 50))
    # GOCBF s0 = 0.01: 98 % -> 97 / 94 / 97 %; ODCBF gamma = 0.1 at 50 agents is illegible
    assert paper["MPC-GOCBF s0=0.01"] == pytest.approx([0.0, -1 / 98, -4 / 98, -1 / 98])
    assert paper["MPC-ODCBF gamma=0.1"][3] is None
    pytest.importorskip("matplotlib")
    with pytest.raises(ValueError, match="one change rate per crowd size"):
        multi_agent.figure10(tmp_path / "fig10.png", rates, paper, (20, 30, 50))
    paper = multi_agent.paper_change_rates(methods, (20, 30, 50))
    multi_agent.figure10(tmp_path / "fig10.png", rates, paper, (20, 30, 50))
    assert (tmp_path / "fig10.png").stat().st_size > 0


SUCCESSES = {  # of 20 episodes, at 20, 30, 40, 50 agents: every claim of Sec. 5.3 holds
    "MPC-ODCBF gamma=0.1": (12, 11, 10, 9),
    "MPC-ODCBF gamma=0.9": (18, 16, 14, 12),
    "MPC-GOCBF s0=0.01": (19, 19, 18, 18),
    "MPC-GOCBF s0=0.05": (18, 18, 17, 17),
}


def _records(successes=SUCCESSES, distance_offset_at_20=0.0):
    """20 paired episodes per method and crowd size: times 10 steps apart per method (with
    unit noise), distances the same for every method at 20 agents (but for the offset) and
    0.5 m apart at the others."""
    rng = np.random.default_rng(1)
    recs = []
    for i, (m, counts) in enumerate(successes.items()):
        for n, k in zip(multi_agent.N_AGENTS, counts, strict=True):
            spread = distance_offset_at_20 * i if n == 20 else 0.5 * i
            for s in range(20):
                recs.append(
                    {"method": m, "n_agents": n, "seed": s, "success": s < k,
                     "collision": s >= k, "time": float(100 + 10 * i + rng.normal()),
                     "path_length": 3.0 + 0.01 * s + spread, "infeasible_steps": 0,
                     "interventions": 0}
                )  # fmt: skip
    return recs


def _verdicts(recs):
    from ocbf_gym.evaluation import summarize_by

    methods, sizes = list(multi_agent.METHODS), multi_agent.N_AGENTS
    summ = summarize_by(recs, ("method", "n_agents"))
    return [
        c.holds
        for c in multi_agent.check_claims(
            summ,
            multi_agent.anova_tables(recs, methods, sizes, "time"),
            multi_agent.anova_tables(recs, methods, sizes, "path_length"),
            methods,
            sizes,
        )
    ]


def test_sec53_verdicts_follow_the_records():
    pytest.importorskip("scipy")
    assert _verdicts(_records()) == [True] * 5
    # each claim can fail
    flat = {m: (c[0],) * 4 for m, c in SUCCESSES.items()}  # no decrease, no change rates
    assert _verdicts(_records(flat))[0] is False
    swapped = {**SUCCESSES, "MPC-GOCBF s0=0.05": (20, 20, 20, 20)}  # stricter S_0 wins
    assert _verdicts(_records(swapped))[1] is False
    assert _verdicts(_records(distance_offset_at_20=0.5))[3] is False  # N = 20 differs too
    unstable = {**SUCCESSES, "MPC-GOCBF s0=0.01": (19, 5, 5, 5)}
    assert _verdicts(_records(unstable))[4] is False


# ------------------------------------------------------------------ safety filters
def test_safety_filter_cuts_collisions_of_random_policy_on_crowd():
    pytest.importorskip("ocbf_gym.wrappers")
    methods = [
        Method("random", policy="random"),
        Method(
            "random+GOCBF filter",
            policy="random",
            filter_form="gocbf",
            filter_kwargs={"s0": 0.01, "weight": 1e4},
            filter_horizon=8,
        ),
    ]
    # 100-step episodes (10 s) keep the test short; random walks collide early
    res = sweep(
        "ocbf_gym/UnicycleCrowd-v0",
        methods,
        grid={"n_agents": [40]},
        seeds=range(6),
        env_kwargs={"max_episode_steps": 100},
        executor="serial",
        progress=False,
    )
    coll = {
        m.label: sum(r["collision"] for r in res.records if r["method"] == m.label) for m in methods
    }
    filt = [r for r in res.records if r["method"] == "random+GOCBF filter"]
    assert sum(r["interventions"] for r in filt) > 0
    assert coll["random"] >= 2, coll  # the test means something
    # over 100 full episodes the filter cuts collisions by ~40 % (docs/readme/multi_agent.md),
    # not to zero: a forward-only unicycle pushed around by random proposals gets cornered
    assert coll["random+GOCBF filter"] < coll["random"], coll


def _greedy(obs: np.ndarray) -> np.ndarray:
    """Nominal swarm policy that ignores the others: full speed, turn towards the goal."""
    x, y, th = obs[:3]
    g = obs[3:7]
    e = (np.arctan2((g[1] + g[3]) / 2 - y, (g[0] + g[2]) / 2 - x) - th + np.pi) % (2 * np.pi)
    e -= np.pi
    return np.array([0.4 * max(np.cos(e), 0.0), np.clip(4 * e, -2, 2)], dtype=np.float32)


def _swarm_collisions(penv, seed: int) -> int:
    obs, _ = penv.reset(seed=seed)
    hit = set()
    while penv.agents:
        obs, _, _, _, infos = penv.step({a: _greedy(obs[a]) for a in penv.agents})
        hit |= {a for a, inf in infos.items() if inf["collision"]}
    return len(hit)


def test_parallel_safety_filter_cuts_collisions_on_swarm():
    """Goal-greedy proposals (random walks in the swarm rarely meet within a short test)."""
    wrappers = pytest.importorskip("ocbf_gym.wrappers")
    if not hasattr(wrappers, "ParallelSafetyFilter"):
        pytest.skip("ParallelSafetyFilter is not available in this install")
    from ocbf_gym.envs import unicycle_swarm_v0

    kw = dict(n_agents=8, arena_half_width=1.2, min_goal_distance=1.2, max_episode_steps=60)
    raw = sum(_swarm_collisions(unicycle_swarm_v0.parallel_env(**kw), s) for s in range(3))
    assert raw >= 4  # the test means something
    penv = wrappers.ParallelSafetyFilter(
        unicycle_swarm_v0.parallel_env(**kw), form=forms.GOCBF(s0=0.01, weight=1e4), horizon=5
    )
    filt = sum(_swarm_collisions(penv, s) for s in range(3))
    assert filt < raw / 2, (filt, raw)

"""ocbf_gym beside the libraries a user would otherwise pick: do-mpc and cbfpy.

    python benchmarks/peers.py [--repeats 3] [--episodes 30] [--out -]

**DI MPC** (Sec. 5.1: ``DoubleIntegrator-v0``, the paper's start, 100 steps, DCBF gamma = 0.1,
N = 8): ``MPCController`` with the default backend and with IPOPT, the naive ``casadi.Opti`` +
IPOPT baseline (:mod:`baseline`) and do-mpc's MPC (:class:`DoMPC`) on the same problem, each
closed loop in turn per repeat.  Formulation differences: none in the problem (the same
dynamics, Eq. 23 cost, bounds, and DCBF row h(f(x_k, u_k)) >= (1 - gamma) h(x_k) for k = 0..N-1);
do-mpc is given the goal and the obstacle as constants (Sec. 5.1's are static), solves with
IPOPT at its defaults and warm-starts IPOPT from its previous solution (primal and dual), as
do-mpc does.  The closed loops must agree to 1e-4.

**One-step CBF-QP filter** on ``DoubleIntegrator-v0`` (start (-3.5, -3.5) m at rest,
``start_noise=0.5``, 50-step episodes, so that the bare env's random walk stays in its box):
``SafetyFilter(env, form=DCBF(0.1), horizon=1, certified=False)`` (the paper's filter, the
same kind of decision as cbfpy's; the target is on it) and the default certified filter (which
also keeps a braking path inside the box, an NLP with a square root: FATROP) against cbfpy's
CBF filter (:class:`CbfpyFilter`, elastiqp backend, tolerance 1e-6) on the same seeded random
proposals (uniform in the action box), and the plain filter once more with
``MPCSettings(free_optimum=False)``, which runs its QP at every step as cbfpy does (by default
a step whose proposal satisfies the row is answered without a solver,
:mod:`ocbf_gym.mpc.free_optimum`).  Timed: the filter's decision per env step (for
ocbf_gym the wrapper's ``step`` minus the bare env's ``step``, measured in the same run; for
cbfpy the ``safety_filter`` call).
Formulation differences: ocbf_gym's filter is the discrete-time Eq. (6), h(x_1) >= (1 - gamma)
h(x_0) with x_1 the exact discrete step; cbfpy's is the continuous-time CBF condition of a
relative-degree-2 barrier (a high-order CBF: with h_1 = dh/dt + h, dh_1/dt + h_1 >= 0, class-K
functions alpha(h) = h), with its l1-relaxed QP (the row can be violated at a penalty); so the
two filters do not return the same actions, only the same kind of decision per step.

Each peer is skipped with a message when it is not installed (``pip install -e ".[bench]"``).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import time
import warnings

# cbfpy's recommended configuration (it warns without it): single-threaded XLA and BLAS, set
# before numpy and JAX load; on these problem sizes no solver here uses BLAS threads anyway
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import gymnasium as gym
import numpy as np
from _report import Report, add_out_argument, percentile
from baseline import OptiBaseline

import ocbf_gym  # noqa: F401
from ocbf_gym import MPCController, forms
from ocbf_gym.mpc import MPCSettings
from ocbf_gym.wrappers import SafetyFilter

DI = "ocbf_gym/DoubleIntegrator-v0"


def available(module: str) -> bool:
    """Whether ``module`` is installed (cbfpy also needs its elastiqp backend)."""
    names = ("cbfpy", "elastiqp") if module == "cbfpy" else (module,)
    return all(importlib.util.find_spec(n) is not None for n in names)


class DoMPC:
    """do-mpc's MPC of the Sec. 5.1 problem with the DCBF row, as a ``predict``-able policy."""

    def __init__(self, env, horizon: int = 8, gamma: float = 0.1) -> None:
        import casadi as ca
        import do_mpc

        spec = env.unwrapped.control_spec()
        sys_, cost = spec.system, spec.cost
        goal = np.concatenate([env.unwrapped.goal, np.zeros(2)])
        obst = env.unwrapped.obstacles[0]
        model = do_mpc.model.Model("discrete")
        x = model.set_variable("_x", "x", shape=(sys_.n_x, 1))
        u = model.set_variable("_u", "u", shape=(sys_.n_u, 1))
        model.set_rhs("x", sys_.step_expr(x, u))
        model.setup()
        mpc = do_mpc.controller.MPC(model)
        mpc.settings.n_horizon = horizon
        mpc.settings.t_step = sys_.dt
        mpc.settings.store_full_solution = False
        mpc.settings.nlpsol_opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": 0}
        e = x - goal
        Q, R, P = (ca.DM(m) for m in (cost.Q, cost.R, cost.P))
        mpc.set_objective(lterm=ca.bilin(Q, e, e) + ca.bilin(R, u, u), mterm=ca.bilin(P, e, e))
        mpc.bounds["lower", "_u", "u"] = sys_.u_lb
        mpc.bounds["upper", "_u", "u"] = sys_.u_ub
        mpc.bounds["lower", "_x", "x"] = sys_.x_lb
        mpc.bounds["upper", "_x", "x"] = sys_.x_ub

        def h(z):
            return (z[0] - obst[0]) ** 2 + (z[1] - obst[1]) ** 2 - obst[2] ** 2

        mpc.set_nl_cons("dcbf", (1 - gamma) * h(x) - h(sys_.step_expr(x, u)), ub=0)
        with _quiet():
            mpc.setup()
        self._dompc, self.n_x = mpc, sys_.n_x
        self._started = False

    def reset(self) -> None:
        self._dompc.reset_history()
        self._started = False

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        x0 = np.asarray(obs[: self.n_x], dtype=float).reshape(-1, 1)
        if not self._started:
            self._dompc.x0 = x0
            self._dompc.set_initial_guess()
            self._started = True
        u = self._dompc.make_step(x0)
        return np.asarray(u, dtype=np.float32).ravel(), state


class _quiet:
    """do-mpc prints while building; keep the report clean."""

    def __enter__(self):
        import contextlib
        import io

        self._cm = contextlib.redirect_stdout(io.StringIO())
        self._cm.__enter__()

    def __exit__(self, *exc):
        self._cm.__exit__(*exc)


def di_mpc(repeats: int) -> tuple[list[list], dict]:
    """The DI closed loop with every method, loop after loop per repeat."""
    makers = {
        "ocbf_gym default": lambda env: MPCController.from_env(env, 8, forms.DCBF(0.1)),
        "ocbf_gym ipopt": lambda env: MPCController.from_env(
            env, 8, forms.DCBF(0.1), backend="ipopt"
        ),
        "Opti + IPOPT": lambda env: OptiBaseline.from_env(env, 8, forms.DCBF(0.1)),
    }
    if available("do_mpc"):
        makers["do-mpc"] = lambda env: DoMPC(env)
    runs = {}
    for name, make in makers.items():
        env = gym.make(DI, terminate_on_goal=False)
        runs[name] = {"env": env, "ctrl": make(env), "t": [], "x": None}
    for _ in range(repeats):
        for r in runs.values():
            obs, _ = r["env"].reset(seed=0)
            r["ctrl"].reset()
            xs = [obs[:4].copy()]
            for _ in range(100):
                t0 = time.perf_counter()
                a, _ = r["ctrl"].predict(obs)
                r["t"].append(time.perf_counter() - t0)
                obs, *_ = r["env"].step(a)
                xs.append(obs[:4].copy())
            r["x"] = np.array(xs)
    ref = runs["Opti + IPOPT"]
    rows, summary = [], {}
    for name, r in runs.items():
        t = 1e3 * np.asarray(r["t"])
        med = float(np.median(t))
        dev = float(np.max(np.abs(r["x"] - ref["x"])))
        summary[name] = {"median": med, "p95": percentile(t, 95), "dev": dev}
        rows.append([name, f"{med:.3f}", f"{percentile(t, 95):.3f}",
                     f"{np.median(ref['t']) * 1e3 / med:.1f}", f"{dev:.1e}"])  # fmt: skip
    return rows, summary


class CbfpyFilter:
    """cbfpy's CBF-QP filter for the DI's circle (a relative-degree-2 barrier)."""

    def __init__(self, env) -> None:
        os.environ.setdefault("JAX_ENABLE_X64", "True")
        import jax.numpy as jnp
        from cbfpy import CBF, CBFConfig

        sys_ = env.unwrapped.system
        obst = np.asarray(env.unwrapped.obstacles[0], dtype=float)

        class Config(CBFConfig):
            def __init__(self):
                super().__init__(n=4, m=2, u_min=sys_.u_lb, u_max=sys_.u_ub,
                                 backend="elastiqp", solver_tol=1e-6)  # fmt: skip

            def f(self, z):
                return jnp.array([z[2], z[3], 0.0, 0.0])

            def g(self, z):
                return jnp.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])

            def h_2(self, z):
                d = z[:2] - obst[:2]
                return jnp.array([d @ d - obst[2] ** 2])

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.cbf = CBF.from_config(Config())
        self.jnp = jnp

    def __call__(self, state: np.ndarray, u_des: np.ndarray) -> np.ndarray:
        return np.asarray(self.cbf.safety_filter(self.jnp.asarray(state), self.jnp.asarray(u_des)))


def one_step_filter(episodes: int) -> tuple[list[list], dict]:
    """Per-step decision time of ocbf_gym's CBF-QP filter and cbfpy's, same proposals."""
    kw = {"start": (-3.5, -3.5, 0.0, 0.0), "start_noise": 0.5, "max_episode_steps": 50}
    bare = gym.make(DI, **kw)
    plain = SafetyFilter(gym.make(DI, **kw), form=forms.DCBF(0.1), certified=False)
    certified = SafetyFilter(gym.make(DI, **kw), form=forms.DCBF(0.1))
    peer = CbfpyFilter(gym.make(DI, **kw)) if available("cbfpy") else None
    solved = SafetyFilter(
        gym.make(DI, **kw), form=forms.DCBF(0.1), certified=False,
        settings=MPCSettings(free_optimum=False),
    )  # fmt: skip
    filters = {
        "ocbf_gym SafetyFilter.step": plain,
        "ocbf_gym SafetyFilter.step, every step solved": solved,
        "ocbf_gym SafetyFilter.step, certified": certified,
    }
    times = {"bare env.step": [], **{name: [] for name in filters}, "cbfpy safety_filter": []}
    for ep in range(episodes):
        for name, env in (("bare env.step", bare), *filters.items()):
            rng = np.random.default_rng(ep)
            obs, _ = env.reset(seed=ep)
            while True:
                a = rng.uniform(-1.0, 1.0, 2).astype(np.float32)
                t0 = time.perf_counter()
                obs, _, term, trunc, _ = env.step(a)
                times[name].append(time.perf_counter() - t0)
                if term or trunc:
                    break
        if peer is not None:
            rng = np.random.default_rng(ep)
            obs, _ = bare.reset(seed=ep)
            if ep == 0:
                peer(obs[:4], np.zeros(2))  # JIT compile, untimed
            while True:
                a = rng.uniform(-1.0, 1.0, 2)
                t0 = time.perf_counter()
                safe = peer(obs[:4], a)
                times["cbfpy safety_filter"].append(time.perf_counter() - t0)
                obs, _, term, trunc, _ = bare.step(safe.astype(np.float32))
                if term or trunc:
                    break
    base = float(np.median(times["bare env.step"]))
    rows, summary = [], {}
    for name, t in times.items():
        if not t:
            continue
        med = float(np.median(t))
        over = med - base if name.startswith("ocbf_gym") else med
        summary[name] = 1e3 * over
        rows.append([name, len(t), f"{1e3 * med:.3f}", f"{1e3 * percentile(t, 95):.3f}",
                     "-" if name == "bare env.step" else f"{1e3 * over:.3f}"])  # fmt: skip
    return rows, summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--episodes", type=int, default=30)
    add_out_argument(ap, "peers")
    args = ap.parse_args()
    warnings.simplefilter("ignore", RuntimeWarning)
    rep = Report("ocbf_gym beside do-mpc and cbfpy", args.out)
    rep.add(__doc__.split("\n\n", 1)[1].rsplit("\n\nEach peer", 1)[0].strip())
    for module, pkg in (("do_mpc", "do-mpc"), ("cbfpy", "cbfpy")):
        if not available(module):
            rep.add(f"*{pkg} is not installed: its rows are skipped (`pip install -e .[bench]`).*")
    rows, s = di_mpc(args.repeats)
    rep.add("## DI MPC, DCBF gamma = 0.1, N = 8 (per `predict`)")
    rep.table(["method", "median [ms]", "p95 [ms]", "Opti / method", "max dev. [m, m/s]"], rows)
    if "do-mpc" in s:
        d, o = s["ocbf_gym default"], s["do-mpc"]
        rep.target("DI MPC: do-mpc / ocbf_gym default (median)", o["median"] / d["median"], 50)
        rep.target("DI MPC: do-mpc's deviation from the baseline", o["dev"], 1e-4, unit="",
                   lower=True)  # fmt: skip
    rows, s = one_step_filter(args.episodes)
    rep.add("## One-step CBF-QP filter on the DI (per env step)")
    note = "decision: the filter's time per step (ocbf_gym: over the bare step)."
    rep.table(["method", "steps", "median [ms]", "p95 [ms]", "decision [ms]"], rows, note=note)
    if "cbfpy safety_filter" in s:
        ratio = s["cbfpy safety_filter"] / s["ocbf_gym SafetyFilter.step"]
        rep.target("one-step filter: cbfpy / ocbf_gym decision time", ratio, 2)
    rep.write()


if __name__ == "__main__":
    main()

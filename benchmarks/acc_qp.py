"""Per-step QP solve time of Fig. 8's ACC controllers (CLF-CBF-QP, N = 1), closed loop.

    python benchmarks/acc_qp.py [--v0 32] [--seconds 10] [--repeats 2] [--backend ipopt]

Each controller of :data:`ocbf_gym.controllers.clf_cbf_qp.CONTROLLERS` drives
``AdaptiveCruise-v0`` from v0 for
``seconds`` (100 QPs per second), ``repeats`` times, interleaved controller by controller so
that machine noise hits every controller alike.  Reported per step: the solver's own wall
time (``MPCSolution.solve_time``, including the cold-start retry when there is one) and the
time of ``MPCController.predict`` as a user calls it (Python overhead included), median and
95th percentile, and the number of failed QPs.
"""

from __future__ import annotations

import argparse
import platform
import time

import gymnasium as gym
import numpy as np

import ocbf_gym  # noqa: F401
from ocbf_gym.controllers import clf_cbf_qp as acc


def closed_loop(name: str, v0: float, steps: int, backend: str | None):
    env = gym.make("ocbf_gym/AdaptiveCruise-v0", v0=v0)
    ctrl = acc.make_controller(env, name, backend=backend)
    obs, _ = env.reset(seed=0)
    solver, wall, fails = [], [], 0
    for _ in range(steps):
        t0 = time.perf_counter()
        u, _ = ctrl.predict(obs)
        wall.append(time.perf_counter() - t0)
        sol = ctrl.last_solution
        solver.append(sol.solve_time)
        fails += not sol.success
        obs, *_ = env.step(u)
    return solver, wall, fails


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--v0", type=float, default=32.0)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--backend", default=None)
    args = parser.parse_args()
    steps = round(args.seconds / 0.01)
    data = {name: ([], [], 0) for name in acc.CONTROLLERS}
    for _ in range(args.repeats):
        for name in acc.CONTROLLERS:
            s, w, f = closed_loop(name, args.v0, steps, args.backend)
            data[name][0].extend(s)
            data[name][1].extend(w)
            data[name] = (data[name][0], data[name][1], data[name][2] + f)
    print(
        f"# ACC QP solve time: v0 = {args.v0:g} m/s, {steps} steps x {args.repeats} repeats, "
        f"backend {args.backend or 'ipopt'}; {platform.processor() or platform.machine()}, "
        f"python {platform.python_version()}, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}"
    )
    print()
    print(
        "| controller | solver ms median | solver ms p95 | predict ms median | predict ms p95 "
        "| failed QPs |"
    )
    print("|---|---|---|---|---|---|")
    for name, (s, w, f) in data.items():
        s, w = 1e3 * np.asarray(s), 1e3 * np.asarray(w)
        print(
            f"| {name} | {np.median(s):.2f} | {np.percentile(s, 95):.2f} | "
            f"{np.median(w):.2f} | {np.percentile(w, 95):.2f} | {f} |"
        )


if __name__ == "__main__":
    main()

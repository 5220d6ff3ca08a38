"""Per-solve time of every CBF form at N = 8 on the Sec. 5.1 closed loop.

    python benchmarks/forms_n8.py [--backend NAME] [--repeats 3] [--out -]

Each form runs the paper's 100-step closed loop ``repeats`` times, interleaved form by form so
that machine noise hits every form alike; the time is that of ``MPCController.predict`` as a
user calls it (Python overhead included) and, separately, the solver's own wall time.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
from _report import Report, add_out_argument

import ocbf_gym  # noqa: F401
from ocbf_gym import MPCController, forms
from ocbf_gym.mpc import DEFAULT_BACKEND

FORMS = {
    "DC": forms.DC(),
    "DCBF g=0.1": forms.DCBF(0.1),
    "GCBF g=0.1 m=3": forms.GCBF(0.1, 3),
    "ODCBF g=0.3 p=1e2": forms.ODCBF(0.3, 1e2),
    "OCBF conservative W=1e3": forms.OCBF("conservative", 1e3),
    "OCBF aggressive W=1e2": forms.OCBF("aggressive", 1e2),
    "OCBF target g0=0.5 W=1e2": forms.OCBF("target", 1e2, 0.5),
    "GOCBF s0=1 W=1e2": forms.GOCBF(1.0, 1e2),
}


def closed_loop(ctrl: MPCController, steps: int = 100) -> tuple[list[float], list[float], int]:
    env = gym.make("ocbf_gym/DoubleIntegrator-v0", terminate_on_goal=False)
    obs, _ = env.reset(seed=0)
    ctrl.reset()
    wall, solver, fails = [], [], 0
    for _ in range(steps):
        t0 = time.perf_counter()
        action, _ = ctrl.predict(obs)
        wall.append(time.perf_counter() - t0)
        solver.append(ctrl.last_solution.solve_time)
        fails += not ctrl.last_solution.success
        obs, _, term, trunc, _ = env.step(action)
        if term or trunc:
            break
    return wall, solver, fails


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backend", default=None)
    ap.add_argument("--repeats", type=int, default=3)
    add_out_argument(ap, "forms_n8")
    args = ap.parse_args()
    env = gym.make("ocbf_gym/DoubleIntegrator-v0")
    ctrls = {k: MPCController.from_env(env, 8, f, backend=args.backend) for k, f in FORMS.items()}
    data = {k: ([], [], 0) for k in FORMS}
    for _ in range(args.repeats):
        for k, c in ctrls.items():
            w, s, f = closed_loop(c)
            data[k] = (data[k][0] + w, data[k][1] + s, data[k][2] + f)
    backend = args.backend or DEFAULT_BACKEND
    rep = Report("Per-solve time of every CBF form at N = 8 (Sec. 5.1 closed loop)", args.out)
    rep.add(
        f"Backend `{backend}`; {args.repeats} x 100-step closed loops per form, interleaved form "
        "by form."
    )
    rows = []
    for k, (w, s, f) in data.items():
        w, s = 1e3 * np.array(w), 1e3 * np.array(s)
        impl = f"{ctrls[k].mpc.backend} ({ctrls[k].mpc.backend_impl})"
        rows.append([k, impl, f"{np.median(w):.3f}", f"{np.percentile(w, 95):.3f}",
                     f"{np.median(s):.3f}", f])  # fmt: skip
    rep.table(["form", "backend", "predict median [ms]", "predict p95 [ms]",
               "solver median [ms]", "failed"], rows)  # fmt: skip
    rep.write()


if __name__ == "__main__":
    main()

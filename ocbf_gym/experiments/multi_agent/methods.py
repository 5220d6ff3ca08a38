"""The set-up of Sec. 5.3: the env, the crowd sizes and the four methods of Table 1.

Controller choices (the paper gives none for this section): horizon N = 8 (0.8 s), the env's
Eq. (23) cost (x_ref = goal centre and bearing to it, Q = diag(10, 10, 1), R = diag(1, 0.1),
P = diag(100, 100, 1)), K = 6 barriers (the 6 nearest agents, their positions predicted exactly
over the horizon), and the same weight 10^4 on the form's variable for both forms
(p_omega (omega_k - 1)^2 for ODCBF, W_S (S_k - S_0)^2 for GOCBF; 10^4 is the W_S of the
paper's Fig. 8).
"""

from __future__ import annotations

from ...evaluation import Method

__all__ = ["ENV_ID", "HORIZON", "METHODS", "N_AGENTS", "WEIGHT"]

ENV_ID = "ocbf_gym/UnicycleCrowd-v0"
#: MPC horizon N of every method.
HORIZON = 8
#: Weight of the form's variable (p_omega or W_S) of every method.
WEIGHT = 1e4
#: The crowd sizes of Table 1 (the number of other agents).
N_AGENTS = (20, 30, 40, 50)

#: The four methods of Table 1, by label.
METHODS: dict[str, Method] = {
    m.label: m
    for m in (
        Method("MPC-ODCBF gamma=0.1", "odcbf", {"gamma": 0.1, "weight": WEIGHT}, HORIZON),
        Method("MPC-ODCBF gamma=0.9", "odcbf", {"gamma": 0.9, "weight": WEIGHT}, HORIZON),
        Method("MPC-GOCBF s0=0.01", "gocbf", {"s0": 0.01, "weight": WEIGHT}, HORIZON),
        Method("MPC-GOCBF s0=0.05", "gocbf", {"s0": 0.05, "weight": WEIGHT}, HORIZON),
    )
}

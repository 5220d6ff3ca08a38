"""The paper's numbers for Sec. 5.3: Table 1 (performance), Tables 2-3 (ANOVA)."""

from __future__ import annotations

from typing import Any

__all__ = ["ALPHA", "PAPER_TABLE1", "PAPER_TABLE2", "PAPER_TABLE3"]

#: The significance level the paper reads Tables 2-3 with ("p-values ... less than 0.05").
ALPHA = 0.05

#: Table 1: method -> metric -> values at 20, 30, 40, 50 agents: success rate, and (mean, std)
#: of the time [steps] and distance [m] over the successful episodes.  None: illegible in the
#: paper's text (the 50-agent success rates of ODCBF gamma=0.1/0.9 are missing and a "97%" sits
#: in the gamma=0.9 row, probably GOCBF s0=0.01's: Table 2's DF at N = 50, 303 successful runs,
#: then leaves 121 % for the two ODCBF rates together).
PAPER_TABLE1: dict[str, dict[str, list[Any]]] = {
    "MPC-ODCBF gamma=0.1": {
        "success": [0.60, 0.58, 0.54, None],
        "time": [(87.85, 33.36), (96.43, 37.62), (109.93, 28.44), (114.51, 31.54)],
        "distance": [(3.62, 1.19), (3.76, 1.26), (4.16, 1.00), (4.09, 0.90)],
    },
    "MPC-ODCBF gamma=0.9": {
        "success": [0.96, 0.89, 0.78, None],
        "time": [(104.24, 43.38), (115.06, 37.61), (138.38, 52.39), (138.61, 40.42)],
        "distance": [(4.13, 1.64), (4.45, 1.40), (5.12, 1.97), (4.83, 1.35)],
    },
    "MPC-GOCBF s0=0.01": {
        "success": [0.98, 0.97, 0.94, 0.97],
        "time": [(102.31, 41.34), (116.55, 40.63), (120.87, 36.10), (139.36, 37.74)],
        "distance": [(3.99, 1.48), (4.34, 1.32), (4.46, 1.22), (4.83, 1.25)],
    },
    "MPC-GOCBF s0=0.05": {
        "success": [0.96, 0.92, 0.91, 0.85],
        "time": [(93.88, 41.31), (113.97, 39.38), (123.69, 36.66), (133.39, 1.04)],
        "distance": [(3.75, 1.39), (4.25, 1.35), (4.45, 1.34), (4.55, 1.04)],
    },
}

#: Table 2, one-way ANOVA of the average time across the four methods: n_agents -> F, its
#: p-value and the degrees of freedom (between, within).
PAPER_TABLE2: dict[int, dict[str, Any]] = {
    20: {"F": 2.694, "p": 0.046, "df": (3, 346)},
    30: {"F": 3.782, "p": 0.011, "df": (3, 332)},
    40: {"F": 5.834, "p": 0.000688, "df": (3, 313)},
    50: {"F": 5.746, "p": 0.000781, "df": (3, 299)},
}

#: Table 3, one-way ANOVA of the average distance, as :data:`PAPER_TABLE2`.
PAPER_TABLE3: dict[int, dict[str, Any]] = {
    20: {"F": 2.034, "p": 0.109, "df": (3, 346)},
    30: {"F": 3.417, "p": 0.0177, "df": (3, 332)},
    40: {"F": 5.640, "p": 0.000893, "df": (3, 313)},
    50: {"F": 5.034, "p": 0.00203, "df": (3, 299)},
}

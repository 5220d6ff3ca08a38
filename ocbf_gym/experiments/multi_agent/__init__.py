"""Sec. 5.3: collision avoidance among multiple agents, Table 1, Tables 2-3 and Figs. 9-10.

MPC-ODCBF (gamma = 0.1, 0.9) and MPC-GOCBF (S_0 = 0.01, 0.05) drive the ego agent of
``ocbf_gym/UnicycleCrowd-v0`` through crowds of 20, 30, 40 and 50 agents, 100 episodes each
with the *same* seeds for every method (a paired comparison).  :func:`run` writes under
``out_dir``:

- ``results.jsonl``: one record per episode, appended as episodes finish (re-running resumes);
- ``table1.md`` / ``table1.csv``: success rate, average time [steps] and average distance [m]
  (mean/std over the successful episodes), as Table 1;
- ``anova_time.*`` / ``anova_distance.*``: one-way ANOVA across the four methods per crowd
  size, as Tables 2-3;
- ``fig9.png``: a snapshot of an episode and the ego's trajectory, as Fig. 9;
- ``fig10.png`` / ``fig10.csv``: the change rate of each method's success rate from the
  smallest crowd to the larger ones, (SR_n - SR_20) / SR_20, as Fig. 10, with the paper's
  (computed from its Table 1) beside ours;
- ``summary.md``: the verdicts of the paper's claims, then all of the above with the paper's
  numbers beside ours; ``verdicts.json``: the verdicts, for ``index.md``.

Modules: :mod:`.methods` (the set-up), :mod:`.paper` (the paper's numbers), :mod:`.tables`,
:mod:`.figures`, :mod:`.claims` (the verdicts), :mod:`.section` (``run``).
"""

from .claims import check_claims
from .figures import figure9, figure10
from .methods import ENV_ID, HORIZON, METHODS, N_AGENTS, WEIGHT
from .paper import PAPER_TABLE1, PAPER_TABLE2, PAPER_TABLE3
from .section import run
from .tables import (
    anova_tables,
    change_rates,
    paper_change_rates,
    side_by_side_rows,
    table1_rows,
)

__all__ = [
    "ENV_ID",
    "HORIZON",
    "METHODS",
    "N_AGENTS",
    "PAPER_TABLE1",
    "PAPER_TABLE2",
    "PAPER_TABLE3",
    "WEIGHT",
    "anova_tables",
    "change_rates",
    "check_claims",
    "figure9",
    "figure10",
    "paper_change_rates",
    "run",
    "side_by_side_rows",
    "table1_rows",
]

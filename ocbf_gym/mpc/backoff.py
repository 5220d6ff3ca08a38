"""The backoff of a closed loop: after a rejected fast answer, a run of solves goes straight to
the reference.  Failures come in runs (a hard stretch of the closed loop), and a failing fast
attempt costs several reference solves, so the next 1, 2, 4, ... (at most ``backoff_max``)
solves skip the fast backend; an accepted fast answer ends the run.

The same memory, for the multipliers: after a fast attempt warm-started from the shifted
multipliers is rejected and its retry from zero multipliers accepted (the shifted multipliers
misled the solver), the next 8, 16, 32 and then 64 (:data:`DUAL_RUNS`) solves start from
zero multipliers, the run doubling with every such event of the episode, until a solve from
zero multipliers is rejected too (then they are no better a start: the run ends).  Why: a misled SQP
spends its whole iteration budget (on the double-integrator filter ~40 times a converging
solve) before the retry answers, while the shifted multipliers save at most about half of a
converging solve (a tracking policy, whose problem changes little from step to step: 2.6x
faster solves).  So they pay only where fewer than about one warm start in 70 misleads, and
a run of 8 solves without them costs less than the next misled attempt would; where the
problem changes much between steps (a safety filter under random proposals: one warm start in
ten misleads), the loop soon starts almost every solve from zero multipliers.

And for infeasible steps: after the reference (IPOPT) fails on a step where no answer of the
chain was feasible, the next 1, 2, 4, ... (at most ``backoff_max``) such steps (every answer
of the chain, the rescues' included, infeasible) fail at once, without asking the reference,
reported with :data:`INFEASIBLE_RUN` in their status; any accepted answer ends the run.  Why:
a state the input bounds cannot save stays so for several steps (a double integrator pressed
against its box under an uncertified filter, a unicycle cornered in the swarm), IPOPT spends
10-30 ms on each to report it infeasible again, and on such repeats it found a solution in 1
of 183 (the DI filter and the swarm under random proposals; ``benchmarks/rescue.py``); the
run is capped, so the reference keeps being asked.
"""

from __future__ import annotations

import dataclasses

__all__ = ["DUAL_RUNS", "INFEASIBLE_RUN", "SKIPPED", "Backoff"]

#: The shortest and the longest run of solves started from zero multipliers after a
#: misleading warm start (~70 warm starts must succeed per misleading one for the multipliers
#: to pay, see above).
DUAL_RUNS = (8, 64)

#: Appended to the status of a solve that did not ask the reference, in a run of infeasible
#: steps (see :class:`Backoff`).
INFEASIBLE_RUN = "reference skipped: the loop's recent steps were infeasible"

#: ``MPCSolution.primary_status`` of a solve that skipped the fast backend (``backoff_max``).
SKIPPED = "skipped (fast backend rejected on a recent solve)"


@dataclasses.dataclass
class Backoff:
    """The backoff of one closed loop (step 4 of the fallback chain).

    Attributes:
        run: solves to skip after the next rejection (doubles, at most ``backoff_max``; 0
            after an accepted fast answer).
        skip_left: solves still to send straight to the reference.
        dual_run: solves to start from zero multipliers after the next misleading warm start
            (doubles with each, within :data:`DUAL_RUNS`; 0 at an episode start).
        dual_left: solves still to start from zero multipliers.
        infeasible_run: infeasible steps to fail at once after the reference's next failure
            (doubles, at most ``backoff_max``; 0 after an accepted answer).
        infeasible_left: infeasible steps still to fail without the reference.
    """

    run: int = 0
    skip_left: int = 0
    dual_run: int = 0
    dual_left: int = 0
    infeasible_run: int = 0
    infeasible_left: int = 0

    def reset(self) -> None:
        """Forget the recent rejections (at an episode start)."""
        self.run = 0
        self.skip_left = 0
        self.dual_run = 0
        self.dual_left = 0
        self.infeasible_run = 0
        self.infeasible_left = 0

    def misled(self) -> None:
        """A warm start's multipliers misled the fast solver: start the next run of solves
        from zero multipliers."""
        self.dual_run = min(max(DUAL_RUNS[0], 2 * self.dual_run), DUAL_RUNS[1])
        self.dual_left = self.dual_run

    def end_dual_run(self) -> None:
        """A solve started from zero multipliers was rejected too: start from the shifted
        multipliers again (the next misleading one starts the shortest run)."""
        self.dual_run = 0
        self.dual_left = 0

    def infeasible(self, backoff_max: int) -> None:
        """The reference failed where nothing feasible was found: the next run of such
        steps fails without it."""
        self.infeasible_run = min(max(1, 2 * self.infeasible_run), backoff_max)
        self.infeasible_left = self.infeasible_run

    def feasible(self) -> None:
        """An answer was accepted: the run of infeasible steps is over."""
        self.infeasible_run = 0
        self.infeasible_left = 0

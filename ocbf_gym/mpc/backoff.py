"""The backoff of a closed loop: after a rejected fast answer, a run of solves goes straight to
the reference.  Failures come in runs (a hard stretch of the closed loop), and a failing fast
attempt costs several reference solves, so the next 1, 2, 4, ... (at most ``backoff_max``)
solves skip the fast backend; an accepted fast answer ends the run.

The same memory, for the multipliers: after a fast attempt warm-started from the shifted
multipliers is rejected and its retry from zero multipliers accepted (the shifted multipliers
misled the solver), the next 8, 16, 32 and then 64 (:data:`DUAL_RUNS`) solves start from zero
multipliers, the run doubling with every such event of the episode, until a solve from zero
multipliers is rejected too (then they are no better a start: the run ends). Why: a misled SQP
spends its whole iteration budget (on the double-integrator filter ~40 times a converging
solve) before the retry answers, while the shifted multipliers save at most about half of a
converging solve (a tracking policy, whose problem changes little from step to step: 2.6x
faster solves). So they pay only where fewer than about one warm start in 70 misleads, and a
run of 8 solves without them costs less than the next misled attempt would; where the problem
changes much between steps (a safety filter under random proposals: one warm start in ten
misleads), the loop soon starts almost every solve from zero multipliers.

The same memory, for a backend with a second solver (``Backend.second``): after its first
solver's answer is rejected, the next 1, 2, 4, ... (at most :data:`PILOT_RUN_MAX`) solves
start with the second, until the first, tried again, is accepted.  Why: the first solver
(``"sqp-convex-fatrop-c"``'s convexified SQP, capped at four iterations) answers an easy step
in about half the second's time but spends about twice the second's time on a step it fails
(its QPs at their iteration cap), so it pays only where more than about five of six of its
attempts succeed; a filter that intervenes at every step (full acceleration at an obstacle)
fails it on most steps, one that rarely intervenes almost never.
"""

from __future__ import annotations

import dataclasses

__all__ = ["DUAL_RUNS", "PILOT_RUN_MAX", "SKIPPED", "Backoff"]

#: The shortest and the longest run of solves started from zero multipliers after a
#: misleading warm start (~70 warm starts must succeed per misleading one for the multipliers
#: to pay, see above).
DUAL_RUNS = (8, 64)

#: The longest run of solves that start with a backend's second solver after its first
#: solver's answer was rejected (with five of six attempts to succeed for the first to pay,
#: a rarely tried first solver must cost little).
PILOT_RUN_MAX = 64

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
        pilot_run: solves to start with the second solver after the next rejection of the
            first (doubles, at most :data:`PILOT_RUN_MAX`; 0 after an accepted first answer).
        pilot_left: solves still to start with the second solver.
    """

    run: int = 0
    skip_left: int = 0
    dual_run: int = 0
    dual_left: int = 0
    pilot_run: int = 0
    pilot_left: int = 0

    def reset(self) -> None:
        """Forget the recent rejections (at an episode start)."""
        self.run = 0
        self.skip_left = 0
        self.dual_run = 0
        self.dual_left = 0
        self.pilot_run = 0
        self.pilot_left = 0

    def pilot_rejected(self) -> None:
        """The first solver's answer was rejected: start the next run of solves with the
        second solver."""
        self.pilot_run = min(max(1, 2 * self.pilot_run), PILOT_RUN_MAX)
        self.pilot_left = self.pilot_run

    def keeps_duals(self) -> bool:
        """Whether the next warm start keeps its shifted multipliers: not while a run of
        solves from zero multipliers lasts (this counts it down; a solve that skips the fast
        backend does not count)."""
        if self.dual_left > 0 and self.skip_left <= 0:
            self.dual_left -= 1
            return False
        return True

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

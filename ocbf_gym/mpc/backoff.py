"""The backoff of a closed loop: after a rejected fast answer, a run of solves goes straight to
the reference.  Failures come in runs (a hard stretch of the closed loop), and a failing fast
attempt costs several reference solves, so the next 1, 2, 4, ... (at most ``backoff_max``)
solves skip the fast backend; an accepted fast answer ends the run."""

from __future__ import annotations

import dataclasses

__all__ = ["SKIPPED", "Backoff"]

#: ``MPCSolution.primary_status`` of a solve that skipped the fast backend (``backoff_max``).
SKIPPED = "skipped (fast backend rejected on a recent solve)"


@dataclasses.dataclass
class Backoff:
    """The backoff of one closed loop (step 4 of the fallback chain).

    Attributes:
        run: solves to skip after the next rejection (doubles, at most ``backoff_max``; 0
            after an accepted fast answer).
        skip_left: solves still to send straight to the reference.
    """

    run: int = 0
    skip_left: int = 0

    def reset(self) -> None:
        """Forget the recent rejections (at an episode start)."""
        self.run = 0
        self.skip_left = 0

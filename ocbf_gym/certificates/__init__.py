"""Terminal ingredients: what makes a safety filter's problem recursively feasible.

The paper's CBF forms constrain h along the horizon only; nothing in a horizon-N problem
remembers that the system must still be able to stay safe after step N under its input bounds
(a double integrator moving fast towards a wall, a car closing on a slower one).  A *terminal
ingredient* adds rows on the last predicted state x_N that confine it to a set T with

1. T inside the safe set (every barrier >= 0 and every state bound the env checks), and
2. T invariant under a known *backup* policy pi: x in T implies f(x, pi(x)) in T.

Then the filter problem is recursively feasible for *any* proposal: if the plan
(u_0, ..., u_{N-1}) is feasible at time t, its tail (u_1, ..., u_{N-1}, pi(x_N)) keeps every
safety row and the terminal row at t + 1.  A certified filter therefore always has a safe
action: the first input of a freshly solved certified plan, or else the next input of the last
certified plan, and after its end the backup, which keeps the state in T forever (exact model
assumed).

A task declares its ingredient in ``ControlSpec.certificate`` (so a user's own env can too),
or a tuple of them, the *modes* of a set that is a union (the filter solves the mode of its
last certified plan first):

=========================================  ===================================================
ingredient                                 task
=========================================  ===================================================
:class:`BrakingSegment`                    double integrator: the straight braking path stays
                                           in the box and clear of every disk
:class:`ConstantJerk`                      triple integrator: a saturated jerk carries the
                                           state away from the barrier
:class:`BrakingHeadway`                    adaptive cruise: full braking keeps the headway
:class:`BackupTrajectory`                  generic: the barrier and the bounds along a
                                           maneuver ending at a fixed point of the backup
:class:`InvariantSet`                      generic: a closed-form invariant set
=========================================  ===================================================

The terminal set depends on the form's decay (:func:`terminal_decay`): the forms with a
variable of their own relax the appended row to h >= 0 (OCBF gamma = 1, ODCBF omega = 0,
GOCBF S = 0, :func:`relaxing_value`), and so does DC; DCBF(gamma) needs its decay kept along
the backup.  GCBF with N > 1 cannot be kept by any terminal set (its row is relative to
h(x_0)): the certified filter adds h(x_k) >= 0 where GCBF has no row and stays safe through its
certified tail.  It adds h(x_k) >= 0 to ODCBF's rows too: with omega_k unbounded, a solution
whose h(x_k) is a tolerance below 0 could otherwise have h(x_{k+1}) far below it.
"""

from __future__ import annotations

from .base import (
    BackupTrajectory,
    InvariantSet,
    SymbolicBackup,
    TerminalIngredient,
    relaxing_value,
    terminal_decay,
)
from .braking_headway import BrakingHeadway
from .braking_segment import BrakingSegment
from .constant_jerk import ConstantJerk

__all__ = [
    "BackupTrajectory",
    "BrakingHeadway",
    "BrakingSegment",
    "ConstantJerk",
    "InvariantSet",
    "SymbolicBackup",
    "TerminalIngredient",
    "relaxing_value",
    "terminal_decay",
]

"""Controllers built from a task's :class:`~ocbf_gym.spec.ControlSpec`.

=============================================  ===============================================
module                                         what it holds
=============================================  ===============================================
:mod:`~ocbf_gym.controllers.policy`            :class:`MPCController`, the MPC as a policy
                                               (stable-baselines3's ``predict`` protocol)
:mod:`~ocbf_gym.controllers.safety_filter`     :class:`SafetyFilterController`, the closest
                                               safe action to a proposed one
:mod:`~ocbf_gym.controllers.filter_result`     :class:`FilterResult`, what one filter call
                                               did, and its ``info["safety"]``
:mod:`~ocbf_gym.controllers.certified`         the certified filter's step over the modes of
                                               a task's certificate
:mod:`~ocbf_gym.controllers.shield`            the evasive look-ahead check where no
                                               certificate exists (the crowd)
:mod:`~ocbf_gym.controllers.plan`              :class:`PlanMemory`, warm starts and fallbacks
                                               shared by both
:mod:`~ocbf_gym.controllers.clf_cbf_qp`        ref. [5]'s CLF-CBF-QP controllers for adaptive
                                               cruise control (Fig. 8)
=============================================  ===============================================
"""

from __future__ import annotations

from ..spec import check_same_task, spec_of, spec_signature
from .filter_result import FilterResult
from .plan import PlanMemory
from .policy import FALLBACKS, MPCController, MPCFailure
from .safety_filter import SafetyFilterController

__all__ = [
    "FALLBACKS",
    "FilterResult",
    "MPCController",
    "MPCFailure",
    "PlanMemory",
    "SafetyFilterController",
    "check_same_task",
    "spec_of",
    "spec_signature",
]

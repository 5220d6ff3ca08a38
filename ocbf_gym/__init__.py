"""ocbf_gym: environments and MPC with (optimizable) control barrier functions.

Importing the package registers every environment with Gymnasium
(``gym.make("ocbf_gym/DoubleIntegrator-v0")``).
"""

from __future__ import annotations

from . import envs, forms
from .controllers import MPCController, MPCFailure, SafetyFilterController
from .mpc import MPC, MPCSettings, MPCSolution
from .spec import ControlSpec

__version__ = "0.1.0"

__all__ = [
    "MPC",
    "ControlSpec",
    "MPCController",
    "MPCFailure",
    "MPCSettings",
    "MPCSolution",
    "SafetyFilterController",
    "__version__",
    "envs",
    "forms",
]

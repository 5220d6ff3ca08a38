"""The environments; importing :mod:`ocbf_gym` registers them with Gymnasium.

Every ``register`` call lives here, with string entry points, so importing the package stays
cheap and every id is listed in one place.
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

__all__ = ["ENV_IDS", "register_envs"]

#: Gymnasium ids this package registers, with their entry points.
ENV_IDS: dict[str, str] = {
    "ocbf_gym/DoubleIntegrator-v0": "ocbf_gym.envs.double_integrator:DoubleIntegratorEnv",
}


def register_envs() -> None:
    """Register every environment (idempotent)."""
    for env_id, entry_point in ENV_IDS.items():
        if env_id not in registry:
            register(id=env_id, entry_point=entry_point)


register_envs()

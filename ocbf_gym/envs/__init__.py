"""The environments; importing :mod:`ocbf_gym` registers them with Gymnasium.

Every ``register`` call lives here, with string entry points, so importing the package stays
cheap and every id is listed in one place.
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

__all__ = ["ENV_IDS", "MAX_EPISODE_STEPS", "available_env_ids", "register_envs"]

#: Gymnasium ids this package registers, with their entry points.
ENV_IDS: dict[str, str] = {
    "ocbf_gym/DoubleIntegrator-v0": "ocbf_gym.envs.double_integrator:DoubleIntegratorEnv",
    "ocbf_gym/TripleIntegrator-v0": "ocbf_gym.envs.triple_integrator:TripleIntegratorEnv",
    "ocbf_gym/AdaptiveCruise-v0": "ocbf_gym.envs.adaptive_cruise:AdaptiveCruiseEnv",
    "ocbf_gym/UnicycleCrowd-v0": "ocbf_gym.envs.unicycle_crowd:UnicycleCrowdEnv",
}


def available_env_ids() -> list[str]:
    """Registered ids whose module is present in this install."""
    import importlib.util

    return [i for i, ep in ENV_IDS.items() if importlib.util.find_spec(ep.split(":")[0])]


#: Episode limits [steps] of the registered ids (each env class's own default; a test checks
#: they agree).  Under ``gym.make`` Gymnasium's ``TimeLimit`` truncates with this limit or
#: the ``max_episode_steps`` given to ``gym.make``, and the env's own limit is off (None):
#: otherwise ``gym.make(id, max_episode_steps=n)`` with n above the default would still stop
#: at the default.  A directly constructed env truncates by itself.
MAX_EPISODE_STEPS: dict[str, int] = {
    "ocbf_gym/DoubleIntegrator-v0": 100,
    "ocbf_gym/TripleIntegrator-v0": 100,
    "ocbf_gym/AdaptiveCruise-v0": 3000,
    "ocbf_gym/UnicycleCrowd-v0": 300,
}


def register_envs() -> None:
    """Register every environment (idempotent)."""
    for env_id, entry_point in ENV_IDS.items():
        if env_id not in registry:
            register(
                id=env_id,
                entry_point=entry_point,
                max_episode_steps=MAX_EPISODE_STEPS[env_id],
                kwargs={"max_episode_steps": None},
            )


register_envs()

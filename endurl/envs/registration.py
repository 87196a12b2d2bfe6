"""Gymnasium registration of the learned-RV environments, for use outside the platform::

    import gymnasium as gym
    import endurl.envs.registration  # noqa: F401  (registers the ids below)

    env = gym.make("endurl/RingLeader-v0", reward="safety", csc="path/to/csc_state.pt")
    env = gym.make("endurl/RingLocal-v0")                       # RL+L (SPEC §3)
    env = gym.make("endurl/RingPlatoon-v0", leader_policy=f, penetration=0.2)  # RLlib MultiAgentEnv

``gym.make`` keyword arguments are the env constructors' (see :mod:`endurl.envs.ring`,
:mod:`endurl.envs.ring_platoon`). Gymnasium's own time limit is not added: the envs truncate
at their ``horizon_steps`` themselves. The platoon env is an RLlib ``MultiAgentEnv`` (dict
observations per agent); gymnasium only constructs it. Registration is idempotent.
"""
from __future__ import annotations

import gymnasium as gym

ENV_IDS = {
    "endurl/RingLeader-v0": "endurl.envs.ring:RingLeaderEnv",
    "endurl/RingLocal-v0": "endurl.envs.ring:RingLocalEnv",
    "endurl/RingPlatoon-v0": "endurl.envs.ring_platoon:RingPlatoonEnv",
}


def register_envs() -> tuple[str, ...]:
    """Register every id of :data:`ENV_IDS` with gymnasium (once)."""
    for env_id, entry_point in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(env_id, entry_point=entry_point, disable_env_checker=True,
                         order_enforce=False)
    return tuple(ENV_IDS)


register_envs()

"""Gymnasium registration of the learned-RV environments, for use outside the platform::

    import gymnasium as gym
    import endurl.envs.registration  # noqa: F401  (registers the ids below)

    env = gym.make("endurl/RingLeader-v0", reward="safety", csc="path/to/csc_state.pt")
    env = gym.make("endurl/RingLocal-v0")                       # RL+L (docs/method.md §3)
    env = gym.make("endurl/RingPlatoon-v0", leader_policy=f, penetration=0.2)  # RLlib MultiAgentEnv
    env = gym.make("endurl/BottleneckRV-v0", reward="efficiency", penetration=0.05)  # RLlib MultiAgentEnv
    env = gym.make("endurl/BottleneckGlobal-v0", penetration=0.05)   # RL+G (docs/method.md §3)

``gym.make`` keyword arguments are the env constructors' (see :mod:`endurl.envs.ring`,
:mod:`endurl.envs.ring_platoon`, :mod:`endurl.envs.bottleneck`,
:mod:`endurl.envs.bottleneck_agents`). Gymnasium's own time limit is not added: the envs truncate
at their ``horizon_steps`` themselves. The platoon and bottleneck-RV envs are RLlib ``MultiAgentEnv`` s (dict
observations per agent); gymnasium only constructs it. Registration is idempotent.
"""
from __future__ import annotations

import gymnasium as gym

ENV_IDS = {
    "endurl/RingLeader-v0": "endurl.envs.ring:RingLeaderEnv",
    "endurl/RingLocal-v0": "endurl.envs.ring:RingLocalEnv",
    "endurl/RingPlatoon-v0": "endurl.envs.ring_platoon:RingPlatoonEnv",
    "endurl/BottleneckRV-v0": "endurl.envs.bottleneck_agents:BottleneckRVEnv",
    "endurl/BottleneckGlobal-v0": "endurl.envs.bottleneck:BottleneckGlobalEnv",
}


def register_envs() -> tuple[str, ...]:
    """Register every id of :data:`ENV_IDS` with gymnasium (once)."""
    for env_id, entry_point in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(env_id, entry_point=entry_point, disable_env_checker=True,
                         order_enforce=False)
    return tuple(ENV_IDS)


register_envs()

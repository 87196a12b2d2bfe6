"""The ring platoon of docs/method.md §1.1/§5 as an RLlib multi-agent env: a frozen leader policy and
trained followers sharing one policy.

At penetration p the ring holds one contiguous platoon of ``round(22·p)`` RVs (20 % → 4,
40 % → 9, 60 % → 13). Its leader (the RV whose leader is an HV) is driven by the leader
policy trained at 5 % (``leader_policy``: a callable from (n, 9) leader observations to the
policy's (n, 1) outputs in RLlib's normalised action space, e.g. the ``normalized_actions`` of
:func:`endurl.rl.policy.load_policy`), frozen and driven through
:class:`endurl.envs.adapters.LeaderAdapter` as it is deployed; each follower is an agent
``follower_j`` (j = 1 … k−1, its place behind the leader), all mapped to one shared follower
policy. Follower observations have the same size at every p
(:func:`endurl.envs.observations.follower_observations`), so a follower policy trained at 20 %
runs at 40 % and 60 %. Reward of follower j (docs/method.md §5):
``−2·gap_j − 4·|v_{j−1} − v_j| − 4·|a_j| + 10`` (:func:`endurl.envs.rewards.platoon_follower_reward`);
``follower_reward="headway"`` charges ``|gap_j − (2 m + T·v_j)|`` (T ``follower_time_headway_s``,
1.2 s by default) instead of ``gap_j`` and the larger of the commanded and realised ``|a_j|``
(:func:`endurl.envs.rewards.headway_follower_reward`).

``platoon_penetrations``: each episode draws its platoon size from these rates (uniformly, from
the episode's seed), so that one follower policy learns every size it will drive; an episode
with k RVs has the agents ``follower_1 … follower_{k−1}``.

The episode is that of :mod:`endurl.envs.ring` (warm-up 2500 steps all IDM, horizon 4500).
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np
from ray.rllib.env.multi_agent_env import MultiAgentEnv

from endurl.envs.adapters import FollowerAdapter, LeaderAdapter, agent_actions
from endurl.envs.base import TrainingEnv
from endurl.envs.observations import platoon_order
from endurl.envs.rewards import (
    FOLLOWER_TIME_HEADWAY_S,
    charged_accel,
    check_follower_reward,
    check_time_headway,
    check_weight,
    headway_follower_reward,
    platoon_follower_reward,
)
from endurl.envs.ring import RING_HORIZON_STEPS, RING_LENGTH_M, RING_WARMUP_STEPS, RingRun
from endurl.envs.scenario import ring_rv_count
from endurl.sim.networks import validate_penetration

LeaderPolicy = Callable[[np.ndarray], np.ndarray]


def follower_agent_ids(n_rv: int) -> list[str]:
    return [f"follower_{j}" for j in range(1, n_rv)]


class RingPlatoonEnv(TrainingEnv, MultiAgentEnv):
    """Followers of a ring platoon (p > 5 %) behind a frozen leader policy (docs/method.md §5);
    its ``step`` is the multi-agent env's own (dicts per agent)."""

    def __init__(self, leader_policy: LeaderPolicy | None = None, penetration: float = 0.2, csc=None,
                 ring_length_m: float = RING_LENGTH_M, warmup_steps: int = RING_WARMUP_STEPS,
                 horizon_steps: int = RING_HORIZON_STEPS, perturb: bool = False,
                 follower_reward: str = "paper", ring_length_range_m: tuple[float, float] | None = None,
                 follower_override_penalty: float = 0.0,
                 follower_time_headway_s: float = FOLLOWER_TIME_HEADWAY_S,
                 platoon_penetrations: tuple[float, ...] = ()) -> None:
        super().__init__()
        self.keep_options(follower_reward=check_follower_reward(follower_reward),
                          time_headway_s=check_time_headway(follower_time_headway_s),
                          override_penalty=check_weight(follower_override_penalty, "follower_override_penalty"))
        if leader_policy is None or not callable(leader_policy):
            raise ValueError("leader_policy: the platoon needs the frozen leader policy trained at 5 % "
                             "(a callable from (n, 9) observations to its (n, 1) normalised outputs, e.g. "
                             "endurl.rl.policy.load_policy(checkpoint).normalized_actions)")
        rates = tuple(platoon_penetrations) or (penetration,)
        name = "platoon_penetrations" if platoon_penetrations else "penetration"
        sizes = []
        for rate in rates:
            validate_penetration(rate)
            n_rv = ring_rv_count(rate)
            if n_rv < 2:
                raise ValueError(f"{name}: {rate:g} gives {n_rv} RV; a platoon with followers needs "
                                 f"at least 2 (p ≥ 0.07, e.g. 0.2)")
            sizes.append(n_rv)
        self.leader_policy = leader_policy
        self.penetration = penetration
        # one simulation per platoon size, the current one running (libsumo holds one per process)
        self.runs = {n: RingRun(ring_length_m, n, warmup_steps, horizon_steps, perturb, ring_length_range_m)
                     for n in sorted(set(sizes))}
        self.sizes = sizes
        self.run = self.runs[sizes[0]]
        # observation spaces of the longest ring; each episode's ring is set at reset
        self.leader = LeaderAdapter(csc, self.run.longest_ring_m)
        self.adapter = FollowerAdapter(self.run.longest_ring_m)
        self.stage_source = self.leader.stage_source
        self.csc_source = self.leader.csc_source
        self.possible_agents = follower_agent_ids(max(sizes))
        self.agents = list(self.possible_agents)
        self.observation_spaces = {a: self.adapter.observation_space for a in self.possible_agents}
        self.action_spaces = {a: self.adapter.action_space for a in self.possible_agents}
        self.members = np.zeros(0, dtype=np.int64)
        self._slot = np.zeros(0, dtype=np.int64)
        self.np_random = np.random.default_rng()

    def _observe(self, state) -> dict[str, np.ndarray]:
        obs = self.adapter.observe(state, self.members)
        return {a: obs[i] for i, a in enumerate(self.agents)}

    def _start(self, episode_seed: int):
        if len(self.sizes) > 1:
            n_rv = self.sizes[int(np.random.default_rng([episode_seed, 2]).integers(len(self.sizes)))]
            if self.runs[n_rv] is not self.run:
                self.run.close()  # the next reset starts SUMO with this size's platoon
                self.run = self.runs[n_rv]
        return self.run.reset(episode_seed)

    def _first_observation(self, state, episode_seed: int):
        self.leader.ring_length_m = self.adapter.ring_length_m = self.run.ring_length_m  # this episode's ring
        self.members = platoon_order(state)
        if len(self.members) != self.run.n_rv:
            raise RuntimeError(f"the {self.run.n_rv} RVs do not form one platoon ({len(self.members)} in a row)")
        # position of each member (front first) in the RV accelerations Scenario.step takes
        where = {int(i): k for k, i in enumerate(self.run.rv_indices)}
        self._slot = np.array([where[int(i)] for i in self.members], dtype=np.int64)
        self.agents = follower_agent_ids(self.run.n_rv)
        info = {"csc_source": self.csc_source, "episode_seed": episode_seed, "n_rv": self.run.n_rv}
        return self._observe(state), {a: dict(info) for a in self.agents}

    def step(self, action_dict: dict):
        state = self.run.state
        a = np.empty(len(self.members))
        a[0] = self.leader.act(self.leader_policy, state, self.members[:1])[0]
        agents = self.agents
        a[1:] = self.adapter.command(agent_actions(action_dict, agents))
        rv_accel = np.empty(len(a))
        rv_accel[self._slot] = a
        state = self.run.step(rv_accel)
        m = self.members
        mismatch = state.speed_mps[m[:-1]] - state.speed_mps[m[1:]]
        if self.follower_reward == "paper":
            rewards = platoon_follower_reward(state.gap_m[m[1:]], mismatch, a[1:])
        else:  # SUMO's braking for a follower is charged too
            charged = charged_accel("larger", a[1:], state.accel_mps2[m[1:]])
            rewards = headway_follower_reward(state.gap_m[m[1:]], state.speed_mps[m[1:]], mismatch, charged,
                                              self.time_headway_s)
        if self.override_penalty and state.overridden is not None:
            rewards = rewards - self.override_penalty * state.overridden[m[1:]]
        done = self.run.truncated
        obs = self._observe(state)
        rew = {agent: float(rewards[i]) for i, agent in enumerate(agents)}
        infos = {agent: (self.run.episode_info() if done else {}) for agent in agents}
        if done:
            self.agents = []
        return obs, rew, {"__all__": False}, {"__all__": done}, infos

"""The dispersed EnduRL RVs of the bottleneck as an RLlib multi-agent env (docs/method.md §1.2, §5).

One agent per RV on the road, all mapped to one shared policy. Agents appear when their RV
enters at the inflow and leave (``terminated``) when it drives off the end of the road.
Observation and action: :class:`endurl.envs.adapters.DispersedAdapter` (the 9 numbers of the ring
leader, with the CSC's bottleneck thresholds), as the deployed controller sees them; rewards: efficiency or the bottleneck's safety+stability
(:mod:`endurl.envs.rewards`, ``v* = v_n``). The episode is :class:`endurl.envs.bottleneck.BottleneckRun`'s.
"""
from __future__ import annotations

from typing import ClassVar

import numpy as np
from ray.rllib.env.multi_agent_env import MultiAgentEnv

from endurl.envs.adapters import DispersedAdapter, agent_actions
from endurl.envs.bottleneck import (
    BOTTLENECK_HORIZON_STEPS,
    BOTTLENECK_INFLOW_VEH_PER_H,
    BOTTLENECK_TRAIN_PENETRATION,
    BOTTLENECK_WARMUP_STEPS,
    BottleneckRun,
)
from endurl.envs.rewards import bottleneck_rv_reward, check_reward_kind
from endurl.envs.ring import SEED_BOUND
from endurl.sim.networks import RV_FLOW_ID
from endurl.sim.session import VehicleState


class BottleneckRVEnv(MultiAgentEnv):
    """The dispersed EnduRL RVs of the bottleneck, one agent per RV, one shared policy (docs/method.md §5).

    Agent ids are SUMO's vehicle ids (``rv.<k>``). An RV that leaves the road gets its last
    reward, ``terminated`` and its last observation again (RLlib needs one to close its
    trajectory). ``csc`` as in :class:`endurl.envs.ring.RingLeaderEnv` (None: the ground-truth
    label fallback, flagged in ``csc_source``).
    """

    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(self, reward: str = "efficiency", csc=None, penetration: float = BOTTLENECK_TRAIN_PENETRATION,
                 inflow_veh_per_h: float = BOTTLENECK_INFLOW_VEH_PER_H, warmup_steps: int = BOTTLENECK_WARMUP_STEPS,
                 horizon_steps: int = BOTTLENECK_HORIZON_STEPS) -> None:
        super().__init__()
        self.reward_kind = check_reward_kind(reward)
        self.run = BottleneckRun(inflow_veh_per_h, penetration, warmup_steps, horizon_steps)
        self.adapter = DispersedAdapter(csc)
        self.stage_source = self.adapter.stage_source
        self.csc_source = self.adapter.csc_source
        self._obs_space = self.adapter.observation_space
        self._act_space = self.adapter.action_space
        # agents come and go; RLlib's action connectors need every id's space up front: SUMO names
        # the RVs of the "rv" flow rv.0, rv.1, … and at most this many depart in an episode
        net = self.run.network
        steps = self.run.warmup_steps + self.run.horizon_steps
        n_max = int(np.ceil(net.inflow_veh_per_h * net.penetration * steps * net.step_length_s / 3600.0)) + 2
        self.possible_agents = [f"{RV_FLOW_ID}.{k}" for k in range(n_max)]
        self.observation_spaces = {a: self._obs_space for a in self.possible_agents}
        self.action_spaces = {a: self._act_space for a in self.possible_agents}
        self.agents: list[str] = []
        self._last_obs: dict[str, np.ndarray] = {}
        self._last_speed: dict[str, float] = {}
        self._stage: dict[str, int] = {}
        self.np_random = np.random.default_rng()

    @staticmethod
    def shared_observation_space():
        """Every agent's space: the 9 numbers of the leader observation (leaders up to 200 m)."""
        return DispersedAdapter().observation_space

    @staticmethod
    def shared_action_space():
        return DispersedAdapter().action_space

    def _observe(self, state: VehicleState) -> dict[str, np.ndarray]:
        rv = self.run.rv_indices()
        ids = [state.ids[i] for i in rv]
        if not ids:
            self._stage = {}
            return {}
        stages = self.adapter.stages(state, rv)
        obs = self.adapter.observe(state, rv, stages)
        self._stage = dict(zip(ids, stages.tolist()))
        out = {vid: obs[k] for k, vid in enumerate(ids)}
        unknown = [v for v in ids if v not in self.observation_spaces]
        if unknown:
            raise RuntimeError(f"RV {unknown[0]} is not among the {len(self.possible_agents)} agents this episode can "
                               f"have (more RVs departed than its inflow allows)")
        self._last_obs.update(out)
        self._last_speed.update(zip(ids, state.speed_mps[rv].tolist()))
        return out

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self.np_random = np.random.default_rng(seed)
        episode_seed = int(self.np_random.integers(SEED_BOUND))
        self._last_obs, self._last_speed = {}, {}
        state = self.run.reset(episode_seed)
        obs = self._observe(state)
        self.agents = list(obs)
        info = {"csc_source": self.csc_source, "episode_seed": episode_seed}
        return obs, {a: dict(info) for a in obs}

    def step(self, action_dict: dict):
        state = self.run.state
        rv = self.run.rv_indices()
        ids = [state.ids[i] for i in rv]
        a = self.adapter.command(agent_actions(action_dict, ids))
        stage = np.array([self._stage.get(v, 0) for v in ids], dtype=np.int64)
        state, _ = self.run.step(a)
        obs = self._observe(state)
        speed = np.array([self._last_speed[v] for v in ids])  # after the step (last seen for leavers)
        r = bottleneck_rv_reward(self.reward_kind, speed, a, stage)
        rewards = {vid: float(r[k]) for k, vid in enumerate(ids) if vid in action_dict}
        done = self.run.truncated
        terminateds, truncateds = {"__all__": False}, {"__all__": done}
        for vid in ids:
            if vid not in obs and vid in action_dict:  # drove off the road
                obs[vid] = self._last_obs[vid]
                terminateds[vid] = True
        self.agents = [] if done else [v for v in obs if not terminateds.get(v)]
        infos = {vid: (self.run.episode_info() if done else {}) for vid in obs}
        for vid in list(self._last_obs):
            if terminateds.get(vid):
                del self._last_obs[vid], self._last_speed[vid]
        return obs, rewards, terminateds, truncateds, infos

    def close(self) -> None:
        self.run.close()

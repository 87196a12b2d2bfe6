"""The dispersed EnduRL RVs of the bottleneck (docs/method.md §1.2, §5): every RV on the road
drives by one shared policy and earns its own reward.

Two faces of one simulation:

- :class:`BottleneckFleet`: the RVs as arrays. ``reset`` and ``step`` take and give one row per
  RV on the road, in the order SUMO let them in. This is what the batched sampler
  (:mod:`endurl.rl.fleet_runner`) steps: one policy forward pass for all RVs per env step.
- :class:`BottleneckRVEnv`: the same as an RLlib multi-agent env, one agent per RV (RLlib's
  ``MultiAgentEnvRunner`` samples it). It is a thin layer of dicts over the fleet, so the two
  give the same observations, rewards and flags for the same actions (tests/test_fleet_runner.py).

Agents come and go. An RV is an agent from the step it is first on the road. When it drives off
the end, its last reward comes with ``terminated`` and its last observation again (the one its
last action was chosen on: it has no later one). At the horizon every RV on the road is
truncated with its observation after the last step. Observation and action:
:class:`endurl.envs.adapters.DispersedAdapter` (the 9 numbers of the ring leader, with the CSC's
bottleneck thresholds), as the deployed controller sees them; rewards: efficiency or the
bottleneck's safety+stability (:mod:`endurl.envs.rewards`, ``v* = v_n``), charged on the
commanded acceleration and the CSC stage the action was chosen on, with the RV's speed after the
step (for an RV that left, its last speed seen). The episode is
:class:`endurl.envs.bottleneck.BottleneckRun`'s; each episode's seed is drawn from the env's own
generator (below :data:`endurl.envs.base.SEED_BOUND`), seeded by ``reset(seed=...)``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from ray.rllib.env.multi_agent_env import MultiAgentEnv

from endurl.csc.observation import SPEED_SCALE_MPS
from endurl.envs.adapters import DispersedAdapter, agent_actions
from endurl.envs.base import TrainingEnv
from endurl.envs.bottleneck import (
    BOTTLENECK_HORIZON_STEPS,
    BOTTLENECK_INFLOW_VEH_PER_H,
    BOTTLENECK_TRAIN_PENETRATION,
    BOTTLENECK_WARMUP_STEPS,
    BottleneckRun,
)
from endurl.envs.rewards import bottleneck_rv_reward, check_reward_kind, check_risky_speed
from endurl.sim.networks import RV_FLOW_ID


@dataclass
class FleetStep:
    """One env step of the dispersed RVs.

    ``acted`` are the RVs that were given actions (the ``ids`` of the step before), with one row
    each in ``rewards``, ``left`` (drove off the road in this step) and ``next_obs`` (the
    observation after the step; for an RV that left, its last one). ``ids`` and ``obs`` are the
    RVs on the road now, the ones that act next. ``truncated``: the horizon has come."""

    acted: list[str]
    rewards: np.ndarray
    left: np.ndarray
    next_obs: np.ndarray
    ids: list[str]
    obs: np.ndarray
    truncated: bool
    info: dict


class BottleneckFleet(TrainingEnv):
    """The dispersed RVs of one bottleneck simulation as arrays (docs/method.md §5).

    ``reset(seed)`` → ``(ids, obs, info)``; ``step(accel)`` with one commanded acceleration per
    RV of ``ids`` (m/s², bounded to ±3 here) → :class:`FleetStep`. ``csc`` as in
    :class:`endurl.envs.ring.RingLeaderEnv` (None: the ground-truth label fallback, flagged in
    ``csc_source``). ``risky_speed``: what the safety+stability reward charges in the risky stages
    (:func:`endurl.envs.rewards.safety_stability_bottleneck_reward`). One per process (libsumo);
    SUMO starts at the first reset. Its episode seed, reset and close are
    :class:`endurl.envs.base.TrainingEnv`'s; its ``step`` is its own (arrays).
    """

    def __init__(self, reward: str = "efficiency", csc=None, penetration: float = BOTTLENECK_TRAIN_PENETRATION,
                 inflow_veh_per_h: float = BOTTLENECK_INFLOW_VEH_PER_H, warmup_steps: int = BOTTLENECK_WARMUP_STEPS,
                 horizon_steps: int = BOTTLENECK_HORIZON_STEPS, risky_speed: str = "own") -> None:
        self.keep_options(reward_kind=check_reward_kind(reward), risky_speed=check_risky_speed(risky_speed))
        self.run = BottleneckRun(inflow_veh_per_h, penetration, warmup_steps, horizon_steps)
        self.adapter = DispersedAdapter(csc)
        self.csc_source = self.adapter.csc_source
        self.observation_space = self.adapter.observation_space
        self.action_space = self.adapter.action_space
        self.np_random = np.random.default_rng()
        self._ids: list[str] = []
        self._obs = np.zeros((0, self.observation_space.shape[0]), np.float32)
        self._speed = np.zeros(0)
        self._stage = np.zeros(0, np.int64)

    def max_rvs(self) -> int:
        """How many RVs can depart in one episode: SUMO names them ``rv.0 … rv.<max_rvs − 1>``."""
        net, run = self.run.network, self.run
        steps = run.warmup_steps + run.horizon_steps
        return int(np.ceil(net.inflow_veh_per_h * net.penetration * steps * net.step_length_s / 3600.0)) + 2

    def _observe_rvs(self) -> tuple[list[str], np.ndarray]:
        state = self.run.state
        rv = self.run.rv_indices()
        ids = [state.ids[i] for i in rv]
        stages = self.adapter.stages(state, rv) if len(rv) else np.zeros(0, np.int64)
        self._ids, self._stage, self._speed = ids, stages, state.speed_mps[rv]
        self._obs = self.adapter.observe(state, rv, stages)
        return ids, self._obs

    def _first_observation(self, state, episode_seed: int) -> tuple[list[str], np.ndarray, dict]:
        """A new episode's ``(ids, obs, info)`` (``reset(seed)`` reseeds the generator its episode
        seeds come from)."""
        ids, obs = self._observe_rvs()
        return ids, obs, {"csc_source": self.csc_source, "episode_seed": episode_seed}

    def step(self, accel) -> FleetStep:
        """One 0.5 s step with ``accel`` (one per RV of the last ``ids``)."""
        acted, obs_before, speed_before, stage = self._ids, self._obs, self._speed, self._stage
        accel = np.asarray(accel, dtype=np.float64).reshape(-1)
        if len(accel) != len(acted):
            raise ValueError(f"accel: one acceleration per RV on the road ({len(acted)}), got {len(accel)}")
        a = self.adapter.command(accel)
        self.run.step(a)
        ids, obs = self._observe_rvs()
        row = {vid: k for k, vid in enumerate(ids)}
        where = np.fromiter((row.get(v, -1) for v in acted), np.int64, len(acted))
        left = where < 0
        stays = np.where(left, 0, where)
        speed = np.where(left, speed_before, self._speed[stays] if len(ids) else speed_before)
        next_obs = obs_before.copy()
        next_obs[~left] = obs[where[~left]]
        closing = None
        if self.risky_speed == "closing":  # v − v_leader after the step, from the leader observation's Δv
            closing = np.where(left, 0.0, -SPEED_SCALE_MPS * next_obs[:, 2].astype(np.float64))
        rewards = bottleneck_rv_reward(self.reward_kind, speed, a, stage, self.risky_speed, closing)
        truncated = self.run.truncated
        return FleetStep(acted, np.asarray(rewards, dtype=np.float64), left, next_obs, ids, obs, truncated,
                         self.run.episode_info() if truncated else {})


class BottleneckRVEnv(MultiAgentEnv):
    """The dispersed EnduRL RVs of the bottleneck, one agent per RV, one shared policy (docs/method.md §5):
    :class:`BottleneckFleet` as RLlib's multi-agent env.

    Agent ids are SUMO's vehicle ids (``rv.<k>``). RLlib's action connectors need every agent's
    space up front, so ``possible_agents`` lists the ids this episode's inflow can give.
    """

    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(self, reward: str = "efficiency", csc=None, penetration: float = BOTTLENECK_TRAIN_PENETRATION,
                 inflow_veh_per_h: float = BOTTLENECK_INFLOW_VEH_PER_H, warmup_steps: int = BOTTLENECK_WARMUP_STEPS,
                 horizon_steps: int = BOTTLENECK_HORIZON_STEPS, risky_speed: str = "own") -> None:
        super().__init__()
        self.fleet = BottleneckFleet(reward, csc, penetration, inflow_veh_per_h, warmup_steps, horizon_steps,
                                     risky_speed)
        self.run, self.adapter = self.fleet.run, self.fleet.adapter
        self.reward_kind = self.fleet.reward_kind
        self.csc_source = self.fleet.csc_source
        self.possible_agents = [f"{RV_FLOW_ID}.{k}" for k in range(self.fleet.max_rvs())]
        self.observation_spaces = {a: self.fleet.observation_space for a in self.possible_agents}
        self.action_spaces = {a: self.fleet.action_space for a in self.possible_agents}
        self.agents: list[str] = []

    @staticmethod
    def shared_observation_space():
        """Every agent's space: the 9 numbers of the leader observation (leaders up to 200 m)."""
        return DispersedAdapter().observation_space

    @staticmethod
    def shared_action_space():
        return DispersedAdapter().action_space

    def _as_dict(self, ids: list[str], obs: np.ndarray) -> dict[str, np.ndarray]:
        unknown = [v for v in ids if v not in self.observation_spaces]
        if unknown:
            raise RuntimeError(f"RV {unknown[0]} is not among the {len(self.possible_agents)} agents this episode can "
                               f"have (more RVs departed than its inflow allows)")
        return dict(zip(ids, obs))

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        ids, obs, info = self.fleet.reset(seed)
        out = self._as_dict(ids, obs)
        self.agents = list(out)
        return out, {a: dict(info) for a in out}

    def step(self, action_dict: dict):
        acted = self.fleet._ids
        step = self.fleet.step(agent_actions(action_dict, acted))
        obs = self._as_dict(step.ids, step.obs)
        rewards = {vid: float(r) for vid, r in zip(acted, step.rewards) if vid in action_dict}
        terminateds, truncateds = {"__all__": False}, {"__all__": step.truncated}
        for k in np.flatnonzero(step.left):
            vid = acted[k]
            if vid in action_dict:  # drove off the road
                obs[vid] = step.next_obs[k]
                terminateds[vid] = True
        self.agents = [] if step.truncated else [v for v in obs if not terminateds.get(v)]
        infos = {vid: (dict(step.info) if step.truncated else {}) for vid in obs}
        return obs, rewards, terminateds, truncateds, infos

    def close(self) -> None:
        self.fleet.close()

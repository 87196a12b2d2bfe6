"""Bottleneck environments of the learned RVs (docs/method.md §1.2, §3, §5) on the one simulation core
(:class:`endurl.envs.scenario.Scenario`).

- :class:`BottleneckRun`: one simulation with its warm-up, horizon and outflow
  (:class:`endurl.envs.episode.EpisodeRun`), shared by both envs; the dispersed EnduRL RVs'
  multi-agent env is :mod:`endurl.envs.bottleneck_agents`.
- :class:`BottleneckGlobalEnv`: RL+G (Vinitsky et al., FLOW ``BottleneckDesiredVelocityEnv``,
  docs/method.md §3), one agent that sees the whole road by cells and sets a desired speed per controlled
  cell (:class:`endurl.envs.adapters.DesiredSpeedCells`, RL+G's adapter); reward = outflow.

An episode (docs/method.md §1.2, §5): ``reset`` restarts SUMO (``libsumo.load``) with an empty road, runs the
100-step warm-up with every vehicle (RVs too) on IDM + noise, then ``horizon_steps`` = 1300
steps of 0.5 s under the policy, after which the episode is truncated. The inflow is 3600 veh/h
with the RVs an evenly spaced flow of ``3600·p`` veh/h. One env per process (libsumo); SUMO
starts at the first ``reset``.
"""
from __future__ import annotations

from typing import ClassVar

import gymnasium as gym
import numpy as np

from endurl.envs.adapters import DesiredSpeedCells
from endurl.envs.base import TrainingEnv
from endurl.envs.episode import EpisodeRun
from endurl.envs.scenario import BOTTLENECK_WARMUP_STEPS
from endurl.sim.networks import BOTTLENECK_INFLOW_VEH_PER_H, BottleneckNetwork
from endurl.sim.session import RV, VehicleState

BOTTLENECK_HORIZON_STEPS = 1300  # RL horizon (docs/rl.md)
BOTTLENECK_TRAIN_PENETRATION = 0.05


class BottleneckRun(EpisodeRun):
    """One bottleneck simulation (docs/method.md §1.2): the episode of
    :class:`endurl.envs.episode.EpisodeRun` and the outflow of each step."""

    def __init__(self, inflow_veh_per_h: float = BOTTLENECK_INFLOW_VEH_PER_H,
                 penetration: float = BOTTLENECK_TRAIN_PENETRATION, warmup_steps: int = BOTTLENECK_WARMUP_STEPS,
                 horizon_steps: int = BOTTLENECK_HORIZON_STEPS) -> None:
        network = BottleneckNetwork(inflow_veh_per_h=float(inflow_veh_per_h), penetration=float(penetration))
        if penetration <= 0:
            raise ValueError(f"penetration: the learned bottleneck RVs need RVs (> 0), got {penetration}")
        super().__init__(network, network.penetration, warmup_steps, horizon_steps)

    def rv_indices(self) -> np.ndarray:
        """RVs of the current state, in the order ``Scenario.step`` takes their accelerations."""
        return np.flatnonzero(self.scenario.state.kind == RV)

    def step(self, rv_accel: np.ndarray) -> tuple[VehicleState, int]:
        """One 0.5 s step; returns the new state and the vehicles that left the road in it."""
        before = self.scenario.session.arrived
        state = super().step(rv_accel)
        return state, self.scenario.session.arrived - before

    def episode_info(self) -> dict:
        return {**super().episode_info(), "outflow_veh": self.scenario.session.arrived}


class BottleneckGlobalEnv(TrainingEnv, gym.Env):
    """RL+G (docs/method.md §3): global cell observation → desired-speed changes; reward = vehicles that
    left the road in the step (the outflow)."""

    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(self, penetration: float = BOTTLENECK_TRAIN_PENETRATION,
                 inflow_veh_per_h: float = BOTTLENECK_INFLOW_VEH_PER_H, warmup_steps: int = BOTTLENECK_WARMUP_STEPS,
                 horizon_steps: int = BOTTLENECK_HORIZON_STEPS, global_action: str = "flow") -> None:
        self.run = BottleneckRun(inflow_veh_per_h, penetration, warmup_steps, horizon_steps)
        self.cells = DesiredSpeedCells(self.run.network, global_action)
        self.observation_space = self.cells.observation_space()
        self.action_space = self.cells.action_space()

    def _first_observation(self, state, episode_seed: int):
        self.cells.reset()
        return self._observe(state), {"episode_seed": episode_seed}

    def _act(self, action) -> np.ndarray:
        self.cells.apply(action)
        return self.cells.rv_accelerations(self.run.state, self.run.rv_indices(), self.run.scenario.idm)

    def _advance(self, rv_accel: np.ndarray) -> VehicleState:
        state, self._exits = self.run.step(rv_accel)
        self.cells.record_outflow(self._exits)
        return state

    def _reward(self, state) -> float:
        return float(self._exits)

    def _observe(self, state) -> np.ndarray:
        return self.cells.observe(state)


GLOBAL_OBS_SIZE = DesiredSpeedCells(BottleneckNetwork()).obs_size  # 169

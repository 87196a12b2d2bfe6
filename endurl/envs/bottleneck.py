"""Bottleneck environments of the learned RVs (docs/method.md §1.2, §3, §5) on the one simulation core
(:class:`endurl.envs.scenario.Scenario`).

- :class:`BottleneckRun`: one simulation with its warm-up, horizon and outflow, shared by both
  envs; the dispersed EnduRL RVs' multi-agent env is :mod:`endurl.envs.bottleneck_agents`.
- :class:`BottleneckGlobalEnv`: RL+G (Vinitsky et al., FLOW ``BottleneckDesiredVelocityEnv``,
  docs/method.md §3), one agent that sees the whole road by cells and sets a desired speed per controlled
  cell (:class:`DesiredSpeedCells`); reward = outflow.

An episode (docs/method.md §1.2): ``reset`` restarts SUMO (``libsumo.load``) with an empty road, runs the
100-step warm-up with every vehicle (RVs too) on IDM + noise, then ``horizon_steps`` = 1300
steps of 0.5 s under the policy, after which the episode is truncated. The inflow is 3600 veh/h
with the RVs an evenly spaced flow of ``3600·p`` veh/h. One env per process (libsumo); SUMO
starts at the first ``reset``.
"""
from __future__ import annotations

from typing import ClassVar

import gymnasium as gym
import numpy as np

from endurl.drivers.idm import IDMParams, idm_acceleration
from endurl.envs.ring import SEED_BOUND, _check_steps
from endurl.envs.scenario import BOTTLENECK_WARMUP_STEPS, Scenario, validate_penetration
from endurl.sim.networks import BOTTLENECK_INFLOW_VEH_PER_H, BottleneckNetwork
from endurl.sim.session import RV, VehicleState

BOTTLENECK_HORIZON_STEPS = 1300  # RL horizon (docs/rl.md)
BOTTLENECK_TRAIN_PENETRATION = 0.05


class BottleneckRun:
    """One bottleneck simulation: lazy start, warm-up, step counting, outflow (docs/method.md §1.2)."""

    def __init__(self, inflow_veh_per_h: float = BOTTLENECK_INFLOW_VEH_PER_H,
                 penetration: float = BOTTLENECK_TRAIN_PENETRATION, warmup_steps: int = BOTTLENECK_WARMUP_STEPS,
                 horizon_steps: int = BOTTLENECK_HORIZON_STEPS) -> None:
        validate_penetration(penetration)
        if penetration <= 0:
            raise ValueError(f"penetration: the learned bottleneck RVs need RVs (> 0), got {penetration}")
        self.network = BottleneckNetwork(inflow_veh_per_h=float(inflow_veh_per_h), penetration=float(penetration))
        self.warmup_steps = _check_steps("warmup_steps", warmup_steps, 0)
        self.horizon_steps = _check_steps("horizon_steps", horizon_steps, 1)
        self.scenario: Scenario | None = None
        self.t = 0

    @property
    def state(self) -> VehicleState:
        return self.scenario.state

    def reset(self, seed: int) -> VehicleState:
        if self.scenario is None:
            self.scenario = Scenario(self.network, self.network.penetration, seed=seed)
        self.scenario.reset(seed)
        for _ in range(self.warmup_steps):
            self.scenario.step()
        self.t = 0
        return self.scenario.state

    def rv_indices(self) -> np.ndarray:
        """RVs of the current state, in the order ``Scenario.step`` takes their accelerations."""
        return np.flatnonzero(self.scenario.state.kind == RV)

    def step(self, rv_accel: np.ndarray) -> tuple[VehicleState, int]:
        """One 0.5 s step; returns the new state and the vehicles that left the road in it."""
        before = self.scenario.session.arrived
        state = self.scenario.step(rv_accel)
        self.t += 1
        return state, self.scenario.session.arrived - before

    @property
    def truncated(self) -> bool:
        return self.t >= self.horizon_steps

    def episode_info(self) -> dict:
        return {"collisions": self.scenario.collisions, "overrides": self.scenario.overrides,
                "outflow_veh": self.scenario.session.arrived}

    def close(self) -> None:
        if self.scenario is not None:
            self.scenario.close()
            self.scenario = None


# -- RL+G ------------------------------------------------------------------------------------------
class DesiredSpeedCells:
    """RL+G's view and action of the bottleneck by cells (segment × lane; docs/method.md §3).

    Segments: the 100 m start edge, the 310 m approach in 2, the 140 m pre-merge edge, the
    280 m middle section in 2 and the 155 m narrow section (7 segments, 42 cells). Observation per
    cell: vehicle count / 10, mean speed / 17 m/s of all vehicles and of the RVs (0 when empty),
    plus the outflow of the last 20 s / 3600 veh/h (169 numbers). Controlled cells: the approach,
    the pre-merge edge and the middle section (32 cells), whose desired speed each step changes by
    the action (m/s, in [−1.5, 1], FLOW's bounds) within [0, 17] m/s. An RV in a controlled cell
    drives the IDM with that desired speed (the one IDM, ``v0`` per RV); elsewhere the plain IDM.
    """

    SPLITS = (1, 2, 1, 2, 1)  # segments per edge
    CONTROLLED_EDGES = (1, 2, 3)  # approach, pre_merge, middle
    ACTION_LOW, ACTION_HIGH = -1.5, 1.0
    COUNT_SCALE = 10.0
    OUTFLOW_WINDOW_S = 20.0

    def __init__(self, network: BottleneckNetwork) -> None:
        self.network = network
        self.speed_limit = network.speed_limit_mps
        bounds, lanes, controlled = [], [], []
        x = 0.0
        for e, ((_, length, n_lanes), k) in enumerate(zip(network.segments, self.SPLITS)):
            for j in range(k):
                bounds.append(x + length * (j + 1) / k)
                lanes.append(n_lanes)
                controlled.append(e in self.CONTROLLED_EDGES)
            x += length
        self.segment_end_m = np.array(bounds)
        self.segment_lanes = np.array(lanes, dtype=np.int64)
        self.cell_offset = np.concatenate([[0], np.cumsum(self.segment_lanes)[:-1]]).astype(np.int64)
        self.n_cells = int(self.segment_lanes.sum())
        cell_controlled = np.repeat(np.array(controlled), self.segment_lanes)
        self.controlled_cells = np.flatnonzero(cell_controlled)
        self.n_actions = len(self.controlled_cells)
        self.obs_size = 4 * self.n_cells + 1
        self.outflow_steps = max(1, round(self.OUTFLOW_WINDOW_S / network.step_length_s))
        self.reset()

    def reset(self) -> None:
        self.desired = np.full(self.n_actions, self.speed_limit)
        self._exits: list[int] = []

    def observation_space(self) -> gym.spaces.Box:
        return gym.spaces.Box(0.0, 100.0, shape=(self.obs_size,), dtype=np.float32)

    def action_space(self) -> gym.spaces.Box:
        return gym.spaces.Box(self.ACTION_LOW, self.ACTION_HIGH, shape=(self.n_actions,), dtype=np.float32)

    def cells(self, state: VehicleState) -> np.ndarray:
        """Cell index of every vehicle of ``state`` (lanes clipped to the segment's)."""
        seg = np.minimum(np.searchsorted(self.segment_end_m, state.x_m, side="right"), len(self.segment_end_m) - 1)
        lane = np.clip(state.lane, 0, self.segment_lanes[seg] - 1)
        return self.cell_offset[seg] + lane

    def record_outflow(self, exits: int) -> None:
        self._exits.append(int(exits))
        del self._exits[:-self.outflow_steps]

    def observe(self, state: VehicleState) -> np.ndarray:
        cell = self.cells(state)
        obs = np.zeros(self.obs_size, dtype=np.float32)
        n = self.n_cells
        for k, mask in enumerate((np.ones(state.n, dtype=bool), state.kind == RV)):
            c, v = cell[mask], state.speed_mps[mask]
            count = np.bincount(c, minlength=n)
            total = np.bincount(c, weights=v, minlength=n)
            obs[2 * k * n:(2 * k + 1) * n] = count / self.COUNT_SCALE
            obs[(2 * k + 1) * n:(2 * k + 2) * n] = np.divide(total, np.maximum(count, 1)) / self.speed_limit
        window_s = len(self._exits) * self.network.step_length_s
        obs[-1] = (sum(self._exits) * 3600.0 / window_s / self.network.inflow_veh_per_h) if window_s else 0.0
        return obs

    def apply(self, action) -> None:
        """Change each controlled cell's desired speed by ``action`` (m/s), within [0, 17]."""
        d = np.clip(np.asarray(action, dtype=float).reshape(-1), self.ACTION_LOW, self.ACTION_HIGH)
        if d.shape != (self.n_actions,):
            raise ValueError(f"action: expected {self.n_actions} desired-speed changes, got shape {np.shape(action)}")
        self.desired = np.clip(self.desired + d, 0.0, self.speed_limit)

    def rv_accelerations(self, state: VehicleState, rv_indices: np.ndarray, idm: IDMParams | None = None) -> np.ndarray:
        """IDM acceleration of each RV with its cell's desired speed as ``v0`` (speed limit outside)."""
        idm = idm or IDMParams()
        v0 = np.full(self.n_cells, self.speed_limit)
        v0[self.controlled_cells] = self.desired
        cell = self.cells(state)[rv_indices]
        p = IDMParams(a=idm.a, b=idm.b, T=idm.T, delta=idm.delta, s0=idm.s0, v0=np.maximum(v0[cell], 0.1),
                      noise_std=0.0)
        return idm_acceleration(state.speed_mps[rv_indices], state.gap_m[rv_indices],
                                state.leader_speed_mps[rv_indices], p)


class BottleneckGlobalEnv(gym.Env):
    """RL+G (docs/method.md §3): global cell observation → desired-speed changes; reward = vehicles that
    left the road in the step (the outflow)."""

    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(self, penetration: float = BOTTLENECK_TRAIN_PENETRATION,
                 inflow_veh_per_h: float = BOTTLENECK_INFLOW_VEH_PER_H, warmup_steps: int = BOTTLENECK_WARMUP_STEPS,
                 horizon_steps: int = BOTTLENECK_HORIZON_STEPS) -> None:
        self.run = BottleneckRun(inflow_veh_per_h, penetration, warmup_steps, horizon_steps)
        self.cells = DesiredSpeedCells(self.run.network)
        self.observation_space = self.cells.observation_space()
        self.action_space = self.cells.action_space()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        episode_seed = int(self.np_random.integers(SEED_BOUND))
        state = self.run.reset(episode_seed)
        self.cells.reset()
        return self.cells.observe(state), {"episode_seed": episode_seed}

    def step(self, action):
        self.cells.apply(action)
        state = self.run.state
        rv = self.run.rv_indices()
        a = self.cells.rv_accelerations(state, rv, self.run.scenario.idm)
        state, exits = self.run.step(a)
        self.cells.record_outflow(exits)
        truncated = self.run.truncated
        return (self.cells.observe(state), float(exits), False, truncated,
                self.run.episode_info() if truncated else {})

    def close(self) -> None:
        self.run.close()


GLOBAL_OBS_SIZE = DesiredSpeedCells(BottleneckNetwork()).obs_size  # 169

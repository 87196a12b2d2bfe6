"""One adapter per learned role (docs/method.md §3, §5): what the role's policy observes of a
scenario state and how the policy's output becomes a command. The training envs
(:mod:`endurl.envs.ring`, :mod:`endurl.envs.ring_platoon`, :mod:`endurl.envs.bottleneck_agents`,
:mod:`endurl.envs.bottleneck`) and the deployed controllers (:mod:`endurl.rl.controller`) both
go through them.

| role | adapter | observation | command |
| --- | --- | --- | --- |
| ring leader (safety+stability, efficiency) | :class:`LeaderAdapter` | 9: ``[v, Δx, Δv]`` ⊕ one-hot CSC | acceleration |
| bottleneck dispersed EnduRL RV | :class:`DispersedAdapter` | the leader's 9, bottleneck CSC | acceleration |
| ring platoon follower | :class:`FollowerAdapter` | 7 platoon numbers | acceleration |
| RL+L | :class:`LocalAdapter` | 3: ``[v, Δv, headway]`` | acceleration |
| RL+G | :class:`DesiredSpeedCells` | 169 numbers by cell | desired speed per cell |

A policy's output is the mean of its Gaussian in RLlib's normalised action space [−1, 1].
In training, RLlib's env runner maps its (sampled) actions onto the env's action space
(``normalize_actions=True``, RLlib's ``unsquash_action``) before the env sees them; the env
then turns the action into its command with :meth:`command`. A deployed policy's mean goes
through :meth:`from_policy` (the same map) and then :meth:`command`: :meth:`accelerations`.
"""
from __future__ import annotations

from typing import ClassVar

import gymnasium as gym
import numpy as np

from endurl.drivers.base import RV_ACCEL_BOUND_MPS2
from endurl.drivers.idm import IDMParams, idm_acceleration
from endurl.envs.observations import (
    follower_observation_space,
    follower_observations,
    leader_observation_space,
    leader_observations,
    make_stage_source,
    rl_local_observation_space,
    rl_local_observations,
)
from endurl.envs.scenario import BOTTLENECK_LEADER_LOOKAHEAD_M
from endurl.sim.networks import VEHICLE_LENGTH_M, BottleneckNetwork
from endurl.sim.session import RV, VehicleState


def action_space() -> gym.spaces.Box:
    """One acceleration in m/s², bounded to ±3 (docs/method.md §3, §5)."""
    return gym.spaces.Box(-RV_ACCEL_BOUND_MPS2, RV_ACCEL_BOUND_MPS2, shape=(1,), dtype=np.float32)


def agent_actions(action_dict: dict, agent_ids) -> np.ndarray:
    """(n,) float64: the first number of each agent's action, 0 for an agent without one."""
    out = np.zeros(len(agent_ids))
    for k, agent in enumerate(agent_ids):
        if agent in action_dict:
            out[k] = np.asarray(action_dict[agent], dtype=np.float64).reshape(-1)[0]
    return out


class AccelerationAdapter:
    """The command of the roles that drive by acceleration: ``Box(−3, 3)`` m/s² (docs/method.md §5)."""

    role: ClassVar[str]

    def __init__(self) -> None:
        self.action_space = action_space()

    @staticmethod
    def command(actions) -> np.ndarray:
        """(n,) float64 commanded accelerations of ``n`` RVs' actions (m/s², one per RV), within ±3."""
        a = np.asarray(actions, dtype=np.float64)
        a = a.reshape(len(a), -1)[:, 0] if a.ndim > 1 else a.reshape(-1)
        return np.clip(a, -RV_ACCEL_BOUND_MPS2, RV_ACCEL_BOUND_MPS2)

    @staticmethod
    def from_policy(output: np.ndarray) -> np.ndarray:
        """The actions of a policy's ``(n, 1)`` (or ``(n,)``) normalised outputs: ``clip(3·μ, −3, 3)`` m/s².

        RLlib's ``unsquash_action`` onto ``Box(−3, 3)`` computes ``−3 + (μ + 1)·6/2`` in float32:
        the same map up to float32 rounding (< 5·10⁻⁷ m/s²). Deployed policies are evaluated with
        this form."""
        mean = np.asarray(output)
        mean = mean[:, 0] if mean.ndim > 1 else mean
        return np.clip(RV_ACCEL_BOUND_MPS2 * mean, -RV_ACCEL_BOUND_MPS2, RV_ACCEL_BOUND_MPS2)

    def accelerations(self, output: np.ndarray) -> np.ndarray:
        """(n,) commanded accelerations of a deployed policy's ``(n, 1)`` normalised output."""
        return self.command(self.from_policy(output))


class LeaderAdapter(AccelerationAdapter):
    """The ring's EnduRL leader (the RV at 5 %, a platoon's front): ``[v/10, Δx/50, Δv/10]`` ⊕
    the one-hot CSC stage of its zone (docs/method.md §4, §5).

    ``csc``: a trained classifier, its path / URI, or None (the ground-truth label of the zone
    now, flagged ``csc_source = "ground_truth_label"``)."""

    role = "leader"
    env = "ring"

    def __init__(self, csc, ring_length_m: float | None) -> None:
        super().__init__()
        self.ring_length_m = ring_length_m
        self.stage_source = make_stage_source(csc, self.env)
        self.csc_source = self.stage_source.name
        self.observation_space = leader_observation_space(self._observed_length_m())

    def _observed_length_m(self) -> float:
        return self.ring_length_m

    def stages(self, state: VehicleState, rv_indices: np.ndarray) -> np.ndarray:
        """(n,) the CSC stage of each RV's zone."""
        return self.stage_source.stages(state, rv_indices, self.ring_length_m)

    @staticmethod
    def observe(state: VehicleState, rv_indices: np.ndarray, stages: np.ndarray) -> np.ndarray:
        """(n, 9) float32 observations of the RVs ``rv_indices`` given their CSC ``stages``."""
        return leader_observations(state, rv_indices, stages)

    def act(self, policy, state: VehicleState, rv_indices: np.ndarray) -> np.ndarray:
        """(n,) commanded accelerations of the RVs under ``policy`` (observations → normalised outputs)."""
        return self.accelerations(policy(self.observe(state, rv_indices, self.stages(state, rv_indices))))


class DispersedAdapter(LeaderAdapter):
    """The bottleneck's dispersed EnduRL RVs: the leader's observation with the bottleneck's CSC
    thresholds, leaders seen up to SUMO's 200 m look-ahead (docs/method.md §4, §5)."""

    role = "dispersed"
    env = "bottleneck"

    def __init__(self, csc=None) -> None:
        super().__init__(csc, None)

    def _observed_length_m(self) -> float:
        return BOTTLENECK_LEADER_LOOKAHEAD_M + VEHICLE_LENGTH_M


class FollowerAdapter(AccelerationAdapter):
    """A ring platoon's followers (docs/method.md §5): own speed, the vehicle ahead, the platoon
    leader and the spread of the members' speeds, 7 numbers at every platoon size."""

    role = "follower"

    def __init__(self, ring_length_m: float) -> None:
        super().__init__()
        self.ring_length_m = ring_length_m
        self.observation_space = follower_observation_space(ring_length_m)

    def observe(self, state: VehicleState, members: np.ndarray) -> np.ndarray:
        """(k − 1, 7) float32 for the followers ``members[1:]`` of a platoon ordered front first."""
        return follower_observations(state, members, self.ring_length_m)


class LocalAdapter(AccelerationAdapter):
    """RL+L (Wu et al., docs/method.md §3): ``[v/15, Δv/15, headway/270]``."""

    role = "local"

    def __init__(self) -> None:
        super().__init__()
        self.observation_space = rl_local_observation_space()

    @staticmethod
    def observe(state: VehicleState, rv_indices: np.ndarray) -> np.ndarray:
        """(n, 3) float32 observations of the RVs ``rv_indices``."""
        return rl_local_observations(state, rv_indices)


GLOBAL_ACTIONS = ("flow", "centred", "speed")  # RL+G's action spaces (DesiredSpeedCells)


def check_global_action(which: str) -> str:
    if which not in GLOBAL_ACTIONS:
        raise ValueError(f"global_action: must be one of {', '.join(GLOBAL_ACTIONS)}, got {which!r}")
    return which


class DesiredSpeedCells:
    """RL+G's view and command of the bottleneck by cells (segment × lane; docs/method.md §3).

    Segments: the 100 m start edge, the 310 m approach in 2, the 140 m pre-merge edge, the
    280 m middle section in 2 and the 155 m narrow section (7 segments, 42 cells). Observation per
    cell: vehicle count / 10, mean speed / 17 m/s of all vehicles and of the RVs (0 when empty),
    plus the outflow of the last 20 s / 3600 veh/h (169 numbers). Controlled cells: the approach,
    the pre-merge edge and the middle section (32 cells), whose desired speed each step changes by
    the action within [0, 17] m/s. An RV in a controlled cell drives the IDM with that desired
    speed (the one IDM, ``v0`` per RV); elsewhere the plain IDM.

    ``action`` (docs/method.md §3, §8): "flow" is FLOW's action space, the change in m/s in
    [−1.5, 1]; RLlib's normalised output 0 (an untrained policy's mean) unsquashes to −0.25 m/s
    per step, which empties every cell's desired speed in ~34 s. "centred" is the policy's
    normalised output u in [−1, 1] itself, mapped to 1.5·u m/s below 0 and u m/s above (the same
    bounds), so that u = 0 leaves the desired speeds alone. "speed" is no change at all: u sets
    the desired speed itself, 17·(1 + u) m/s within [0, 17] (u ≥ 0 the speed limit), so a bias
    of the policy's mean slows the cells by that share and does not add up step after step.
    """

    role = "global"
    SPLITS = (1, 2, 1, 2, 1)  # segments per edge
    CONTROLLED_EDGES = (1, 2, 3)  # approach, pre_merge, middle
    ACTION_LOW, ACTION_HIGH = -1.5, 1.0  # m/s per step, FLOW's bounds
    COUNT_SCALE = 10.0
    OUTFLOW_WINDOW_S = 20.0

    def __init__(self, network: BottleneckNetwork, action: str = "flow") -> None:
        self.network = network
        self.action = check_global_action(action)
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
        low, high = (self.ACTION_LOW, self.ACTION_HIGH) if self.action == "flow" else (-1.0, 1.0)
        return gym.spaces.Box(low, high, shape=(self.n_actions,), dtype=np.float32)

    def speed_changes(self, action) -> np.ndarray:
        """The desired-speed change (m/s) of each controlled cell for an ``action`` of :meth:`action_space`."""
        a = np.asarray(action, dtype=float).reshape(-1)
        if self.action == "speed":
            return self.desired_speeds(a) - self.desired
        if self.action == "flow":
            return np.clip(a, self.ACTION_LOW, self.ACTION_HIGH)
        u = np.clip(a, -1.0, 1.0)
        return np.where(u < 0, -self.ACTION_LOW * u, self.ACTION_HIGH * u)

    def desired_speeds(self, action) -> np.ndarray:
        """The "speed" form: each controlled cell's desired speed 17·(1 + u) m/s within [0, 17]."""
        u = np.asarray(action, dtype=float).reshape(-1)
        return self.speed_limit * np.clip(1.0 + u, 0.0, 1.0)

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

    def from_policy(self, output: np.ndarray) -> np.ndarray:
        """The action of the policy's normalised output: RLlib's own ``unsquash_action`` onto
        :meth:`action_space`, as in training."""
        from ray.rllib.utils.spaces.space_utils import unsquash_action

        return unsquash_action(np.asarray(output), self.action_space())

    def apply(self, action) -> None:
        """Change each controlled cell's desired speed by :meth:`speed_changes` of ``action``, within
        [0, 17] m/s; in the "speed" form set it to :meth:`desired_speeds`."""
        a = np.asarray(action, dtype=float).reshape(-1)
        if a.shape != (self.n_actions,):
            raise ValueError(f"action: expected {self.n_actions} desired-speed changes, got shape {np.shape(action)}")
        if self.action == "speed":
            self.desired = self.desired_speeds(a)
        else:
            self.desired = np.clip(self.desired + self.speed_changes(a), 0.0, self.speed_limit)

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


ADAPTERS = {"leader": LeaderAdapter, "dispersed": DispersedAdapter, "follower": FollowerAdapter,
            "local": LocalAdapter, "global": DesiredSpeedCells}

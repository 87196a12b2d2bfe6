"""Ring environments of the learned RVs (docs/method.md §1.1, §3, §5) on the one simulation core
(:class:`endurl.envs.scenario.Scenario`).

- :class:`RingLeaderEnv`: the single EnduRL RV of the ring at 5 % (the platoon leader of higher
  penetrations), both reward kinds ("safety": safety+stability, "efficiency").
- :class:`RingLocalEnv`: RL+L (Wu et al., FLOW ``WaveAttenuationPOEnv``), one RV at 5 %.
- The platoon followers' multi-agent env is :mod:`endurl.envs.ring_platoon`.

An episode (docs/method.md §1.1, §5): ``reset`` restarts SUMO with ``libsumo.load`` (no new process), spreads
the 22 cars at speed 0 and runs the 2500-step warm-up with every car (RVs too) driving IDM +
noise; then ``horizon_steps`` = 4500 steps of 0.1 s under the policy, after which the episode is
truncated (never terminated: SUMO's safe-speed check prevents crashes; collisions and
overrides are counted in ``info`` at the end). Each episode's SUMO/IDM seed is drawn from the
env's seeded ``np_random``, so ``reset(seed=s)`` reproduces a whole sequence of episodes
(:class:`endurl.envs.base.TrainingEnv`, the base of every training env).
``perturb=True`` trains under the real-world perturbations the evaluation applies (docs/method.md §2.2):
the HVs get events drawn from the ring's default profile over the whole horizon (4500 steps:
one 6-minute part and a 1.5-minute part, 10–30 events per 6 minutes), seeded by the episode.

Observations and actions go through the role adapters of :mod:`endurl.envs.adapters`, which the
deployed controllers use too. Actions are accelerations in m/s², ``Box(−3, 3)`` (docs/method.md §5);
RLlib maps its normalised [−1, 1] outputs onto that box. The episode (warm-up, take-over,
perturbations) is :class:`endurl.envs.episode.EpisodeRun`'s. SUMO starts at the first ``reset``, not in the constructor, so
building an env (e.g. to read its spaces) is free. One env per process (libsumo).
"""
from __future__ import annotations

from typing import ClassVar

import gymnasium as gym
import numpy as np

from endurl.drivers.perturbation import PerturbationProfile
from endurl.envs.adapters import LeaderAdapter, LocalAdapter
from endurl.envs.base import TrainingEnv, check_flag
from endurl.envs.episode import EpisodeRun, check_steps
from endurl.envs.rewards import (
    RL_LOCAL_ACCEL_WEIGHT,
    SAFETY_SPEED_WEIGHT,
    charged_accel,
    check_accel_charge,
    check_forming_penalty,
    check_long_gap_above,
    check_reward_accel,
    check_reward_kind,
    check_ttc_penalty_below,
    check_weight,
    long_gap_penalty,
    ring_leader_reward,
    rl_local_reward,
    ttc_penalty,
)
from endurl.envs.scenario import RING_WARMUP_STEPS
from endurl.metrics.safety import CRITICAL_TTC_S
from endurl.sim.networks import RING_LENGTH_M, RingNetwork
from endurl.sim.session import RV

# a bad option value raises ValueError, whatever its type (as the sweep schema's checks do): TRY004 is off

RING_HORIZON_STEPS = 4500  # RL training horizon after the warm-up (docs/rl.md)


class RingRun(EpisodeRun):
    """One ring simulation with ``n_rv`` RVs in one platoon (docs/method.md §1.1): the episode of
    :class:`endurl.envs.episode.EpisodeRun`; ``perturb`` gives the HVs the ring's real-world
    perturbations (docs/method.md §2.2) over the horizon.

    ``length_range_m = (shortest, longest)``: each episode draws its ring length uniformly from
    that range (with the episode's seed, to 0.5 m), and the simulation restarts on the new ring;
    ``ring_length_m`` is then the current episode's and ``longest_ring_m`` bounds the observations."""

    LENGTH_STEP_M = 0.5  # drawn lengths are rounded to this: a bounded set of cached networks

    def __init__(self, ring_length_m: float = RING_LENGTH_M, n_rv: int = 1,
                 warmup_steps: int = RING_WARMUP_STEPS, horizon_steps: int = RING_HORIZON_STEPS,
                 perturb: bool = False, length_range_m: tuple[float, float] | None = None) -> None:
        if isinstance(ring_length_m, bool) or not isinstance(ring_length_m, (int, float)):
            raise ValueError(f"ring_length_m: must be a number, got {ring_length_m!r}")  # noqa: TRY004
        self.length_range_m = None
        if length_range_m is not None:
            lo, hi = (float(v) for v in length_range_m)
            if not 0 < lo < hi:
                raise ValueError(f"ring_length_range_m: must be [shortest, longest] with 0 < shortest < longest, "
                                 f"got {list(length_range_m)}")
            RingNetwork(length_m=lo)  # the shortest ring must hold the vehicles: fail before any episode
            self.length_range_m = (lo, hi)
            ring_length_m = hi
        self.longest_ring_m = float(ring_length_m)
        network = RingNetwork(length_m=float(ring_length_m))
        self.n_rv = check_steps("n_rv", n_rv, 1)
        if self.n_rv >= network.n_vehicles:
            raise ValueError(f"n_rv: must be below the {network.n_vehicles} vehicles of the ring, got {n_rv}")
        if not isinstance(perturb, bool):
            raise ValueError(f"perturb: must be true or false, got {perturb!r}")  # noqa: TRY004
        self.perturb = perturb
        # ring_rv_count(n/22) == n for every n < 22
        super().__init__(network, self.n_rv / network.n_vehicles, warmup_steps, horizon_steps,
                         PerturbationProfile.for_network("ring") if perturb else None)
        self.ring_length_m = network.length_m
        self.rv_indices = np.zeros(0, dtype=np.int64)

    def reset(self, seed: int):
        if self.length_range_m is not None:
            lo, hi = self.length_range_m
            drawn = np.random.default_rng([seed, 1]).uniform(lo, hi)
            length = min(hi, max(lo, round(drawn / self.LENGTH_STEP_M) * self.LENGTH_STEP_M))
            if length != self.network.length_m:
                self.close()  # the next reset starts SUMO on the new ring
                self.network = RingNetwork(length_m=length)
                self.ring_length_m = self.network.length_m
        state = super().reset(seed)
        self.rv_indices = np.flatnonzero(state.kind == RV)
        return state


class RingLeaderEnv(TrainingEnv, gym.Env):
    """The EnduRL RV alone in the ring (5 %; docs/method.md §5): obs 9 = ``[v, Δx, Δv]`` ⊕ one-hot CSC.

    ``reward``: "safety" (safety+stability) or "efficiency". ``csc``: a trained classifier, its
    path or MLflow URI; None falls back to the ground-truth label of the zone now (flagged:
    ``self.csc_source`` and ``info["csc_source"]`` at reset are "ground_truth_label").
    """

    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(self, reward: str = "safety", csc=None, ring_length_m: float = RING_LENGTH_M,
                 warmup_steps: int = RING_WARMUP_STEPS, horizon_steps: int = RING_HORIZON_STEPS,
                 perturb: bool = False, reward_accel: str = "commanded", forming_penalty: str = "always",
                 ttc_penalty: bool = False, ttc_penalty_below_s: float = CRITICAL_TTC_S,
                 ring_length_range_m: tuple[float, float] | None = None, override_penalty: float = 0.0,
                 speed_weight: float = SAFETY_SPEED_WEIGHT, ttc_penalty_weight: float = 1.0,
                 long_gap_penalty_m: float | None = None, accel_charge: str = "abs") -> None:
        self.keep_options(
            reward_kind=check_reward_kind(reward), accel_charge=check_accel_charge(accel_charge),
            speed_weight=check_weight(speed_weight, "speed_weight"),
            override_penalty=check_weight(override_penalty, "override_penalty"),
            reward_accel=check_reward_accel(reward_accel), forming_penalty=check_forming_penalty(forming_penalty),
            ttc_penalty=check_flag(ttc_penalty, "ttc_penalty"),
            ttc_penalty_below_s=check_ttc_penalty_below(ttc_penalty_below_s),
            ttc_penalty_weight=check_weight(ttc_penalty_weight, "ttc_penalty_weight"),
            long_gap_penalty_m=None if long_gap_penalty_m is None else check_long_gap_above(long_gap_penalty_m))
        self.run = RingRun(ring_length_m, 1, warmup_steps, horizon_steps, perturb, ring_length_range_m)
        self.adapter = LeaderAdapter(csc, self.run.longest_ring_m)  # its observation space: the longest ring
        self.stage_source = self.adapter.stage_source
        self.csc_source = self.adapter.csc_source
        self.observation_space = self.adapter.observation_space
        self.action_space = self.adapter.action_space
        self._stage = np.zeros(1, dtype=np.int64)

    def _observe(self, state) -> np.ndarray:
        rv = self.run.rv_indices
        self._stage = self.adapter.stages(state, rv)
        return self.adapter.observe(state, rv, self._stage)[0]

    def _first_observation(self, state, episode_seed: int):
        self.adapter.ring_length_m = self.run.ring_length_m  # this episode's ring
        return self._observe(state), {"csc_source": self.csc_source, "episode_seed": episode_seed}

    def _act(self, action) -> np.ndarray:
        self._commanded = float(self.adapter.command(action)[0])
        self._acted_on = self._stage  # the stage the action was chosen upon (rewards.py)
        return np.array([self._commanded])

    def _reward(self, state) -> float:
        rv = self.run.rv_indices[0]
        a = float(charged_accel(self.reward_accel, self._commanded, state.accel_mps2[rv]))
        reward = float(ring_leader_reward(self.reward_kind, state.speed_mps, a, self._acted_on[0], self.forming_penalty,
                                          self.speed_weight, self.accel_charge))
        if self.ttc_penalty:
            reward += float(ttc_penalty(state.gap_m[rv], state.speed_mps[rv], state.leader_speed_mps[rv],
                                        self.ttc_penalty_below_s, self.ttc_penalty_weight))
        if self.long_gap_penalty_m is not None:
            reward += float(long_gap_penalty(state.gap_m[rv], self.long_gap_penalty_m))
        if self.override_penalty and state.overridden is not None and state.overridden[rv]:
            reward -= self.override_penalty
        return reward


class RingLocalEnv(TrainingEnv, gym.Env):
    """RL+L (Wu et al., docs/method.md §3): one RV at 5 %, obs ``[v/15, Δv/15, headway/270]``, reward
    ``0.2·mean(v_all) − 4·|a_RV|``; ``reward_accel`` says which a_RV it charges (as the leader's)."""

    metadata: ClassVar[dict] = {"render_modes": []}

    def __init__(self, ring_length_m: float = RING_LENGTH_M, warmup_steps: int = RING_WARMUP_STEPS,
                 horizon_steps: int = RING_HORIZON_STEPS, perturb: bool = False,
                 ring_length_range_m: tuple[float, float] | None = None, reward_accel: str = "commanded",
                 local_accel_weight: float = RL_LOCAL_ACCEL_WEIGHT) -> None:
        self.keep_options(reward_accel=check_reward_accel(reward_accel),
                          local_accel_weight=_check_local_weight(local_accel_weight))
        self.run = RingRun(ring_length_m, 1, warmup_steps, horizon_steps, perturb, ring_length_range_m)
        self.adapter = LocalAdapter()
        self.observation_space = self.adapter.observation_space
        self.action_space = self.adapter.action_space

    def _first_observation(self, state, episode_seed: int):
        return self._observe(state), {"episode_seed": episode_seed}

    def _act(self, action) -> np.ndarray:
        self._commanded = self.adapter.command(action)
        return self._commanded

    def _reward(self, state) -> float:
        a = charged_accel(self.reward_accel, self._commanded, state.accel_mps2[self.run.rv_indices])
        return rl_local_reward(state.speed_mps, a, self.local_accel_weight)

    def _observe(self, state) -> np.ndarray:
        return self.adapter.observe(state, self.run.rv_indices)[0]


def _check_local_weight(value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0:
        raise ValueError(f"local_accel_weight: must be a number ≥ 0, got {value!r}")
    return float(value)

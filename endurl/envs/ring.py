"""Ring environments of the learned RVs (docs/method.md §1.1, §3, §5) on the one simulation core
(:class:`endurl.envs.scenario.Scenario`).

- :class:`RingLeaderEnv`: the single EnduRL RV of the ring at 5 % (the platoon leader of higher
  penetrations), both reward kinds ("safety": safety+stability, "efficiency").
- :class:`RingLocalEnv`: RL+L (Wu et al., FLOW ``WaveAttenuationPOEnv``), one RV at 5 %.
- The platoon followers' multi-agent env is :mod:`endurl.envs.ring_platoon`.

An episode (docs/method.md §1.1): ``reset`` restarts SUMO with ``libsumo.load`` (no new process), spreads
the 22 cars at speed 0 and runs the 2500-step warm-up with every car (RVs too) driving IDM +
noise; then ``horizon_steps`` = 4500 steps of 0.1 s under the policy, after which the episode is
truncated (never terminated: SUMO's safe-speed check prevents crashes; collisions and
overrides are counted in ``info`` at the end). Each episode's SUMO/IDM seed is drawn from the
env's seeded ``np_random``, so ``reset(seed=s)`` reproduces a whole sequence of episodes.
``perturb=True`` trains under the real-world perturbations the evaluation applies (docs/method.md §2.2):
the HVs get events drawn from the ring's default profile over the whole horizon (4500 steps:
one 6-minute part and a 1.5-minute part, 10–30 events per 6 minutes), seeded by the episode.

Actions are accelerations in m/s², ``Box(−3, 3)`` (docs/method.md §5); RLlib maps its normalised
[−1, 1] outputs onto that box. SUMO starts at the first ``reset``, not in the constructor, so
building an env (e.g. to read its spaces) is free. One env per process (libsumo).
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np

from endurl.drivers.base import RV_ACCEL_BOUND_MPS2
from endurl.drivers.perturbation import PerturbationProfile, Perturber
from endurl.envs.observations import (
    leader_observation_space,
    leader_observations,
    make_stage_source,
    rl_local_observation_space,
    rl_local_observations,
)
from endurl.envs.rewards import (
    charged_accel,
    check_forming_penalty,
    check_reward_accel,
    check_reward_kind,
    check_ttc_penalty_below,
    ring_leader_reward,
    rl_local_reward,
    ttc_penalty,
)
from endurl.envs.scenario import RING_WARMUP_STEPS, Scenario
from endurl.metrics.safety import CRITICAL_TTC_S
from endurl.sim.networks import RING_LENGTH_M, RingNetwork
from endurl.sim.session import RV

RING_HORIZON_STEPS = 4500  # RL training horizon after the warm-up (docs/rl.md)
SEED_BOUND = 2**31 - 1


def _check_steps(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name}: must be an integer ≥ {minimum}, got {value!r}")
    return int(value)


def action_space() -> gym.spaces.Box:
    """One acceleration in m/s², bounded to ±3 (docs/method.md §3, §5)."""
    return gym.spaces.Box(-RV_ACCEL_BOUND_MPS2, RV_ACCEL_BOUND_MPS2, shape=(1,), dtype=np.float32)


class RingRun:
    """One ring simulation with ``n_rv`` RVs: lazy start, warm-up, step counting (docs/method.md §1.1).

    ``length_range_m = (shortest, longest)``: each episode draws its ring length uniformly from
    that range (with the episode's seed, to 0.5 m), and the simulation restarts on the new ring;
    ``ring_length_m`` is then the current episode's and ``longest_ring_m`` bounds the observations."""

    LENGTH_STEP_M = 0.5  # drawn lengths are rounded to this: a bounded set of cached networks

    def __init__(self, ring_length_m: float = RING_LENGTH_M, n_rv: int = 1,
                 warmup_steps: int = RING_WARMUP_STEPS, horizon_steps: int = RING_HORIZON_STEPS,
                 perturb: bool = False, length_range_m: tuple[float, float] | None = None) -> None:
        if isinstance(ring_length_m, bool) or not isinstance(ring_length_m, (int, float)):
            raise ValueError(f"ring_length_m: must be a number, got {ring_length_m!r}")
        if length_range_m is not None:
            lo, hi = (float(v) for v in length_range_m)
            if not 0 < lo < hi:
                raise ValueError(f"ring_length_range_m: must be [shortest, longest] with 0 < shortest < longest, "
                                 f"got {list(length_range_m)}")
            RingNetwork(length_m=lo)  # the shortest ring must hold the vehicles: fail before any episode
            self.length_range_m = (lo, hi)
            ring_length_m = hi
        else:
            self.length_range_m = None
        self.longest_ring_m = float(ring_length_m)
        self.network = RingNetwork(length_m=float(ring_length_m))
        self.n_rv = _check_steps("n_rv", n_rv, 1)
        if self.n_rv >= self.network.n_vehicles:
            raise ValueError(f"n_rv: must be below the {self.network.n_vehicles} vehicles of the ring, got {n_rv}")
        self.warmup_steps = _check_steps("warmup_steps", warmup_steps, 0)
        self.horizon_steps = _check_steps("horizon_steps", horizon_steps, 1)
        self.ring_length_m = self.network.length_m
        if not isinstance(perturb, bool):
            raise ValueError(f"perturb: must be true or false, got {perturb!r}")
        self.perturb = perturb
        self.perturber: Perturber | None = None
        self.scenario: Scenario | None = None
        self.t = 0
        self.rv_indices = np.zeros(0, dtype=np.int64)

    @property
    def state(self):
        return self.scenario.state

    def reset(self, seed: int):
        """Restart with ``seed`` and run the all-IDM warm-up; returns the state after it."""
        if self.length_range_m is not None:
            lo, hi = self.length_range_m
            drawn = np.random.default_rng([seed, 1]).uniform(lo, hi)
            length = min(hi, max(lo, round(drawn / self.LENGTH_STEP_M) * self.LENGTH_STEP_M))
            if length != self.network.length_m or self.scenario is None:
                self.close()
                self.network = RingNetwork(length_m=length)
                self.ring_length_m = self.network.length_m
        if self.scenario is None:
            # ring_rv_count(n/22) == n for every n < 22
            self.scenario = Scenario(self.network, self.n_rv / self.network.n_vehicles, seed=seed)
        self.scenario.reset(seed)
        step = self.scenario.step
        for _ in range(self.warmup_steps):
            step()
        self.t = 0
        self.rv_indices = np.flatnonzero(self.scenario.state.kind == RV)
        if self.perturb:  # events over the whole episode after the warm-up, seeded by the episode
            self.perturber = Perturber(PerturbationProfile.for_network("ring"), 0, self.horizon_steps,
                                       self.scenario.dt, seed)
        return self.scenario.state

    def step(self, rv_accel: np.ndarray):
        """One 0.1 s step with the RVs' accelerations (aligned with ``rv_indices``)."""
        override = self.perturber(self.t, self.scenario) if self.perturber is not None else None
        state = self.scenario.step(rv_accel, override)
        self.t += 1
        return state

    @property
    def truncated(self) -> bool:
        return self.t >= self.horizon_steps

    def episode_info(self) -> dict:
        return {"collisions": self.scenario.collisions, "overrides": self.scenario.overrides}

    def close(self) -> None:
        if self.scenario is not None:
            self.scenario.close()
            self.scenario = None


class RingLeaderEnv(gym.Env):
    """The EnduRL RV alone in the ring (5 %; docs/method.md §5): obs 9 = ``[v, Δx, Δv]`` ⊕ one-hot CSC.

    ``reward``: "safety" (safety+stability) or "efficiency". ``csc``: a trained classifier, its
    path or MLflow URI; None falls back to the ground-truth label of the zone now (flagged:
    ``self.csc_source`` and ``info["csc_source"]`` at reset are "ground_truth_label").
    """

    metadata = {"render_modes": []}

    def __init__(self, reward: str = "safety", csc=None, ring_length_m: float = RING_LENGTH_M,
                 warmup_steps: int = RING_WARMUP_STEPS, horizon_steps: int = RING_HORIZON_STEPS,
                 perturb: bool = False, reward_accel: str = "commanded", forming_penalty: str = "always",
                 ttc_penalty: bool = False, ttc_penalty_below_s: float = CRITICAL_TTC_S,
                 ring_length_range_m: tuple[float, float] | None = None) -> None:
        self.reward_kind = check_reward_kind(reward)
        self.reward_accel = check_reward_accel(reward_accel)
        self.forming_penalty = check_forming_penalty(forming_penalty)
        if not isinstance(ttc_penalty, bool):
            raise ValueError(f"ttc_penalty: must be true or false, got {ttc_penalty!r}")
        self.ttc_penalty = ttc_penalty
        self.ttc_penalty_below_s = check_ttc_penalty_below(ttc_penalty_below_s)
        self.run = RingRun(ring_length_m, 1, warmup_steps, horizon_steps, perturb, ring_length_range_m)
        self.stage_source = make_stage_source(csc, "ring")
        self.csc_source = self.stage_source.name
        self.observation_space = leader_observation_space(self.run.longest_ring_m)
        self.action_space = action_space()
        self._stage = np.zeros(1, dtype=np.int64)

    def _observe(self, state) -> np.ndarray:
        rv = self.run.rv_indices
        self._stage = self.stage_source.stages(state, rv, self.run.ring_length_m)
        return leader_observations(state, rv, self._stage)[0]

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        episode_seed = int(self.np_random.integers(SEED_BOUND))
        state = self.run.reset(episode_seed)
        return self._observe(state), {"csc_source": self.csc_source, "episode_seed": episode_seed}

    def step(self, action):
        a = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -RV_ACCEL_BOUND_MPS2,
                          RV_ACCEL_BOUND_MPS2))
        stage = self._stage  # the stage the action was chosen upon (rewards.py)
        state = self.run.step(np.array([a]))
        a = float(charged_accel(self.reward_accel, a, state.accel_mps2[self.run.rv_indices[0]]))
        reward = float(ring_leader_reward(self.reward_kind, state.speed_mps, a, stage[0], self.forming_penalty))
        if self.ttc_penalty:
            rv = self.run.rv_indices[0]
            reward += float(ttc_penalty(state.gap_m[rv], state.speed_mps[rv], state.leader_speed_mps[rv],
                                        self.ttc_penalty_below_s))
        obs = self._observe(state)
        truncated = self.run.truncated
        return obs, reward, False, truncated, (self.run.episode_info() if truncated else {})

    def close(self) -> None:
        self.run.close()


class RingLocalEnv(gym.Env):
    """RL+L (Wu et al., docs/method.md §3): one RV at 5 %, obs ``[v/15, Δv/15, headway/270]``, reward
    ``0.2·mean(v_all) − 4·|a_RV|``."""

    metadata = {"render_modes": []}

    def __init__(self, ring_length_m: float = RING_LENGTH_M, warmup_steps: int = RING_WARMUP_STEPS,
                 horizon_steps: int = RING_HORIZON_STEPS, perturb: bool = False,
                 ring_length_range_m: tuple[float, float] | None = None) -> None:
        self.run = RingRun(ring_length_m, 1, warmup_steps, horizon_steps, perturb, ring_length_range_m)
        self.observation_space = rl_local_observation_space()
        self.action_space = action_space()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        episode_seed = int(self.np_random.integers(SEED_BOUND))
        state = self.run.reset(episode_seed)
        return rl_local_observations(state, self.run.rv_indices)[0], {"episode_seed": episode_seed}

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[:1], -RV_ACCEL_BOUND_MPS2, RV_ACCEL_BOUND_MPS2)
        state = self.run.step(a)
        reward = rl_local_reward(state.speed_mps, a)
        truncated = self.run.truncated
        obs = rl_local_observations(state, self.run.rv_indices)[0]
        return obs, reward, False, truncated, (self.run.episode_info() if truncated else {})

    def close(self) -> None:
        self.run.close()

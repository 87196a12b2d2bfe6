"""What the learned RVs observe (docs/method.md §5, §3), vectorised over RVs, and where their CSC stage
comes from.

- **Leader / dispersed EnduRL RV** (9 numbers): ``[v/10, Δx/50, (v_l − v)/10]`` ⊕ one-hot CSC
  (6). ``Δx`` is the front-to-front distance to the immediate leader (relative position,
  bumper gap + vehicle length); the scales are the CSC's own (speed / 10 m/s, position / the
  50 m sensing zone, :mod:`endurl.csc.observation`). Without a leader: ``Δx = 50 m`` (the zone
  edge) and ``v_l = v``.
- **Platoon follower** (7 numbers, the same for every platoon size so that one follower policy
  runs at 20, 40 and 60 %): own speed, relative position and speed of the vehicle ahead of it in
  the platoon, of the platoon leader, and the mean and largest relative speed over all platoon
  members. (The reference observed every member in a vector sized to the platoon, which ties a
  policy to one penetration rate; these summaries keep the information the reward needs.)
- **RL+L** (Wu et al., FLOW ``WaveAttenuationPOEnv``): ``[v/15, (v_l − v)/15, headway/L_max]``
  with ``L_max = 270 m``, the longest ring FLOW trained on.

The CSC stage of each RV comes from a :class:`StageSource`: the trained classifier
(:class:`ClassifierStages`, preferred) or, when none is given, the ground-truth label of the
zone now (:class:`LabelStages`, flagged ``csc_source = "ground_truth_label"``: it is the stage at
``t`` whereas the CSC predicts ``t + 10``).
"""
from __future__ import annotations

from pathlib import Path
from typing import Protocol

import numpy as np

from endurl.csc.labels import N_STAGES, ZONE_LENGTH_M
from endurl.csc.model import CongestionStageClassifier
from endurl.csc.observation import SPEED_SCALE_MPS, observation_labels, zone_observations
from endurl.sim.networks import VEHICLE_LENGTH_M
from endurl.sim.session import RV, VehicleState

LEADER_OBS_SIZE = 3 + N_STAGES  # 9
FOLLOWER_OBS_SIZE = 7
RL_LOCAL_OBS_SIZE = 3
RL_LOCAL_SPEED_SCALE_MPS = 15.0
RL_LOCAL_MAX_LENGTH_M = 270.0
CSC_SOURCES = ("classifier", "ground_truth_label")


class StageSource(Protocol):
    """The congestion stage of each RV's sensing zone (docs/method.md §4)."""

    name: str  # one of CSC_SOURCES

    def stages(self, state: VehicleState, rv_indices: np.ndarray, ring_length_m: float | None) -> np.ndarray:
        """(n,) int64 :class:`CongestionStage` values."""


class ClassifierStages:
    """The trained CSC, run on every RV every step (:meth:`CongestionStageClassifier.predict`)."""

    name = "classifier"

    def __init__(self, classifier: CongestionStageClassifier) -> None:
        self.classifier = classifier

    def stages(self, state, rv_indices, ring_length_m):
        return self.classifier.predict(zone_observations(state, rv_indices, ring_length_m))


class LabelStages:
    """Fallback without a trained CSC: the label (docs/method.md §4) of each RV's zone at this step."""

    name = "ground_truth_label"

    def __init__(self, env: str = "ring") -> None:
        self.env = env

    def stages(self, state, rv_indices, ring_length_m):
        return observation_labels(zone_observations(state, rv_indices, ring_length_m), self.env)


def make_stage_source(csc=None, env: str = "ring") -> StageSource:
    """``csc``: a trained classifier, its path / MLflow URI (preferred), or None for the
    ground-truth-label fallback."""
    if csc is None:
        return LabelStages(env)
    if isinstance(csc, (ClassifierStages, LabelStages)):
        return csc
    if isinstance(csc, CongestionStageClassifier):
        return ClassifierStages(csc)
    if isinstance(csc, (str, Path)):
        return ClassifierStages(CongestionStageClassifier.load(csc))
    raise ValueError(f"csc: a CongestionStageClassifier, a path/URI to one, or None, got {type(csc).__name__}")


def leader_observation_space(ring_length_m: float):
    """Bounds of :func:`leader_observations`: speeds up to the 30 m/s limit, positions up to the ring."""
    import gymnasium as gym

    hi_dx = max(1.0, ring_length_m / ZONE_LENGTH_M)
    low = np.array([0.0, 0.0, -3.0] + [0.0] * N_STAGES, dtype=np.float32)
    high = np.array([3.0, hi_dx, 3.0] + [1.0] * N_STAGES, dtype=np.float32)
    return gym.spaces.Box(low, high, dtype=np.float32)


def rl_local_observation_space():
    import gymnasium as gym

    return gym.spaces.Box(np.array([0.0, -2.0, 0.0], dtype=np.float32), np.array([2.0, 2.0, 1.0], dtype=np.float32),
                          dtype=np.float32)


def follower_observation_space(ring_length_m: float):
    import gymnasium as gym

    hi_dx = max(1.0, ring_length_m / ZONE_LENGTH_M)
    low = np.array([0.0, 0.0, -3.0, 0.0, -3.0, -3.0, 0.0], dtype=np.float32)
    high = np.array([3.0, hi_dx, 3.0, 1.0, 3.0, 3.0, 3.0], dtype=np.float32)
    return gym.spaces.Box(low, high, dtype=np.float32)


def one_hot(stages: np.ndarray) -> np.ndarray:
    out = np.zeros((len(stages), N_STAGES), dtype=np.float32)
    out[np.arange(len(stages)), stages] = 1.0
    return out


def leader_view(state: VehicleState, rv_indices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(v, Δx front-to-front, v_l)`` of each RV; no leader: ``Δx = 50 m``, ``v_l = v``."""
    v = state.speed_mps[rv_indices]
    lead = state.leader[rv_indices]
    has = lead >= 0
    gap = state.gap_m[rv_indices]
    dx = np.where(has & np.isfinite(gap), gap + VEHICLE_LENGTH_M, ZONE_LENGTH_M)
    v_l = np.where(has, state.speed_mps[np.where(has, lead, 0)], v)
    return v, dx, v_l


def leader_observations(state: VehicleState, rv_indices: np.ndarray, stages: np.ndarray) -> np.ndarray:
    """(n, 9) float32: ``[v/10, Δx/50, (v_l − v)/10, one-hot(stage)]`` (docs/method.md §5)."""
    v, dx, v_l = leader_view(state, rv_indices)
    obs = np.empty((len(rv_indices), LEADER_OBS_SIZE), dtype=np.float32)
    obs[:, 0] = v / SPEED_SCALE_MPS
    obs[:, 1] = dx / ZONE_LENGTH_M
    obs[:, 2] = (v_l - v) / SPEED_SCALE_MPS
    obs[:, 3:] = one_hot(np.asarray(stages, dtype=np.int64))
    return obs


def rl_local_observations(state: VehicleState, rv_indices: np.ndarray) -> np.ndarray:
    """(n, 3) float32: ``[v/15, (v_l − v)/15, headway/270]`` (docs/method.md §3, RL+L)."""
    v, dx, v_l = leader_view(state, rv_indices)
    gap = dx - VEHICLE_LENGTH_M
    obs = np.empty((len(rv_indices), RL_LOCAL_OBS_SIZE), dtype=np.float32)
    obs[:, 0] = v / RL_LOCAL_SPEED_SCALE_MPS
    obs[:, 1] = (v_l - v) / RL_LOCAL_SPEED_SCALE_MPS
    obs[:, 2] = gap / RL_LOCAL_MAX_LENGTH_M
    return obs


def platoon_order(state: VehicleState) -> np.ndarray:
    """Indices of the RV platoon in road order, its leader first (the RV whose leader is not
    an RV), then each member's follower while it is an RV. Empty without RVs."""
    rv = state.kind == RV
    lead = state.leader
    has = lead >= 0
    front = np.flatnonzero(rv & (~has | ~rv[np.where(has, lead, 0)]))
    if len(front) == 0:
        return np.zeros(0, dtype=np.int64)
    out = [int(front[0])]
    follower = state.follower
    while True:
        f = int(follower[out[-1]])
        if f < 0 or not rv[f] or f in out:
            break
        out.append(f)
    return np.asarray(out, dtype=np.int64)


def follower_observations(state: VehicleState, members: np.ndarray, ring_length_m: float) -> np.ndarray:
    """(k − 1, 7) float32 for the followers ``members[1:]`` of a platoon ordered front first:
    ``[v/10, Δx_ahead/50, (v_ahead − v)/10, Δx_head/L, (v_head − v)/10, mean_m (v_m − v)/10,
    max_m |v_m − v|/10]`` (Δx front-to-front along the ring; m over all members)."""
    x = state.x_m[members]
    v = state.speed_mps[members]
    xf, vf = x[1:], v[1:]
    dx_ahead = (x[:-1] - xf) % ring_length_m
    dx_head = (x[0] - xf) % ring_length_m
    rel = v[None, :] - vf[:, None]  # (followers, members)
    obs = np.empty((len(xf), FOLLOWER_OBS_SIZE), dtype=np.float32)
    obs[:, 0] = vf / SPEED_SCALE_MPS
    obs[:, 1] = dx_ahead / ZONE_LENGTH_M
    obs[:, 2] = (v[:-1] - vf) / SPEED_SCALE_MPS
    obs[:, 3] = dx_head / ring_length_m
    obs[:, 4] = (v[0] - vf) / SPEED_SCALE_MPS
    obs[:, 5] = rel.mean(axis=1) / SPEED_SCALE_MPS
    obs[:, 6] = np.abs(rel).max(axis=1) / SPEED_SCALE_MPS
    return obs

"""The CSC's input: what an RV sees in its 50 m sensing zone (docs/method.md §4), vectorised over RVs.

Rows ``[relative position / 50, speed / 10]`` of the RV (position 0) and of the vehicles ahead
of it in the same lane within 50 m, nearest first, at most 10 rows, padded with −1 and
flattened to 20 numbers.

"Ahead in the same lane" follows SUMO's leader chain (``VehicleState.leader``): the leader,
its leader, … while the front-to-front distance stays within 50 m. On the ring this is the
next cars around the loop; in the bottleneck it follows the lane through the zipper merges
exactly as SUMO's ``getLeader`` does, so a car on the other merging lane is not in the zone
until it has merged. Any vehicle can be the observer (a virtual sensor): the dataset uses
every vehicle, the environments the RVs.
"""
from __future__ import annotations

import numpy as np

from endurl.csc.labels import ZONE_LENGTH_M, ZONE_ROWS, label_zones
from endurl.sim.session import VehicleState

OBS_SIZE = 2 * ZONE_ROWS  # 20
PAD = -1.0
SPEED_SCALE_MPS = 10.0


def _rv_indices(state: VehicleState, rv_indices) -> np.ndarray:
    rv = np.asarray(rv_indices if rv_indices is not None else [], dtype=np.int64).ravel()
    if len(rv) and (rv.min() < 0 or rv.max() >= state.n):
        raise ValueError(f"rv_indices: indices must lie in [0, {state.n}) for this state, got {rv.min()}..{rv.max()}")
    return rv


def zone_members(state: VehicleState, rv_indices, ring_length_m: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Indices (n_rv, 10; −1 absent) and relative positions (m; nan absent) of each RV's zone."""
    rv = _rv_indices(state, rv_indices)
    n = len(rv)
    idx = np.full((n, ZONE_ROWS), -1, dtype=np.int64)
    rel = np.full((n, ZONE_ROWS), np.nan)
    if n == 0:
        return idx, rel
    idx[:, 0] = rv
    rel[:, 0] = 0.0
    x, leader = state.x_m, state.leader
    x_rv = x[rv]
    cur = rv
    prev = np.zeros(n)
    alive = np.ones(n, dtype=bool)
    for k in range(1, ZONE_ROWS):
        nxt = leader[cur]  # -1 (no leader) reads x[-1]: masked out below
        r = x[nxt] - x_rv
        if ring_length_m is not None:
            r %= ring_length_m
        alive = alive & (nxt >= 0) & (nxt != rv) & (r > prev) & (r <= ZONE_LENGTH_M)
        if not alive.any():
            break
        idx[:, k] = np.where(alive, nxt, -1)
        rel[:, k] = np.where(alive, r, np.nan)
        prev = r
        cur = np.where(alive, nxt, cur)
    return idx, rel


def zone_observations(state: VehicleState, rv_indices, ring_length_m: float | None) -> np.ndarray:
    """The 20-number zone observation of each RV in ``rv_indices`` (float32, (n_rv, 20))."""
    idx, rel = zone_members(state, rv_indices, ring_length_m)
    present = idx >= 0
    obs = np.full((len(idx), OBS_SIZE), PAD, dtype=np.float32)
    speed = state.speed_mps[np.where(present, idx, 0)] if state.n else np.zeros(idx.shape)
    obs[:, 0::2] = np.where(present, rel / ZONE_LENGTH_M, PAD)
    obs[:, 1::2] = np.where(present, speed / SPEED_SCALE_MPS, PAD)
    return obs


def check_observations(obs) -> np.ndarray:
    arr = np.asarray(obs, dtype=np.float32)
    if arr.ndim == 1 and arr.shape[0] == OBS_SIZE:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != OBS_SIZE:
        raise ValueError(f"obs: expected shape (n, {OBS_SIZE}), got {np.shape(obs)}")
    return arr


def observation_positions(obs) -> np.ndarray:
    """Relative positions (m, nan for padding) of the rows of observations (n, 20)."""
    p = check_observations(obs)[:, 0::2].astype(float)
    return np.where(p < 0, np.nan, p * ZONE_LENGTH_M)


def observation_labels(obs, env: str) -> np.ndarray:
    """The stage (docs/method.md §4) of the zone each observation shows (n,) — the label at that step."""
    return label_zones(observation_positions(obs), env)


def zone_labels(state: VehicleState, rv_indices, ring_length_m: float | None, env: str) -> np.ndarray:
    """The stage of each RV's zone now (the CSC predicts this 10 steps ahead)."""
    return observation_labels(zone_observations(state, rv_indices, ring_length_m), env)

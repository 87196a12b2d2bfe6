"""The six congestion stages of a sensing zone and their labelling rules (docs/method.md §4).

A zone is the RV and the vehicles ahead of it in the same lane within 50 m, RV first, sorted
by distance. From the consecutive spacings ``d_i = x_{i+1} − x_i`` (normalised by 50 m) and
``g = 6.8/50``:

- **No vehicle**: only the RV in the zone.
- **Leaving**: every ``1.05·d_i < d_{i+1}`` (spacing grows downstream).
- **Forming**: some ``d_i > 1.10·d_{i+1}`` (spacing shrinks downstream).
- **Free flow**: all ``d ≥ 1.45·g`` (bottleneck ``1.40·g``).
- **Congested**: all ``d ≤ 1.2·g`` (bottleneck ``1.25·g``).
- **Undefined**: none of these.

Precedence: Free flow over Leaving and Forming, Congested over Forming, otherwise the first
match in the order Leaving, Forming, Free flow, Congested. As a decision list this is
``Free flow > Leaving > Congested > Forming > Undefined`` (Leaving and Forming exclude each
other, and so do Free flow and Congested).

Choice where the paper is silent: Leaving and Forming compare *pairs* of consecutive spacings, so
they need at least two spacings (three vehicles); a zone with one vehicle ahead is Free flow,
Congested or Undefined (an empty "every" is not read as Leaving).

The class order of :class:`CongestionStage` is the index of the CSC's output unit and of the
one-hot vector the RL observations carry (the reference code's order).
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from endurl.sim.networks import check_network

ZONE_LENGTH_M = 50.0  # docs/method.md §4 sensing zone; also the position normaliser
ZONE_ROWS = 10  # the RV and at most 9 vehicles ahead


class CongestionStage(IntEnum):
    """CSC classes; the value is the network's output index (one-hot position)."""

    LEAVING = 0
    FORMING = 1
    FREE_FLOW = 2
    CONGESTED = 3
    UNDEFINED = 4
    NO_VEHICLE = 5


N_STAGES = len(CongestionStage)
STAGE_NAMES = tuple(s.name.lower() for s in CongestionStage)


@dataclass(frozen=True)
class LabelThresholds:
    """Factors of docs/method.md §4; ``g`` is the reference spacing 6.8 m normalised by the zone length."""

    free_flow: float
    congested: float
    leaving: float = 1.05
    forming: float = 1.10
    g: float = 6.8 / ZONE_LENGTH_M


THRESHOLDS = {
    "ring": LabelThresholds(free_flow=1.45, congested=1.2),
    "bottleneck": LabelThresholds(free_flow=1.40, congested=1.25),
}


def thresholds_for(env: str) -> LabelThresholds:
    return THRESHOLDS[check_network(env)]


def label_zones(positions: np.ndarray, env: str) -> np.ndarray:
    """Stage of many zones at once.

    ``positions``: (n, k) positions in metres along the road, RV first, ascending, padded
    with nan for absent vehicles (padding only at the end of a row). Returns (n,) int64
    stage values.
    """
    th = thresholds_for(env)
    pos = np.asarray(positions, dtype=float)
    if pos.ndim != 2 or pos.shape[1] < 1:
        raise ValueError(f"positions: expected a 2-D array (zones, vehicles), got shape {pos.shape}")
    d = np.diff(pos, axis=1) / ZONE_LENGTH_M  # nan where either vehicle is absent
    has_d = ~np.isnan(d)
    n_d = has_d.sum(axis=1)
    with np.errstate(invalid="ignore"):
        free = np.where(has_d, d >= th.free_flow * th.g, True).all(axis=1)
        congested = np.where(has_d, d <= th.congested * th.g, True).all(axis=1)
        pair = has_d[:, :-1] & has_d[:, 1:]
        grows = np.where(pair, th.leaving * d[:, :-1] < d[:, 1:], True).all(axis=1)
        shrinks = np.where(pair, d[:, :-1] > th.forming * d[:, 1:], False).any(axis=1)
    two = n_d >= 2
    out = np.full(len(pos), int(CongestionStage.UNDEFINED), dtype=np.int64)
    # decision list, lowest precedence first so that later assignments win
    out[two & shrinks] = CongestionStage.FORMING
    out[congested] = CongestionStage.CONGESTED
    out[two & grows] = CongestionStage.LEAVING
    out[free] = CongestionStage.FREE_FLOW
    out[n_d == 0] = CongestionStage.NO_VEHICLE
    return out


def label_zone(positions_m, env: str) -> CongestionStage:
    """Stage of one zone from the positions (m) of the RV and the vehicles ahead (docs/method.md §4).

    ``positions_m`` must be ascending, RV first (absolute or relative positions: only the
    spacings matter).
    """
    pos = np.asarray(positions_m, dtype=float).ravel()
    if len(pos) == 0:
        raise ValueError("positions_m: the zone needs at least the RV's position")
    if not np.all(np.isfinite(pos)):
        raise ValueError("positions_m: positions must be finite")
    if np.any(np.diff(pos) <= 0):
        raise ValueError("positions_m: positions must be strictly ascending (RV first, then the vehicles ahead)")
    return CongestionStage(int(label_zones(pos[None, :], env)[0]))

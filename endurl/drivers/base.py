"""What every robot-vehicle controller sees and returns (docs/method.md §3).

A controller maps the RVs of one step to accelerations; it is vectorised over RVs and keeps
any memory (PIwS's speed history, LACC's lag) keyed by vehicle id, because RVs enter and
leave the bottleneck.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from endurl.drivers.idm import MIN_GAP_FLOOR_M

RV_ACCEL_BOUND_MPS2 = 3.0  # docs/method.md §3: all RV accelerations are bounded to [−3, 3] m/s²


@dataclass(frozen=True)
class RVInputs:
    """Local view of every RV in one step (arrays aligned with ``ids``).

    Gaps are bumper-to-bumper; without a leader/follower the gap is inf and the speed nan.
    ``state`` is the whole step (``endurl.sim.session.VehicleState``) for controllers that sense
    beyond their neighbours (a learned RV's CSC zone, a platoon); classic laws ignore it.
    """

    ids: list[str]
    speed: np.ndarray
    leader_speed: np.ndarray
    gap: np.ndarray
    follower_speed: np.ndarray
    follower_gap: np.ndarray
    dt: float
    state: Any = None

    @property
    def n(self) -> int:
        return len(self.ids)


class RVController(Protocol):
    """A baseline or learned RV driving law."""

    name: str

    def reset(self) -> None:
        """Forget all per-vehicle memory (a new run)."""

    def accelerations(self, rv: RVInputs) -> np.ndarray:
        """Acceleration of each RV in m/s² (bounded by the caller to ±3)."""


def closing_speed_and_gap(gap_m, speed_mps, leader_speed_mps) -> tuple[np.ndarray, np.ndarray]:
    """``(closing speed v_f − v_l, gap)`` as arrays, for TTC / DRAC (docs/method.md §6) and the safe-approach
    bound: the closing speed is 0 without a leader (gap or leader speed not finite); the gap is
    ∞ then, and floored at 1 mm like the IDM's."""
    gap = np.asarray(gap_m, dtype=float)
    dv = np.asarray(speed_mps, dtype=float) - np.asarray(leader_speed_mps, dtype=float)
    dv = np.where(np.isfinite(gap) & np.isfinite(dv), dv, 0.0)
    return dv, np.maximum(np.where(np.isfinite(gap), gap, np.inf), MIN_GAP_FLOOR_M)


def bound_rv_accel(accel: np.ndarray) -> np.ndarray:
    return np.clip(accel, -RV_ACCEL_BOUND_MPS2, RV_ACCEL_BOUND_MPS2)


SAFE_APPROACH_MARGIN_M = 2.0  # the IDM's jam gap s0 (docs/method.md §2.1)
SAFE_APPROACH_ONSET_MPS2 = 0.3  # needed deceleration at which the bound starts to brake


def safe_approach(accel, speed, gap, leader_speed, margin_m: float = SAFE_APPROACH_MARGIN_M,
                  onset_mps2: float = SAFE_APPROACH_ONSET_MPS2) -> np.ndarray:
    """An RV's acceleration bounded by a safe approach to its leader (an option of the learned
    ring leader, not in the paper's method, docs/method.md §5; docs/rl.md). The deceleration that
    brings the RV down to its leader's speed ``margin_m`` behind it, if the leader keeps its speed, is
    ``(v − v_l)²/(2·(gap − margin))``; once it reaches ``onset_mps2`` the RV brakes at least that
    hard. Braking at the needed rate keeps the need constant, so closing in on a stopped leader
    bottoms out at a TTC of ``√(2·margin/onset)`` (3.7 s with the defaults) where the IDM, which
    brakes late and harder, gets ~2 s. Without a leader (gap ∞, leader speed nan) or when not
    closing in, ``accel`` is returned unchanged."""
    dv, gap = closing_speed_and_gap(gap, speed, leader_speed)
    closing = np.maximum(dv, 0.0)
    need = closing * closing / (2.0 * np.maximum(gap - margin_m, MIN_GAP_FLOOR_M))
    a = np.asarray(accel, dtype=float)
    return np.where(need >= onset_mps2, np.minimum(a, -need), a)

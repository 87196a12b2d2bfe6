"""What every robot-vehicle controller sees and returns (SPEC §3).

A controller maps the RVs of one step to accelerations; it is vectorised over RVs and keeps
any memory (PIwS's speed history, LACC's lag) keyed by vehicle id, because RVs enter and
leave the bottleneck.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

RV_ACCEL_BOUND_MPS2 = 3.0  # SPEC §3: all RV accelerations are bounded to [−3, 3] m/s²
# controllers that run in one environment only (SPEC §3): the others run in both
CONTROLLER_ENVS = {"rl_local": ("ring",), "rl_global": ("bottleneck",)}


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


def bound_rv_accel(accel: np.ndarray) -> np.ndarray:
    return np.clip(accel, -RV_ACCEL_BOUND_MPS2, RV_ACCEL_BOUND_MPS2)

"""Per-step vehicle states collected into the trajectory table every metric reads
(docs/method.md §6): one row per vehicle and step. ``overridden`` is True where SUMO's
safe-speed check reduced the commanded speed in that step."""
from __future__ import annotations

import numpy as np
import pandas as pd

from endurl.sim.session import KIND_NAMES, VehicleState

COLUMNS = ["step", "time_s", "vehicle_id", "kind", "x_m", "lane", "speed_mps", "accel_mps2",
           "leader_id", "gap_m", "leader_speed_mps", "fuel_mg", "overridden"]


class TrajectoryRecorder:
    """Collects ``VehicleState``s; ``frame()`` gives one row per vehicle and step."""

    def __init__(self, dt: float) -> None:
        self.dt = dt
        self._codes: dict[str, int] = {}
        self._names: list[str] = []
        self._chunks: list[tuple] = []

    def _code(self, ids: list[str]) -> np.ndarray:
        codes = self._codes
        for vid in ids:
            if vid not in codes:
                codes[vid] = len(self._names)
                self._names.append(vid)
        return np.fromiter((codes[v] for v in ids), np.int64, len(ids))

    def record(self, step: int, state: VehicleState) -> None:
        code = self._code(state.ids)
        leader_code = np.where(state.leader >= 0, code[state.leader] if state.n else state.leader, -1)
        self._chunks.append((step, state.time_s, code, state.kind.copy(), state.x_m, state.lane,
                             state.speed_mps, state.accel_mps2, leader_code, state.gap_m,
                             state.leader_speed_mps, state.fuel_mg_per_s * self.dt,
                             state.overridden if state.overridden is not None else np.zeros(state.n, bool)))

    def frame(self) -> pd.DataFrame:
        if not self._chunks:
            return pd.DataFrame(columns=COLUMNS)
        lengths = [len(c[2]) for c in self._chunks]
        names = np.array(self._names + [""], dtype=object)
        code = np.concatenate([c[2] for c in self._chunks])
        leader = np.concatenate([c[8] for c in self._chunks])
        kind = np.concatenate([c[3] for c in self._chunks])
        df = pd.DataFrame({
            "step": np.repeat([c[0] for c in self._chunks], lengths).astype(np.int64),
            "time_s": np.repeat([c[1] for c in self._chunks], lengths).astype(float),
            "vehicle_id": names[code],
            "kind": np.array(KIND_NAMES, dtype=object)[kind],
            "x_m": np.concatenate([c[4] for c in self._chunks]),
            "lane": np.concatenate([c[5] for c in self._chunks]).astype(np.int64),
            "speed_mps": np.concatenate([c[6] for c in self._chunks]),
            "accel_mps2": np.concatenate([c[7] for c in self._chunks]),
            "leader_id": names[leader],  # -1 → ""
            "gap_m": np.concatenate([c[9] for c in self._chunks]),
            "leader_speed_mps": np.concatenate([c[10] for c in self._chunks]),
            "fuel_mg": np.concatenate([c[11] for c in self._chunks]),
            "overridden": np.concatenate([c[12] for c in self._chunks]).astype(bool),
        })
        df["leader_id"] = df["leader_id"].replace("", None)
        return df

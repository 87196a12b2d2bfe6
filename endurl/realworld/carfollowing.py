"""Car-following samples of I-24 MOTION trajectories (docs/method.md §2.3): leaders, the filter, events.

Pipeline, in bounded memory for files of many GB:

1. stream the trajectories (``i24.read_trajectories``), put each on the common time grid with
   smoothed speeds and accelerations (``kinematics``), and spill the samples to a temporary
   store partitioned into time blocks of ``block_s`` seconds;
2. per block (with its neighbours for context): match every sample to its leader, the nearest
   vehicle ahead in the same direction and lane at the same instant; apply the four rules of the
   car-following filter, each a separate function below; segment the kept accelerations into
   events (``events.segment_events``); accumulate the acceleration histogram, the events and the
   car-following time per 6-minute window of the data.

Choices where docs/method.md §2.3 is silent: "leader and ego in the same lane for ≥ 5 s" means the ego
has had *this* leader in *this* lane without interruption for the last 5 s (a cut-in restarts
the clock); lanes are bands of ``lane_width_m`` (12 ft) in y; space headway is the difference of
the two positions along the road (front-to-front); the speed limit is 31 m/s (≈ 70 mph, so that
the 4-second rule gives its 124 m).
"""
from __future__ import annotations

import shutil
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
from pydantic import BaseModel, ConfigDict, Field, model_validator

from endurl.drivers.perturbation import FREQUENCY_WINDOW_S
from endurl.realworld.events import EVENT_COLUMNS, segment_events
from endurl.realworld.histogram import AccelHistogram
from endurl.realworld.i24 import FEET_M, TrajectoryFormatError, read_trajectories
from endurl.realworld.kinematics import trajectory_samples

RULES = ("has_leader", "same_lane_long_enough", "not_slow", "headway_short")


class FilterConfig(BaseModel):
    """Parameters of the car-following filter and the signal processing (docs/method.md §2.3 defaults)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    speed_limit_mps: float = Field(31.0, gt=0)
    min_speed_share: float = Field(0.1, ge=0, lt=1, description="ego speed must exceed this share of the limit")
    headway_rule_s: float = Field(4.0, gt=0, description="space headway < this × speed limit (124 m)")
    min_same_lane_s: float = Field(5.0, ge=0)
    lane_width_m: float = Field(12 * FEET_M, gt=0)
    lane_origin_m: float = 0.0
    sample_hz: float = Field(25.0, gt=0, description="common time grid (I-24 MOTION samples at 25 Hz)")
    smoothing_s: float = Field(1.0, gt=0, description="Savitzky–Golay window (s), for speeds and for accelerations")
    event_threshold_mps2: float = Field(0.5, gt=0, description="events: same-sign runs that go beyond ±this")
    event_exit_share: float = Field(0.7, gt=0, le=1, description="… and last while beyond ±this share of it")
    min_event_s: float = Field(0.3, ge=0, description="events: shortest duration (width at half the peak)")
    block_s: float = Field(60.0, gt=0, description="time block processed at once (bounded memory)")

    @model_validator(mode="after")
    def _block_covers_lookback(self) -> FilterConfig:
        if self.block_s < self.min_same_lane_s:
            raise ValueError(f"block_s: must be at least min_same_lane_s ({self.block_s} < {self.min_same_lane_s})")
        return self

    @property
    def max_headway_m(self) -> float:
        return self.headway_rule_s * self.speed_limit_mps

    @property
    def min_speed_mps(self) -> float:
        return self.min_speed_share * self.speed_limit_mps

    @property
    def event_exit_mps2(self) -> float:
        return self.event_exit_share * self.event_threshold_mps2


# -- leaders -----------------------------------------------------------------------------------------
def match_leaders(k: np.ndarray, direction: np.ndarray, lane: np.ndarray, s_m: np.ndarray,
                  vehicle: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Leader of every sample: the nearest vehicle ahead (larger ``s``) in the same direction and lane
    at the same grid instant ``k``. Returns (leader vehicle code or -1, space headway in m or inf)."""
    n = len(k)
    order = np.lexsort((s_m, lane, direction, k))
    ks, ds, ls, ss = k[order], direction[order], lane[order], s_m[order]
    same = np.zeros(n, dtype=bool)
    if n > 1:
        same[:-1] = (ks[1:] == ks[:-1]) & (ds[1:] == ds[:-1]) & (ls[1:] == ls[:-1])
    leader_sorted = np.full(n, -1, dtype=np.int64)
    headway_sorted = np.full(n, np.inf)
    idx = np.flatnonzero(same)
    leader_sorted[idx] = vehicle[order][idx + 1]
    headway_sorted[idx] = ss[idx + 1] - ss[idx]
    leader = np.empty(n, dtype=np.int64)
    headway = np.empty(n)
    leader[order], headway[order] = leader_sorted, headway_sorted
    return leader, headway


def time_with_leader_s(vehicle: np.ndarray, k: np.ndarray, leader: np.ndarray, lane: np.ndarray,
                       sample_hz: float) -> np.ndarray:
    """For samples sorted by (vehicle, k): how long the ego has had this leader in this lane, in s.

    The clock restarts when the leader or the lane changes or a sample is missing.
    """
    n = len(k)
    if n == 0:
        return np.zeros(0)
    restart = np.ones(n, dtype=bool)
    restart[1:] = ((vehicle[1:] != vehicle[:-1]) | (np.diff(k) != 1) | (leader[1:] != leader[:-1])
                   | (lane[1:] != lane[:-1]))
    run_start = np.maximum.accumulate(np.where(restart, np.arange(n), 0))
    return (k - k[run_start]) / sample_hz


# -- the four rules of the filter (docs/method.md §2.3), each a separate function -------------------------
def has_leader(leader: np.ndarray) -> np.ndarray:
    """The ego has a leader: the nearest vehicle ahead in the same lane."""
    return np.asarray(leader) >= 0


def same_lane_long_enough(time_with_leader: np.ndarray, min_s: float = 5.0) -> np.ndarray:
    """Leader and ego have been in the same lane for at least ``min_s`` seconds."""
    return np.asarray(time_with_leader) >= min_s


def not_slow(speed_mps: np.ndarray, speed_limit_mps: float = 31.0, share: float = 0.1) -> np.ndarray:
    """Ego speed above ``share`` of the speed limit (not approaching stationary traffic)."""
    return np.asarray(speed_mps) > share * speed_limit_mps


def headway_short(headway_m: np.ndarray, max_m: float = 124.0) -> np.ndarray:
    """Space headway below ``max_m`` (the 4-second rule at the speed limit: not free flow)."""
    return np.asarray(headway_m) < max_m


def car_following_mask(frame: pd.DataFrame, cfg: FilterConfig) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The filter: samples passing every rule, and each rule's own mask (columns ``leader``,
    ``time_with_leader_s``, ``speed``, ``headway_m``)."""
    rules = {
        "has_leader": has_leader(frame["leader"].to_numpy()),
        "same_lane_long_enough": same_lane_long_enough(frame["time_with_leader_s"].to_numpy(), cfg.min_same_lane_s),
        "not_slow": not_slow(frame["speed"].to_numpy(), cfg.speed_limit_mps, cfg.min_speed_share),
        "headway_short": headway_short(frame["headway_m"].to_numpy(), cfg.max_headway_m),
    }
    keep = np.logical_and.reduce(list(rules.values()))
    return keep, rules


# -- the whole pipeline ---------------------------------------------------------------------------------
@dataclass
class CarFollowingData:
    """What the filter kept from the trajectory files: histogram, events, car-following time."""

    paths: list[str]
    config: FilterConfig
    n_trajectories: int = 0
    n_too_short: int = 0
    n_samples: int = 0
    n_kept: int = 0
    dropped_by_rule: dict[str, int] = field(default_factory=lambda: dict.fromkeys(RULES, 0))
    accel: AccelHistogram = field(default_factory=AccelHistogram)
    events: pd.DataFrame = field(default_factory=lambda: pd.DataFrame({c: [] for c in EVENT_COLUMNS}))
    car_following_s_by_window: dict[int, float] = field(default_factory=dict)
    vehicle_ids: list[str] = field(default_factory=list)
    kept_counts: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    def kept_by_vehicle(self) -> pd.Series:
        """Car-following samples kept per trajectory id."""
        return pd.Series(self.kept_counts, index=self.vehicle_ids, name="kept")

    def events_by_window(self) -> dict[int, int]:
        window_k = FREQUENCY_WINDOW_S * self.config.sample_hz
        w = np.floor(self.events["start_k"].to_numpy(dtype=float) / window_k).astype(np.int64)
        counts = pd.Series(w).value_counts()
        return {int(i): int(counts.get(i, 0)) for i in self.car_following_s_by_window}

    def describe(self) -> str:
        drops = ", ".join(f"{r} {self.dropped_by_rule[r]:,}" for r in RULES)
        return (f"{self.n_trajectories:,} trajectories ({self.n_too_short:,} too short), {self.n_samples:,} samples at "
                f"{self.config.sample_hz:g} Hz; car-following kept {self.n_kept:,} "
                f"(failing each rule: {drops}); {len(self.events):,} events beyond ±{self.config.event_threshold_mps2:g} m/s²")


class _BlockStore:
    """Samples spilled to parquet files, one directory per time block."""

    def __init__(self, root: Path, block_steps: int, flush_rows: int) -> None:
        self.root, self.block_steps, self.flush_rows = root, block_steps, flush_rows
        self._buffer: list[pd.DataFrame] = []
        self._rows = 0
        self._files = 0

    def add(self, frame: pd.DataFrame) -> None:
        self._buffer.append(frame)
        self._rows += len(frame)
        if self._rows >= self.flush_rows:
            self.flush()

    def flush(self) -> None:
        if not self._buffer:
            return
        frame = pd.concat(self._buffer, ignore_index=True)
        self._buffer, self._rows = [], 0
        for b, part in frame.groupby(frame["k"] // self.block_steps, sort=False):
            d = self.root / str(int(b))
            d.mkdir(exist_ok=True)
            part.to_parquet(d / f"{self._files}.parquet", index=False)
            self._files += 1

    def blocks(self) -> list[int]:
        return sorted(int(p.name) for p in self.root.iterdir() if p.is_dir())

    def read(self, b: int) -> pd.DataFrame | None:
        d = self.root / str(b)
        if not d.is_dir():
            return None
        return pd.concat([pd.read_parquet(f) for f in sorted(d.iterdir())], ignore_index=True)


def car_following_data(paths: str | Path | Iterable[str | Path], config: FilterConfig | None = None,
                       flush_rows: int = 2_000_000, workdir: str | Path | None = None) -> CarFollowingData:
    """Run the docs/method.md §2.3 pipeline over I-24 MOTION files; raises ``TrajectoryFormatError`` on bad input
    and when no sample passes the car-following filter."""
    paths = [Path(paths)] if isinstance(paths, (str, Path)) else [Path(p) for p in paths]
    if not paths:
        raise TrajectoryFormatError("trajectories: no file given")
    cfg = config or FilterConfig()
    out = CarFollowingData(paths=[str(p) for p in paths], config=cfg)
    block_steps = max(1, int(round(cfg.block_s * cfg.sample_hz)))
    tmp = Path(tempfile.mkdtemp(prefix="endurl-i24-", dir=workdir))
    try:
        store = _BlockStore(tmp, block_steps, flush_rows)
        codes: dict[str, int] = {}
        for path in paths:
            for traj in read_trajectories(path):
                out.n_trajectories += 1
                s = trajectory_samples(traj, cfg.sample_hz, cfg.smoothing_s, cfg.lane_width_m, cfg.lane_origin_m)
                if s is None:
                    out.n_too_short += 1
                    continue
                key = f"{path.name}:{traj.id}"
                if key in codes:
                    raise TrajectoryFormatError(f"{path}: trajectory {traj.id!r}: _id: appears twice")
                codes[key] = len(out.vehicle_ids)
                out.vehicle_ids.append(traj.id)
                n = len(s["k"])
                store.add(pd.DataFrame({
                    "k": s["k"], "vehicle": np.full(n, codes[key], dtype=np.int64),
                    "direction": np.full(n, traj.direction, dtype=np.int8), "lane": s["lane"].astype(np.int32),
                    "s_m": s["s_m"], "speed": s["speed"].astype(np.float32), "accel": s["accel"].astype(np.float32),
                }))
                out.n_samples += n
        store.flush()
        out.kept_counts = np.zeros(len(out.vehicle_ids), dtype=np.int64)
        events = []
        blocks = store.blocks()
        cached: dict[int, pd.DataFrame | None] = {}
        for b in blocks:
            for nb in (b - 1, b, b + 1):
                if nb not in cached:
                    cached[nb] = store.read(nb)
            for old in [c for c in cached if c < b - 1]:
                del cached[old]
            events.append(_process_block(b, [cached[x] for x in (b - 1, b, b + 1)], block_steps, cfg, out))
        events = [e for e in events if len(e)]
        if events:
            out.events = pd.concat(events, ignore_index=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if out.n_kept == 0:
        names = ", ".join(str(p) for p in paths)
        raise TrajectoryFormatError(f"{names}: no car-following samples: {out.describe()}")
    return out


def _process_block(b: int, frames: list[pd.DataFrame | None], block_steps: int, cfg: FilterConfig,
                   out: CarFollowingData) -> pd.DataFrame:
    """Leaders, filter and events for block ``b``; its neighbours give context only."""
    frame = pd.concat([f for f in frames if f is not None], ignore_index=True)
    leader, headway = match_leaders(frame["k"].to_numpy(), frame["direction"].to_numpy(), frame["lane"].to_numpy(),
                                    frame["s_m"].to_numpy(), frame["vehicle"].to_numpy())
    frame["leader"], frame["headway_m"] = leader, headway
    frame = frame.sort_values(["vehicle", "k"], kind="stable", ignore_index=True)
    frame["time_with_leader_s"] = time_with_leader_s(frame["vehicle"].to_numpy(), frame["k"].to_numpy(),
                                                     frame["leader"].to_numpy(), frame["lane"].to_numpy(), cfg.sample_hz)
    keep, rules = car_following_mask(frame, cfg)
    here = (frame["k"].to_numpy() // block_steps) == b
    out.n_kept += int(np.count_nonzero(keep & here))
    for name, ok in rules.items():
        out.dropped_by_rule[name] += int(np.count_nonzero(~ok & here))
    kept = frame[keep]
    out.accel.add(kept["accel"].to_numpy()[here[keep]])
    out.kept_counts += np.bincount(kept["vehicle"].to_numpy()[here[keep]], minlength=len(out.kept_counts))
    window_k = FREQUENCY_WINDOW_S * cfg.sample_hz
    win = np.floor(kept["k"].to_numpy()[here[keep]] / window_k).astype(np.int64)
    for w, count in zip(*np.unique(win, return_counts=True)):
        out.car_following_s_by_window[int(w)] = out.car_following_s_by_window.get(int(w), 0.0) + count / cfg.sample_hz
    ev = segment_events(kept["vehicle"].to_numpy(), kept["k"].to_numpy(), kept["accel"].to_numpy(),
                        cfg.event_threshold_mps2, cfg.sample_hz, cfg.event_exit_mps2, cfg.min_event_s)
    return ev[(ev["start_k"].to_numpy() // block_steps) == b]

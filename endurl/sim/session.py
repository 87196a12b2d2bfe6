"""One SUMO simulation per process, read as numpy arrays each step (SPEC §1.3, PITFALLS).

libsumo keeps one global simulation per process: a second ``libsumo.start`` silently
replaces the first. :class:`SumoSession` therefore refuses to open while another session of
the same process is open. The TraCI backend (same API over a socket) exists so that
``jobs/bench.py`` can measure the stack the paper ran on with the very same code.
"""
from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from endurl.sim.networks import NetworkFiles

HV, RV = 0, 1
KIND_NAMES = ("hv", "rv")
OVERRIDE_TOLERANCE_MPS = 1e-3
# FLOW's speed mode 25: SUMO's safe-speed check on, its acceleration limits off.
SPEED_MODE_SAFE = 25

_open_session: "SumoSession | None" = None


def _backend(name: str):
    if name == "libsumo":
        import libsumo

        return libsumo
    if name == "traci":
        import traci

        return traci
    raise ValueError(f"backend: unknown SUMO backend {name!r} (libsumo or traci)")


@dataclass
class VehicleState:
    """Every vehicle on the road after one step; index ``i`` is the same vehicle in all arrays.

    ``leader``/``follower`` are indices into these arrays (-1: none); ``gap_m`` is the
    bumper-to-bumper gap to the leader (inf without one); ``x_m`` is the position along the
    road, continuous through merges (ring: modulo its length).
    """

    time_s: float
    ids: list[str]
    kind: np.ndarray
    x_m: np.ndarray
    lane: np.ndarray
    speed_mps: np.ndarray
    accel_mps2: np.ndarray
    leader: np.ndarray
    gap_m: np.ndarray
    follower: np.ndarray
    follower_gap_m: np.ndarray
    fuel_mg_per_s: np.ndarray
    index: dict[str, int] = field(repr=False)

    @property
    def n(self) -> int:
        return len(self.ids)

    @property
    def leader_speed_mps(self) -> np.ndarray:
        """Speed of each vehicle's leader (nan without one)."""
        out = np.full(self.n, np.nan)
        has = self.leader >= 0
        out[has] = self.speed_mps[self.leader[has]]
        return out

    @property
    def follower_speed_mps(self) -> np.ndarray:
        out = np.full(self.n, np.nan)
        has = self.follower >= 0
        out[has] = self.speed_mps[self.follower[has]]
        return out


class SumoSession:
    """A running SUMO simulation of one network.

    ``edge_offsets`` maps edge ids to their start position along the road, so ``x_m`` can be
    formed from SUMO's odometer; ``ring_length_m`` wraps positions on a ring.
    """

    def __init__(
        self,
        files: NetworkFiles,
        step_length_s: float,
        seed: int,
        edge_offsets: dict[str, float],
        leader_lookahead_m: float,
        ring_length_m: float | None = None,
        min_gap_m: dict[int, float] | None = None,
        backend: str = "libsumo",
        controlled: bool = True,
    ) -> None:
        self.files = files
        self.step_length_s = step_length_s
        self.seed = seed
        self.edge_offsets = edge_offsets
        self.leader_lookahead_m = leader_lookahead_m
        self.ring_length_m = ring_length_m
        self.min_gap_m = min_gap_m or {HV: 0.0, RV: 0.0}
        self.backend_name = backend
        self.controlled = controlled
        self.sumo = _backend(backend)
        self._started = False
        self._reset_counters()

    # -- lifecycle ---------------------------------------------------------------------------
    def _command(self, seed: int) -> list[str]:
        binary = "sumo"
        if self.backend_name == "traci":
            binary = shutil.which("sumo") or str(Path(__import__("sumo").SUMO_HOME) / "bin" / "sumo")
        return [
            binary, "-n", str(self.files.net), "-r", str(self.files.routes),
            "--step-length", str(self.step_length_s), "--seed", str(seed),
            "--no-step-log", "true", "--no-warnings", "true", "--time-to-teleport", "-1",
            "--collision.action", "warn", "--collision.check-junctions", "true",
            "--device.emissions.probability", "0",
        ]

    def start(self) -> "SumoSession":
        global _open_session
        if _open_session is not None and _open_session is not self:
            raise RuntimeError(
                "a SUMO session is already open in this process; libsumo runs one simulation per "
                "process (close it first, or run the second simulation in another process)"
            )
        cmd = self._command(self.seed)
        if self._started:
            self.sumo.load(cmd[1:])
        else:
            self.sumo.start(cmd)
            self._started = True
        _open_session = self
        self._reset_counters()
        return self

    def reset(self, seed: int) -> None:
        """Restart the same network with a new seed (``load``: no new process)."""
        self.seed = seed
        self.start()

    def close(self) -> None:
        global _open_session
        if self._started:
            try:
                self.sumo.close()
            finally:
                self._started = False
                if _open_session is self:
                    _open_session = None

    def __enter__(self) -> "SumoSession":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def _reset_counters(self) -> None:
        self.time_s = 0.0
        self.collisions = 0
        self.overrides = 0
        self.arrived = 0
        self._kind: dict[str, int] = {}
        self._offset: dict[str, float] = {}
        self._pending: list[str] = []
        self._commanded: dict[str, float] = {}
        self._collided: set[tuple[str, str]] = set()
        self.state: VehicleState | None = None

    # -- vehicles ----------------------------------------------------------------------------
    def add_vehicle(self, vehicle_id: str, route_id: str, kind: int, depart_pos_m: float, depart_speed_mps: float = 0.0) -> None:
        self.sumo.vehicle.add(
            vehicle_id, route_id, typeID=KIND_NAMES[kind], depart="now",
            departPos=f"{depart_pos_m:.6f}", departSpeed=f"{depart_speed_mps:.6f}",
        )

    def _register(self, vehicle_id: str) -> None:
        v = self.sumo.vehicle
        self._kind[vehicle_id] = RV if v.getTypeID(vehicle_id) == "rv" else HV
        c = self.sumo.constants
        v.subscribe(vehicle_id, [c.VAR_SPEED, c.VAR_ACCELERATION, c.VAR_DISTANCE, c.VAR_ROAD_ID,
                                 c.VAR_LANEPOSITION, c.VAR_LANE_INDEX, c.VAR_FUELCONSUMPTION])
        v.subscribeLeader(vehicle_id, self.leader_lookahead_m)
        if self.controlled:
            v.setSpeedMode(vehicle_id, SPEED_MODE_SAFE)
            v.setLaneChangeMode(vehicle_id, 0)  # no voluntary lane changes (SPEC §1.2)
        self._pending.append(vehicle_id)

    # -- stepping ----------------------------------------------------------------------------
    def command_speeds(self, state: VehicleState, speeds_mps: np.ndarray) -> None:
        """Command next speeds for every vehicle of ``state`` (nan: leave to SUMO)."""
        set_speed = self.sumo.vehicle.setSpeed
        commanded = self._commanded
        commanded.clear()
        for vid, v in zip(state.ids, speeds_mps.tolist()):
            if v == v:  # not nan
                set_speed(vid, v)
                commanded[vid] = v

    def step(self) -> VehicleState:
        """Advance one step and return the new state; counts collisions and overrides."""
        sim = self.sumo.simulation
        self.sumo.simulationStep()
        self.time_s = sim.getTime()
        for vid in sim.getDepartedIDList():
            self._register(vid)
        self.arrived += sim.getArrivedNumber()
        if sim.getCollidingVehiclesNumber():
            for col in sim.getCollisions():
                pair = (col.collider, col.victim)
                if pair not in self._collided:
                    self._collided.add(pair)
                    self.collisions += 1
        self.state = self._read()
        return self.state

    def _read(self) -> VehicleState:
        c = self.sumo.constants
        results = self.sumo.vehicle.getAllSubscriptionResults()
        ids = list(results)
        rows = list(results.values())
        n = len(ids)
        index = {vid: i for i, vid in enumerate(ids)}
        speed = np.fromiter((r[c.VAR_SPEED] for r in rows), float, n)
        distance = np.fromiter((r[c.VAR_DISTANCE] for r in rows), float, n)
        if self._pending:  # first sight of a vehicle: fix the odometer's origin on the road
            for vid in self._pending:
                r = results.get(vid)
                if r is not None:
                    self._offset[vid] = (self.edge_offsets.get(r[c.VAR_ROAD_ID], 0.0)
                                         + r[c.VAR_LANEPOSITION] - r[c.VAR_DISTANCE])
            self._pending = [vid for vid in self._pending if vid not in results]
        offset = self._offset
        x = distance + np.fromiter((offset[v] for v in ids), float, n)
        if self.ring_length_m is not None:
            x %= self.ring_length_m
        kind = np.fromiter((self._kind[v] for v in ids), np.int8, n)
        leaders = [r[c.VAR_LEADER] for r in rows]
        leader = np.fromiter((index.get(lv[0], -1) if lv else -1 for lv in leaders), np.int64, n)
        gap = np.fromiter((lv[1] if lv and lv[0] else np.inf for lv in leaders), float, n)
        gap[leader < 0] = np.inf
        if n:
            gap += np.where(kind == RV, self.min_gap_m[RV], self.min_gap_m[HV])  # getLeader excludes ego minGap
        follower, follower_gap = _followers(leader, gap)
        if self._commanded:
            cmd = self._commanded
            self.overrides += sum(1 for vid, v in zip(ids, speed.tolist())
                                  if vid in cmd and v < cmd[vid] - OVERRIDE_TOLERANCE_MPS)
        return VehicleState(
            time_s=self.time_s, ids=ids, kind=kind, x_m=x,
            lane=np.fromiter((r[c.VAR_LANE_INDEX] for r in rows), np.int64, n),
            speed_mps=speed,
            accel_mps2=np.fromiter((r[c.VAR_ACCELERATION] for r in rows), float, n),
            leader=leader, gap_m=gap, follower=follower, follower_gap_m=follower_gap,
            fuel_mg_per_s=np.fromiter((r[c.VAR_FUELCONSUMPTION] for r in rows), float, n),
            index=index,
        )


def _followers(leader: np.ndarray, gap: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Invert the leader relation: each vehicle's closest follower (-1 if none)."""
    n = len(leader)
    follower = np.full(n, -1, dtype=np.int64)
    follower_gap = np.full(n, np.inf)
    who = np.flatnonzero(leader >= 0)
    if len(who):
        # assign farthest first so the closest follower of a shared leader is written last
        order = who[np.argsort(-gap[who], kind="stable")]
        follower[leader[order]] = order
        follower_gap[leader[order]] = gap[order]
    return follower, follower_gap

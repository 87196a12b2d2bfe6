"""One SUMO simulation per process, read as numpy arrays each step (docs/method.md §1.3; libsumo allows one per process).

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

_open_session: SumoSession | None = None


def _backend(name: str):
    if name == "libsumo":
        import libsumo

        return libsumo
    if name == "traci":
        import traci

        return traci
    raise ValueError(f"backend: unknown SUMO backend {name!r} (libsumo or traci)")


class _Accessors:
    """Per-vehicle getters/setters of the hot path.

    With libsumo these are the SWIG functions themselves, skipping the Python wrapper layer of
    ``libsumo.vehicle`` (half the cost of each call); with TraCI the usual methods.
    """

    def __init__(self, sumo, backend: str) -> None:
        if backend == "libsumo":
            from libsumo import _libsumo as raw

            self.speed, self.distance = raw.vehicle_getSpeed, raw.vehicle_getDistance
            self.lane_index, self.fuel = raw.vehicle_getLaneIndex, raw.vehicle_getFuelConsumption
            self.leader = raw.vehicle_getLeader  # ('', -1) without a leader
            self.set_speed = raw.vehicle_setSpeed
        else:
            self.set_speed = sumo.vehicle.setSpeed

    def register(self, vehicle_id: str, lookahead_m: float) -> None:
        """Called once per new vehicle (nothing to do for plain getters)."""

    def refresh(self) -> None:
        """Called once per step before the getters (nothing to do for plain getters)."""


class _SubscribedAccessors(_Accessors):
    """FLOW-style reading over TraCI: every vehicle subscribed, one bulk fetch per step.

    Used by ``jobs/bench.py`` to measure the stack the paper ran on with the same read code. The
    variables are those FLOW's TraCI vehicle kernel subscribes for every vehicle (lane index, lane
    position, road, speed, position, angle, speed without TraCI, fuel, distance; the leader within
    2000 m), except its route edges: FLOW's ring reroutes a 4-edge route, ours repeats it
    10,000 times, and fetching that every step would charge TraCI for a cost FLOW never had.
    """

    def __init__(self, sumo, backend: str) -> None:
        super().__init__(sumo, backend)
        c = sumo.constants
        self._sumo, self._vars = sumo, (c.VAR_SPEED, c.VAR_DISTANCE, c.VAR_LANE_INDEX,
                                        c.VAR_FUELCONSUMPTION, c.VAR_ROAD_ID, c.VAR_LANEPOSITION,
                                        c.VAR_POSITION, c.VAR_ANGLE, c.VAR_SPEED_WITHOUT_TRACI)
        self._res: dict = {}
        V = self._vars
        self.speed = lambda vid: self._res[vid][V[0]]
        self.distance = lambda vid: self._res[vid][V[1]]
        self.lane_index = lambda vid: self._res[vid][V[2]]
        self.fuel = lambda vid: self._res[vid][V[3]]
        self.leader = lambda vid, look: self._res[vid][c.VAR_LEADER] or ("", -1)

    def register(self, vehicle_id: str, lookahead_m: float) -> None:
        self._sumo.vehicle.subscribe(vehicle_id, self._vars)
        self._sumo.vehicle.subscribeLeader(vehicle_id, lookahead_m)

    def refresh(self) -> None:
        self._res = self._sumo.vehicle.getAllSubscriptionResults()


@dataclass
class VehicleState:
    """Every vehicle on the road after one step; index ``i`` is the same vehicle in all arrays.

    ``leader``/``follower`` are indices into these arrays (-1: none); ``gap_m`` is the
    bumper-to-bumper gap to the leader (inf without one); ``x_m`` is the position along the
    road, continuous through merges (ring: modulo its length). ``overridden`` marks the
    vehicles whose commanded speed SUMO's safe-speed check reduced in this step (None when
    nothing was commanded).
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
    overridden: np.ndarray | None = field(default=None, repr=False)

    @property
    def n(self) -> int:
        return len(self.ids)

    @property
    def leader_speed_mps(self) -> np.ndarray:
        """Speed of each vehicle's leader (nan without one)."""
        out = self.speed_mps[self.leader]
        none = self.leader < 0
        if none.any():
            out[none] = np.nan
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
        vehicle_length_m: float = 5.0,
        sumo_args: tuple[str, ...] = (),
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
        self.vehicle_length_m = vehicle_length_m
        self.sumo_args = tuple(sumo_args)  # extra SUMO options (e.g. an SSM device and its output)
        # fuel is read only while someone records it (metrics); control does not need it
        self.read_fuel = False
        self.sumo = _backend(backend)
        self._get = (_Accessors if backend == "libsumo" else _SubscribedAccessors)(self.sumo, backend)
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
            # SUMO's lane-level collision check, physical overlaps only (its default also flags
            # gaps below the minGap); its optional junction check flags the overlap of the two
            # converging lane shapes inside a zipper merge as collisions
            "--collision.action", "warn", "--collision.check-junctions", "false",
            "--collision.mingap-factor", "0",
            "--device.emissions.probability", "0", *self.sumo_args,
        ]

    def start(self) -> SumoSession:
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

    def vehicle_types(self) -> dict[str, dict]:
        """The HV and RV vTypes as SUMO runs them: minGap read back from SUMO, the car-following
        model behind its safe-speed check from the routes file it loaded."""
        import xml.etree.ElementTree as ET

        models = {t.get("id"): t.get("carFollowModel", "Krauss")
                  for t in ET.parse(self.files.routes).getroot().iter("vType")}
        return {name: {"min_gap_m": float(self.sumo.vehicletype.getMinGap(name)), "car_follow_model": models[name]}
                for name in KIND_NAMES}

    def __enter__(self) -> SumoSession:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def _reset_counters(self) -> None:
        self.time_s = 0.0
        self.collisions = 0  # SUMO's collision episodes: contiguous spells of a colliding pair
        self.collision_vehicles: set[str] = set()
        self.overrides = 0
        self.arrived = 0
        self._kind: dict[str, int] = {}
        self._offset: dict[str, float] = {}
        self._ids: list[str] | None = None
        self._commanded: tuple[list[str], np.ndarray] | None = None
        self._collided: set[tuple[str, str]] = set()
        self._changed = True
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
        self._offset[vehicle_id] = (self.edge_offsets.get(v.getRoadID(vehicle_id), 0.0)
                                    + v.getLanePosition(vehicle_id) - v.getDistance(vehicle_id))
        self._get.register(vehicle_id, self.leader_lookahead_m)
        if self.controlled:
            v.setSpeedMode(vehicle_id, SPEED_MODE_SAFE)
            v.setLaneChangeMode(vehicle_id, 0)  # no voluntary lane changes (docs/method.md §1.2)

    # -- stepping ----------------------------------------------------------------------------
    def command_speeds(self, state: VehicleState, speeds_mps: np.ndarray) -> None:
        """Command the next speed of every vehicle of ``state`` (docs/method.md §1.3)."""
        list(map(self._get.set_speed, state.ids, speeds_mps.tolist()))
        self._commanded = (state.ids, speeds_mps)

    def step(self) -> VehicleState:
        """Advance one step and return the new state; counts collision episodes (SUMO's own
        check: physical overlaps on a lane) and safe-speed overrides."""
        sim = self.sumo.simulation
        self.sumo.simulationStep()
        self.time_s = sim.getTime()
        departed = sim.getDepartedIDList()
        arrived = sim.getArrivedIDList()
        if departed or arrived or self._ids is None:
            for vid in departed:
                self._register(vid)
            self._membership_changed(arrived)
        self.arrived += len(arrived)
        colliding: set[tuple[str, str]] = set()
        if sim.getCollidingVehiclesNumber():
            colliding = {(col.collider, col.victim) for col in sim.getCollisions()}
            self.collisions += len(colliding - self._collided)  # a new episode per pair
            self.collision_vehicles.update(v for pair in colliding for v in pair)
        self._collided = colliding
        self.state = self._read()
        return self.state

    def _membership_changed(self, arrived) -> None:
        for vid in arrived:
            self._kind.pop(vid, None)
            self._offset.pop(vid, None)
        prev_ids, prev_speed = (self.state.ids, self.state.speed_mps) if self.state is not None else ([], [])
        self._prev_speed_by_id = dict(zip(prev_ids, np.asarray(prev_speed).tolist()))
        ids = list(self._offset)  # departure order: deterministic for a seed
        n = len(ids)
        self._ids = ids
        self._index = {vid: i for i, vid in enumerate(ids)}
        self._kind_arr = np.fromiter((self._kind[v] for v in ids), np.int8, n)
        self._offset_arr = np.fromiter((self._offset[v] for v in ids), float, n)
        self._min_gap_arr = np.where(self._kind_arr == RV, self.min_gap_m[RV], self.min_gap_m[HV])
        self._arange = np.arange(n)
        self._no_fuel = np.full(n, np.nan)
        self._single_lane = np.zeros(n, dtype=np.int64)
        for a in (self._kind_arr, self._no_fuel, self._single_lane):
            a.flags.writeable = False  # shared between steps
        self._changed = True

    def _read(self) -> VehicleState:
        """The state of every vehicle, with one libsumo getter per vehicle and quantity.

        (Plain getters are cheaper than subscriptions in libsumo: measured in jobs/bench.py.)
        Ring leaders come from the order along the ring; bottleneck leaders from getLeader.
        """
        get = self._get
        get.refresh()
        ids, n = self._ids, len(self._ids)
        speed = np.fromiter(map(get.speed, ids), float, n)
        x = np.fromiter(map(get.distance, ids), float, n)
        x += self._offset_arr
        if self.ring_length_m is not None and n > 1:
            L = self.ring_length_m
            x %= L
            lane = self._single_lane
            order = x.argsort()
            leader = np.empty(n, dtype=np.int64)
            leader[order[:-1]] = order[1:]
            leader[order[-1]] = order[0]
            gap = x[leader]
            gap -= x
            gap %= L
            gap -= self.vehicle_length_m
            follower = np.empty(n, dtype=np.int64)  # one lane, a cycle: invert the permutation
            follower[leader] = self._arange
            follower_gap = gap[follower]
        else:
            if self.ring_length_m is not None:
                x %= self.ring_length_m
            lane = np.fromiter(map(get.lane_index, ids), np.int64, n)
            look, index = self.leader_lookahead_m, self._index
            leaders = [get.leader(vid, look) for vid in ids]
            leader = np.fromiter((index.get(lv[0], -1) for lv in leaders), np.int64, n)
            gap = np.fromiter((lv[1] for lv in leaders), float, n)
            gap[leader < 0] = np.inf
            gap += self._min_gap_arr  # getLeader excludes the ego's minGap
            follower, follower_gap = _followers(leader, gap)
        if self._changed:
            prev = self._prev_speed_by_id
            prev_speed = np.fromiter((prev.get(vid, np.nan) for vid in ids), float, n)
            new = np.isnan(prev_speed)
            prev_speed[new] = speed[new]
            accel = (speed - prev_speed) / self.step_length_s
            if new.any():  # first sight: SUMO's own value
                accel[new] = [self.sumo.vehicle.getAcceleration(ids[i]) for i in np.flatnonzero(new)]
        else:
            accel = speed - self.state.speed_mps
            accel /= self.step_length_s
        overridden = None
        if self._commanded is not None:
            cmd_ids, cmd = self._commanded
            if self._changed or cmd_ids is not ids:
                cmd_by_id = dict(zip(cmd_ids, cmd.tolist()))
                cmd = np.fromiter((cmd_by_id.get(vid, np.inf) for vid in ids), float, n)
            overridden = speed < cmd - OVERRIDE_TOLERANCE_MPS
            self.overrides += int(np.count_nonzero(overridden))
            self._commanded = None
        fuel = np.fromiter(map(get.fuel, ids), float, n) if self.read_fuel else self._no_fuel
        self._changed = False
        return VehicleState(
            time_s=self.time_s, ids=ids, kind=self._kind_arr, x_m=x, lane=lane, speed_mps=speed,
            accel_mps2=accel, leader=leader, gap_m=gap, follower=follower, follower_gap_m=follower_gap,
            fuel_mg_per_s=fuel, index=self._index, overridden=overridden,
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

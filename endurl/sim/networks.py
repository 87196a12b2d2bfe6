"""SUMO networks of docs/method.md §1: the single-lane Ring (§1.1) and the 8→4→2-lane Bottleneck (§1.2).

Each network is a small frozen description; ``build()`` writes the SUMO files with
``netconvert`` once into a cache keyed by the geometry and returns their paths.
"""
from __future__ import annotations

import hashlib
import math
import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

VEHICLE_LENGTH_M = 5.0
JAM_DENSITY_VEH_PER_KM = 1000.0 / VEHICLE_LENGTH_M  # 200 veh/km for 5 m cars (docs/method.md §1.1)
EMISSION_CLASS = "HBEFA3/PC_G_EU4"  # docs/method.md §6: the paper's class, set on every vType
CAR_FOLLOW_MODEL = "IDM"  # SUMO's model behind its safe-speed check (see _vtype)

RING = "ring"
BOTTLENECK = "bottleneck"
NETWORKS = (RING, BOTTLENECK)  # the networks every layer names (docs/method.md §1)
RING_LENGTH_M = 260.0  # docs/method.md §1.1: the main ring (84.6 veh/km)
RING_VEHICLES = 22  # docs/method.md §1.1
BOTTLENECK_INFLOW_VEH_PER_H = 3600.0  # docs/method.md §1.2


def check_network(name: str, field: str = "env") -> str:
    """``name`` if it is one of :data:`NETWORKS`; else ``ValueError`` naming ``field``."""
    if name not in NETWORKS:
        raise ValueError(f"{field}: unknown environment {name!r} (choose from {', '.join(NETWORKS)})")
    return name


def cache_dir() -> Path:
    """Where generated networks live (``$ENDURL_CACHE`` or ``~/.cache/endurl``)."""
    root = Path(os.environ.get("ENDURL_CACHE", Path.home() / ".cache" / "endurl"))
    return root / "networks"


def _netconvert() -> str:
    exe = shutil.which("netconvert")
    if exe is None:
        import sumo  # eclipse-sumo ships the binary

        exe = str(Path(sumo.SUMO_HOME) / "bin" / "netconvert")
    return exe


def _vtype(type_id: str, min_gap: float, color: str) -> str:
    # Speed mode 25 turns SUMO's acceleration limits off but keeps its safe-speed check, which
    # uses this vType's car-following model. carFollowModel="IDM" mirrors FLOW's vTypes, the
    # stack the paper's numbers come from (the bottleneck then reproduces the all-IDM outflow
    # of ~1700 veh/h, docs/method.md §1.2); every reduction SUMO makes is counted as an override.
    # sigma=0: all noise comes from our IDM.
    return (
        f'  <vType id="{type_id}" length="{VEHICLE_LENGTH_M}" minGap="{min_gap}" accel="3" '
        f'decel="7.5" emergencyDecel="9" tau="1" sigma="0" maxSpeed="30" speedFactor="1" '
        f'speedDev="0" color="{color}" emissionClass="{EMISSION_CLASS}" carFollowModel="{CAR_FOLLOW_MODEL}"/>\n'
    )


@dataclass(frozen=True)
class NetworkFiles:
    net: Path
    routes: Path


def _atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}-", dir=path.parent)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def _cached_net(key: str, write_inputs, netconvert_args: list[str]) -> Path:
    """Run netconvert once per geometry ``key``; atomic so parallel trials never see half a file."""
    net = cache_dir() / f"{hashlib.sha1(key.encode()).hexdigest()[:12]}.net.xml"
    if net.exists():
        return net
    net.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=net.parent, prefix=".build-") as tmp:
        inputs = write_inputs(Path(tmp))
        out = Path(tmp) / "net.net.xml"
        res = subprocess.run([_netconvert(), *inputs, "-o", str(out), *netconvert_args],
                             capture_output=True, text=True, check=False)
        if res.returncode != 0:
            raise RuntimeError(f"netconvert failed for {key}: {res.stderr.strip()}")
        os.replace(out, net)
    return net


def _cached_routes(key: str, text: str) -> Path:
    path = cache_dir() / f"{hashlib.sha1((key + text).encode()).hexdigest()[:12]}.rou.xml"
    if not path.exists():
        _atomic_write(path, text)
    return path


@dataclass(frozen=True)
class RingNetwork:
    """Single-lane ring of docs/method.md §1.1: four quarter-arc edges, ``n_vehicles`` cars, 30 m/s limit."""

    length_m: float = RING_LENGTH_M
    n_vehicles: int = RING_VEHICLES
    speed_limit_mps: float = 30.0
    step_length_s: float = 0.1
    hv_min_gap_m: float = 0.0  # the IDM gap is then the bumper-to-bumper distance
    # docs/method.md §1.1, §8: at minGap 0 SUMO's standstill check lets a BCM RV creep into its
    # stopped leader; 0.2 m is the reference code's value for its classic RVs
    rv_min_gap_m: float = 0.2

    name = RING
    edges = ("bottom", "right", "top", "left")

    def __post_init__(self) -> None:
        if not (self.length_m > 0):
            raise ValueError(f"length: must be positive, got {self.length_m}")
        if self.n_vehicles < 1:
            raise ValueError(f"n_vehicles: must be at least 1, got {self.n_vehicles}")
        density = self.density_veh_per_km
        if density >= JAM_DENSITY_VEH_PER_KM:
            raise ValueError(
                f"density: {density:.1f} veh/km is at or above the jam density "
                f"{JAM_DENSITY_VEH_PER_KM:.0f} veh/km (length {self.length_m} m for {self.n_vehicles} cars)"
            )

    @classmethod
    def from_density(cls, density_veh_per_km: float, n_vehicles: int = RING_VEHICLES) -> RingNetwork:
        """Ring length ``L = 1000·n/ρ`` (22000/ρ for 22 cars)."""
        if not (density_veh_per_km > 0):
            raise ValueError(f"density: must be positive, got {density_veh_per_km}")
        if density_veh_per_km >= JAM_DENSITY_VEH_PER_KM:
            raise ValueError(
                f"density: {density_veh_per_km} veh/km is at or above the jam density "
                f"{JAM_DENSITY_VEH_PER_KM:.0f} veh/km"
            )
        return cls(length_m=1000.0 * n_vehicles / density_veh_per_km, n_vehicles=n_vehicles)

    @property
    def density_veh_per_km(self) -> float:
        return 1000.0 * self.n_vehicles / self.length_m

    @property
    def edge_length_m(self) -> float:
        return self.length_m / 4

    def build(self) -> NetworkFiles:
        L = self.length_m
        r = L / (2 * math.pi)
        key = f"ring L={L:.6f} v={self.speed_limit_mps}"
        # node i at angle -90° + 90°·i; edge i runs counter-clockwise from node i to node i+1
        angles = [-math.pi / 2 + i * math.pi / 2 for i in range(4)]
        nodes = [(r * math.cos(a), r * math.sin(a)) for a in angles]

        def write_inputs(d: Path) -> list[str]:
            nod = "".join(
                f'  <node id="n{i}" x="{x:.4f}" y="{y:.4f}" type="priority"/>\n' for i, (x, y) in enumerate(nodes)
            )
            (d / "ring.nod.xml").write_text(f"<nodes>\n{nod}</nodes>\n")
            edg = ""
            for i, name in enumerate(self.edges):
                a0 = angles[i]
                shape = " ".join(
                    f"{r * math.cos(a0 + t * math.pi / 2 / 20):.4f},{r * math.sin(a0 + t * math.pi / 2 / 20):.4f}"
                    for t in range(21)
                )
                edg += (
                    f'  <edge id="{name}" from="n{i}" to="n{(i + 1) % 4}" numLanes="1" '
                    f'speed="{self.speed_limit_mps}" length="{self.edge_length_m:.6f}" shape="{shape}"/>\n'
                )
            (d / "ring.edg.xml").write_text(f"<edges>\n{edg}</edges>\n")
            return ["--node-files", str(d / "ring.nod.xml"), "--edge-files", str(d / "ring.edg.xml")]

        routes = "<routes>\n" + _vtype("hv", self.hv_min_gap_m, "white") + _vtype("rv", self.rv_min_gap_m, "red")
        for i, name in enumerate(self.edges):
            loop = " ".join(self.edges[(i + k) % 4] for k in range(4))
            # 10,000 laps outlast any run (≥ 1 Mm); SUMO's start-up time grows with the route
            # (100,000 laps took ~23 s to load, 10,000 take ~0.3 s)
            routes += f'  <route id="from_{name}" edges="{loop}" repeat="10000"/>\n'
        routes += "</routes>\n"
        net = _cached_net(key, write_inputs, ["--no-internal-links", "true", "--no-turnarounds", "true",
                                              "--junctions.limit-turn-speed", "-1"])
        return NetworkFiles(net, _cached_routes(key, routes))


RV_FLOW_ID = "rv"  # the bottleneck's RV flow: SUMO names its vehicles rv.0, rv.1, …


def penetration_problem(share: float, need_rvs: bool = False) -> str | None:
    """Why ``share`` is not an RV penetration, or None: the one rule of every layer (a network,
    a scenario, an evaluation request, a sweep's grid). [0, 1); with ``need_rvs`` (0, 1)."""
    if need_rvs:
        return None if 0 < share < 1 else f"penetration must be in (0, 1) (a share of RVs, 0.05 = 5 %), got {share:g}"
    return None if 0 <= share < 1 else f"must be in [0, 1), got {share}"


def validate_penetration(penetration: float) -> float:
    """``penetration``, or ``ValueError`` "penetration: ..." (:func:`penetration_problem`)."""
    problem = penetration_problem(penetration)
    if problem:
        raise ValueError(f"penetration: {problem}")
    return penetration


@dataclass(frozen=True)
class BottleneckNetwork:
    """Straight 8→4→2-lane road of docs/method.md §1.2 with zipper merges at 550 m and 830 m.

    ``penetration`` is the RV share of the inflow; RVs form their own evenly spaced flow.
    """

    inflow_veh_per_h: float = BOTTLENECK_INFLOW_VEH_PER_H
    penetration: float = 0.0
    speed_limit_mps: float = 17.0
    step_length_s: float = 0.5
    depart_speed_mps: float = 6.0
    hv_min_gap_m: float = 2.5
    # docs/method.md §1.2, §8: every RV controller keeps the HVs' 2.5 m (at the reference RL
    # config's 0.1 m, BCM, LACC and tailgating policies overlap their leaders in stopped queues
    # and at the zipper merges)
    rv_min_gap_m: float = 2.5
    horizon_s: float = 100000.0

    name = BOTTLENECK
    # (edge id, length m, lanes), in driving order
    segments = (("start", 100.0, 8), ("approach", 310.0, 8), ("pre_merge", 140.0, 8),
                ("middle", 280.0, 4), ("narrow", 155.0, 2))
    exit_position_m = 980.0

    def __post_init__(self) -> None:
        if not (self.inflow_veh_per_h > 0):
            raise ValueError(f"inflow: must be positive, got {self.inflow_veh_per_h}")
        validate_penetration(self.penetration)

    @property
    def length_m(self) -> float:
        return sum(s[1] for s in self.segments)

    @property
    def edge_offsets_m(self) -> dict[str, float]:
        out, x = {}, 0.0
        for name, length, _ in self.segments:
            out[name] = x
            x += length
        return out

    def build(self) -> NetworkFiles:
        key = f"bottleneck v={self.speed_limit_mps}"
        xs = [0.0]
        for _, length, _ in self.segments:
            xs.append(xs[-1] + length)

        def write_inputs(d: Path) -> list[str]:
            nod = ""
            for i, x in enumerate(xs):
                # the two lane drops are zipper merges (docs/method.md §1.2)
                kind = "zipper" if x in (550.0, 830.0) else "priority"
                nod += f'  <node id="x{int(x)}" x="{x}" y="0" type="{kind}"/>\n'
            (d / "b.nod.xml").write_text(f"<nodes>\n{nod}</nodes>\n")
            edg = "".join(
                f'  <edge id="{name}" from="x{int(xs[i])}" to="x{int(xs[i + 1])}" numLanes="{lanes}" '
                f'speed="{self.speed_limit_mps}" length="{length}"/>\n'
                for i, (name, length, lanes) in enumerate(self.segments)
            )
            (d / "b.edg.xml").write_text(f"<edges>\n{edg}</edges>\n")
            con = ""
            for (a, _, la), (b, _, lb) in zip(self.segments, self.segments[1:]):
                for lane in range(la):
                    to_lane = lane // 2 if lb < la else lane  # lane i continues into ⌊i/2⌋
                    con += f'  <connection from="{a}" to="{b}" fromLane="{lane}" toLane="{to_lane}"/>\n'
            (d / "b.con.xml").write_text(f"<connections>\n{con}</connections>\n")
            return ["--node-files", str(d / "b.nod.xml"), "--edge-files", str(d / "b.edg.xml"),
                    "--connection-files", str(d / "b.con.xml")]

        route = " ".join(s[0] for s in self.segments)
        q_rv = self.inflow_veh_per_h * self.penetration
        q_hv = self.inflow_veh_per_h - q_rv
        routes = "<routes>\n" + _vtype("hv", self.hv_min_gap_m, "white") + _vtype("rv", self.rv_min_gap_m, "red")
        routes += f'  <route id="main" edges="{route}"/>\n'
        common = f'route="main" begin="0" end="{self.horizon_s}" departLane="random" departPos="0" departSpeed="{self.depart_speed_mps}"'
        if q_hv > 0:
            routes += f'  <flow id="hv" type="hv" {common} vehsPerHour="{q_hv:.6f}"/>\n'
        if q_rv > 0:
            routes += f'  <flow id="{RV_FLOW_ID}" type="rv" {common} vehsPerHour="{q_rv:.6f}"/>\n'
        routes += "</routes>\n"
        net = _cached_net(key, write_inputs, ["--no-turnarounds", "true", "--junctions.limit-turn-speed", "-1"])
        return NetworkFiles(net, _cached_routes(key, routes))

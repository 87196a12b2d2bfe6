"""A network with its vehicles and human drivers: the simulation every job and env steps.

``Scenario.step`` computes the IDM + noise acceleration of every HV (docs/method.md §2.1), takes the
RVs' accelerations from the caller (IDM during warm-up when none are given), and commands
``max(0, v + a·dt)`` to SUMO (docs/method.md §1.3).
"""
from __future__ import annotations

import numpy as np

from endurl.drivers.base import RVInputs, bound_rv_accel
from endurl.drivers.idm import IDMParams, idm_acceleration, idm_noise
from endurl.drivers.perturbation import StepOverride  # lives in drivers; re-exported here
from endurl.sim.networks import RING_VEHICLES, BottleneckNetwork, RingNetwork, validate_penetration
from endurl.sim.session import HV, RV, SumoSession, VehicleState

Network = RingNetwork | BottleneckNetwork

# the episode of each network, shared by the RL envs and the evaluation protocol
RING_WARMUP_STEPS = 2500  # docs/method.md §1.1: all IDM before the RVs take over
BOTTLENECK_WARMUP_STEPS = 100  # docs/method.md §1.2: RVs take over here
BOTTLENECK_LEADER_LOOKAHEAD_M = 200.0  # how far SUMO looks for each vehicle's leader


def ring_rv_count(penetration: float, n_vehicles: int = RING_VEHICLES) -> int:
    """RVs in the ring platoon: ``round(22·p)``, one at 5 % (docs/method.md §1.1); 0 for p = 0."""
    if penetration <= 0:
        return 0
    return max(1, round(n_vehicles * penetration))


RV_LAYOUTS = ("platoon", "spread")


def ring_rv_slots(n_rv: int, n_vehicles: int = RING_VEHICLES, layout: str = "platoon") -> list[int]:
    """Which of the ring's evenly spaced start slots (0 … n−1, in road order) hold RVs: the
    first ``n_rv`` ("platoon": one contiguous platoon, EnduRL, docs/method.md §1.1) or
    ``n_rv`` slots spread evenly round the ring ("spread": RL+L as Wu et al. place them)."""
    if layout not in RV_LAYOUTS:
        raise ValueError(f"rv_layout: must be one of {', '.join(RV_LAYOUTS)}, got {layout!r}")
    if layout == "platoon" or n_rv == 0:
        return list(range(n_rv))
    return sorted({int(k * n_vehicles // n_rv) for k in range(n_rv)})


class Scenario:
    """Ring or bottleneck with ``penetration`` RVs, seeded; one per process (libsumo)."""

    def __init__(self, network: Network, penetration: float = 0.0, seed: int = 0,
                 idm: IDMParams = IDMParams(), backend: str = "libsumo", sumo_args: tuple[str, ...] = (),
                 rv_layout: str = "platoon") -> None:
        self.network = network
        if isinstance(network, BottleneckNetwork):  # the network checked its share of the inflow
            if network.penetration != penetration:
                raise ValueError("penetration: the bottleneck network and the scenario disagree")
        else:
            validate_penetration(penetration)
        self.penetration = penetration
        self.seed = seed
        self.idm = idm
        self.dt = network.step_length_s
        self.is_ring = isinstance(network, RingNetwork)
        if rv_layout != "platoon" and not self.is_ring:
            raise ValueError(f"rv_layout: {rv_layout!r} is a ring layout; the bottleneck's RVs enter with the inflow")
        n_rv = ring_rv_count(penetration, network.n_vehicles) if self.is_ring else 0
        self.rv_slots = frozenset(ring_rv_slots(n_rv, network.n_vehicles, rv_layout)) if self.is_ring else frozenset()
        files = network.build()
        if self.is_ring:
            offsets = {e: i * network.edge_length_m for i, e in enumerate(network.edges)}
            self.session = SumoSession(files, self.dt, seed, offsets, leader_lookahead_m=network.length_m,
                                       ring_length_m=network.length_m,
                                       min_gap_m={HV: network.hv_min_gap_m, RV: network.rv_min_gap_m},
                                       backend=backend, sumo_args=sumo_args)
            self.speed_limit = network.speed_limit_mps
        else:
            self.session = SumoSession(files, self.dt, seed, network.edge_offsets_m,
                                       leader_lookahead_m=BOTTLENECK_LEADER_LOOKAHEAD_M,
                                       min_gap_m={HV: network.hv_min_gap_m, RV: network.rv_min_gap_m},
                                       backend=backend, sumo_args=sumo_args)
            self.speed_limit = network.speed_limit_mps
        self.rng = np.random.default_rng(seed)
        self.step_index = 0
        self.state: VehicleState | None = None

    # -- lifecycle ---------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> VehicleState:
        if seed is not None:
            self.seed = seed
        self.rng = np.random.default_rng(self.seed)
        if self.session._started:
            self.session.reset(self.seed)
        else:
            self.session.start()
        self.step_index = 0
        if self.is_ring:
            self._place_ring_vehicles()
        self.state = self.session.step()
        return self.state

    def close(self) -> None:
        self.session.close()

    def __enter__(self) -> Scenario:
        self.reset()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _place_ring_vehicles(self) -> None:
        """22 cars spread uniformly, speed 0; the RVs in ``rv_slots`` (one contiguous platoon
        by default, docs/method.md §1.1)."""
        net: RingNetwork = self.network
        spacing = net.length_m / net.n_vehicles
        for i in range(net.n_vehicles):
            pos = i * spacing
            edge = min(int(pos // net.edge_length_m), 3)
            kind = RV if i in self.rv_slots else HV
            # ids sort in road order so that a platoon is rv_00 (last) … rv_k (leader)
            vid = f"rv_{i:02d}" if kind == RV else f"hv_{i:02d}"
            self.session.add_vehicle(vid, f"from_{net.edges[edge]}", kind, pos - edge * net.edge_length_m)

    # -- stepping ----------------------------------------------------------------------------
    def rv_inputs(self, state: VehicleState | None = None) -> RVInputs:
        s = state or self.state
        rv = np.flatnonzero(s.kind == RV)
        return RVInputs(
            ids=[s.ids[i] for i in rv], speed=s.speed_mps[rv], leader_speed=s.leader_speed_mps[rv],
            gap=s.gap_m[rv], follower_speed=s.follower_speed_mps[rv], follower_gap=s.follower_gap_m[rv],
            dt=self.dt, state=s,
        )

    def human_accelerations(self, state: VehicleState, override: StepOverride | None = None) -> np.ndarray:
        """IDM + noise for every vehicle of ``state`` (perturbation ``override`` replaces IDM)."""
        a = idm_acceleration(state.speed_mps, state.gap_m, state.leader_speed_mps, self.idm)
        if override is not None and override.vehicle_ids:
            idx = [state.index[v] for v in override.vehicle_ids if v in state.index]
            keep = [k for k, v in enumerate(override.vehicle_ids) if v in state.index]
            a[idx] = np.asarray(override.accel_mps2)[keep]
        return a + idm_noise(self.rng, state.n, self.dt, self.idm)

    def step(self, rv_accel: np.ndarray | None = None, override: StepOverride | None = None) -> VehicleState:
        """One step: HVs by IDM, RVs by ``rv_accel`` (aligned with ``rv_inputs().ids``) or IDM."""
        s = self.state
        a = self.human_accelerations(s, override)
        if rv_accel is not None:
            rv = s.kind == RV
            a[rv] = bound_rv_accel(np.asarray(rv_accel, dtype=float))
        self.last_accel = a
        v_cmd = np.minimum(np.maximum(s.speed_mps + a * self.dt, 0.0), self.speed_limit)
        self.session.command_speeds(s, v_cmd)
        self.state = self.session.step()
        self.step_index += 1
        return self.state

    @property
    def collisions(self) -> int:
        return self.session.collisions

    @property
    def overrides(self) -> int:
        return self.session.overrides

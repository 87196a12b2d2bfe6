"""What one evaluation run measures (docs/method.md §6): :class:`WindowMetrics` over the
measured window's rows and :class:`RunMetrics`, the run's whole record (stabilisation, WAR,
collisions and overrides beside the window's metrics), the flat row of runs.csv."""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any

import pandas as pd

from endurl.envs.rollout import RolloutResult
from endurl.experiments.protocol.phases import Segments
from endurl.experiments.protocol.request import EvaluationRequest
from endurl.metrics import safety
from endurl.metrics.fuel import fleet_fuel_economy_mpg, fuel_economy_mpg
from endurl.metrics.stability import (
    cav_vehicle,
    controller_acceleration_variation,
    stabilization,
    wave_attenuation_ratio,
)
from endurl.metrics.traffic import (
    exit_throughput_veh_per_h,
    mean_speed,
    ring_throughput_veh_per_h,
    speed_std_across_vehicles,
)
from endurl.sim.networks import BottleneckNetwork, RingNetwork


def _as_dict(record) -> dict[str, Any]:
    return {f.name: getattr(record, f.name) for f in fields(record)}


@dataclass(frozen=True)
class WindowMetrics:
    """Safety, efficiency and CAV over the rows of a measured window (docs/method.md §6).

    The paper's cells: TTC and DRAC over the RVs whose leader is an HV (the IDM baseline: every
    vehicle), CAV of the worst RV (the IDM baseline: one vehicle drawn by the seed), the mean of
    per-vehicle mpg. Beside them: network-wide TTC/DRAC, the platoon-internal worst TTC and
    smallest gap, TET, the fleet's mpg, the share of RV steps SUMO's safe-speed check
    overrode, and the collision episodes (gap ≤ 0) of the window.
    """

    ttc_worst_s: float
    drac_worst: float
    fuel_mpg: float
    throughput_veh_per_h: float
    cav: float
    mean_speed: float
    speed_std_across_vehicles: float
    ttc_worst_all_s: float
    drac_worst_all: float
    ttc_worst_rv_behind_rv_s: float
    min_gap_rv_behind_rv_m: float
    tet_s_per_veh_h: float
    fuel_mpg_fleet: float
    override_share_rv: float
    collisions_window: int

    @classmethod
    def of(cls, traj: pd.DataFrame, network: RingNetwork | BottleneckNetwork, controller: str,
           seed: int) -> WindowMetrics:
        dt = network.step_length_s
        if isinstance(network, RingNetwork):
            throughput = ring_throughput_veh_per_h(traj, network.length_m, dt)
        else:
            throughput = exit_throughput_veh_per_h(traj, dt)
        idm = controller == "idm"
        scored, everyone, platoon = safety.paper_basis(traj, every_vehicle=idm), safety.all_vehicles(traj), \
            safety.rv_behind_rv(traj)
        rv = traj["kind"] == "rv"
        return cls(
            ttc_worst_s=safety.worst_ttc(scored), drac_worst=safety.worst_drac(scored),
            fuel_mpg=fuel_economy_mpg(traj, dt), throughput_veh_per_h=throughput,
            cav=controller_acceleration_variation(traj, cav_vehicle(traj, seed) if idm else None),
            mean_speed=mean_speed(traj), speed_std_across_vehicles=speed_std_across_vehicles(traj),
            ttc_worst_all_s=safety.worst_ttc(everyone), drac_worst_all=safety.worst_drac(everyone),
            ttc_worst_rv_behind_rv_s=safety.worst_ttc(platoon), min_gap_rv_behind_rv_m=safety.min_gap_m(platoon),
            tet_s_per_veh_h=safety.time_exposed_s_per_veh_h(scored),
            fuel_mpg_fleet=fleet_fuel_economy_mpg(traj, dt),
            override_share_rv=float(traj.loc[rv, "overridden"].mean()) if rv.any() else float("nan"),
            collisions_window=safety.collision_counts(traj)["collisions"],
        )

    def as_dict(self) -> dict[str, Any]:
        return _as_dict(self)

    def flags(self) -> dict[str, str]:
        """Why a metric is not a finite number."""
        flags = {}
        if self.ttc_worst_s == math.inf:
            flags["ttc_worst_s"] = "inf: no scored vehicle closed in on its leader in the window"
        for name in ("ttc_worst_s", "drac_worst", "fuel_mpg", "cav", "mean_speed"):
            v = getattr(self, name)
            if v is None or (isinstance(v, float) and math.isnan(v)):
                flags[name] = "nan: no rows to measure in the window"
        for name in ("ttc_worst_rv_behind_rv_s", "min_gap_rv_behind_rv_m"):
            v = getattr(self, name)
            if isinstance(v, float) and math.isnan(v):
                flags[name] = "nan: no RV followed another RV in the window"
        return flags


@dataclass(frozen=True)
class RunMetrics:
    """The record of one evaluation run (docs/method.md §6 and run facts): the window's metrics,
    stabilisation and WAR, collisions and overrides over the run. ``flags`` say why a metric is
    None or not finite. :meth:`as_dict` is the flat row of runs.csv, summary.json and MLflow."""

    window: WindowMetrics
    stable: bool | None
    time_to_stabilize_s: float | None
    stable_mean_speed: float | None
    war: float | None
    collisions: int
    collision_vehicles: int
    sumo_collisions: int
    overrides: int
    perturbation_events: int
    n_rv: int | None
    steps: int
    wall_s: float
    flags: dict[str, str] = field(default_factory=dict)

    @classmethod
    def of(cls, request: EvaluationRequest, network: RingNetwork | BottleneckNetwork, run: RolloutResult,
           segments: Segments, wall_s: float) -> RunMetrics:
        traj = run.trajectory
        w = segments.window
        window = WindowMetrics.of(traj[(traj["step"] >= w.start_step) & (traj["step"] < w.end_step)], network,
                                  request.controller, request.seed)
        flags = window.flags()
        std = segments.standard_perturbation
        if request.env == "ring":
            st = stabilization(traj, request.takeover_step, network.step_length_s, request.horizon_steps,
                               until_step=std.start_step if std else None)
            stable, time_to_stabilize_s, stable_mean_speed = st.stable, st.time_to_stabilize_s, st.mean_speed_once_stable
            if not st.stable:
                flags["war"] = (f"Unstable: traffic never stabilised within "
                                f"{request.horizon_steps * network.step_length_s:.0f} s")
                for name in ("time_to_stabilize_s", "stable_mean_speed"):
                    flags[name] = "traffic never stabilised"
        else:
            stable = time_to_stabilize_s = stable_mean_speed = None
            for name in ("stable", "time_to_stabilize_s", "stable_mean_speed"):
                flags[name] = "not assessed: stabilisation is a ring study (docs/method.md §6, Table I)"
        war = None
        if std is not None:
            war = wave_attenuation_ratio(traj, std.vehicles.lead, std.vehicles.follow, std.start_step, std.end_step)
            if war is None and "war" not in flags:
                flags["war"] = ("no HV ahead of / behind the RVs at the standard perturbation"
                                if std.vehicles.lead is None or std.vehicles.follow is None
                                else "the perturbed HV's speed did not drop")
        collisions = safety.collision_counts(traj)  # from the take-over (the recorded rows) on
        return cls(window=window, stable=stable, time_to_stabilize_s=time_to_stabilize_s,
                   stable_mean_speed=stable_mean_speed, war=war, collisions=collisions["collisions"],
                   collision_vehicles=collisions["collision_vehicles"], sumo_collisions=run.collisions,
                   overrides=run.overrides, perturbation_events=len(w.perturbations),
                   n_rv=request.rv_count if request.env == "ring" else None, steps=run.steps, wall_s=wall_s,
                   flags=flags)

    def as_dict(self) -> dict[str, Any]:
        """The flat record: the window's metrics, then the run's (``flags`` apart)."""
        run = {k: v for k, v in _as_dict(self).items() if k not in ("window", "flags")}
        return {**self.window.as_dict(), **run}

"""The evaluation protocol of docs/method.md §7 as one function, :func:`evaluate`, and the
stabilisation study of docs/method.md §6 (Table I), :func:`min_stabilizing_rvs`.

Ring (dt 0.1 s): warm-up 2500 steps, all IDM (RVs drive as IDM HVs, docs/method.md §1.1); the RVs take
over and get up to the stabilisation horizon (1200 s) to stabilise traffic, watched online
with the same rule the metric uses (:func:`endurl.metrics.stability.first_stable_index`). Once
stable (plus a short hold, for the average speed once stable) the standard perturbation hits
the HV just ahead of the RV platoon (docs/method.md §6, WAR) and the response window follows. Then,
with ``protocol="perturbed"``, 3600 steps (6 minutes) of real-world perturbations (docs/method.md §2.2)
over which the safety and efficiency metrics are measured. If traffic never stabilises, WAR is
"Unstable" (``war = None``, ``stable = False``) and the perturbed window starts at the end of
the horizon. ``protocol="stability"`` stops after the response window (or the horizon); its
safety/efficiency metrics are measured from the take-over to the end.

Bottleneck (dt 0.5 s): the RVs take over at the end of the 100-step warm-up (docs/method.md §1.2), the
road fills until step 500, then 720 steps (6 minutes) are measured, with perturbations under
``protocol="perturbed"`` and without under ``"stability"``. The bottleneck never meets the
ring's stabilisation rule (vehicles enter at 6 m/s and merge twice), so stabilisation is not
assessed there (``stable = None``); WAR uses the standard perturbation at step 440 on the HV
ahead of one RV in the 8-lane section (:func:`bottleneck_wave_vehicles`), so its response
window ends where the measured window starts.

Choices where the paper is silent (all overridable through ``**options``):

- The standard perturbation "forces the HV to 3 m/s for 2 s": its acceleration is replaced by
  ``(3 − v)/dt`` bounded to ±3 m/s² (the perturbation range of docs/method.md §2.2) for 2 s; the response
  window is 30 s from its start (``response_s``).
- The IDM baseline at penetration p keeps the RV slots (``kind == "rv"``) but drives them by
  IDM + noise all run long, so the per-vehicle metrics have "the vehicle that sits in the RV's
  slot" (docs/method.md §3). The perturbation sampler never picks RV slots. At p = 0 there is no slot:
  per-vehicle metrics use every vehicle and WAR the vehicle ``hv_00`` (ring) / any HV (bottleneck).
- Collisions and SUMO safe-speed overrides are counted over the whole run.
"""
from __future__ import annotations

import itertools
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from endurl.drivers.base import RV_ACCEL_BOUND_MPS2
from endurl.drivers.perturbation import PerturbationProfile, Perturber, StepOverride
from endurl.envs.rollout import rollout
from endurl.envs.scenario import (
    BOTTLENECK_WARMUP_STEPS,
    RING_WARMUP_STEPS,
    Scenario,
    ring_rv_count,
    validate_penetration,
)
from endurl.experiments.controllers import check_controller, make_controller, ring_rv_layout
from endurl.metrics import safety
from endurl.metrics.fuel import fleet_fuel_economy_mpg, fuel_economy_mpg
from endurl.metrics.stability import (
    STABLE_RUN_STEPS,
    STABLE_SPEED_STD_MPS,
    cav_vehicle,
    controller_acceleration_variation,
    first_stable_index,
    stabilization,
    wave_attenuation_ratio,
)
from endurl.metrics.traffic import (
    exit_throughput_veh_per_h,
    mean_speed,
    ring_throughput_veh_per_h,
    speed_std_across_vehicles,
)
from endurl.sim.networks import (
    BOTTLENECK_INFLOW_VEH_PER_H,
    RING_LENGTH_M,
    RING_VEHICLES,
    BottleneckNetwork,
    RingNetwork,
    check_network,
)
from endurl.sim.session import HV, RV, VehicleState

PROTOCOLS = ("perturbed", "stability")
BOTTLENECK_FILL_STEPS = 500  # docs/method.md §7: the measured window starts here
WINDOW_S = 360.0  # docs/method.md §7: 6 minutes of perturbations
STABILIZATION_HORIZON_S = 1200.0  # docs/method.md §6
STANDARD_PERTURBATION_SPEED_MPS = 3.0  # docs/method.md §6 (WAR)
STANDARD_PERTURBATION_S = 2.0
RESPONSE_S = 30.0
STABLE_HOLD_S = 10.0
STABILITY_CHECK_EVERY_STEPS = 10
# bottleneck WAR: an RV in the 8-lane section before the 8→4 merge at 550 m, behind an HV
# faster than the forced 3 m/s (so the standard perturbation is a real drop)
BOTTLENECK_WAR_SECTION_M = (50.0, 520.0)
BOTTLENECK_WAR_MIN_LEAD_SPEED_MPS = 3.5

PROTOCOL_OPTIONS = ("n_rv", "ring_length_m", "profile", "warmup_steps", "fill_steps", "window_s",
                    "stabilization_horizon_s", "response_s", "hold_s", "record_from_step")


@dataclass
class EvalResult:
    """One evaluation run: ``metrics`` is the flat record of docs/method.md §6 (+ run facts); ``flags``
    say why a metric is None or infinite; ``phases`` are rollout step indices."""

    config: dict[str, Any]
    metrics: dict[str, float | bool | None]
    flags: dict[str, str]
    trajectory: pd.DataFrame
    figures: dict[str, Path] = field(default_factory=dict)
    phases: dict[str, int | None] = field(default_factory=dict)
    perturbations: list[dict] = field(default_factory=list)
    wave: dict[str, Any] = field(default_factory=dict)
    vehicle_types: dict[str, dict] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        """A JSON-safe record: non-finite numbers become null (the reason is in ``flags``)."""
        def clean(v):
            if isinstance(v, float) and not math.isfinite(v):
                return None
            if isinstance(v, (np.floating, np.integer)):
                return clean(v.item())
            return v
        return {**{k: clean(v) for k, v in self.config.items()}, **{k: clean(v) for k, v in self.metrics.items()},
                "flags": dict(self.flags), "phases": dict(self.phases), **self.phases,
                "vehicle_types": self.vehicle_types,
                "figures": {k: str(p) for k, p in self.figures.items()}}

    def write_summary(self, path: Path) -> Path:
        path = Path(path)
        path.write_text(json.dumps(self.summary(), indent=2, allow_nan=False))
        return path


# -- input validation (before SUMO starts) ------------------------------------------------------
@dataclass(frozen=True)
class _Plan:
    env: str
    controller: str
    penetration: float
    scenario_penetration: float
    n_rv: int
    seed: int
    protocol: str
    network: RingNetwork | BottleneckNetwork
    profile: PerturbationProfile | None
    warmup_steps: int
    fill_steps: int
    window_steps: int
    horizon_steps: int
    response_steps: int
    hold_steps: int
    record_from_step: int | None
    controller_options: dict


def _number(name: str, value, positive: bool = True, allow_zero: bool = False) -> float:
    numeric = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    if not numeric or not math.isfinite(value):
        raise ValueError(f"{name}: must be a finite number, got {value!r}")
    if positive and not (value > 0 or (allow_zero and value == 0)):
        raise ValueError(f"{name}: must be {'non-negative' if allow_zero else 'positive'}, got {value}")
    return float(value)


def _integer(name: str, value, minimum: int = 0) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name}: must be an integer ≥ {minimum}, got {value!r}")
    return int(value)


def _plan(env, controller, penetration, seed, density, inflow, protocol, options) -> _Plan:
    check_network(env)
    check_controller(controller)
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol: unknown protocol {protocol!r} (choose from {', '.join(PROTOCOLS)})")
    seed = _integer("seed", seed)
    penetration = validate_penetration(_number("penetration", penetration, allow_zero=True))
    opts = dict(options)
    own = {k: opts.pop(k) for k in PROTOCOL_OPTIONS if k in opts}
    ring = env == "ring"
    dt = 0.1 if ring else 0.5
    if ring:
        if inflow is not None:
            raise ValueError("inflow: only the bottleneck takes an inflow (the ring takes a density)")
        if density is not None and "ring_length_m" in own:
            raise ValueError("ring_length_m: give the ring a density or a length, not both")
        if density is not None:
            network = RingNetwork.from_density(_number("density", density))
        else:
            network = RingNetwork(length_m=_number("ring_length_m", own.get("ring_length_m", RING_LENGTH_M)))
        n_rv = ring_rv_count(penetration, network.n_vehicles)
        scenario_penetration = penetration
        if "n_rv" in own:
            n_rv = _integer("n_rv", own["n_rv"])
            if n_rv >= network.n_vehicles:
                raise ValueError(f"n_rv: must be below the {network.n_vehicles} vehicles of the ring, got {n_rv}")
            scenario_penetration = n_rv / network.n_vehicles  # ring_rv_count(n/22) == n
            penetration = scenario_penetration
    else:
        for name in ("n_rv", "ring_length_m"):
            if name in own:
                raise ValueError(f"{name}: only the ring takes {name} (the bottleneck's RVs are a flow share)")
        if density is not None:
            raise ValueError("density: the bottleneck takes an inflow, not a density")
        q = BOTTLENECK_INFLOW_VEH_PER_H if inflow is None else _number("inflow", inflow)
        network = BottleneckNetwork(inflow_veh_per_h=q, penetration=penetration)
        scenario_penetration = penetration
        n_rv = 0
    if controller != "idm" and scenario_penetration == 0:
        raise ValueError(f"penetration: controller {controller!r} needs RVs (penetration > 0)")
    profile = None
    if protocol == "perturbed":
        p = own.get("profile")
        if p is None:
            profile = PerturbationProfile.for_network(env)
        elif isinstance(p, PerturbationProfile):
            profile = p
        elif isinstance(p, (str, Path)):
            profile = PerturbationProfile.from_yaml(p)
        else:
            raise ValueError(f"profile: a PerturbationProfile or a YAML path, got {type(p).__name__}")
    elif "profile" in own:
        raise ValueError("profile: the stability protocol has no random perturbations")
    warmup = _integer("warmup_steps", own.get("warmup_steps", RING_WARMUP_STEPS if ring else BOTTLENECK_WARMUP_STEPS))
    fill = _integer("fill_steps", own.get("fill_steps", BOTTLENECK_FILL_STEPS))
    steps = lambda name, default, minimum=0: max(minimum, round(_number(name, own.get(name, default),
                                                                              allow_zero=minimum == 0) / dt))
    response = steps("response_s", RESPONSE_S, 1)
    if not ring and fill < warmup + response:
        raise ValueError(f"fill_steps: must leave the response window ({response} steps) after the warm-up "
                         f"({warmup} steps), got {fill}")
    record_from = own.get("record_from_step")
    if record_from is not None:
        record_from = _integer("record_from_step", record_from)
    return _Plan(
        env=env, controller=controller, penetration=penetration, scenario_penetration=scenario_penetration,
        n_rv=n_rv, seed=seed, protocol=protocol, network=network, profile=profile, warmup_steps=warmup,
        fill_steps=fill, window_steps=steps("window_s", WINDOW_S, 1),
        horizon_steps=steps("stabilization_horizon_s", STABILIZATION_HORIZON_S, STABLE_RUN_STEPS),
        response_steps=response, hold_steps=steps("hold_s", STABLE_HOLD_S),
        record_from_step=record_from, controller_options=opts,
    )


# -- the standard perturbation and who it is measured on ----------------------------------------
def platoon_neighbours(state: VehicleState, members: np.ndarray) -> tuple[int | None, int | None, int | None]:
    """``(front member, HV just ahead, HV just behind)`` of the platoon ``members`` (bool mask).

    The front member is the one whose leader is not a member; the HV just behind is the
    follower of the member whose follower is not a member (None when missing).
    """
    has_l = state.leader >= 0
    front = np.flatnonzero(members & has_l & ~members[np.where(has_l, state.leader, 0)])
    has_f = state.follower >= 0
    rear = np.flatnonzero(members & has_f & ~members[np.where(has_f, state.follower, 0)])
    if len(front) == 0:
        return None, None, None
    lead = int(state.leader[front[0]])
    follow = int(state.follower[rear[0]]) if len(rear) else None
    return int(front[0]), lead, follow


def followers_chain(state: VehicleState, start: int | None, n: int) -> list[int]:
    """``start`` and up to ``n − 1`` vehicles behind it, following the follower links."""
    out: list[int] = []
    i = start
    while i is not None and i >= 0 and len(out) < n and i not in out:
        out.append(int(i))
        i = int(state.follower[i])
    return out


def ring_wave_vehicles(state: VehicleState) -> dict[str, Any]:
    """The ring's WAR vehicles: the RV platoon (or the slot ``hv_00`` without RVs), the HV
    just ahead (perturbed) and the HVs just behind. With RVs spread round the ring (RL+L), the
    "platoon" is the first run of consecutive RVs."""
    members = state.kind == RV
    if not members.any():
        members = np.zeros(state.n, dtype=bool)
        members[state.index.get("hv_00", 0)] = True
    front, lead, _ = platoon_neighbours(state, members)
    # the run of consecutive members from the front one, in road order
    chain = followers_chain(state, front, int(members.sum())) if front is not None else []
    rvs = list(itertools.takewhile(lambda i: members[i], chain))
    follow = int(state.follower[rvs[-1]]) if rvs and state.follower[rvs[-1]] >= 0 else None
    return {"lead": lead, "rvs": rvs, "follow": follow, "behind": followers_chain(state, follow, 3)}


def bottleneck_wave_vehicles(state: VehicleState, any_rv: bool) -> dict[str, Any]:
    """The bottleneck's WAR vehicles: one RV (any vehicle at p = 0) in the 8-lane section with
    an HV ahead faster than 3.5 m/s and an HV behind; the one closest to the section's middle."""
    lo, hi = BOTTLENECK_WAR_SECTION_M
    slot = (state.kind == RV) if any_rv else (state.kind == HV)
    lead_ok = (state.leader >= 0)
    lead_idx = np.where(lead_ok, state.leader, 0)
    fol_idx = np.where(state.follower >= 0, state.follower, 0)
    fast_lead = state.speed_mps[lead_idx] > BOTTLENECK_WAR_MIN_LEAD_SPEED_MPS
    ok = (slot & lead_ok & (state.kind[lead_idx] == HV) & fast_lead & (state.follower >= 0)
          & (state.kind[fol_idx] == HV) & (state.x_m >= lo) & (state.x_m <= hi))
    cand = np.flatnonzero(ok)
    if len(cand) == 0:
        return {"lead": None, "rvs": [], "follow": None, "behind": []}
    i = int(cand[np.argmin(np.abs(state.x_m[cand] - 0.5 * (lo + hi)))])
    follow = int(state.follower[i])
    return {"lead": int(state.leader[i]), "rvs": [i], "follow": follow, "behind": followers_chain(state, follow, 3)}


class _Phases:
    """Drives one run: decides online when the standard perturbation and the perturbed window
    start (``override``), and when the run ends (``stop``). Step indices are rollout steps."""

    def __init__(self, plan: _Plan, dt: float) -> None:
        self.plan, self.dt = plan, dt
        self.ring = plan.env == "ring"
        self.takeover = plan.warmup_steps
        self.std_steps = max(1, round(STANDARD_PERTURBATION_S / dt))
        self.speed_std: list[float] = []
        self._checked = 0  # how many values the last stability check saw
        self.searching = self.ring
        self.stable_step: int | None = None
        self.pert_start: int | None = None
        self.window_start: int | None = None
        self.end_step: int | None = None
        self.perturber: Perturber | None = None
        self.wave: dict[str, Any] = {}
        self.wave_ids: dict[str, Any] = {}
        if not self.ring:
            self.pert_start = plan.fill_steps - plan.response_steps
            self._measure_from(plan.fill_steps)

    @property
    def max_steps(self) -> int:
        p = self.plan
        if self.ring:
            return self.takeover + p.horizon_steps + p.hold_steps + p.response_steps + p.window_steps + 1
        return p.fill_steps + p.window_steps

    def _measure_from(self, step: int) -> None:
        self.window_start = step
        if self.plan.protocol == "perturbed":
            self.perturber = Perturber(self.plan.profile, step, self.plan.window_steps, self.dt, self.plan.seed)
            self.end_step = step + self.plan.window_steps
        else:
            self.end_step = step if self.ring else step + self.plan.window_steps

    def stop(self, k: int, scenario: Scenario) -> bool:
        state = scenario.state
        if self.searching and k >= self.takeover:
            self.speed_std.append(float(np.std(state.speed_mps, ddof=1)) if state.n > 1 else 0.0)
            n = len(self.speed_std)
            if n % STABILITY_CHECK_EVERY_STEPS == 0 or n >= self.plan.horizon_steps:
                # a stable run completed before the last check would have been found then: only
                # runs ending after it can be new, so the tail since then suffices (same rule)
                offset = max(0, self._checked - STABLE_RUN_STEPS + 1)
                i = first_stable_index(self.speed_std[offset:], STABLE_SPEED_STD_MPS, STABLE_RUN_STEPS)
                i = None if i is None else i + offset
                self._checked = n
                if i is not None:
                    self.searching = False
                    self.stable_step = self.takeover + i
                    self.pert_start = k + 1 + self.plan.hold_steps
                elif n >= self.plan.horizon_steps:
                    self.searching = False
                    self._measure_from(k + 1)
        if self.pert_start is not None and k + 1 == self.pert_start:
            self.wave = (ring_wave_vehicles(state) if self.ring
                         else bottleneck_wave_vehicles(state, self.plan.scenario_penetration > 0))
            ids = state.ids
            self.wave_ids = {"lead": ids[self.wave["lead"]] if self.wave["lead"] is not None else None,
                             "follow": ids[self.wave["follow"]] if self.wave["follow"] is not None else None,
                             "rvs": [ids[i] for i in self.wave["rvs"]],
                             "behind": [ids[i] for i in self.wave["behind"]]}
            if self.ring:
                self._measure_from(self.pert_start + self.plan.response_steps)
        return self.end_step is not None and k + 1 >= self.end_step

    def override(self, k: int, scenario: Scenario) -> StepOverride | None:
        lead = self.wave_ids.get("lead")
        if lead is not None and self.pert_start <= k < self.pert_start + self.std_steps:
            i = scenario.state.index.get(lead)
            if i is not None:
                v = scenario.state.speed_mps[i]
                a = np.clip((STANDARD_PERTURBATION_SPEED_MPS - v) / self.dt, -RV_ACCEL_BOUND_MPS2, RV_ACCEL_BOUND_MPS2)
                return StepOverride([lead], np.array([a]))
        if self.perturber is not None:
            return self.perturber(k, scenario)
        return None


# -- metrics of a measured window ---------------------------------------------------------------
def window_metrics(traj: pd.DataFrame, network: RingNetwork | BottleneckNetwork, controller: str,
                   seed: int) -> dict[str, float]:
    """Safety, efficiency and CAV over the rows of ``traj`` (docs/method.md §6).

    The paper's cells: TTC and DRAC over the RVs whose leader is an HV (the IDM baseline: every
    vehicle), CAV of the worst RV (the IDM baseline: one vehicle drawn by ``seed``), the mean of
    per-vehicle mpg. Beside them: network-wide TTC/DRAC, the platoon-internal worst TTC and
    smallest gap, TET, the fleet's mpg, the share of RV steps SUMO's safe-speed check
    overrode, and the collision episodes (gap ≤ 0) of the window.
    """
    dt = network.step_length_s
    if isinstance(network, RingNetwork):
        throughput = ring_throughput_veh_per_h(traj, network.length_m, dt)
    else:
        throughput = exit_throughput_veh_per_h(traj, dt)
    idm = controller == "idm"
    scored, everyone, platoon = safety.paper_basis(traj, every_vehicle=idm), safety.all_vehicles(traj), \
        safety.rv_behind_rv(traj)
    rv = traj["kind"] == "rv"
    window_collisions = safety.collision_counts(traj)
    return {
        "ttc_worst_s": safety.worst_ttc(scored), "drac_worst": safety.worst_drac(scored),
        "fuel_mpg": fuel_economy_mpg(traj, dt), "throughput_veh_per_h": throughput,
        "cav": controller_acceleration_variation(traj, cav_vehicle(traj, seed) if idm else None),
        "mean_speed": mean_speed(traj), "speed_std_across_vehicles": speed_std_across_vehicles(traj),
        "ttc_worst_all_s": safety.worst_ttc(everyone), "drac_worst_all": safety.worst_drac(everyone),
        "ttc_worst_rv_behind_rv_s": safety.worst_ttc(platoon), "min_gap_rv_behind_rv_m": safety.min_gap_m(platoon),
        "tet_s_per_veh_h": safety.time_exposed_s_per_veh_h(scored),
        "fuel_mpg_fleet": fleet_fuel_economy_mpg(traj, dt),
        "override_share_rv": float(traj.loc[rv, "overridden"].mean()) if rv.any() else float("nan"),
        "collisions_window": window_collisions["collisions"],
    }


def window_flags(metrics: dict) -> dict[str, str]:
    """Why a window metric is not a finite number."""
    flags = {}
    if metrics["ttc_worst_s"] == math.inf:
        flags["ttc_worst_s"] = "inf: no scored vehicle closed in on its leader in the window"
    for name in ("ttc_worst_s", "drac_worst", "fuel_mpg", "cav", "mean_speed"):
        v = metrics[name]
        if v is None or (isinstance(v, float) and math.isnan(v)):
            flags[name] = "nan: no rows to measure in the window"
    for name in ("ttc_worst_rv_behind_rv_s", "min_gap_rv_behind_rv_m"):
        if isinstance(metrics.get(name), float) and math.isnan(metrics[name]):
            flags[name] = "nan: no RV followed another RV in the window"
    return flags


# -- the protocol -----------------------------------------------------------------------------------
def check_inputs(env: str, controller: str, penetration: float, seed: int, density: float | None = None,
                 inflow: float | None = None, protocol: str = "perturbed", **options) -> None:
    """Validate an :func:`evaluate` call without running it (``ValueError`` naming the field)."""
    plan = _plan(env, controller, penetration, seed, density, inflow, protocol, options)
    make_controller(controller, env, plan.network, **plan.controller_options)


def evaluate(env: str, controller: str, penetration: float, seed: int, density: float | None = None,
             inflow: float | None = None, protocol: str = "perturbed", out_dir: Path | None = None,
             sumo_args: tuple[str, ...] = (), **options) -> EvalResult:
    """Run one cell of the paper's tables under the protocol of docs/method.md §7 and measure its §6.

    Options of the protocol: ``n_rv`` (ring: the RV count, overriding ``round(22·p)``),
    ``ring_length_m`` (instead of ``density``; default 260 m), ``profile`` (a
    ``PerturbationProfile`` or YAML path; default the paper's profile of ``env``),
    ``warmup_steps``, ``fill_steps`` (bottleneck), ``window_s``, ``stabilization_horizon_s``,
    ``response_s``, ``hold_s``, ``record_from_step`` (default: the take-over). Any other option
    goes to the controller's factory (e.g. a learned policy's checkpoint) and is an error there
    if unknown. All inputs are validated (``ValueError`` naming the field) before SUMO starts.
    """
    plan = _plan(env, controller, penetration, seed, density, inflow, protocol, options)
    rv_controller = make_controller(controller, env, plan.network, **plan.controller_options)
    network = plan.network
    dt = network.step_length_s
    phases = _Phases(plan, dt)
    record_from = plan.warmup_steps if plan.record_from_step is None else plan.record_from_step
    t0 = time.perf_counter()
    layout = ring_rv_layout(controller) if env == "ring" else "platoon"
    with Scenario(network, plan.scenario_penetration, seed=seed, sumo_args=sumo_args, rv_layout=layout) as scenario:
        vehicle_types = scenario.session.vehicle_types()
        run = rollout(scenario, phases.max_steps, rv_controller, takeover_step=plan.warmup_steps,
                      record_from=record_from, override=phases.override, stop=phases.stop)
    wall = time.perf_counter() - t0
    traj = run.trajectory

    window_start = plan.warmup_steps if (plan.protocol == "stability" and env == "ring") else phases.window_start
    window = traj[(traj["step"] >= window_start) & (traj["step"] < phases.end_step)]
    metrics: dict[str, float | bool | None] = dict(window_metrics(window, network, controller, seed))
    flags = window_flags(metrics)

    # stabilisation (ring) and WAR
    if env == "ring":
        st = stabilization(traj, plan.warmup_steps, dt, plan.horizon_steps, until_step=phases.pert_start)
        metrics.update(stable=st.stable, time_to_stabilize_s=st.time_to_stabilize_s,
                       stable_mean_speed=st.mean_speed_once_stable)
        if not st.stable:
            flags["war"] = f"Unstable: traffic never stabilised within {plan.horizon_steps * dt:.0f} s"
            for name in ("time_to_stabilize_s", "stable_mean_speed"):
                flags[name] = "traffic never stabilised"
    else:
        metrics.update(stable=None, time_to_stabilize_s=None, stable_mean_speed=None)
        for name in ("stable", "time_to_stabilize_s", "stable_mean_speed"):
            flags[name] = "not assessed: stabilisation is a ring study (docs/method.md §6, Table I)"
    war = None
    if phases.pert_start is not None and phases.wave_ids:
        war = wave_attenuation_ratio(traj, phases.wave_ids["lead"], phases.wave_ids["follow"], phases.pert_start,
                                     phases.pert_start + plan.response_steps)
        if war is None and "war" not in flags:
            flags["war"] = ("no HV ahead of / behind the RVs at the standard perturbation"
                            if phases.wave_ids["lead"] is None or phases.wave_ids["follow"] is None
                            else "the perturbed HV's speed did not drop")
    metrics["war"] = war
    applied = list(phases.perturber.applied) if phases.perturber is not None else []
    collisions = safety.collision_counts(traj)  # from the take-over (the recorded rows) on
    metrics.update(**collisions, sumo_collisions=run.collisions, overrides=run.overrides,
                   perturbation_events=len(applied),
                   n_rv=plan.n_rv if env == "ring" else None, steps=run.steps, wall_s=wall)
    config = {"env": env, "controller": controller, "penetration": plan.penetration, "seed": seed,
              "protocol": protocol,
              "density_veh_per_km": (float(density) if density is not None else network.density_veh_per_km)
              if env == "ring" else None,
              "ring_length_m": network.length_m if env == "ring" else None,
              "inflow_veh_per_h": network.inflow_veh_per_h if env == "bottleneck" else None}
    phase_steps = {"takeover_step": plan.warmup_steps, "stable_step": phases.stable_step,
                   "standard_perturbation_step": phases.pert_start if phases.wave_ids else None,
                   "response_end_step": (phases.pert_start + plan.response_steps) if phases.wave_ids else None,
                   "window_start_step": window_start, "window_end_step": phases.end_step}
    result = EvalResult(config=config, metrics=metrics, flags=flags, trajectory=traj, phases=phase_steps,
                        perturbations=applied, wave=dict(phases.wave_ids), vehicle_types=vehicle_types)
    if out_dir is not None:
        result.figures = write_figures(result, Path(out_dir))
    return result


def write_figures(result: EvalResult, out_dir: Path) -> dict[str, Path]:
    """The wave-attenuation speed traces and the time–space diagram of one run."""
    from endurl.viz.figures import time_space_diagram, wave_attenuation_figure

    out_dir.mkdir(parents=True, exist_ok=True)
    c, ph = result.config, result.phases
    title = f"{c['env']}, {c['controller']}, p={c['penetration']:.0%}, seed {c['seed']}, {c['protocol']}"
    figures = {"time_space": time_space_diagram(result.trajectory, out_dir / "time_space.png", title)}
    dt = 0.1 if c["env"] == "ring" else 0.5
    if result.wave.get("lead") is not None:
        start = ph["standard_perturbation_step"]
        figures["wave_attenuation"] = wave_attenuation_figure(
            result.trajectory, out_dir / "wave_attenuation.png", lead_id=result.wave["lead"],
            rv_ids=result.wave["rvs"], behind_ids=result.wave["behind"],
            start_step=start - round(5 / dt), end_step=ph["response_end_step"], perturbation_step=start,
            title=f"standard perturbation: {title}, WAR = {_fmt(result.metrics['war'])}")
    return figures


def _fmt(v) -> str:
    return "n/a" if v is None else f"{v:.2f}"


# -- the stabilisation study (docs/method.md §6, Table I) --------------------------------------------------
@dataclass
class StabilizationStudy:
    """Minimum number of RVs that stabilises the ring, with the runs tried (fewest RVs first)."""

    controller: str
    density_veh_per_km: float | None
    seed: int
    min_rvs: int | None
    time_to_stabilize_s: float | None
    stable_mean_speed: float | None
    war: float | None
    tried: list[dict] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)


def min_stabilizing_rvs(controller: str, density: float | None = 81.0, seed: int = 0, max_rvs: int = 13,
                        min_rvs: int = 1, out_dir: Path | None = None, **options) -> StabilizationStudy:
    """Search the ring's RV count upwards from ``min_rvs`` to ``max_rvs`` for the fewest RVs
    that stabilise traffic within the horizon (``protocol="stability"``, docs/method.md §6 Table I).

    A controller without RVs of its own ("idm") is run once: its RV count changes nothing.
    ``options`` go to :func:`evaluate` (e.g. ``stabilization_horizon_s``, a policy checkpoint).
    With ``out_dir``, the figures of the last run tried (the stabilising one, when found) are
    written there.
    """
    _integer("max_rvs", max_rvs, 1)
    _integer("min_rvs", min_rvs, 1)
    if min_rvs > max_rvs:
        raise ValueError(f"min_rvs: must not exceed max_rvs ({min_rvs} > {max_rvs})")
    check_controller(controller)
    if "n_rv" in options or "profile" in options:
        raise ValueError(f"{'n_rv' if 'n_rv' in options else 'profile'}: set by the study itself")
    ring = RingNetwork.from_density(density) if density is not None else RingNetwork()
    controller_options = {k: v for k, v in options.items() if k not in PROTOCOL_OPTIONS}
    no_rv_law = make_controller(controller, "ring", ring, **controller_options) is None
    counts = [min_rvs] if no_rv_law else range(min_rvs, max_rvs + 1)
    study = StabilizationStudy(controller, density, seed, None, None, None, None)
    r = None
    for n in counts:
        r = evaluate("ring", controller, n / RING_VEHICLES, seed, density=density, protocol="stability", n_rv=n,
                     **options)
        m = r.metrics
        study.tried.append({"n_rv": n, "stable": m["stable"], "time_to_stabilize_s": m["time_to_stabilize_s"],
                            "stable_mean_speed": m["stable_mean_speed"], "war": m["war"],
                            "collisions": m["collisions"], "wall_s": m["wall_s"]})
        if m["stable"]:
            study.min_rvs = n
            study.time_to_stabilize_s = m["time_to_stabilize_s"]
            study.stable_mean_speed = m["stable_mean_speed"]
            study.war = m["war"]
            break
    if out_dir is not None and r is not None:
        write_figures(r, Path(out_dir))
    return study

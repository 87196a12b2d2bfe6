"""The evaluation protocol of docs/method.md §7 as one function, :func:`evaluate`, and the
stabilisation study of docs/method.md §6 (Table I), :func:`min_stabilizing_rvs`.

A run is four phases over one scenario (:class:`Phases`), each returning its segment:

- :meth:`Phases.warm_up`: all IDM until the RVs take over (ring 2500 steps at dt 0.1 s, the RVs
  driving as IDM HVs, docs/method.md §1.1; bottleneck 100 steps at dt 0.5 s, §1.2).
- :meth:`Phases.run_until_stable` (ring): the RVs get up to the stabilisation horizon (1200 s)
  to stabilise traffic, watched online with the rule of the metric
  (:func:`endurl.metrics.stability.first_stable_index`), then a short hold (for the average
  speed once stable). :meth:`Phases.fill_road` (bottleneck): the road fills; the bottleneck never
  meets the ring's rule (vehicles enter at 6 m/s and merge twice), so stabilisation is not
  assessed there (``stable = None``).
- :meth:`Phases.standard_perturbation`: the HV just ahead of the RV platoon is forced to 3 m/s
  (docs/method.md §6, WAR) and the response window follows. In the bottleneck it starts at step
  440 on the HV ahead of one RV in the 8-lane section (:func:`bottleneck_wave_vehicles`), so
  that its response window ends where the measured window starts (step 500). If the ring never
  stabilises there is none: WAR is "Unstable" (``war = None``, ``stable = False``).
- :meth:`Phases.measure`: with ``protocol="perturbed"``, 6 minutes of real-world perturbations
  (docs/method.md §2.2; ring 3600 steps, bottleneck 720) over which the safety and efficiency
  metrics are measured; ``"stability"`` ends the ring after the response window (or the
  horizon) and measures from the take-over on, and measures the bottleneck's 720 steps without
  perturbations.

Choices where the paper is silent (all overridable through ``**options``, see
:class:`endurl.experiments.request.EvaluationRequest`):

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
from collections.abc import Callable, Generator
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pandas as pd

from endurl.drivers.base import RV_ACCEL_BOUND_MPS2
from endurl.drivers.perturbation import Perturber, StepOverride
from endurl.envs.rollout import RolloutResult, rollout
from endurl.envs.scenario import Scenario
from endurl.experiments.controllers import make_controller, ring_rv_layout
from endurl.experiments.request import EvaluationRequest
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
    RING_VEHICLES,
    BottleneckNetwork,
    RingNetwork,
)
from endurl.sim.session import HV, RV, VehicleState

STANDARD_PERTURBATION_SPEED_MPS = 3.0  # docs/method.md §6 (WAR)
STABILITY_CHECK_EVERY_STEPS = 10
# bottleneck WAR: an RV in the 8-lane section before the 8→4 merge at 550 m, behind an HV
# faster than the forced 3 m/s (so the standard perturbation is a real drop)
BOTTLENECK_WAR_SECTION_M = (50.0, 520.0)
BOTTLENECK_WAR_MIN_LEAD_SPEED_MPS = 3.5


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


# -- the segments of a run -----------------------------------------------------------------------
@dataclass(frozen=True)
class WarmUp:
    """Steps ``[start_step, end_step)``, all IDM; ``end_step`` is the take-over (docs/method.md §7)."""

    start_step: int
    end_step: int


@dataclass(frozen=True)
class Settling:
    """From the take-over to the standard perturbation (or, unstable, the measured window):
    ``stable`` and ``stable_step`` (docs/method.md §6.3, ring); the bottleneck's road filling
    (``stable`` None: not assessed)."""

    start_step: int
    end_step: int
    stable: bool | None
    stable_step: int | None


@dataclass(frozen=True)
class WaveVehicles:
    """Who WAR is measured on (docs/method.md §6.3): the perturbed HV just ahead of the RVs
    (``lead``), the RVs front first, the HV just behind them (``follow``) and the vehicles behind
    from it on. Vehicle ids; None or empty when missing."""

    lead: str | None
    rvs: tuple[str, ...]
    follow: str | None
    behind: tuple[str, ...]

    @classmethod
    def of(cls, state: VehicleState, picked: dict[str, Any]) -> WaveVehicles:
        """From the indices of :func:`ring_wave_vehicles` / :func:`bottleneck_wave_vehicles`."""
        ids = state.ids
        return cls(lead=ids[picked["lead"]] if picked["lead"] is not None else None,
                   rvs=tuple(ids[i] for i in picked["rvs"]),
                   follow=ids[picked["follow"]] if picked["follow"] is not None else None,
                   behind=tuple(ids[i] for i in picked["behind"]))


@dataclass(frozen=True)
class StandardPerturbation:
    """The forced HV's 2 s from ``start_step`` and the response window to ``end_step``."""

    start_step: int
    end_step: int
    vehicles: WaveVehicles


@dataclass(frozen=True)
class Window:
    """The measured steps ``[start_step, end_step)`` and the perturbations applied in them
    (:attr:`endurl.drivers.perturbation.Perturber.applied`)."""

    start_step: int
    end_step: int
    perturbations: tuple[dict, ...] = ()


@dataclass(frozen=True)
class Segments:
    """The phases of one run, in order; no standard perturbation when the ring never stabilised."""

    warm_up: WarmUp
    settling: Settling
    standard_perturbation: StandardPerturbation | None
    window: Window

    def steps(self) -> dict[str, int | None]:
        """The phase boundaries summary.json records (rollout steps; ends exclusive)."""
        std = self.standard_perturbation
        return {"takeover_step": self.warm_up.end_step, "stable_step": self.settling.stable_step,
                "standard_perturbation_step": std.start_step if std else None,
                "response_end_step": std.end_step if std else None,
                "window_start_step": self.window.start_step, "window_end_step": self.window.end_step}


# -- the phases ---------------------------------------------------------------------------------------
Override = Callable[[int, Scenario], "StepOverride | None"]
T = TypeVar("T")
# a phase yields once per simulation step (the override of that step, or None) and returns its segment
Phase = Generator["Override | None", None, T]


class Phases:
    """The phases of docs/method.md §7 over one scenario. ``step`` counts the steps simulated so
    far; :class:`PhaseDriver` runs :meth:`run` inside :func:`endurl.envs.rollout.rollout`."""

    def __init__(self, request: EvaluationRequest, scenario: Scenario) -> None:
        self.request, self.scenario = request, scenario
        self.ring = request.env == "ring"
        self.step = 0

    def run(self) -> Phase[Segments]:
        warm_up = yield from self.warm_up()
        settling = yield from (self.run_until_stable() if self.ring else self.fill_road())
        standard = (yield from self.standard_perturbation()) if settling.stable is not False else None
        window = yield from self.measure()
        return Segments(warm_up, settling, standard, window)

    def _plain_steps(self, n: int) -> Phase[None]:
        for _ in range(n):
            yield None

    def warm_up(self) -> Phase[WarmUp]:
        """All IDM until the take-over (docs/method.md §7)."""
        start = self.step
        yield from self._plain_steps(self.request.takeover_step - start)
        return WarmUp(start, self.step)

    def run_until_stable(self) -> Phase[Settling]:
        """Ring: until the speed spread has stayed ≤ 0.2 m/s for 100 steps (docs/method.md §6.3),
        checked every 10 steps, within the horizon; once stable, the hold."""
        r = self.request
        start = self.step
        speed_std: list[float] = []
        checked = 0  # how many values the last check saw
        while len(speed_std) < r.horizon_steps:
            yield None
            state = self.scenario.state
            speed_std.append(float(np.std(state.speed_mps, ddof=1)) if state.n > 1 else 0.0)
            n = len(speed_std)
            if n % STABILITY_CHECK_EVERY_STEPS == 0 or n >= r.horizon_steps:
                # a stable run completed before the last check would have been found then: only
                # runs ending after it can be new, so the tail since then suffices (same rule)
                offset = max(0, checked - STABLE_RUN_STEPS + 1)
                i = first_stable_index(speed_std[offset:], STABLE_SPEED_STD_MPS, STABLE_RUN_STEPS)
                checked = n
                if i is not None:
                    yield from self._plain_steps(r.hold_steps)
                    return Settling(start, self.step, True, start + offset + i)
        return Settling(start, self.step, False, None)

    def fill_road(self) -> Phase[Settling]:
        """Bottleneck: the road fills until the standard perturbation, whose response window
        ends where the measured window starts (``fill_steps``)."""
        start = self.step
        yield from self._plain_steps(self.request.fill_steps - self.request.response_steps - start)
        return Settling(start, self.step, None, None)

    def standard_perturbation(self) -> Phase[StandardPerturbation]:
        """Pick the WAR vehicles, force the HV just ahead of the RVs to 3 m/s for 2 s, and run
        the response window (docs/method.md §6.3)."""
        r = self.request
        start = self.step
        state = self.scenario.state
        picked = ring_wave_vehicles(state) if self.ring else bottleneck_wave_vehicles(state, r.scenario_penetration > 0)
        vehicles = WaveVehicles.of(state, picked)
        force = None if vehicles.lead is None else _forced_to_standard_speed(vehicles.lead, r.dt)
        for k in range(r.response_steps):
            yield force if k < r.standard_perturbation_steps else None
        return StandardPerturbation(start, self.step, vehicles)

    def measure(self) -> Phase[Window]:
        """The measured window: 6 minutes, with the real-world perturbations under ``perturbed``
        (docs/method.md §2.2). The ring's ``stability`` protocol ends here and is measured from
        the take-over."""
        r = self.request
        start = self.step
        if r.protocol == "stability" and self.ring:
            return Window(r.takeover_step, start)
        if r.protocol == "stability":
            yield from self._plain_steps(r.window_steps)
            return Window(start, self.step)
        perturber = Perturber(r.perturbation_profile, start, r.window_steps, r.dt, r.seed)
        for _ in range(r.window_steps):
            yield perturber
        return Window(start, self.step, tuple(perturber.applied))

    @property
    def max_steps(self) -> int:
        """An upper bound of the run's length (the phases end it)."""
        r = self.request
        if self.ring:
            return r.takeover_step + r.horizon_steps + r.hold_steps + r.response_steps + r.window_steps + 1
        return r.fill_steps + r.window_steps


class PhaseDriver:
    """Runs :meth:`Phases.run` in rollout's step loop: ``override`` gives step k what the phases
    yielded for it, ``stop`` resumes them after the step and ends the rollout when they return
    (``segments``)."""

    def __init__(self, phases: Phases) -> None:
        self._phases = phases
        self._run = phases.run()
        self._override: Override | None = next(self._run)
        self.segments: Segments | None = None

    def override(self, k: int, scenario: Scenario) -> StepOverride | None:
        return None if self._override is None else self._override(k, scenario)

    def stop(self, k: int, scenario: Scenario) -> bool:
        self._phases.step = k + 1
        try:
            self._override = next(self._run)
        except StopIteration as done:
            self.segments = done.value
            return True
        return False


def _forced_to_standard_speed(vehicle_id: str, dt: float) -> Override:
    """The standard perturbation's override: ``(3 − v)/dt`` bounded to ±3 m/s² (while the vehicle is there)."""
    def override(k: int, scenario: Scenario) -> StepOverride | None:
        i = scenario.state.index.get(vehicle_id)
        if i is None:
            return None
        v = scenario.state.speed_mps[i]
        a = np.clip((STANDARD_PERTURBATION_SPEED_MPS - v) / dt, -RV_ACCEL_BOUND_MPS2, RV_ACCEL_BOUND_MPS2)
        return StepOverride([vehicle_id], np.array([a]))
    return override


# -- metrics ------------------------------------------------------------------------------------------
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


@dataclass
class EvalResult:
    """One evaluation run: what was asked, its metrics, the phases' segments and the trajectory."""

    request: EvaluationRequest
    metrics: RunMetrics
    segments: Segments
    trajectory: pd.DataFrame
    vehicle_types: dict[str, dict] = field(default_factory=dict)
    figures: dict[str, Path] = field(default_factory=dict)

    def summary(self, extra: dict[str, Any] | None = None) -> dict[str, Any]:
        """A JSON-safe record: non-finite numbers become null (the reason is in ``flags``).
        ``extra``: a job's further values (e.g. SSM's cross-check), after the metrics."""
        def clean(v):
            if isinstance(v, float) and not math.isfinite(v):
                return None
            if isinstance(v, (np.floating, np.integer)):
                return clean(v.item())
            return v
        steps = self.segments.steps()
        values = {**self.request.record(), **self.metrics.as_dict(), **(extra or {})}
        return {**{k: clean(v) for k, v in values.items()}, "flags": dict(self.metrics.flags), "phases": steps,
                **steps, "vehicle_types": self.vehicle_types, "figures": {k: str(p) for k, p in self.figures.items()}}

    def write_summary(self, path: Path, extra: dict[str, Any] | None = None) -> Path:
        path = Path(path)
        path.write_text(json.dumps(self.summary(extra), indent=2, allow_nan=False))
        return path


# -- the protocol -----------------------------------------------------------------------------------
def _rv_controller(request: EvaluationRequest, network: RingNetwork | BottleneckNetwork):
    return make_controller(request.controller, request.env, network, **request.controller_options)


def check_inputs(env: str, controller: str, penetration: float, seed: int, density: float | None = None,
                 inflow: float | None = None, protocol: str = "perturbed", **options) -> EvaluationRequest:
    """Validate an :func:`evaluate` call without running it (``ValueError`` naming the field); its request."""
    request = EvaluationRequest.of(env, controller, penetration, seed, density, inflow, protocol, **options)
    _rv_controller(request, request.network)
    return request


def evaluate(env: str, controller: str, penetration: float, seed: int, density: float | None = None,
             inflow: float | None = None, protocol: str = "perturbed", out_dir: Path | None = None,
             sumo_args: tuple[str, ...] = (), **options) -> EvalResult:
    """Run one cell of the paper's tables under the protocol of docs/method.md §7 and measure its §6.

    The options are :class:`endurl.experiments.request.EvaluationRequest`'s: the protocol's
    (``n_rv``, ``ring_length_m``, ``profile``, ``warmup_steps``, ``fill_steps``, ``window_s``,
    ``stabilization_horizon_s``, ``response_s``, ``hold_s``, ``record_from_step``), and any other
    goes to the controller's factory (e.g. a learned policy's checkpoint) and is an error there
    if unknown. All inputs are validated (``ValueError`` naming the field) before SUMO starts.
    """
    request = EvaluationRequest.of(env, controller, penetration, seed, density, inflow, protocol, **options)
    network = request.network
    rv_controller = _rv_controller(request, network)
    layout = ring_rv_layout(controller) if env == "ring" else "platoon"
    t0 = time.perf_counter()
    with Scenario(network, request.scenario_penetration, seed=request.seed, sumo_args=sumo_args,
                  rv_layout=layout) as scenario:
        vehicle_types = scenario.session.vehicle_types()
        phases = Phases(request, scenario)
        driver = PhaseDriver(phases)
        run = rollout(scenario, phases.max_steps, rv_controller, takeover_step=request.takeover_step,
                      record_from=request.record_from, override=driver.override, stop=driver.stop)
    wall = time.perf_counter() - t0
    segments = driver.segments
    result = EvalResult(request=request, metrics=RunMetrics.of(request, network, run, segments, wall),
                        segments=segments, trajectory=run.trajectory, vehicle_types=vehicle_types)
    if out_dir is not None:
        result.figures = write_figures(result, Path(out_dir))
    return result


def write_figures(result: EvalResult, out_dir: Path) -> dict[str, Path]:
    """The wave-attenuation speed traces and the time–space diagram of one run."""
    from endurl.viz.figures import time_space_diagram, wave_attenuation_figure

    out_dir.mkdir(parents=True, exist_ok=True)
    r = result.request
    title = f"{r.env}, {r.controller}, p={r.scenario_penetration:.0%}, seed {r.seed}, {r.protocol}"
    figures = {"time_space": time_space_diagram(result.trajectory, out_dir / "time_space.png", title)}
    std = result.segments.standard_perturbation
    if std is not None and std.vehicles.lead is not None:
        figures["wave_attenuation"] = wave_attenuation_figure(
            result.trajectory, out_dir / "wave_attenuation.png", lead_id=std.vehicles.lead,
            rv_ids=list(std.vehicles.rvs), behind_ids=list(std.vehicles.behind),
            start_step=std.start_step - round(5 / r.dt), end_step=std.end_step, perturbation_step=std.start_step,
            title=f"standard perturbation: {title}, WAR = {_fmt(result.metrics.war)}")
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
    for name, n in (("max_rvs", max_rvs), ("min_rvs", min_rvs)):
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"{name}: must be an integer ≥ 1, got {n!r}")
    if min_rvs > max_rvs:
        raise ValueError(f"min_rvs: must not exceed max_rvs ({min_rvs} > {max_rvs})")
    if "n_rv" in options or "profile" in options:
        raise ValueError(f"{'n_rv' if 'n_rv' in options else 'profile'}: set by the study itself")
    first = check_inputs("ring", controller, min_rvs / RING_VEHICLES, seed, density=density, protocol="stability",
                         n_rv=min_rvs, **options)
    no_rv_law = _rv_controller(first, first.network) is None
    counts = [min_rvs] if no_rv_law else range(min_rvs, max_rvs + 1)
    study = StabilizationStudy(controller, density, seed, None, None, None, None)
    r = None
    for n in counts:
        r = evaluate("ring", controller, n / RING_VEHICLES, seed, density=density, protocol="stability", n_rv=n,
                     **options)
        m = r.metrics
        study.tried.append({"n_rv": n, "stable": m.stable, "time_to_stabilize_s": m.time_to_stabilize_s,
                            "stable_mean_speed": m.stable_mean_speed, "war": m.war,
                            "collisions": m.collisions, "wall_s": m.wall_s})
        if m.stable:
            study.min_rvs = n
            study.time_to_stabilize_s = m.time_to_stabilize_s
            study.stable_mean_speed = m.stable_mean_speed
            study.war = m.war
            break
    if out_dir is not None and r is not None:
        write_figures(r, Path(out_dir))
    return study

"""The phases of one evaluation run (docs/method.md §7) and the segments they return.

:func:`endurl.experiments.protocol.run.evaluate` runs them; a run is four phases over one
scenario (:class:`Phases`), each returning its segment:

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
:class:`endurl.experiments.protocol.request.EvaluationRequest`):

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
from collections.abc import Callable, Generator
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np

from endurl.drivers.base import RV_ACCEL_BOUND_MPS2
from endurl.drivers.perturbation import Perturber, StepOverride
from endurl.envs.scenario import Scenario
from endurl.experiments.protocol.request import EvaluationRequest
from endurl.metrics.stability import STABLE_RUN_STEPS, STABLE_SPEED_STD_MPS, first_stable_index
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

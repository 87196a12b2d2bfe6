"""Real-world perturbations of human drivers (docs/method.md §2.2): the profile, the sampler, the perturber.

A :class:`PerturbationProfile` holds the numbers of §2.2 (intensity range, exclusion band,
T_min/T_max, events per 6 minutes, network scale, vehicles per event). :func:`sample_events`
turns a profile and a window into a seeded schedule of events; :class:`Perturber` applies that
schedule in a running scenario (``rollout(..., override=perturber)``): at an event's start it
picks the event's HVs, and while the event lasts it replaces their IDM term by the event's
acceleration A (the scenario still adds the IDM noise).

Choices where the paper, as docs/method.md §2.2 gives it, is silent (written down here, tested
in tests/test_perturbation.py):

- The exclusion band is the open interval (−e, e) of intensities an event never has
  (``exclusion_band`` = e, default 0: the paper's default A ~ U[−3, 3]). A is uniform on
  ``[a_lo, a_hi]`` minus the band. The most common duration maps |A| linearly from
  ``[A_lo, A_hi] = [e, max(|a_lo|, |a_hi|)]`` onto [T_min, T_max]; with the defaults that is
  the paper's A_lo = 0, A_hi = 3.
- The event count is drawn per whole 6-minute part of the window (uniform on the integers
  ``frequency_lo..frequency_hi``, times ``network_scale``); a trailing part shorter than
  6 minutes gets that count scaled by its share of 6 minutes and rounded. Start steps are
  uniform on the steps of their part ("spread over the window").
- An HV already inside an event is not eligible for another one; when fewer eligible HVs than
  ``vehicles_per_event`` exist the event perturbs those there are (none: it is skipped and
  counted in ``Perturber.skipped``). An event still running at the window's end stops there.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Protocol

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from endurl.sim.networks import NETWORKS
from endurl.sim.session import HV, VehicleState

FREQUENCY_WINDOW_S = 360.0  # "for each 6-minute window" (docs/method.md §2.2)
BOTTLENECK_MIN_SPEED_MPS = 3.0  # eligible HVs in the bottleneck drive faster than this (docs/method.md §2.2)
NETWORK_SCALE = {"ring": 1, "bottleneck": 3}
VEHICLES_PER_EVENT = {"ring": 1, "bottleneck": 4}


@dataclass
class StepOverride:
    """HV accelerations that replace the IDM term this step (perturbation events, docs/method.md §2.2)."""

    vehicle_ids: list[str]
    accel_mps2: np.ndarray


class PerturbationProfile(BaseModel):
    """The numbers of docs/method.md §2.2, with its defaults (data profile of the paper, ring network).

    Accelerations in m/s², durations in s, frequencies in events per 6 minutes.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    a_lo: float = Field(-3.0, description="lowest intensity A (m/s²)")
    a_hi: float = Field(3.0, description="highest intensity A (m/s²)")
    exclusion_band: float = Field(0.0, ge=0.0, description="no event has |A| < this (m/s²)")
    T_min: float = Field(0.1, gt=0.0, description="shortest event duration (s)")
    T_max: float = Field(2.5, gt=0.0, description="longest event duration (s)")
    frequency_lo: int = Field(10, ge=0, description="fewest events per 6 minutes (before scale)")
    frequency_hi: int = Field(30, ge=0, description="most events per 6 minutes (before scale)")
    network_scale: int = Field(1, ge=1, description="event count multiplier (ring 1, bottleneck 3)")
    vehicles_per_event: int = Field(1, ge=1, description="HVs perturbed at once (ring 1, bottleneck 4)")

    @model_validator(mode="after")
    def _consistent(self) -> PerturbationProfile:
        for name in ("a_lo", "a_hi", "exclusion_band", "T_min", "T_max"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name}: must be finite, got {getattr(self, name)}")
        if not self.a_lo < self.a_hi:
            raise ValueError(f"a_lo: the intensity range [a_lo, a_hi] = [{self.a_lo}, {self.a_hi}] is empty "
                             "(a_lo must be below a_hi)")
        if self.intensity_measure() <= 0.0:
            raise ValueError(f"exclusion_band: the band (−{self.exclusion_band}, {self.exclusion_band}) covers the "
                             f"whole intensity range [{self.a_lo}, {self.a_hi}]")
        if self.T_min > self.T_max:
            raise ValueError(f"T_min: must not exceed T_max ({self.T_min} > {self.T_max})")
        if self.frequency_lo > self.frequency_hi:
            raise ValueError(f"frequency_lo: must not exceed frequency_hi ({self.frequency_lo} > {self.frequency_hi})")
        return self

    # -- the intensity set [a_lo, a_hi] \ (−e, e) ----------------------------------------------
    def intensity_pieces(self) -> list[tuple[float, float]]:
        """The allowed intensities as disjoint closed intervals (at most two)."""
        e = self.exclusion_band
        pieces = [(self.a_lo, min(self.a_hi, -e)), (max(self.a_lo, e), self.a_hi)] if e > 0 else [(self.a_lo, self.a_hi)]
        return [(lo, hi) for lo, hi in pieces if hi > lo]

    def intensity_measure(self) -> float:
        e = self.exclusion_band
        neg = max(0.0, min(self.a_hi, -e) - self.a_lo)
        pos = max(0.0, self.a_hi - max(self.a_lo, e))
        return neg + pos if e > 0 else self.a_hi - self.a_lo

    @property
    def abs_intensity_range(self) -> tuple[float, float]:
        """``[A_lo, A_hi]``, the |A| range the most common duration is mapped from (docs/method.md §2.2)."""
        return self.exclusion_band, max(abs(self.a_lo), abs(self.a_hi))

    # -- construction ----------------------------------------------------------------------------
    @classmethod
    def for_network(cls, network: Literal[NETWORKS], **overrides) -> PerturbationProfile:
        """The paper's defaults with the network's scale and vehicles per event (ring 1/1, bottleneck 3/4)."""
        if network not in NETWORK_SCALE:
            raise ValueError(f"network: unknown network {network!r} (ring or bottleneck)")
        values = {"network_scale": NETWORK_SCALE[network], "vehicles_per_event": VEHICLES_PER_EVENT[network]}
        return cls.from_dict({**values, **overrides}, source=f"{network} profile")

    @classmethod
    def from_dict(cls, data: object, source: str = "profile") -> PerturbationProfile:
        """Validate a mapping; errors are one ``ValueError`` line naming ``source`` and the field."""
        if not isinstance(data, dict):
            raise ValueError(f"{source}: a profile must be a mapping of field: value, got {type(data).__name__}")
        try:
            return cls(**data)
        except ValidationError as e:
            raise ValueError(f"{source}: {_first_error(e)}") from None

    @classmethod
    def from_yaml(cls, path: str | Path) -> PerturbationProfile:
        """Load with ``yaml.safe_load``; unknown keys and impossible values raise ``ValueError``."""
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as e:
            raise ValueError(f"profile: cannot read {path}: {e.strerror}") from None
        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise ValueError(f"profile: {path} is not valid YAML: {str(e).splitlines()[0]}") from None
        return cls.from_dict({} if data is None else data, source=f"profile {path}")

    def to_yaml(self, path: str | Path, comment: str | None = None) -> Path:
        """Write the profile as a flat YAML mapping (``comment`` lines become a header)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        header = "".join(f"# {line}\n" for line in (comment or "").splitlines())
        path.write_text(header + yaml.safe_dump(self.model_dump(), sort_keys=False))
        return path


def _first_error(e: ValidationError) -> str:
    err = e.errors()[0]
    loc = ".".join(str(p) for p in err["loc"])
    msg = err["msg"]
    if err["type"] == "extra_forbidden":
        return f"{loc}: unknown field (known: {', '.join(PerturbationProfile.model_fields)})"
    if err["type"] == "value_error":  # our own messages already start with the field's name
        return msg.removeprefix("Value error, ")
    return f"{loc}: {msg} (got {err.get('input')!r})"


# -- sampling (docs/method.md §2.2) --------------------------------------------------------------
@dataclass(frozen=True)
class PerturbationEvent:
    """One scheduled event: ``start_step`` relative to the window, ``steps`` ≥ 1, intensity A."""

    start_step: int
    steps: int
    accel_mps2: float
    duration_s: float  # the drawn duration before rounding to steps


def sample_event_count(profile: PerturbationProfile, rng: np.random.Generator) -> int:
    """Events of one 6-minute window: uniform on the integers frequency_lo..frequency_hi, × scale."""
    return int(rng.integers(profile.frequency_lo, profile.frequency_hi + 1)) * profile.network_scale


def sample_intensities(profile: PerturbationProfile, rng: np.random.Generator, n: int) -> np.ndarray:
    """A uniform on ``[a_lo, a_hi]`` outside the exclusion band (docs/method.md §2.2, intensity)."""
    pieces = profile.intensity_pieces()
    u = rng.uniform(0.0, profile.intensity_measure(), n)
    out = np.empty(n)
    offset = 0.0
    for k, (lo, hi) in enumerate(pieces):
        width = hi - lo
        here = (u >= offset) if k == len(pieces) - 1 else (u >= offset) & (u < offset + width)
        out[here] = lo + (u[here] - offset)
        offset += width
    return out


def duration_mode_s(profile: PerturbationProfile, abs_accel: np.ndarray | float) -> np.ndarray:
    """T̂ = T_min + (|A| − A_lo)/(A_hi − A_lo) · (T_max − T_min), clipped to [T_min, T_max]."""
    a_lo, a_hi = profile.abs_intensity_range
    share = np.clip((np.abs(np.asarray(abs_accel, dtype=float)) - a_lo) / (a_hi - a_lo), 0.0, 1.0)
    return profile.T_min + share * (profile.T_max - profile.T_min)


def sample_durations_s(profile: PerturbationProfile, accel: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Durations from the triangular density on [T_min, T_max] with mode T̂(|A|) (docs/method.md §2.2)."""
    accel = np.asarray(accel, dtype=float)
    if profile.T_min == profile.T_max:
        return np.full(accel.shape, profile.T_min)
    return rng.triangular(profile.T_min, duration_mode_s(profile, accel), profile.T_max)


def duration_steps(duration_s: np.ndarray, dt: float) -> np.ndarray:
    """Durations rounded to whole simulation steps, at least one."""
    return np.maximum(1, np.rint(np.asarray(duration_s) / dt)).astype(np.int64)


def sample_events(profile: PerturbationProfile, window_steps: int, dt: float,
                  rng: np.random.Generator) -> list[PerturbationEvent]:
    """The seeded schedule of one window (docs/method.md §2.2): count, start, intensity, duration per event."""
    if window_steps < 0:
        raise ValueError(f"window_steps: must not be negative, got {window_steps}")
    if not dt > 0:
        raise ValueError(f"dt: must be positive, got {dt}")
    part_steps = max(1, int(round(FREQUENCY_WINDOW_S / dt)))
    starts: list[np.ndarray] = []
    for part_start in range(0, window_steps, part_steps):
        steps_here = min(part_steps, window_steps - part_start)
        count = sample_event_count(profile, rng)
        if steps_here < part_steps:
            count = int(round(count * steps_here / part_steps))
        starts.append(np.sort(rng.integers(part_start, part_start + steps_here, count)))
    start = np.concatenate(starts) if starts else np.zeros(0, dtype=np.int64)
    accel = sample_intensities(profile, rng, len(start))
    duration = sample_durations_s(profile, accel, rng)
    steps = duration_steps(duration, dt)
    return [PerturbationEvent(int(s), int(k), float(a), float(d)) for s, k, a, d in zip(start, steps, accel, duration)]


# -- applying a schedule in a scenario --------------------------------------------------------------
class _ScenarioView(Protocol):
    """What the perturber reads of a running scenario (``endurl.envs.scenario.Scenario``)."""

    state: VehicleState
    is_ring: bool


def eligible_hvs(state: VehicleState, min_speed_mps: float, busy: set[str] = frozenset()) -> list[str]:
    """HVs that may start an event: kind HV, with a leader, faster than ``min_speed_mps``, not busy."""
    ok = (state.kind == HV) & (state.leader >= 0) & (state.speed_mps > min_speed_mps)
    return [state.ids[i] for i in np.flatnonzero(ok) if state.ids[i] not in busy]


class Perturber:
    """Applies the seeded schedule of one window; usable as ``rollout(..., override=perturber)``.

    ``window_start_step`` and ``__call__``'s ``step`` count rollout steps; ``applied`` lists one
    dict per perturbed vehicle (``vehicle_id``, ``start_step`` in rollout steps, ``steps``,
    ``accel``, ``event`` = index in ``events``), ``skipped`` the events that found no eligible HV.
    """

    def __init__(self, profile: PerturbationProfile, window_start_step: int, window_steps: int,
                 dt: float, seed: int) -> None:
        if window_start_step < 0:
            raise ValueError(f"window_start_step: must not be negative, got {window_start_step}")
        self.profile = profile
        self.window_start_step = int(window_start_step)
        self.window_steps = int(window_steps)
        self.dt = dt
        self.seed = seed
        schedule_seq, choice_seq = np.random.SeedSequence([seed, 0x5E24]).spawn(2)
        self.events = sample_events(profile, self.window_steps, dt, np.random.default_rng(schedule_seq))
        self._choice_rng = np.random.default_rng(choice_seq)
        self._next = 0
        self._active: dict[str, tuple[int, float]] = {}  # vehicle id → (last step, accel)
        self.applied: list[dict] = []
        self.skipped: list[int] = []

    @property
    def window_end_step(self) -> int:
        return self.window_start_step + self.window_steps

    def __call__(self, step: int, scenario: _ScenarioView) -> StepOverride | None:
        if not self.window_start_step <= step < self.window_end_step:
            return None
        rel = step - self.window_start_step
        self._active = {v: ea for v, ea in self._active.items() if ea[0] >= step}
        while self._next < len(self.events) and self.events[self._next].start_step <= rel:
            self._start(self._next, step, scenario)
            self._next += 1
        if not self._active:
            return None
        ids = list(self._active)
        return StepOverride(vehicle_ids=ids, accel_mps2=np.array([self._active[v][1] for v in ids]))

    def _start(self, index: int, step: int, scenario: _ScenarioView) -> None:
        event = self.events[index]
        min_speed = 0.0 if scenario.is_ring else BOTTLENECK_MIN_SPEED_MPS
        pool = eligible_hvs(scenario.state, min_speed, set(self._active))
        if not pool:
            self.skipped.append(index)
            return
        k = min(self.profile.vehicles_per_event, len(pool))
        chosen = self._choice_rng.choice(len(pool), size=k, replace=False)
        steps = min(event.steps, self.window_end_step - step)
        for i in sorted(chosen.tolist()):
            vid = pool[i]
            self._active[vid] = (step + steps - 1, event.accel_mps2)
            self.applied.append({"vehicle_id": vid, "start_step": step, "steps": steps,
                                 "accel": event.accel_mps2, "event": index})

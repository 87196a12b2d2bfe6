"""One run of a scenario: warm-up, take-over and perturbations (docs/method.md §1.1, §1.2, §2.2).

:class:`Episode` steps a reset :class:`endurl.envs.scenario.Scenario`: before the take-over step
every vehicle, RVs too, drives the IDM + noise; from it on the caller commands the RVs. A
perturbation ``override(step, scenario)`` (e.g. :class:`endurl.drivers.perturbation.Perturber`)
may replace HV accelerations at any step; steps are counted from the reset. The evaluation's
:func:`endurl.envs.rollout.rollout` and the training envs' :class:`EpisodeRun` both step through it.
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np

from endurl.drivers.perturbation import PerturbationProfile, Perturber
from endurl.envs.scenario import Scenario, StepOverride
from endurl.sim.session import VehicleState

Override = Callable[[int, Scenario], StepOverride | None]


def check_steps(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name}: must be an integer ≥ {minimum}, got {value!r}")
    return int(value)


class Episode:
    """Steps of a reset ``scenario``: all IDM before ``takeover_step``, then the caller's RV
    accelerations; ``override`` perturbs HVs; truncated ``horizon_steps`` after the take-over."""

    def __init__(self, scenario: Scenario, takeover_step: int = 0, override: Override | None = None,
                 horizon_steps: int | None = None) -> None:
        self.scenario = scenario
        self.takeover_step = takeover_step
        self.override = override
        self.horizon_steps = horizon_steps
        self.step_index = 0  # steps since the reset

    @property
    def controlled(self) -> bool:
        """Whether the RVs are commanded from this step on (the take-over has come)."""
        return self.step_index >= self.takeover_step

    @property
    def t(self) -> int:
        """Steps since the take-over."""
        return self.step_index - self.takeover_step

    @property
    def truncated(self) -> bool:
        return self.horizon_steps is not None and self.t >= self.horizon_steps

    def step(self, rv_accel: np.ndarray | None = None) -> VehicleState:
        """One step; ``rv_accel`` aligned with the RVs of the current state (None: their IDM)."""
        override = self.override(self.step_index, self.scenario) if self.override is not None else None
        state = self.scenario.step(rv_accel, override)
        self.step_index += 1
        return state

    def warm_up(self) -> VehicleState:
        """Step all IDM up to the take-over; returns the state there."""
        while not self.controlled:
            self.step()
        return self.scenario.state


class EpisodeRun:
    """A training env's simulation: SUMO starts at the first reset (lazily), each reset restarts
    it with the episode's seed and warms up; ``profile`` perturbs the HVs over the horizon."""

    def __init__(self, network, penetration: float, warmup_steps: int, horizon_steps: int,
                 profile: PerturbationProfile | None = None) -> None:
        self.network = network
        self.penetration = penetration
        self.warmup_steps = check_steps("warmup_steps", warmup_steps, 0)
        self.horizon_steps = check_steps("horizon_steps", horizon_steps, 1)
        self.profile = profile
        self.perturber: Perturber | None = None
        self.scenario: Scenario | None = None
        self.episode: Episode | None = None

    @property
    def state(self) -> VehicleState:
        return self.scenario.state

    @property
    def t(self) -> int:
        """Steps since the take-over."""
        return self.episode.t if self.episode is not None else 0

    def reset(self, seed: int) -> VehicleState:
        """Restart with ``seed`` and run the all-IDM warm-up; returns the state after it."""
        if self.scenario is None:
            self.scenario = Scenario(self.network, self.penetration, seed=seed)
        self.scenario.reset(seed)
        # perturbation events over the whole horizon after the warm-up, seeded by the episode
        self.perturber = (Perturber(self.profile, self.warmup_steps, self.horizon_steps, self.scenario.dt, seed)
                          if self.profile is not None else None)
        self.episode = Episode(self.scenario, self.warmup_steps, self.perturber, self.horizon_steps)
        return self.episode.warm_up()

    def step(self, rv_accel: np.ndarray) -> VehicleState:
        """One step with the RVs' accelerations (aligned with the RVs of the current state)."""
        return self.episode.step(rv_accel)

    @property
    def truncated(self) -> bool:
        return self.episode.truncated

    def episode_info(self) -> dict:
        return {"collisions": self.scenario.collisions, "overrides": self.scenario.overrides}

    def close(self) -> None:
        if self.scenario is not None:
            self.scenario.close()
            self.scenario = None

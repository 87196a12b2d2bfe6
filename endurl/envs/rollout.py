"""Run a scenario for a number of steps with a classic RV controller and record it."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import pandas as pd

from endurl.drivers.base import RVController
from endurl.envs.scenario import Scenario, StepOverride
from endurl.sim.trajectory import TrajectoryRecorder


@dataclass
class RolloutResult:
    trajectory: pd.DataFrame
    collisions: int
    overrides: int
    steps: int


def rollout(
    scenario: Scenario,
    steps: int,
    controller: RVController | None = None,
    takeover_step: int = 0,
    record_from: int = 0,
    override: Callable[[int, Scenario], StepOverride | None] | None = None,
    progress: Callable[[int], None] | None = None,
    stop: Callable[[int, Scenario], bool] | None = None,
) -> RolloutResult:
    """Step an already reset ``scenario`` ``steps`` times.

    RVs drive as IDM HVs before ``takeover_step`` and by ``controller`` after (docs/method.md §1.1);
    ``override(step, scenario)`` may replace HV accelerations (perturbations, docs/method.md §2.2).
    Steps before ``record_from`` are not recorded. ``stop(step, scenario)``, called after each
    step, ends the rollout early when it returns True.
    """
    rec = TrajectoryRecorder(scenario.dt)
    if controller is not None:
        controller.reset()
    done = 0
    for k in range(steps):
        scenario.session.read_fuel = k >= record_from
        rv_accel = None
        if controller is not None and k >= takeover_step:
            rv = scenario.rv_inputs()
            if rv.n:
                rv_accel = controller.accelerations(rv)
        state = scenario.step(rv_accel, override(k, scenario) if override else None)
        if k >= record_from:
            rec.record(k, state)
        if progress is not None:
            progress(k)
        done = k + 1
        if stop is not None and stop(k, scenario):
            break
    return RolloutResult(rec.frame(), scenario.collisions, scenario.overrides, done)

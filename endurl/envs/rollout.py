"""Run a scenario for a number of steps with an RV controller and record it: the evaluation's
episode (:class:`endurl.envs.episode.Episode`: warm-up, take-over, perturbations)."""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import pandas as pd

from endurl.drivers.base import RVController
from endurl.envs.episode import Episode, Override
from endurl.envs.scenario import Scenario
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
    override: Override | None = None,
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
    episode = Episode(scenario, takeover_step, override)
    done = 0
    for k in range(steps):
        scenario.session.read_fuel = k >= record_from
        rv_accel = None
        if controller is not None and episode.controlled:
            rv = scenario.rv_inputs()
            if rv.n:
                rv_accel = controller.accelerations(rv)
        state = episode.step(rv_accel)
        if k >= record_from:
            rec.record(k, state)
        if progress is not None:
            progress(k)
        done = k + 1
        if stop is not None and stop(k, scenario):
            break
    return RolloutResult(rec.frame(), scenario.collisions, scenario.overrides, done)

"""One evaluation run (docs/method.md §7): :func:`evaluate` runs an
:class:`endurl.experiments.protocol.request.EvaluationRequest` through its phases
(:mod:`.phases`) and measures it (:mod:`.measures`); :func:`run_steps` is a plain run of a
number of steps (``jobs/simulate.py`` without ``--protocol``)."""
from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from endurl.drivers.base import RVController
from endurl.drivers.perturbation import PerturbationProfile, Perturber
from endurl.envs.rollout import rollout
from endurl.envs.scenario import Scenario
from endurl.experiments.protocol.controllers import make_controller, ring_rv_layout
from endurl.experiments.protocol.measures import RunMetrics, WindowMetrics
from endurl.experiments.protocol.phases import PhaseDriver, Phases, Segments
from endurl.experiments.protocol.request import EvaluationRequest
from endurl.metrics.traffic import window
from endurl.sim.networks import BottleneckNetwork, RingNetwork


@dataclass
class EvalResult:
    """One evaluation run: what was asked, its metrics, the phases' segments and the trajectory."""

    request: EvaluationRequest
    metrics: RunMetrics
    segments: Segments
    trajectory: pd.DataFrame
    vehicle_types: dict[str, dict] = field(default_factory=dict)
    figures: dict[str, Path] = field(default_factory=dict)
    # seconds of each part of the run: setup (the RV controller, e.g. loading a policy), simulation
    # (SUMO and the controllers, the metrics' ``wall_s``), metrics, figures (jobs/bench.py --evaluation)
    timings: dict[str, float] = field(default_factory=dict)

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


def _rv_controller(request: EvaluationRequest, network: RingNetwork | BottleneckNetwork):
    return make_controller(request.controller, request.env, network, **request.controller_options)


def check_inputs(env: str, controller: str, penetration: float, seed: int, density: float | None = None,
                 inflow: float | None = None, protocol: str = "perturbed", **options) -> EvaluationRequest:
    """Validate an :func:`evaluate` call without running it (``ValueError`` naming the field); its request."""
    request = EvaluationRequest.of(env, controller, penetration, seed, density, inflow, protocol, **options)
    _rv_controller(request, request.network)
    return request


def evaluate(env: str | EvaluationRequest, controller: str | None = None, penetration: float | None = None,
             seed: int | None = None, density: float | None = None, inflow: float | None = None,
             protocol: str = "perturbed", out_dir: Path | None = None, sumo_args: tuple[str, ...] = (),
             figures: bool = True, **options) -> EvalResult:
    """Run one cell of the paper's tables under the protocol of docs/method.md §7 and measure its §6.

    ``env``: the cell's request (an :class:`EvaluationRequest`, validated when it was built: a
    sweep's evaluation trial carries one), or its environment, with the rest of the cell as the
    other arguments. The options are the request's: the protocol's (``n_rv``, ``ring_length_m``,
    ``profile``, ``warmup_steps``, ``fill_steps``, ``window_s``, ``stabilization_horizon_s``,
    ``response_s``, ``hold_s``, ``record_from_step``), and any other goes to the controller's
    factory (e.g. a learned policy's checkpoint) and is an error there if unknown. All inputs are
    validated (``ValueError`` naming the field) before SUMO starts. The run's figures go to
    ``out_dir`` unless ``figures`` is false.
    """
    if isinstance(env, EvaluationRequest):
        given = (controller, penetration, seed, density, inflow)
        if any(v is not None for v in given) or protocol != "perturbed" or options:
            raise TypeError("evaluate: a request is the whole cell; give the other arguments to EvaluationRequest")
        request = env
    else:
        request = EvaluationRequest.of(env, controller, penetration, seed, density, inflow, protocol, **options)
    t_setup = time.perf_counter()
    network = request.network
    rv_controller = _rv_controller(request, network)
    layout = ring_rv_layout(request.controller) if request.env == "ring" else "platoon"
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
    t_metrics = time.perf_counter()
    if out_dir is not None and figures:
        result.figures = write_figures(result, Path(out_dir))
    result.timings = {"setup_s": t0 - t_setup, "simulation_s": wall, "metrics_s": t_metrics - t0 - wall,
                      "figures_s": time.perf_counter() - t_metrics}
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


# -- a plain run of a number of steps ------------------------------------------------------------
@dataclass
class PlainRun:
    """``steps`` of one scenario without the protocol's phases: its trajectory, the rows of the
    last ``window_steps`` (``window``) and their metrics, SUMO's collision and override counts,
    the perturbations applied (``perturber``), the vehicle types and the wall time."""

    trajectory: pd.DataFrame
    window: pd.DataFrame
    metrics: WindowMetrics
    collisions: int
    overrides: int
    perturber: Perturber | None
    vehicle_types: dict[str, dict]
    wall_s: float


def run_steps(network: RingNetwork | BottleneckNetwork, controller: str, rv_controller: RVController | None,
              penetration: float, seed: int, steps: int, takeover_step: int, window_steps: int,
              profile: PerturbationProfile | None = None, sumo_args: tuple[str, ...] = (),
              progress: Callable[[int, Scenario], None] | None = None) -> PlainRun:
    """Run ``steps`` steps: every vehicle on the IDM + noise until ``takeover_step``, then the RVs
    on ``rv_controller`` (``controller``'s, made by :func:`make_controller`); with ``profile``,
    real-world perturbations of the HVs over the last ``window_steps`` steps (docs/method.md §2.2),
    the window the metrics are measured over (:class:`WindowMetrics`)."""
    perturber = None
    if profile is not None:
        start = max(0, steps - window_steps)
        perturber = Perturber(profile, start, steps - start, network.step_length_s, seed=seed)
    t0 = time.perf_counter()
    with Scenario(network, penetration, seed=seed, sumo_args=sumo_args) as scenario:
        vehicle_types = scenario.session.vehicle_types()
        run = rollout(scenario, steps, rv_controller, takeover_step=takeover_step, override=perturber,
                      progress=None if progress is None else lambda k: progress(k, scenario))
    wall = time.perf_counter() - t0
    last = window(run.trajectory, window_steps)
    return PlainRun(run.trajectory, last, WindowMetrics.of(last, network, controller, seed), run.collisions,
                    run.overrides, perturber, vehicle_types, wall)

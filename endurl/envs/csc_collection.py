"""CSC training data from a real simulation (docs/method.md §4): every vehicle observes its zone.

This sits in ``envs`` because it steps the simulation core (:class:`Scenario`); the labelling,
windowing and balancing it relies on are pure functions of ``endurl.csc.dataset``.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from endurl.csc.dataset import HORIZON_STEPS, make_network, run_id_for, samples_frame
from endurl.csc.observation import zone_observations
from endurl.envs.scenario import Scenario


def collect_run(env: str, density_or_inflow: float, seed: int, steps: int, *, record_from: int = 0,
                observer_stride: int = 1, horizon: int = HORIZON_STEPS, run_id: str | None = None) -> pd.DataFrame:
    """Samples of one real simulation in this process (libsumo: one per process).

    All vehicles drive IDM + noise (docs/method.md §2.1) for ``steps`` steps from SUMO's start (the ring
    from rest, uniformly spread: the start-up, the free flow and the waves are all in the data);
    every vehicle is an observer from step ``record_from`` on. Only every ``observer_stride``-th
    step becomes a sample (the labels still use every step). Columns: :data:`SAMPLE_COLUMNS`.
    """
    if steps <= horizon:
        raise ValueError(f"steps: must exceed the horizon ({horizon}), got {steps}")
    if not (0 <= record_from < steps - horizon):
        raise ValueError(f"record_from: must be in [0, {steps - horizon}), got {record_from}")
    if observer_stride < 1:
        raise ValueError(f"observer_stride: must be at least 1, got {observer_stride}")
    network = make_network(env, density_or_inflow)
    ring_length = network.length_m if env == "ring" else None
    run_id = run_id or run_id_for(env, density_or_inflow, seed)
    codes: dict[str, int] = {}
    chunks = []
    with Scenario(network, 0.0, seed=seed) as scenario:
        for k in range(steps):
            state = scenario.step()
            if k < record_from or state.n == 0:
                continue
            obs = zone_observations(state, np.arange(state.n), ring_length)
            code = np.fromiter((codes.setdefault(v, len(codes)) for v in state.ids), np.int64, state.n)
            chunks.append((k, code, obs))
    return samples_frame(chunks, list(codes), env, density_or_inflow, seed, run_id, horizon, observer_stride)

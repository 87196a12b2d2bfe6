"""Per-step cost of the CSC at run time (docs/method.md §4: it runs for every RV every step)."""
from __future__ import annotations

import time

import numpy as np

from endurl.sim.session import HV, RV, VehicleState


def _ring_state(n_rv: int, seed: int = 0) -> tuple[VehicleState, np.ndarray, float]:
    """A 22-car (or larger) single-lane ring state with ``n_rv`` RVs, ring-like spacing."""
    n = max(22, n_rv)
    length = n * 11.8
    rng = np.random.default_rng(seed)
    x = np.sort((np.arange(n) * length / n + rng.uniform(-2, 2, n)) % length)
    leader = (np.arange(n) + 1) % n
    gap = (x[leader] - x) % length - 5.0
    kind = np.full(n, HV, dtype=np.int8)
    kind[:n_rv] = RV
    ids = [f"v{i}" for i in range(n)]
    follower = (np.arange(n) - 1) % n
    state = VehicleState(
        time_s=0.0, ids=ids, kind=kind, x_m=x, lane=np.zeros(n, dtype=np.int64),
        speed_mps=rng.uniform(0, 8, n), accel_mps2=np.zeros(n), leader=leader, gap_m=gap,
        follower=follower, follower_gap_m=gap[follower], fuel_mg_per_s=np.zeros(n),
        index={v: i for i, v in enumerate(ids)},
    )
    return state, np.flatnonzero(kind == RV), length


def bench_csc_inference(n_rv: int, classifier=None, steps: int = 2000) -> float:
    """µs per RV-step of the CSC at run time: zone observation + classification of ``n_rv``
    RVs in one vectorised call per step, torch on one thread (an untrained net unless a
    ``CongestionStageClassifier`` is given; the cost does not depend on the weights)."""
    if n_rv < 1:
        raise ValueError(f"n_rv: must be at least 1, got {n_rv}")
    if steps < 1:
        raise ValueError(f"steps: must be at least 1, got {steps}")
    from endurl.csc.model import CongestionStageClassifier, CSCNet

    clf = classifier or CongestionStageClassifier(CSCNet(), num_threads=1)
    state, rv, length = _ring_state(n_rv)
    for _ in range(min(200, steps)):  # warm-up
        clf.predict_state(state, rv, length)
    t0 = time.perf_counter()
    for _ in range(steps):
        clf.predict_state(state, rv, length)
    return (time.perf_counter() - t0) / steps / n_rv * 1e6

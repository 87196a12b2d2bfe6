"""Stability metrics of docs/method.md §6: stabilisation (Table I), controller acceleration variation
(CAV) and the wave attenuation ratio (WAR), from the trajectory table.

Standard deviations follow the reference evaluation code: across vehicles with Bessel's
correction (ddof = 1) for stabilisation, and per RV over time with ddof = 1 for CAV.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

STABLE_SPEED_STD_MPS = 0.2  # docs/method.md §6: the IDM noise level
STABLE_RUN_STEPS = 100  # docs/method.md §6: consecutive steps at or below the threshold
# docs/method.md §6.3: a ring whose mean speed is below this has been stopped, not stabilised
# (a halted ring has no speed spread and would pass the rule above)
HALTED_RING_SPEED_MPS = 1.0


def speed_std_per_step(traj: pd.DataFrame) -> pd.Series:
    """Standard deviation of speeds across vehicles at each step (ddof = 1), indexed by step."""
    return traj.groupby("step")["speed_mps"].std(ddof=1)


def first_stable_index(speed_std, threshold: float = STABLE_SPEED_STD_MPS,
                       run_steps: int = STABLE_RUN_STEPS) -> int | None:
    """Index of the first of ``run_steps`` consecutive values ``≤ threshold`` (None if none)."""
    below = np.asarray(speed_std, dtype=float) <= threshold
    if run_steps < 1:
        raise ValueError(f"run_steps: must be at least 1, got {run_steps}")
    if len(below) < run_steps:
        return None
    csum = np.concatenate([[0], np.cumsum(below)])
    full = np.flatnonzero(csum[run_steps:] - csum[:-run_steps] == run_steps)
    return int(full[0]) if len(full) else None


@dataclass(frozen=True)
class Stabilization:
    """Outcome of :func:`stabilization`; times in s after the RVs took over."""

    stable: bool
    stable_step: int | None
    time_to_stabilize_s: float | None
    mean_speed_once_stable: float | None


def stabilization(traj: pd.DataFrame, takeover_step: int, dt: float, horizon_steps: int | None = None,
                  until_step: int | None = None, threshold: float = STABLE_SPEED_STD_MPS,
                  run_steps: int = STABLE_RUN_STEPS) -> Stabilization:
    """Traffic is stable from the first step of the first run of ``run_steps`` steps whose
    speed spread across vehicles is ``≤ threshold``, searched from ``takeover_step`` over
    ``horizon_steps`` (docs/method.md §6). The mean speed once stable is the mean over steps (of the mean
    across vehicles) from that step up to ``until_step`` (exclusive; default: the table's end).
    The time to stabilise is ``(stable_step − takeover_step)·dt``.
    """
    std = speed_std_per_step(traj)
    std = std[std.index >= takeover_step]
    if horizon_steps is not None:
        std = std[std.index < takeover_step + horizon_steps]
    i = first_stable_index(std.to_numpy(), threshold, run_steps)
    if i is None:
        return Stabilization(False, None, None, None)
    stable_step = int(std.index[i])
    keep = traj["step"] >= stable_step
    if until_step is not None:
        keep &= traj["step"] < until_step
    after = traj[keep]
    mean_speed = float(after.groupby("step")["speed_mps"].mean().mean())
    return Stabilization(True, stable_step, round((stable_step - takeover_step) * dt, 9), mean_speed)


def controller_acceleration_variation(traj: pd.DataFrame, vehicle_id: str | None = None) -> float:
    """CAV: standard deviation over time of each RV's acceleration (ddof = 1); the worst
    (largest) RV is reported (docs/method.md §6.3), in m/s². With ``vehicle_id``, that one
    vehicle's (the IDM baseline's, :func:`cav_vehicle`). Rows without an acceleration are skipped."""
    rows = traj[traj["vehicle_id"] == vehicle_id] if vehicle_id is not None else traj[traj["kind"] == "rv"]
    per_vehicle = rows.groupby("vehicle_id")["accel_mps2"].std(ddof=1).dropna()
    return float(per_vehicle.max()) if len(per_vehicle) else float("nan")


def cav_vehicle(traj: pd.DataFrame, seed: int) -> str | None:
    """The IDM baseline's CAV vehicle, "a single randomly selected vehicle" (the paper), drawn
    by ``seed`` among the vehicles seen for at least half of the table's steps (the whole
    window on the ring; in the bottleneck vehicles come and go)."""
    steps = traj.groupby("vehicle_id")["step"].nunique()
    if steps.empty:
        return None
    candidates = sorted(steps.index[steps >= 0.5 * traj["step"].nunique()]) or sorted(steps.index)
    return str(candidates[np.random.default_rng(seed).integers(len(candidates))])


def speed_drop(traj: pd.DataFrame, vehicle_id: str, start_step: int, end_step: int) -> float | None:
    """Speed drop ``max − min`` of one vehicle over steps ``[start_step, end_step)`` (None if absent)."""
    rows = traj[(traj["vehicle_id"] == vehicle_id) & (traj["step"] >= start_step) & (traj["step"] < end_step)]
    if rows.empty:
        return None
    return float(rows["speed_mps"].max() - rows["speed_mps"].min())


def wave_attenuation_ratio(traj: pd.DataFrame, lead_hv: str | None, follow_hv: str | None,
                           start_step: int, end_step: int) -> float | None:
    """WAR ``1 − Δv_follow / Δv_lead`` over the response window ``[start_step, end_step)``
    of the standard perturbation (docs/method.md §6): ``lead_hv`` is the HV just ahead of the RV(s) that
    was perturbed, ``follow_hv`` the HV just behind them. None when either is missing (e.g. an
    RV without a follower) or the lead HV's speed did not drop.
    """
    if lead_hv is None or follow_hv is None:
        return None
    lead = speed_drop(traj, lead_hv, start_step, end_step)
    follow = speed_drop(traj, follow_hv, start_step, end_step)
    if lead is None or follow is None or lead <= 0:
        return None
    return 1.0 - follow / lead

"""Traffic-level measures of a trajectory table (docs/method.md §6): speeds and throughput."""
from __future__ import annotations

import pandas as pd


def window(traj: pd.DataFrame, last_steps: int) -> pd.DataFrame:
    """Rows of the last ``last_steps`` recorded steps."""
    steps = traj["step"].unique()
    return traj[traj["step"].isin(steps[-last_steps:])] if len(steps) else traj


def mean_speed(traj: pd.DataFrame) -> float:
    """Mean over steps of the mean speed across vehicles (m/s)."""
    return float(traj.groupby("step")["speed_mps"].mean().mean())


def speed_std_across_vehicles(traj: pd.DataFrame) -> float:
    """Standard deviation of speeds across vehicles, averaged over steps (m/s)."""
    return float(traj.groupby("step")["speed_mps"].std(ddof=0).mean())


def ring_throughput_veh_per_h(traj: pd.DataFrame, ring_length_m: float, dt: float, point_m: float = 0.0) -> float:
    """Vehicles passing the fixed point ``point_m`` per hour (docs/method.md §6, ring)."""
    t = traj.sort_values(["vehicle_id", "step"])
    rel = (t["x_m"] - point_m) % ring_length_m
    prev = rel.groupby(t["vehicle_id"]).shift()
    same_vehicle_next_step = t["step"].groupby(t["vehicle_id"]).diff() == 1
    passes = int(((rel < prev - ring_length_m / 2) & same_vehicle_next_step).sum())
    hours = traj["step"].nunique() * dt / 3600.0
    return passes / hours if hours > 0 else 0.0


def exit_throughput_veh_per_h(traj: pd.DataFrame, dt: float) -> float:
    """Vehicles leaving the road per hour (docs/method.md §6, bottleneck).

    A vehicle has left within the table when its last row is before the table's last step
    (the road has one exit, so disappearing means leaving at its end).
    """
    last_step = traj["step"].max()
    last_seen = traj.groupby("vehicle_id")["step"].max()
    left = int((last_seen < last_step).sum())
    hours = traj["step"].nunique() * dt / 3600.0
    return left / hours if hours > 0 else 0.0

"""Per-trajectory kinematics (docs/method.md §2.3): a common time grid, lanes, smoothed speeds, accelerations.

Every trajectory is put on one time grid (``k / sample_hz`` s, linear interpolation between
its own samples) so that vehicles can be matched to leaders at the same instant. Speeds are the
Savitzky–Golay derivative of the position along the direction of travel; accelerations the
Savitzky–Golay derivative of those smoothed speeds (scipy.signal.savgol_filter, polynomial
order 2, window ``smoothing_s``, 1 s by default). Never a plain second difference: white position
noise of σ becomes σ·√6·hz² of acceleration noise (1.5 cm at 25 Hz: 23 m/s²); the two 1-s fits
leave 0.02 m/s² of it, at the price of resolving events only down to ≈ 0.9 s (docs/perturbations.md).
"""
from __future__ import annotations

import numpy as np
from scipy.signal import savgol_filter

from endurl.realworld.i24 import Trajectory

POLYORDER = 2


def grid_steps(timestamp_s: np.ndarray, sample_hz: float) -> np.ndarray:
    """Indices ``k`` of the grid instants ``k / sample_hz`` inside the trajectory's time span."""
    lo = int(np.ceil(timestamp_s[0] * sample_hz - 1e-6))
    hi = int(np.floor(timestamp_s[-1] * sample_hz + 1e-6))
    return np.arange(lo, hi + 1, dtype=np.int64)


def savgol_window(smoothing_s: float, sample_hz: float) -> int:
    """The odd number of samples closest to ``smoothing_s`` (at least polynomial order + 2)."""
    n = int(round(smoothing_s * sample_hz))
    n += 1 - n % 2
    return max(n, POLYORDER + 1 + (POLYORDER + 1) % 2)


def smoothed_speed_accel(s_m: np.ndarray, sample_hz: float, smoothing_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Speed (m/s) from the smoothed derivative of position; acceleration (m/s²) from smoothed speed
    (docs/method.md §2.3)."""
    w = savgol_window(smoothing_s, sample_hz)
    dt = 1.0 / sample_hz
    speed = savgol_filter(s_m, w, POLYORDER, deriv=1, delta=dt)
    accel = savgol_filter(speed, w, POLYORDER, deriv=1, delta=dt)
    return speed, accel


def lane_index(y_m: np.ndarray, lane_width_m: float, lane_origin_m: float = 0.0) -> np.ndarray:
    """Lane of each lateral position: the band ``⌊(y − origin)/width⌋`` it falls in."""
    return np.floor((np.asarray(y_m) - lane_origin_m) / lane_width_m).astype(np.int64)


def trajectory_samples(traj: Trajectory, sample_hz: float, smoothing_s: float, lane_width_m: float,
                       lane_origin_m: float = 0.0) -> dict[str, np.ndarray] | None:
    """Grid samples of one trajectory: ``k``, ``s_m``, ``lane``, ``speed``, ``accel`` (None if too short)."""
    k = grid_steps(traj.timestamp_s, sample_hz)
    if len(k) < savgol_window(smoothing_s, sample_hz):
        return None
    t = k / sample_hz
    s = np.interp(t, traj.timestamp_s, traj.s_m)
    y = np.interp(t, traj.timestamp_s, traj.y_m)
    speed, accel = smoothed_speed_accel(s, sample_hz, smoothing_s)
    return {"k": k, "s_m": s, "lane": lane_index(y, lane_width_m, lane_origin_m), "speed": speed, "accel": accel}

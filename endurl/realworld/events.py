"""Perturbation events in car-following accelerations (SPEC §2.3).

An event is a contiguous run of samples of one vehicle whose acceleration keeps the same sign
beyond ``±threshold``. Its duration is the run's length in samples / sample rate; its intensity
the run's peak (the signed largest |a|): the sampler of §2.2 applies A flat over the whole
duration, and the peak is the flat level of such an event once smoothing has rounded its edges
(the run's mean, which the ramps pull towards the threshold, is kept as ``mean_mps2``). Runs that
touch the start or end of a contiguous stretch of samples are cut by the stretch, not by the
driver, and are left out.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

EVENT_COLUMNS = ["vehicle", "start_k", "samples", "duration_s", "intensity_mps2", "mean_mps2"]


def segment_events(vehicle: np.ndarray, k: np.ndarray, accel: np.ndarray, threshold_mps2: float,
                   sample_hz: float) -> pd.DataFrame:
    """Events of samples sorted by (vehicle, k); a gap in ``k`` ends a stretch.

    Returns one row per event: ``vehicle``, ``start_k`` (grid index of its first sample),
    ``samples``, ``duration_s``, ``intensity_mps2`` (peak: largest |a|, signed) and ``mean_mps2``.
    """
    vehicle, k, accel = np.asarray(vehicle), np.asarray(k), np.asarray(accel, dtype=float)
    n = len(k)
    if n == 0:
        return pd.DataFrame({c: [] for c in EVENT_COLUMNS})
    new_stretch = np.ones(n, dtype=bool)
    new_stretch[1:] = (vehicle[1:] != vehicle[:-1]) | (np.diff(k) != 1)
    end_stretch = np.ones(n, dtype=bool)
    end_stretch[:-1] = new_stretch[1:]
    sign = np.where(accel > threshold_mps2, 1, np.where(accel < -threshold_mps2, -1, 0))
    new_run = new_stretch.copy()
    new_run[1:] |= sign[1:] != sign[:-1]
    run = np.cumsum(new_run) - 1
    first = np.flatnonzero(new_run)
    last = np.append(first[1:] - 1, n - 1)
    keep = (sign[first] != 0) & ~new_stretch[first] & ~end_stretch[last]
    # runs touching a stretch's start/end are censored
    first, last = first[keep], last[keep]
    samples = last - first + 1
    sums = np.bincount(run, weights=accel)[keep]
    peak_idx = [f + int(np.argmax(np.abs(accel[f:l + 1]))) for f, l in zip(first, last)]
    return pd.DataFrame({
        "vehicle": vehicle[first], "start_k": k[first], "samples": samples,
        "duration_s": samples / sample_hz, "intensity_mps2": accel[peak_idx] if peak_idx else np.zeros(0),
        "mean_mps2": sums / samples,
    })

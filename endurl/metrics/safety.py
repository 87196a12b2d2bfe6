"""Safety metrics of SPEC §6: time to collision (TTC) and deceleration rate to avoid a crash
(DRAC), of each RV with respect to its leader, from the trajectory table.

Per-vehicle metrics are about the RVs (``kind == "rv"``). In the IDM baseline the RV slots are
driven by IDM (SPEC §3: "use the vehicle that sits in the RV's slot"); a table without any RV
row falls back to every vehicle (:func:`controlled_rows`).
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from endurl.drivers.base import closing_speed_and_gap


def controlled_rows(traj: pd.DataFrame) -> pd.DataFrame:
    """Rows of the RVs, or every row when the table has no RV (a 100 % HV run)."""
    rv = traj["kind"] == "rv"
    return traj[rv] if rv.any() else traj


CRITICAL_TTC_S = 4.0  # SPEC §6: TTC at or below this is critical


def _columns(traj: pd.DataFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The table's ``(gap, speed, leader speed)`` columns."""
    return tuple(traj[c].to_numpy(dtype=float) for c in ("gap_m", "speed_mps", "leader_speed_mps"))


def ttc_s(gap_m, speed_mps, leader_speed_mps) -> np.ndarray:
    """TTC ``gap/(v_f − v_l)`` when closing in (v_f > v_l), else ∞ (SPEC §6), elementwise.
    ``gap_m`` is bumper-to-bumper (``s − l`` in the SPEC's front-to-front notation)."""
    dv, gap = closing_speed_and_gap(gap_m, speed_mps, leader_speed_mps)
    closing = dv > 0
    return np.where(closing, gap / np.where(closing, dv, 1.0), np.inf)


def time_to_collision(traj: pd.DataFrame) -> np.ndarray:
    """TTC per row of the trajectory table (:func:`ttc_s`)."""
    return ttc_s(*_columns(traj))


def drac(traj: pd.DataFrame) -> np.ndarray:
    """DRAC per row: ``(v_f − v_l)²/gap`` when closing in, else 0 (SPEC §6), in m/s²."""
    dv, gap = closing_speed_and_gap(*_columns(traj))
    return np.where(dv > 0, dv**2 / gap, 0.0)


def worst_ttc(traj: pd.DataFrame) -> float:
    """Lowest TTC over the table's rows and RVs (s); ∞ when no RV ever closes in."""
    rows = controlled_rows(traj)
    return float(time_to_collision(rows).min()) if len(rows) else float("nan")


def worst_drac(traj: pd.DataFrame) -> float:
    """Highest DRAC over the table's rows and RVs (m/s²); 0 when no RV ever closes in."""
    rows = controlled_rows(traj)
    return float(drac(rows).max()) if len(rows) else float("nan")

"""Safety metrics (docs/method.md §6.1): time to collision (TTC), deceleration rate to avoid a
crash (DRAC), time exposed to a critical TTC (TET) and collisions, from the trajectory table.

Which rows are scored (the *basis*) matters as much as the formula:

- the paper's cells (:func:`paper_basis`): the RVs whose leader is an HV (the paper defines both
  measures for "the RV and its HV leader": in a ring platoon only the platoon leader); for the
  IDM baseline every vehicle (the paper reports "worst-case values");
- network-wide (:func:`all_vehicles`): every vehicle with a leader;
- platoon-internal (:func:`rv_behind_rv`): RVs whose leader is an RV.

A row whose gap is ≤ 0 is an overlap, i.e. a collision (:func:`collision_episodes`): it is
never a TTC or DRAC value (with the IDM's 1 mm gap floor it would score Δv²/0.001).
The DRAC here is the paper's ``Δv²/gap``, twice the standard ``Δv²/(2·gap)`` of SUMO's SSM
device and the literature.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from endurl.drivers.base import closing_speed_and_gap

CRITICAL_TTC_S = 4.0  # docs/method.md §6.1: TTC below this is critical


def _columns(traj: pd.DataFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The table's ``(gap, speed, leader speed)`` columns."""
    return tuple(traj[c].to_numpy(dtype=float) for c in ("gap_m", "speed_mps", "leader_speed_mps"))


def ttc_s(gap_m, speed_mps, leader_speed_mps) -> np.ndarray:
    """TTC ``gap/(v_f − v_l)`` when closing in (v_f > v_l), else ∞ (paper eq. of TTC), elementwise.
    ``gap_m`` is bumper-to-bumper (``s − l`` in front-to-front notation), floored at 1 mm as the
    IDM's (the metrics drop overlap rows before calling this; a reward may not)."""
    dv, gap = closing_speed_and_gap(gap_m, speed_mps, leader_speed_mps)
    closing = dv > 0
    return np.where(closing, gap / np.where(closing, dv, 1.0), np.inf)


def time_to_collision(traj: pd.DataFrame) -> np.ndarray:
    """TTC per row of the trajectory table (:func:`ttc_s`)."""
    return ttc_s(*_columns(traj))


def drac(traj: pd.DataFrame) -> np.ndarray:
    """DRAC per row: ``(v_f − v_l)²/gap`` when closing in, else 0 (the paper's formula), m/s²."""
    dv, gap = closing_speed_and_gap(*_columns(traj))
    return np.where(dv > 0, dv**2 / gap, 0.0)


# -- which rows are scored ------------------------------------------------------------------------
def leader_kind(traj: pd.DataFrame) -> pd.Series:
    """Kind (``"hv"``/``"rv"``) of each row's leader, None without one. A vehicle keeps its kind
    all run, so the kinds of the table's own rows name every leader it holds."""
    kinds = traj.drop_duplicates("vehicle_id").set_index("vehicle_id")["kind"]
    return traj["leader_id"].map(kinds)


def overlapping(traj: pd.DataFrame) -> np.ndarray:
    """Rows whose follower overlaps its leader (gap ≤ 0): collisions, not TTC values."""
    return traj["gap_m"].to_numpy(dtype=float) <= 0.0


def all_vehicles(traj: pd.DataFrame) -> pd.DataFrame:
    """Every row with a leader and a positive gap (network-wide basis)."""
    has_leader = traj["leader_id"].notna().to_numpy()
    return traj[has_leader & ~overlapping(traj)]


def rv_behind_hv(traj: pd.DataFrame) -> pd.DataFrame:
    """RV rows whose leader is an HV, without overlaps."""
    keep = (traj["kind"] == "rv").to_numpy() & (leader_kind(traj) == "hv").to_numpy() & ~overlapping(traj)
    return traj[keep]


def rv_behind_rv(traj: pd.DataFrame) -> pd.DataFrame:
    """RV rows whose leader is an RV (inside a platoon), without overlaps."""
    keep = (traj["kind"] == "rv").to_numpy() & (leader_kind(traj) == "rv").to_numpy() & ~overlapping(traj)
    return traj[keep]


def paper_basis(traj: pd.DataFrame, every_vehicle: bool = False) -> pd.DataFrame:
    """The rows behind the paper's TTC and DRAC cells: RVs whose leader is an HV; every vehicle
    for the IDM baseline (``every_vehicle``) or a table without RVs."""
    if every_vehicle or not (traj["kind"] == "rv").any():
        return all_vehicles(traj)
    return rv_behind_hv(traj)


# -- worst values and exposure ----------------------------------------------------------------------
def worst_ttc(rows: pd.DataFrame) -> float:
    """Lowest TTC over ``rows`` (s): ∞ when none closes in, nan when there is no row."""
    return float(time_to_collision(rows).min()) if len(rows) else float("nan")


def worst_drac(rows: pd.DataFrame) -> float:
    """Highest DRAC over ``rows`` (m/s²): 0 when none closes in, nan when there is no row."""
    return float(drac(rows).max()) if len(rows) else float("nan")


def time_exposed_s_per_veh_h(rows: pd.DataFrame, threshold_s: float = CRITICAL_TTC_S) -> float:
    """TET: time spent with a TTC below ``threshold_s`` per vehicle-hour of ``rows`` (s/veh·h);
    each row is one vehicle for one step, so this is 3600 × the share of such rows."""
    if not len(rows):
        return float("nan")
    return float(3600.0 * np.count_nonzero(time_to_collision(rows) < threshold_s) / len(rows))


def min_gap_m(rows: pd.DataFrame) -> float:
    """Smallest bumper-to-bumper gap over ``rows`` (m), nan when there is no row."""
    return float(rows["gap_m"].min()) if len(rows) else float("nan")


# -- collisions -------------------------------------------------------------------------------------
def collision_episodes(traj: pd.DataFrame) -> pd.DataFrame:
    """Contiguous overlap spells of a (follower, leader) pair: one row per episode with
    ``vehicle_id, leader_id, start_step, end_step`` (inclusive) and ``max_overlap_m``.
    A pair that overlaps, separates and overlaps again has two episodes."""
    cols = ["vehicle_id", "leader_id", "start_step", "end_step", "max_overlap_m"]
    rows = traj.loc[overlapping(traj), ["vehicle_id", "leader_id", "step", "gap_m"]]
    if rows.empty:
        return pd.DataFrame(columns=cols)
    rows = rows.sort_values(["vehicle_id", "leader_id", "step"])
    pair = rows["vehicle_id"] + "\0" + rows["leader_id"].fillna("")
    new = (pair != pair.shift()) | (rows["step"].diff() != 1)
    episode = new.cumsum()
    g = rows.groupby(episode)
    return pd.DataFrame({"vehicle_id": g["vehicle_id"].first(), "leader_id": g["leader_id"].first(),
                         "start_step": g["step"].min(), "end_step": g["step"].max(),
                         "max_overlap_m": -g["gap_m"].min()})[cols].reset_index(drop=True)


def collision_counts(traj: pd.DataFrame) -> dict[str, int]:
    """``collisions`` (episodes) and ``collision_vehicles`` (distinct vehicles in them)."""
    ep = collision_episodes(traj)
    vehicles = set(ep["vehicle_id"]) | set(ep["leader_id"].dropna())
    return {"collisions": len(ep), "collision_vehicles": len(vehicles)}

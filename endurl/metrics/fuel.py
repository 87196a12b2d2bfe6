"""Fuel economy of docs/method.md §6, from the trajectory table's ``fuel_mg`` column.

SUMO reports fuel in mg/s (≥ 1.14) with the emission class of the vType, here set explicitly
to HBEFA3 ``PC_G_EU4`` (``endurl.sim.networks.EMISSION_CLASS``); the recorder stores mg per
step. Gasoline density 0.737 kg/L, US gallons.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

GASOLINE_DENSITY_KG_PER_L = 0.737
LITRES_PER_US_GALLON = 3.785411784
METRES_PER_MILE = 1609.344


def mg_to_gallons(fuel_mg):
    """Milligrams of gasoline → US gallons."""
    return np.asarray(fuel_mg, dtype=float) * 1e-6 / GASOLINE_DENSITY_KG_PER_L / LITRES_PER_US_GALLON


def fuel_economy_per_vehicle(traj: pd.DataFrame, dt: float) -> pd.DataFrame:
    """Miles, gallons and mpg of every vehicle over the table's rows.

    Distance is ``Σ v·dt`` over the vehicle's rows (SUMO's Euler update moves a vehicle by its
    new speed times dt), so rows a vehicle is absent from (it left, or left and re-entered)
    add nothing. A vehicle that burnt no fuel has mpg nan.
    """
    g = traj.assign(_m=traj["speed_mps"] * dt).groupby("vehicle_id")
    out = pd.DataFrame({"miles": g["_m"].sum() / METRES_PER_MILE,
                        "gallons": mg_to_gallons(g["fuel_mg"].sum())})
    out["mpg"] = out["miles"] / out["gallons"].where(out["gallons"] > 0)
    return out


def fuel_economy_mpg(traj: pd.DataFrame, dt: float) -> float:
    """Miles per gallon averaged over the vehicles of the table (the paper's, docs/method.md §6.2)."""
    mpg = fuel_economy_per_vehicle(traj, dt)["mpg"].dropna()
    return float(mpg.mean()) if len(mpg) else float("nan")


def fleet_fuel_economy_mpg(traj: pd.DataFrame, dt: float) -> float:
    """Total miles over total gallons of the table's vehicles (docs/method.md §6.2): unlike the
    mean of per-vehicle figures, a vehicle seen only briefly weighs by what it drove."""
    per = fuel_economy_per_vehicle(traj, dt)
    gallons = per["gallons"].sum()
    return float(per["miles"].sum() / gallons) if gallons > 0 else float("nan")

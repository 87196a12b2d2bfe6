"""The platform's TTC and DRAC against SUMO's SSM device (docs/method.md §6), over the
platform's own scored (step, follower, leader) rows; :mod:`endurl.sim.ssm` turns the device on
and reads its output. SSM's DRAC is ``Δv²/(2·gap)``, half the paper's ``Δv²/gap``; its times are
the step's start, i.e. the trajectory's ``time_s`` minus one step length.
"""
from __future__ import annotations

import math

import numpy as np
import pandas as pd

from endurl.metrics.safety import worst_drac, worst_ttc


def match_rows(ssm: pd.DataFrame, rows: pd.DataFrame, dt: float) -> pd.DataFrame:
    """The platform's ``rows`` (``step, time_s, vehicle_id, leader_id`` …) with SSM's ``ttc_s``,
    ``drac_mps2`` and ``type`` of the same step, ego = the row's vehicle, foe = its leader
    (nan where SSM has no value): SSM's time + ``dt`` is the row's ``time_s``."""
    key = ssm.assign(tick=np.rint(ssm["time_s"].to_numpy(dtype=float) / dt).astype(np.int64) + 1)
    key = key.rename(columns={"ego": "vehicle_id", "foe": "leader_id", "type": "ssm_type"})
    key = key.drop(columns="time_s").drop_duplicates(["tick", "vehicle_id", "leader_id"])
    left = rows.assign(tick=np.rint(rows["time_s"].to_numpy(dtype=float) / dt).astype(np.int64))
    return left.merge(key, on=["tick", "vehicle_id", "leader_id"], how="left").drop(columns="tick")


def _finite(x: float) -> float | None:
    """``x``, or None when it is not finite (JSON)."""
    return x if math.isfinite(x) else None


def cross_check(ssm: pd.DataFrame, rows: pd.DataFrame, dt: float) -> dict[str, float | int | None]:
    """Worst TTC and DRAC of the platform and of SSM over the same scored ``rows``
    (docs/method.md §6), with ``ssm_drac_ratio`` (platform / SSM: 2 when they agree) and how many
    of the platform's closing rows SSM has no TTC for (``ssm_unmatched_closing_rows``)."""
    m = match_rows(ssm, rows, dt)
    ttc = m["ttc_s"].to_numpy(dtype=float)
    drac = m["drac_mps2"].to_numpy(dtype=float)
    platform_ttc, platform_drac = worst_ttc(rows), worst_drac(rows)
    ssm_ttc = float(np.nanmin(ttc)) if np.isfinite(ttc).any() else (math.inf if len(m) else math.nan)
    ssm_drac = float(np.nanmax(drac)) if np.isfinite(drac).any() else (0.0 if len(m) else math.nan)
    closing = (rows["speed_mps"] > rows["leader_speed_mps"]).to_numpy()
    return {
        "platform_ttc_worst_s": _finite(platform_ttc), "platform_drac_worst": _finite(platform_drac),
        "ssm_ttc_worst_s": _finite(ssm_ttc), "ssm_drac_worst": _finite(ssm_drac),
        "ssm_drac_ratio": _finite(platform_drac / ssm_drac) if ssm_drac > 0 else None,
        "ssm_closing_rows": int(closing.sum()),
        "ssm_unmatched_closing_rows": int((closing & np.isnan(ttc)).sum()),
    }

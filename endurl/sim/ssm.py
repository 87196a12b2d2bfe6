"""SUMO's SSM device as an independent cross-check of the platform's TTC and DRAC
(docs/method.md §6): the SUMO options that turn it on and a parser of its XML output (the
comparison with the platform's metrics is :mod:`endurl.metrics.ssm`).

SSM's DRAC is ``Δv²/(2·gap)``, half the paper's ``Δv²/gap``; its TTC is the platform's
``gap/Δv``. Its times are the simulation time of the step's start, i.e. the TraCI time after
the step (the trajectory's ``time_s``) minus one step length.
"""
from __future__ import annotations

import gzip
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pandas as pd

SSM_FILE = "ssm.xml.gz"  # SUMO gzips an output whose name ends in .gz
# detection range (m), SUMO's default: leaders farther away are not compared. On a ring, a range
# whose scan reaches back onto the vehicle's own edge (≥ ring length − edge length) makes SUMO
# 1.28 log nothing for that vehicle
SSM_RANGE_M = 50.0
COLUMNS = ["ego", "foe", "time_s", "type", "ttc_s", "drac_mps2"]


def ssm_sumo_args(path: Path, range_m: float = SSM_RANGE_M) -> tuple[str, ...]:
    """SUMO options for an SSM device on every vehicle logging per-step TTC and DRAC to ``path``
    (docs/method.md §6). The thresholds keep every closing step (TTC < 10⁹ s, DRAC > 0); the
    conflicts where the ego leads (the foe at risk) are left out, each pair is logged once with
    the follower as ego; ``--precision 6`` writes values to 1e-6 (SUMO's default: 2 decimals)."""
    return ("--device.ssm.probability", "1", "--device.ssm.measures", "TTC DRAC",
            "--device.ssm.thresholds", "1e9 0", "--device.ssm.trajectories", "true",
            "--device.ssm.range", f"{range_m:g}", "--device.ssm.exclude-conflict-types", "foe",
            "--device.ssm.file", str(path), "--precision", "6")


def _values(elem: ET.Element | None, n: int) -> np.ndarray:
    """A ``values="…"`` span as floats (``NA`` → nan); all-nan when the span is absent."""
    if elem is None:
        return np.full(n, np.nan)
    return np.fromstring(elem.get("values", "").replace("NA", "nan"), sep=" ")


def read_ssm(path: Path) -> pd.DataFrame:
    """SSM's per-step values (docs/method.md §6): one row per conflict and time step with a TTC
    or a DRAC, columns ``ego, foe, time_s`` (SSM's time), ``type`` (its encounter type code),
    ``ttc_s`` and ``drac_mps2`` (nan where SSM wrote NA)."""
    path = Path(path)
    chunks: list[pd.DataFrame] = []
    with (gzip.open(path, "rb") if path.suffix == ".gz" else open(path, "rb")) as f:
        for _, elem in ET.iterparse(f, events=("end",)):
            if elem.tag != "conflict":
                continue
            time = _values(elem.find("timeSpan"), 0)
            n = len(time)
            ttc, drac = _values(elem.find("TTCSpan"), n), _values(elem.find("DRACSpan"), n)
            kind = np.nan_to_num(_values(elem.find("typeSpan"), n), nan=-1)
            keep = ~(np.isnan(ttc) & np.isnan(drac))
            if keep.any():
                chunks.append(pd.DataFrame({"ego": elem.get("ego"), "foe": elem.get("foe"), "time_s": time[keep],
                                            "type": kind[keep].astype(np.int64), "ttc_s": ttc[keep],
                                            "drac_mps2": drac[keep]}))
            elem.clear()
    if not chunks:
        return pd.DataFrame({c: pd.Series(dtype=object if c in ("ego", "foe") else float) for c in COLUMNS})
    return pd.concat(chunks, ignore_index=True)

"""CSC training data from real simulations (docs/method.md §4): samples, windowing, balancing.

One sample is what one observer vehicle sees at step ``t`` (the 20-number zone observation),
the stage of its zone at ``t`` (``label``) and at ``t + 10`` (``label_future``, the target).

Choices where the paper is silent (written down here because later stages rely on them):

- **Observers**: every vehicle on the road is an observer (a virtual sensor), not only RVs:
  an RV's input is defined purely by the zone ahead of it, all vehicles drive IDM during
  collection (the reference collected with the RVs driving as IDM too), and using all 22 ring
  cars (hundreds in the bottleneck) gives 22× more data per simulated second.
- **Windowing** pairs ``(run_id, vehicle_id, t)`` with ``(run_id, vehicle_id, t + 10)`` exactly:
  never across runs, and a vehicle that left the road before ``t + 10`` gives no sample.
- **Balancing** (the reference's rule): a sample is a *transition* when ``label ≠
  label_future``. Samples going from No vehicle to another class are dropped (nothing in an
  empty zone predicts what enters it). Then every group (transition or not) × target class
  present is cut to the size of the smallest group (optionally capped), so transitions and
  non-transitions are 50/50 and the classes equal. No vehicle is topped up with synthetic
  samples (RV row with random position in [0, 1) and random speed up to the speed limit, the
  rest −1) until it has as many samples as a class with both groups; on the ring, where a
  zone is never empty, the class is entirely synthetic.
"""
from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from endurl.csc.labels import N_STAGES, STAGE_NAMES, CongestionStage
from endurl.csc.observation import OBS_SIZE, PAD, SPEED_SCALE_MPS, observation_labels
from endurl.sim.networks import BOTTLENECK, RING, BottleneckNetwork, RingNetwork, check_network

HORIZON_STEPS = 10  # docs/method.md §4: predict the stage of t+10 from the input at t
OBS_COLUMNS = [f"obs_{i:02d}" for i in range(OBS_SIZE)]
SAMPLE_COLUMNS = ["run_id", "env", "condition", "seed", "step", "vehicle_id", *OBS_COLUMNS, "label", "label_future"]
SPEED_LIMIT_MPS = {RING: RingNetwork.speed_limit_mps, BOTTLENECK: BottleneckNetwork.speed_limit_mps}


def make_network(env: str, density_or_inflow: float, penetration: float = 0.0):
    """Ring from a density (veh/km) or bottleneck from an inflow (veh/h) (docs/method.md §1)."""
    if check_network(env) == RING:
        return RingNetwork.from_density(density_or_inflow)
    return BottleneckNetwork(inflow_veh_per_h=density_or_inflow, penetration=penetration)


def run_id_for(env: str, density_or_inflow: float, seed: int) -> str:
    return f"{env}-{density_or_inflow:g}-s{seed}"


def samples_frame(chunks, names: list[str], env: str, condition: float, seed: int, run_id: str,
                  horizon: int = HORIZON_STEPS, observer_stride: int = 1) -> pd.DataFrame:
    """Per-step ``(step, vehicle codes, observations)`` chunks → labelled, windowed samples."""
    if not chunks:
        return pd.DataFrame({c: pd.Series(dtype=float) for c in SAMPLE_COLUMNS})
    lengths = [len(c[1]) for c in chunks]
    obs = np.concatenate([c[2] for c in chunks])
    df = pd.DataFrame(obs, columns=OBS_COLUMNS)
    df.insert(0, "run_id", run_id)
    df.insert(1, "env", env)
    df.insert(2, "condition", float(condition))
    df.insert(3, "seed", int(seed))
    df.insert(4, "step", np.repeat([c[0] for c in chunks], lengths).astype(np.int64))
    df.insert(5, "vehicle_id", np.asarray(names, dtype=object)[np.concatenate([c[1] for c in chunks])])
    df["label"] = observation_labels(obs, env).astype(np.int8)
    df = add_future_labels(df, horizon)
    if observer_stride > 1:
        df = df[df["step"] % observer_stride == 0]
    return df.reset_index(drop=True)


def add_future_labels(df: pd.DataFrame, horizon: int = HORIZON_STEPS) -> pd.DataFrame:
    """Add ``label_future`` = the same observer's ``label`` ``horizon`` steps later in the same
    run; rows without one (end of run, vehicle gone) are dropped. Never crosses runs."""
    if horizon < 1:
        raise ValueError(f"horizon: must be at least 1, got {horizon}")
    for col in ("run_id", "vehicle_id", "step", "label"):
        if col not in df.columns:
            raise ValueError(f"samples: missing column {col!r}")
    future = df[["run_id", "vehicle_id", "step", "label"]].rename(columns={"label": "label_future"})
    future = future.assign(step=future["step"] - horizon)
    out = df.drop(columns=["label_future"], errors="ignore").merge(
        future, on=["run_id", "vehicle_id", "step"], how="inner", validate="one_to_one")
    out["label_future"] = out["label_future"].astype(np.int8)
    return out


# -- files ------------------------------------------------------------------------------------
def write_samples(df: pd.DataFrame, path: str | Path) -> Path:
    """Write samples to parquet atomically (a crash never leaves half a file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}-", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        df.to_parquet(tmp, index=False)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def read_samples(paths) -> pd.DataFrame:
    paths = [Path(p) for p in ([paths] if isinstance(paths, (str, Path)) else paths)]
    if not paths:
        raise ValueError("paths: no sample files given")
    frames = [pd.read_parquet(p) for p in paths]
    df = pd.concat(frames, ignore_index=True)
    missing = [c for c in SAMPLE_COLUMNS if c not in df.columns]
    if missing:
        raise ValueError(f"samples: missing columns {missing}")
    return df


# -- balancing --------------------------------------------------------------------------------
@dataclass
class BalancedSet:
    """Balanced samples: inputs, targets and where each came from."""

    X: np.ndarray
    y: np.ndarray
    transition: np.ndarray
    synthetic: np.ndarray
    info: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.y)

    def class_counts(self) -> dict[str, int]:
        counts = np.bincount(self.y, minlength=N_STAGES)
        return {STAGE_NAMES[k]: int(counts[k]) for k in range(N_STAGES)}


def synthetic_no_vehicle(n: int, rng: np.random.Generator, speed_limit_mps: float) -> np.ndarray:
    """``n`` No-vehicle observations: RV row random (position in [0, 1), speed up to the
    limit, both normalised as in the observation), the other rows −1 (docs/method.md §4)."""
    obs = np.full((n, OBS_SIZE), PAD, dtype=np.float32)
    obs[:, 0] = rng.uniform(0.0, 1.0, n)
    obs[:, 1] = rng.uniform(0.0, speed_limit_mps / SPEED_SCALE_MPS, n)
    return obs


def balance_samples(df: pd.DataFrame, env: str, rng: np.random.Generator,
                    max_per_group: int | None = None) -> BalancedSet:
    """Balance transition/non-transition and classes; add synthetic No-vehicle samples."""
    check_network(env)
    if max_per_group is not None and max_per_group < 1:
        raise ValueError(f"max_per_group: must be at least 1, got {max_per_group}")
    label = df["label"].to_numpy(np.int64)
    target = df["label_future"].to_numpy(np.int64)
    nv = int(CongestionStage.NO_VEHICLE)
    from_empty = (label == nv) & (target != nv)
    transition = label != target
    keep = ~from_empty
    groups: dict[tuple[bool, int], np.ndarray] = {}
    for trans in (False, True):
        for c in range(N_STAGES):
            idx = np.flatnonzero(keep & (transition == trans) & (target == c))
            if len(idx):
                groups[(trans, c)] = idx
    info: dict = {
        "samples_in": len(df), "dropped_from_no_vehicle": int(from_empty.sum()),
        "group_counts": {f"{'transition' if t else 'steady'}/{STAGE_NAMES[c]}": len(v)
                         for (t, c), v in groups.items()},
    }
    if not groups:
        raise ValueError("samples: nothing to balance (no samples with a future label)")
    per_group = min(len(v) for v in groups.values())
    if max_per_group is not None:
        per_group = min(per_group, max_per_group)
    info["per_group"] = int(per_group)
    missing = [f"{'transition' if t else 'steady'}/{STAGE_NAMES[c]}" for t in (False, True)
               for c in range(N_STAGES) if c != nv and (t, c) not in groups]
    info["missing_groups"] = missing
    picked = [np.sort(rng.choice(v, per_group, replace=False)) for v in groups.values()]
    rows = np.concatenate(picked)
    X = df.iloc[rows, [df.columns.get_loc(c) for c in OBS_COLUMNS]].to_numpy(np.float32)
    y = target[rows]
    trans = transition[rows]
    n_synth = max(0, 2 * per_group - int((y == nv).sum()))
    if n_synth:
        X = np.concatenate([X, synthetic_no_vehicle(n_synth, rng, SPEED_LIMIT_MPS[env])])
        y = np.concatenate([y, np.full(n_synth, nv, dtype=np.int64)])
        trans = np.concatenate([trans, np.zeros(n_synth, dtype=bool)])
    synthetic = np.zeros(len(y), dtype=bool)
    synthetic[len(rows):] = True
    info["synthetic_no_vehicle"] = int(n_synth)
    order = rng.permutation(len(y))
    return BalancedSet(X[order], y[order], trans[order], synthetic[order], info)

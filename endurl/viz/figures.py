"""Figures a researcher looks at: time–space diagrams (PLATFORM.md, Outputs)."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pandas as pd  # noqa: E402


def time_space_diagram(traj: pd.DataFrame, path: Path, title: str, max_points: int = 400_000) -> Path:
    """Position along the road against time, coloured by speed; one panel per lane group."""
    df = traj
    if len(df) > max_points:
        df = df.iloc[:: len(df) // max_points + 1]
    fig, ax = plt.subplots(figsize=(10, 5), dpi=110)
    sc = ax.scatter(df["time_s"], df["x_m"], c=df["speed_mps"], s=0.3, cmap="RdYlGn", vmin=0,
                    vmax=max(1.0, float(traj["speed_mps"].quantile(0.99))), rasterized=True)
    fig.colorbar(sc, ax=ax, label="speed (m/s)")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("position along the road (m)")
    ax.set_title(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path

"""Figures a researcher looks at: time–space diagrams (docs/sweeps.md)."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd


def time_space_diagram(traj: pd.DataFrame, path: Path, title: str, bins: tuple[int, int] = (900, 420)) -> Path:
    """Position along the road against time, coloured by speed: the mean speed of the vehicles
    in each cell of a ``bins`` (time × position) grid, empty cells blank. An image of the same
    picture as a scatter of every vehicle-step, at a fraction of its cost."""
    t, x, v = (traj[c].to_numpy(float) for c in ("time_s", "x_m", "speed_mps"))
    edges = (np.linspace(t.min(), t.max() + 1e-9, bins[0] + 1), np.linspace(x.min(), x.max() + 1e-9, bins[1] + 1))
    count, _, _ = np.histogram2d(t, x, bins=edges)
    total, _, _ = np.histogram2d(t, x, bins=edges, weights=v)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(count > 0, total / count, np.nan)
    fig, ax = plt.subplots(figsize=(10, 5), dpi=110)
    image = ax.imshow(mean.T, origin="lower", aspect="auto", cmap="RdYlGn", vmin=0, interpolation="nearest",
                      vmax=max(1.0, float(np.quantile(v, 0.99))), extent=(edges[0][0], edges[0][-1], edges[1][0],
                                                                           edges[1][-1]))
    fig.colorbar(image, ax=ax, label="speed (m/s)")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("position along the road (m)")
    ax.set_title(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path


def wave_attenuation_figure(traj: pd.DataFrame, path: Path, lead_id: str, rv_ids: list[str], behind_ids: list[str],
                            start_step: int, end_step: int, perturbation_step: int, title: str) -> Path:
    """Speed traces around the standard perturbation (docs/method.md §6, WAR; the paper's
    wave-attenuation figure): the perturbed HV just ahead of the RVs, the RVs (front first)
    and the HVs just behind them."""
    df = traj[(traj["step"] >= start_step) & (traj["step"] < end_step)]
    fig, ax = plt.subplots(figsize=(9, 4.5), dpi=110)

    def trace(vid: str, **style) -> None:
        rows = df[df["vehicle_id"] == vid]
        ax.plot(rows["time_s"], rows["speed_mps"], **style)

    trace(lead_id, color="tab:red", lw=2.0, label=f"perturbed HV ({lead_id})")
    blues = plt.cm.Blues([0.9 - 0.5 * i / max(1, len(rv_ids) - 1) for i in range(len(rv_ids))])
    for i, vid in enumerate(rv_ids):
        labelled = len(rv_ids) <= 4 or i in (0, len(rv_ids) - 1)  # a long platoon: its front and rear
        trace(vid, color=blues[i], lw=1.4, label=f"RV ({vid})" if labelled else None)
    greys = ["black", "dimgray", "darkgray", "silver"]
    for i, vid in enumerate(behind_ids):
        trace(vid, color=greys[min(i, 3)], lw=1.2, ls="--", label=f"HV behind #{i + 1} ({vid})")
    at = traj.loc[traj["step"] == perturbation_step, "time_s"]
    if len(at):
        ax.axvline(float(at.iloc[0]), color="tab:red", lw=0.8, ls=":")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("speed (m/s)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path


def approach_figure(runs: dict[str, pd.DataFrame], path: Path, title: str, idm_worst_ttc_s: float | None = None,
                    before_s: float = 20.0, after_s: float = 10.0) -> Path:
    """Gap, speed and TTC of the RV around the worst moment (lowest TTC) of the first run in
    ``runs`` (label → the RV's rows of a trajectory, with a ``ttc_s`` column), every run on the
    same clock; the IDM's worst TTC and the critical 4 s of docs/method.md §6.1 as lines."""
    import numpy as np

    first = next(iter(runs.values()))
    t0 = float(first["time_s"].to_numpy()[int(np.argmin(first["ttc_s"].to_numpy()))])
    fig, axes = plt.subplots(3, 1, figsize=(6.5, 6.4), sharex=True)
    for k, (label, rows) in enumerate(runs.items()):
        near = rows[(rows["time_s"] >= t0 - before_s) & (rows["time_s"] <= t0 + after_s)]
        x = near["time_s"] - t0
        worst = float(rows["ttc_s"].min())
        axes[0].plot(x, near["gap_m"], color=f"C{k}", label=f"{label} (worst TTC {worst:.2f} s)")
        axes[1].plot(x, near["speed_mps"], color=f"C{k}")
        axes[2].plot(x, np.minimum(near["ttc_s"], 20.0), color=f"C{k}")
        if k == 0:
            axes[1].plot(x, near["leader_speed_mps"], color="0.5", ls=":", label=f"RV's leader ({label})")
    if idm_worst_ttc_s is not None:
        axes[2].axhline(idm_worst_ttc_s, color="0.3", ls="--", lw=1, label=f"IDM's worst TTC ({idm_worst_ttc_s:.2f} s)")
    axes[2].axhline(4.0, color="0.6", ls=":", lw=1, label="critical 4 s (docs/method.md §6)")
    for ax, name in zip(axes, ("gap (m)", "speed (m/s)", "TTC (s, capped at 20)")):
        ax.set_ylabel(name)
        ax.legend(fontsize=7)
    axes[2].set_xlabel(f"time from the worst moment of '{next(iter(runs))}' (s)")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)

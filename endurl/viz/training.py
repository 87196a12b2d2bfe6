"""Figures of a policy's training (docs/rl.md): its curves against env steps
(:func:`training_curve_figure`, from ``training.csv``) and the validation of its checkpoints
(:func:`selection_figure`, from ``selection.csv``)."""
from __future__ import annotations

from pathlib import Path


def training_curve_figure(training_csv: Path, path: Path, title: str) -> Path:
    """Return, the critic's explained variance, the action std and the throughput against
    environment steps (one point per PPO iteration)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pandas as pd

    df = pd.read_csv(training_csv)
    panels = (("return_mean_unscaled", "episode return (paper's reward units)", "tab:blue"),
              ("vf_explained_var", "value function: explained variance", "tab:purple"),
              ("action_std_mps2", "policy action std (m/s²)", "tab:orange"),
              ("steps_per_s", "env steps / s", "tab:green"))
    fig, axes = plt.subplots(1, len(panels), figsize=(16, 3.8), dpi=110)
    for ax, (col, label, color) in zip(axes, panels):
        if col in df:
            ax.plot(df["env_steps"], df[col], marker=".", color=color)
        ax.set_xlabel("environment steps")
        ax.set_ylabel(label)
    axes[1].axhline(0.5, color="0.6", ls="--", lw=1)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def selection_figure(selection_csv: Path, path: Path, selected: int | None) -> Path:
    """The validation metrics of every checkpoint against the iteration, the kept one marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pandas as pd

    df = pd.read_csv(selection_csv)
    # the criterion's metrics present in this run's rows (docs/rl.md, "Checkpoint selection")
    labels = {"war_mean": "WAR (mean)", "ttc_worst_mean_s": "worst TTC, mean (s)",
              "mean_speed_min_mps": "ring speed, min (m/s)", "throughput_ratio": "throughput / IDM's",
              "min_gap_rv_behind_rv_m": "gap RV→RV, min (m)", "override_share_max": "SUMO override share, max"}
    # a follower validated at several platoon sizes has one column per size: "war_mean_p40"
    sized = {c: [k for k in df if k.startswith(f"{c}_p") and df[k].notna().any()] for c in labels}
    panels = [c for c in labels if (c in df and df[c].notna().any()) or sized[c]] or ["score"]
    labels["score"] = "score"
    fig, axes = plt.subplots(len(panels), 1, figsize=(6.5, 2.2 * len(panels)), sharex=True, squeeze=False)
    ok = df["score"].notna()
    for ax, col in zip(axes[:, 0], panels):
        for name in ([col] if col in df else sized[col]):
            y = df[name].replace([float("inf")], float("nan"))
            ax.plot(df["iteration"], y, "o-", ms=3, label=f"{name.rsplit('_p', 1)[1]} %" if name != col else None)
            ax.plot(df["iteration"][~ok], y[~ok], "x", color="tab:red")
        ax.plot([], [], "x", color="tab:red", label="not eligible")
        if selected is not None:
            ax.axvline(selected, color="tab:green", lw=1, label=f"kept: iteration {selected}")
        idm_ttc = [k for k in df if k.startswith("idm_ttc_worst_mean_s")]
        if col == "ttc_worst_mean_s" and idm_ttc:
            ax.axhline(float(df[idm_ttc[0]].iloc[0]), color="0.5", ls="--", lw=1, label="IDM")
            ax.set_yscale("log")
        ax.set_ylabel(labels[col])
    axes[0, 0].legend(fontsize=7)
    axes[-1, 0].set_xlabel("PPO iteration")
    fig.suptitle("checkpoint selection on the validation seeds", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path

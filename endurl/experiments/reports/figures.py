"""The report's figures in ``results/<sweep>/figures/`` (docs/sweeps.md): each metric against
penetration per environment, against density or inflow where several were run, the
stabilisation times against RV count, and a copy of every per-run figure of the lowest seed."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pandas as pd

from endurl.experiments.reports.tables import LABELS, ROW_NAMES, TABLE_METRICS, _to_float


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def metric_figures(long: pd.DataFrame, out_dir: Path) -> list[Path]:
    """One figure per environment: each table metric against penetration, one line per table row."""
    if long.empty:
        return []
    plt = _plt()
    paths = []
    for env, g in long.groupby("env", sort=False):
        fig, axes = plt.subplots(2, 3, figsize=(13, 7), dpi=100)
        for ax, (metric, (col, _)) in zip(axes.ravel(), TABLE_METRICS.items()):
            gm = g[g["metric"] == metric]
            for row, row_name in ROW_NAMES.items():
                gr = gm[gm["row"] == row].sort_values("penetration")
                if gr.empty:
                    continue
                ax.errorbar(gr["penetration"] * 100, gr["mean"], yerr=gr["std"].fillna(0), marker="o",
                            capsize=3, label=row_name)
            ax.set_title(col)
            ax.set_xlabel("penetration (%)")
        axes.ravel()[0].legend(fontsize=8)
        fig.suptitle(f"{env}: mean ± std over seeds")
        fig.tight_layout()
        path = out_dir / f"metrics_{env.split()[0].lower()}_{env.split()[1]}.png"
        fig.savefig(path)
        plt.close(fig)
        paths.append(path)
    return paths


LEVEL_OF = {"ring": ("density", "density (veh/km)"), "bottleneck": ("inflow", "inflow (veh/h)")}


def robustness_figures(df: pd.DataFrame, out_dir: Path, metrics: dict = TABLE_METRICS) -> list[Path]:
    """Per network evaluated at more than one density (ring) or inflow (bottleneck): each metric
    (rows) against that level, one panel per penetration (columns), one line per controller alone
    (mean over seeds, the band ± one std)."""
    plt = _plt()
    paths = []
    for env, (level, xlabel) in LEVEL_OF.items():
        g = df[df["env"] == env] if len(df) and "env" in df else df.iloc[0:0]
        if g.empty or level not in g or g[level].nunique() < 2:
            continue
        pens = sorted(g["penetration"].unique())
        fig, axes = plt.subplots(len(metrics), len(pens), figsize=(3.4 * len(pens), 2.4 * len(metrics)),
                                 dpi=100, sharex=True, squeeze=False)
        for j, p in enumerate(pens):
            gp = g[g["penetration"] == p]
            for i, (metric, (col, _)) in enumerate(metrics.items()):
                ax = axes[i, j]
                for controller in [c for c in LABELS if c in set(gp["controller"])]:
                    gc = gp[gp["controller"] == controller]
                    stats = pd.Series(_to_float(gc[metric]), index=gc[level]).groupby(level=0).agg(["mean", "std"])
                    x = stats.index.to_numpy(dtype=float)
                    line, = ax.plot(x, stats["mean"], marker="o", ms=3, label=LABELS[controller])
                    ax.fill_between(x, stats["mean"] - stats["std"].fillna(0), stats["mean"] + stats["std"].fillna(0),
                                    color=line.get_color(), alpha=0.15, lw=0)
                if i == 0:
                    ax.set_title(f"{p * 100:g} % RVs")
                if j == 0:
                    ax.set_ylabel(col)
                if i == len(metrics) - 1:
                    ax.set_xlabel(xlabel)
        handles, labels = axes[0, 0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="lower center", ncol=min(5, len(labels)), fontsize=8)
        fig.suptitle(f"{env}: metrics against {level}, mean ± std over seeds")
        fig.tight_layout(rect=(0, 0.04, 1, 0.97))
        path = out_dir / f"robustness_{env}.png"
        fig.savefig(path)
        plt.close(fig)
        paths.append(path)
    return paths


def stabilization_figure(df: pd.DataFrame, out_dir: Path) -> list[Path]:
    """Time to stabilise against the minimum stabilising RV count, one point per controller and seed."""
    if df.empty or "min_rvs" not in df:
        return []
    ok = df[np.isfinite(_to_float(df["min_rvs"]))]
    if ok.empty:
        return []
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=100)
    for controller, g in ok.groupby("controller", sort=False):
        ax.scatter(_to_float(g["min_rvs"]), _to_float(g["time_to_stabilize_s"]), s=40,
                   label=ROW_NAMES.get(controller, controller))
    ax.set_xlabel("minimum number of RVs that stabilises the ring")
    ax.set_ylabel("time to stabilise (s)")
    ax.set_title("Stabilisation of the ring (paper Table I)")
    ax.legend()
    fig.tight_layout()
    path = out_dir / "stabilization.png"
    fig.savefig(path)
    plt.close(fig)
    return [path]


def copy_run_figures(records: list[dict], trials_dir: Path, out_dir: Path) -> list[Path]:
    """Per-run figures of the lowest seed of each grid point, copied as ``<trial key>_<name>.png``."""
    fin = [r for r in records if r.get("status") == "finished" and r.get("figures")]
    if not fin:
        return []
    min_seed = min(int(r["params"].get("seed", 0)) for r in fin)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for r in fin:
        if int(r["params"].get("seed", 0)) != min_seed:
            continue
        for rel in r["figures"].values():
            src = trials_dir / r["key"] / rel
            if src.is_file():
                dst = out_dir / f"{r['key']}_{Path(rel).name}"
                shutil.copyfile(src, dst)
                paths.append(dst)
    return paths

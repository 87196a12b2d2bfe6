"""A sweep's report in ``results/<sweep>/`` (docs/sweeps.md; docs/method.md §6, §7).

- ``table.md`` / ``table.csv``: the paper's main table. Rows are penetration × controller,
  columns per environment (and density/inflow) the six metrics TTC, DRAC, FE, throughput,
  CAV, WAR; each cell ``mean ± std (n)`` over the seeds (sample std, ddof = 1). RL+L (ring)
  and RL+G (bottleneck) share the ``RL`` row; the ``EnduRL`` row takes its safety and
  stability cells (TTC, DRAC, CAV, WAR) from the safety+stability RV and its efficiency cells
  (FE, throughput) from the efficiency RV (docs/method.md §7); the safety policy under the
  safe-approach bound is its own row. Each environment has a ``Collisions`` column and every cell
  from runs with collisions is marked. ``table_values.csv`` has the same numbers
  in long form.
- ``table_companion.md`` / ``.csv``: every controller alone, the measures beside the paper's
  cells (network-wide TTC/DRAC, platoon-internal TTC and gap, TET, fleet mpg, RV overrides).
- ``stabilization.md`` / ``.csv``: paper Table I. For each controller and seed the minimum RV
  count that stabilised the ring (searched upwards), then the time to stabilise and the
  average speed once stable at that count; mean ± std over the seeds that stabilised.
- ``vs_paper.md``: every main-table and Table I cell beside the paper's published value where it
  is known, with its direction against IDM (endurl/experiments/published.py).
- ``figures/``: each metric against penetration per environment, the stabilisation times
  against RV count, and a copy of every per-run figure of the lowest seed.

Conventions: a TTC of ∞ (no closing approach in the window) is the safest value; when only
some seeds give ∞ the cell shows the finite seeds' mean and ``[k ∞]``. WAR is ``Unstable``
when traffic stabilised in no seed; when only some seeds give a WAR, the cell is over those
and says ``(k of n, m Unstable)``. Failed trials are not in the cells; they are listed below.
"""
from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pandas as pd

from endurl.drivers.registry import CONTROLLER_NAMES, CONTROLLERS, Controller, policy_of
from endurl.experiments import published
from endurl.experiments.tracking import atomic_write_text
from endurl.metrics.stability import HALTED_RING_SPEED_MPS


def _rank(name: str) -> int:
    return CONTROLLER_NAMES.index(name)


def _by_row() -> list[Controller]:
    """The controllers grouped by main-table row: the baselines' rows, then EnduRL's (its platoon
    controllers, docs/method.md §7), each row and each controller in registry order."""
    first: dict[str, tuple[bool, int]] = {}
    for c in CONTROLLERS.values():
        first.setdefault(c.table_row.key, (c.platoon, _rank(c.name)))
    rows = sorted(first, key=first.__getitem__)
    return sorted(CONTROLLERS.values(), key=lambda c: (rows.index(c.table_row.key), _rank(c.name)))


# controller → (main-table row, the metrics of that row it supplies; None = all); the companion
# table's rows are the controllers alone, in this order
ROW_OF = {c.name: (c.table_row.key, c.cells) for c in _by_row()}
ROW_NAMES = {c.table_row.key: c.table_row.name for c in _by_row()}
LABELS = {c.name: c.label for c in _by_row()}
# paper Table I: registry order, a filter right after the policy it drives
TABLE_I_ORDER = tuple(sorted(CONTROLLERS, key=lambda c: (_rank(policy_of(c)), _rank(c))))

# metric → (column name, decimals)
TABLE_METRICS = {"ttc_worst_s": ("TTC (s)", 2), "drac_worst": ("DRAC (m/s²)", 3), "fuel_mpg": ("FE (mpg)", 2),
                 "throughput_veh_per_h": ("Throughput (veh/h)", 0), "cav": ("CAV (m/s²)", 3),
                 "war": ("WAR", 3)}
# beside the paper's cells (docs/method.md §6): network-wide safety (the basis of the paper's
# classic bottleneck cells), platoon-internal safety, exposure, fleet fuel economy, overrides
COMPANION_METRICS = {"ttc_worst_all_s": ("TTC all (s)", 2), "drac_worst_all": ("DRAC all (m/s²)", 3),
                     "ttc_worst_rv_behind_rv_s": ("TTC RV→RV (s)", 2),
                     "min_gap_rv_behind_rv_m": ("min gap RV→RV (m)", 2),
                     "tet_s_per_veh_h": ("TET (s/veh·h)", 0), "fuel_mpg_fleet": ("FE fleet (mpg)", 2),
                     "override_share_rv": ("RV overrides (share)", 3)}


def env_label(env: str, density=None, inflow=None) -> str:
    if env == "ring":
        return f"Ring {float(density):.3g} veh/km"
    return f"Bottleneck {float(inflow):.4g} veh/h"


def frame(records: list[dict], stage: str) -> pd.DataFrame:
    """Finished trials of ``stage`` as one row each: the grid point's parameters and its metrics."""
    rows = []
    for r in records:
        if r["stage"] != stage or r.get("status") != "finished":
            continue
        rows.append({**r["params"], **(r.get("metrics") or {}), "key": r["key"]})
    return pd.DataFrame(rows)


def _to_float(values) -> np.ndarray:
    out = []
    for v in values:
        if v is None or isinstance(v, str):
            out.append(np.nan)
        else:
            try:
                out.append(float(v))
            except (TypeError, ValueError):
                out.append(np.nan)
    return np.asarray(out, dtype=float)


def summarize(values, metric: str, stable=None) -> dict:
    """Mean, sample std and counts over seeds, with ∞ (TTC) and unstable runs (``stable`` is
    False: WAR is "Unstable") kept apart."""
    x = _to_float(values)
    n = len(x)
    inf = int(np.isinf(x).sum())
    finite = x[np.isfinite(x)]
    unstable = sum(s is False or s == 0 for s in stable) if stable is not None else 0
    return {"n": n, "n_valid": len(finite), "n_inf": inf, "n_unstable": int(unstable),
            "mean": float(finite.mean()) if len(finite) else math.nan,
            "std": float(finite.std(ddof=1)) if len(finite) > 1 else math.nan}


def format_cell(s: dict, metric: str, decimals: int) -> str:
    n = s["n"]
    if n == 0:
        return ""
    if s["n_valid"] == 0:
        if s["n_inf"] == n:
            return f"∞ ({n})"
        return f"Unstable ({n})" if metric == "war" and s.get("n_unstable") == n else f"n/a ({n})"
    body = f"{s['mean']:.{decimals}f}"
    if s["n_valid"] > 1:
        body += f" ± {s['std']:.{decimals}f}"
    if metric == "war" and s["n_valid"] < n:
        unstable = f", {s['n_unstable']} Unstable" if s.get("n_unstable") else ""
        return f"{body} ({s['n_valid']} of {n}{unstable})"
    if s["n_inf"]:
        return f"{body} ({n}) [{s['n_inf']} ∞]"
    return f"{body} ({n})"


def _with_collisions(text: str, s: dict) -> str:
    """Mark a cell whose runs had collisions (docs/method.md §6.1: overlaps are collisions)."""
    k = s.get("runs_with_collisions") or 0
    return f"{text} ⚠ collisions in {k} of {s['n']}" if text and k else text


def main_table(df: pd.DataFrame, metrics: dict = TABLE_METRICS, merge_rows: bool = True) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The paper-layout table (strings) and the long-form numbers behind it.

    ``merge_rows``: RL+L / RL+G share a row and EnduRL takes its cells from its two RVs, as
    in the paper; otherwise every controller is its own row with every metric of ``metrics``.
    Each environment also gets a ``Collisions`` column (episodes summed over the seeds), and
    every cell from runs with collisions is marked.
    """
    if df.empty:
        return pd.DataFrame(), pd.DataFrame()
    df = df.copy()
    df["env_label"] = [env_label(e, d, q) for e, d, q in
                       zip(df["env"], df.get("density", [None] * len(df)), df.get("inflow", [None] * len(df)))]
    if "collisions" not in df:
        df["collisions"] = 0
    envs = list(dict.fromkeys(sorted(df["env_label"], key=lambda s: (not s.startswith("Ring"), s))))
    long_rows = []
    for (label, controller, p), g in df.groupby(["env_label", "controller", "penetration"], sort=False):
        row, only = ROW_OF[controller] if merge_rows else (controller, None)
        collisions = np.nan_to_num(_to_float(g["collisions"]))
        hit = {"collisions": int(collisions.sum()), "runs_with_collisions": int((collisions > 0).sum())}
        for metric in metrics:
            if only is not None and metric not in only:
                continue
            if metric not in g:
                continue
            stable = [None if isinstance(v, float) and math.isnan(v) else v for v in g["stable"]] \
                if metric == "war" and "stable" in g else None
            s = summarize(g[metric].tolist(), metric, stable)
            long_rows.append({"env": label, "row": row, "controller": controller, "penetration": p,
                              "metric": metric, **s, **hit})
    long = pd.DataFrame(long_rows)
    table_rows = []
    pens = sorted(df["penetration"].unique())
    order = tuple(ROW_NAMES) if merge_rows else tuple(ROW_OF)
    names = ROW_NAMES if merge_rows else LABELS
    rows_present = [r for r in order if r in set(long["row"])] if len(long) else []
    for p in pens:
        for row in rows_present:
            cells = {"Penetration": f"{p * 100:g} %", "Controller": names[row]}
            any_cell = False
            for label in envs:
                here = long[(long["env"] == label) & (long["row"] == row) & (long["penetration"] == p)]
                for metric, (col, dec) in metrics.items():
                    sel = here[here["metric"] == metric]
                    text = _with_collisions(format_cell(sel.iloc[0].to_dict(), metric, dec), sel.iloc[0].to_dict()) \
                        if len(sel) else ""
                    any_cell |= bool(text)
                    cells[f"{label}: {col}"] = text
                per_controller = here.drop_duplicates("controller")
                cells[f"{label}: Collisions"] = str(int(per_controller["collisions"].sum())) if len(here) else ""
            if any_cell:
                table_rows.append(cells)
    return pd.DataFrame(table_rows), long


def markdown(df: pd.DataFrame) -> str:
    """A GitHub-flavoured markdown table (no extra dependency)."""
    if df.empty:
        return "_no finished runs_\n"
    cols = list(df.columns)
    lines = ["| " + " | ".join(cols) + " |", "| " + " | ".join("---" for _ in cols) + " |"]
    for _, r in df.iterrows():
        lines.append("| " + " | ".join(str(r[c]).replace("|", "\\|") for c in cols) + " |")
    return "\n".join(lines) + "\n"


def stabilization_table(df: pd.DataFrame) -> pd.DataFrame:
    """Paper Table I: per controller the minimum stabilising RV count (over seeds), the time to
    stabilise and the average speed once stable at that count (mean ± std over stable seeds)."""
    if df.empty:
        return pd.DataFrame()
    order = {c: i for i, c in enumerate(TABLE_I_ORDER)}
    rows = []
    df = df.assign(platoon=_to_float(df["platoon"]) if "platoon" in df else np.nan)

    def rank(item) -> tuple:  # the controller's place, then its search row before its platoon rows
        (controller, platoon), _ = item
        return order.get(controller, 99), -1.0 if pd.isna(platoon) else float(platoon)

    for (controller, platoon), g in sorted(df.groupby(["controller", "platoon"], dropna=False), key=rank):
        n = len(g)
        name = LABELS.get(controller, controller)
        if not pd.isna(platoon):  # EnduRL's platoon rows (paper Table I "Ours 20 %")
            name = f"{name}, {round(float(platoon) * 100):g} % platoon"
        # a ring brought to a halt has no speed spread: "stable", but it is stopped, not stabilised
        halted = np.isfinite(_to_float(g["min_rvs"])) & (_to_float(g["stable_mean_speed"]) < HALTED_RING_SPEED_MPS)
        ok = np.isfinite(_to_float(g["min_rvs"])) & ~halted
        mins = [int(m) for m in _to_float(g["min_rvs"][ok])]
        stable = g[ok]
        tried = f"{int(g['rvs_from'].min())}–{int(g['rvs_to'].max())}"
        if controller == "idm":
            tried = "no RVs (all IDM)"
        if halted.any():
            tried += f"; stops the ring on {int(halted.sum())} of {n} seeds"
        if not mins:
            rows.append({"Controller": name,
                         "Min. RVs": "never stable" if controller == "idm"
                         else "stops the ring" if halted.all()
                         else f"not stable with ≤ {int(g['rvs_to'].max())}",
                         "Time to stabilise (s)": "—", "Avg. speed once stable (m/s)": "—",
                         "Seeds stable": f"0/{n}", "RV counts searched": tried})
            continue
        t = summarize(stable["time_to_stabilize_s"].tolist(), "time")
        v = summarize(stable["stable_mean_speed"].tolist(), "speed")
        rows.append({"Controller": name,
                     "Min. RVs": f"{min(mins)}" if min(mins) == max(mins) else f"{min(mins)}–{max(mins)}",
                     "Time to stabilise (s)": format_cell(t, "time", 1),
                     "Avg. speed once stable (m/s)": format_cell(v, "speed", 2),
                     "Seeds stable": f"{len(mins)}/{n}", "RV counts searched": tried})
    return pd.DataFrame(rows)


# -- figures ------------------------------------------------------------------------------------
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


# -- the whole report -----------------------------------------------------------------------------
def failures_md(records: list[dict]) -> str:
    failed = [r for r in records if r.get("status") == "failed"]
    if not failed:
        return ""
    lines = [f"\n**{len(failed)} failed trial(s)** (not in the table; rerun the sweep to retry them):\n"]
    lines += [f"- `{r['key']}`: {(r.get('error') or '').splitlines()[0] if r.get('error') else 'error'}"
              for r in failed]
    return "\n".join(lines) + "\n"


def write_report(sweep_name: str, records: list[dict], results_dir: Path, trials_dir: Path,
                 figures: bool = True) -> dict:
    """Write every report file; returns ``{"files": [...], "summary": {...}}``."""
    results_dir = Path(results_dir)
    files: list[Path] = []
    ev = [r for r in records if r["stage"] == "evaluate"]
    st = [r for r in records if r["stage"] == "stability"]

    table, long = main_table(frame(ev, "evaluate"))
    head = (f"# {sweep_name}: main table\n\nmean ± std (number of seeds) over the perturbation window "
            f"(docs/method.md §6–7). TTC/DRAC/CAV/WAR: safety+stability RV; FE/throughput: efficiency RV. "
            f"TTC/DRAC over the RVs whose leader is an HV (IDM: all vehicles); Collisions: overlap episodes "
            f"summed over the seeds, and a cell from runs with collisions says so. "
            f"Network-wide and other measures: table_companion.md.\n\n")
    atomic_write_text(results_dir / "table.md", head + markdown(table) + failures_md(ev))
    atomic_write_text(results_dir / "table.csv", table.to_csv(index=False))
    atomic_write_text(results_dir / "table_values.csv", long.to_csv(index=False))
    files += [results_dir / "table.md", results_dir / "table.csv", results_dir / "table_values.csv"]
    companion, companion_long = main_table(frame(ev, "evaluate"), COMPANION_METRICS, merge_rows=False)
    head = (f"# {sweep_name}: beside the main table\n\nEvery controller alone, mean ± std (seeds) over the "
            f"perturbation window (docs/method.md §6): TTC/DRAC over all vehicles (network-wide, the basis of "
            f"the paper's classic bottleneck cells), the worst TTC and smallest gap of RVs behind RVs, time with "
            f"TTC < 4 s per vehicle-hour (TET, over the main table's vehicles), the fleet's fuel economy "
            f"(total miles / total gallons) and the share of RV steps SUMO's safe-speed check overrode.\n\n")
    atomic_write_text(results_dir / "table_companion.md", head + markdown(companion))
    atomic_write_text(results_dir / "table_companion.csv", companion.to_csv(index=False))
    atomic_write_text(results_dir / "table_companion_values.csv", companion_long.to_csv(index=False))
    files += [results_dir / f"table_companion.{ext}" for ext in ("md", "csv")] + \
        [results_dir / "table_companion_values.csv"]

    sdf = frame(st, "stability")
    stab = stabilization_table(sdf)
    head = (f"# {sweep_name}: stabilisation (paper Table I)\n\nRing, RVs take over after the warm-up, "
            f"stable = speed std across vehicles ≤ 0.2 m/s for 100 steps (docs/method.md §6.3). Time: mean ± std "
            f"(seeds) at the minimum stabilising RV count.\n\n")
    atomic_write_text(results_dir / "stabilization.md", head + markdown(stab) + failures_md(st))
    atomic_write_text(results_dir / "stabilization.csv", stab.to_csv(index=False))
    files += [results_dir / "stabilization.md", results_dir / "stabilization.csv"]

    def cell_text(s: dict, metric: str) -> str:
        return _with_collisions(format_cell(s, metric, TABLE_METRICS[metric][1]), s)

    versus = published.main_comparison(long, companion_long, ROW_NAMES,
                                       {m: col for m, (col, _) in TABLE_METRICS.items()}, cell_text)
    atomic_write_text(results_dir / "vs_paper.md", published.vs_paper_markdown(
        sweep_name, versus, published.table_i_comparison(stab, LABELS), markdown))
    files.append(results_dir / "vs_paper.md")

    if figures:
        fig_dir = results_dir / "figures"
        fig_dir.mkdir(parents=True, exist_ok=True)
        files += metric_figures(long, fig_dir)
        files += robustness_figures(frame(ev, "evaluate"), fig_dir)
        files += stabilization_figure(sdf, fig_dir)
        files += copy_run_figures(ev + st, trials_dir, fig_dir / "runs")
    summary = {"evaluate_finished": sum(r["status"] == "finished" for r in ev),
               "evaluate_failed": sum(r["status"] == "failed" for r in ev),
               "stability_finished": sum(r["status"] == "finished" for r in st),
               "stability_failed": sum(r["status"] == "failed" for r in st)}
    return {"files": files, "summary": summary}

"""The tables of a sweep's report in ``results/<sweep>/`` (docs/sweeps.md; docs/method.md §6, §7),
written by :func:`endurl.experiments.reports.write.write_report`.

- ``table.md`` / ``table.csv``: the paper's main table. Rows are penetration × controller,
  columns per environment (and density/inflow) the six metrics TTC, DRAC, FE, throughput,
  CAV, WAR; each cell ``mean ± std (n)`` over the seeds (sample std, ddof = 1); a learned cell
  trained under several training seeds gives the mean ± std over the trainings of each
  training's mean over the seeds, ``(3 trainings × 3 seeds)``. RL+L (ring)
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
  is known, with its direction against IDM (endurl/experiments/reports/published.py).
- ``figures/``: each metric against penetration per environment, the stabilisation times
  against RV count, and a copy of every per-run figure of the lowest seed.

Conventions: a TTC of ∞ (no closing approach in the window) is the safest value; when only
some seeds give ∞ the cell shows the finite seeds' mean and ``[k ∞]``. WAR is ``Unstable``
when traffic stabilised in no seed; when only some seeds give a WAR, the cell is over those
and says ``(k of n, m Unstable)``. Failed trials are not in the cells; they are listed below.
"""
from __future__ import annotations

import math

import numpy as np
import pandas as pd

from endurl.drivers.registry import CONTROLLER_NAMES, CONTROLLERS, Controller, policy_of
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


def summarize_trainings(g: pd.DataFrame, metric: str) -> dict:
    """A cell over several training seeds (Henderson et al., "Deep RL that matters"): the mean
    and sample std over the trainings of each training's mean over its evaluation seeds
    (:func:`summarize`), with the counts of every run."""
    per = []
    for _, sub in g.groupby("train_seed"):
        stable = list(sub["stable"]) if metric == "war" and "stable" in sub else None
        per.append(summarize(sub[metric].tolist(), metric, stable))
    means = np.array([t["mean"] for t in per if t["n_valid"]])
    return {"n": sum(t["n"] for t in per), "n_valid": sum(t["n_valid"] for t in per),
            "n_inf": sum(t["n_inf"] for t in per), "n_unstable": sum(t["n_unstable"] for t in per),
            "mean": float(means.mean()) if len(means) else math.nan,
            "std": float(means.std(ddof=1)) if len(means) > 1 else math.nan,
            "n_trainings": len(per), "n_trainings_valid": len(means)}


def format_cell(s: dict, metric: str, decimals: int) -> str:
    n = s["n"]
    if n == 0:
        return ""
    if s["n_valid"] == 0:
        if s["n_inf"] == n:
            return f"∞ ({n})"
        return f"Unstable ({n})" if metric == "war" and s.get("n_unstable") == n else f"n/a ({n})"
    body = f"{s['mean']:.{decimals}f}"
    trainings = s.get("n_trainings") or 0
    if trainings > 1:  # the spread is over the trainings: "(3 trainings × 3 seeds)"
        if s["n_trainings_valid"] > 1:
            body += f" ± {s['std']:.{decimals}f}"
        body += f" ({trainings} trainings × {n // trainings} seeds)"
        return body + (f" [{s['n_inf']} ∞]" if s["n_inf"] else "")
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
            if "train_seed" in g and g["train_seed"].nunique() > 1:
                s = summarize_trainings(g, metric)
            else:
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

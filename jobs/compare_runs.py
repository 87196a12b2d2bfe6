#!/usr/bin/env python
"""Compare two sweeps' runs.csv row by row: does one reproduce the other?

    python jobs/compare_runs.py results/paper-eval/runs.csv docs/results/ring-rl/runs.csv \
        --controllers endurl_safety endurl_safety_shielded endurl_efficiency rl_local --rtol 1e-9

Rows are matched on (stage, env, controller, penetration, density, inflow, seed, protocol) and the
trial's name (its key without the configuration hash: a stability platoon's ``-p20``); every
metric column both files have (run ids, keys, wall times and errors apart) is compared, NaN
equal to NaN and ∞ to ∞. Prints, per controller, the rows matched and the largest relative
difference, and the rows of one file the other lacks; exit status 1 when a matched value
differs by more than ``--rtol`` (relative to the larger magnitude), 2 for bad input.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd

KEYS = ["stage", "env", "controller", "penetration", "density", "inflow", "seed", "protocol", "trial"]
NOT_METRICS = {"status", "error", "run_id", "key", "wall_s"}


def read_runs(path: Path) -> pd.DataFrame:
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    df = pd.read_csv(path)
    missing = [k for k in ("controller", "seed", "key") if k not in df.columns]
    if missing:
        raise ValueError(f"{path}: not a runs.csv (no {missing[0]!r} column)")
    df["trial"] = df["key"].astype(str).str.rsplit("-", n=1).str[0]  # the hash covers how its policy was named
    return df


def compare(a: pd.DataFrame, b: pd.DataFrame, controllers: list[str] | None) -> tuple[pd.DataFrame, list[str]]:
    """Per controller: rows matched and the largest relative difference; and the unmatched rows."""
    keys = [k for k in KEYS if k in a.columns and k in b.columns]
    if controllers:
        a, b = a[a.controller.isin(controllers)], b[b.controller.isin(controllers)]
    metrics = [c for c in a.columns if c in b.columns and c not in NOT_METRICS and c not in keys
               and pd.api.types.is_numeric_dtype(a[c]) and pd.api.types.is_numeric_dtype(b[c])]
    m = a.merge(b, on=keys, how="outer", suffixes=("_a", "_b"), indicator=True)
    unmatched = [f"{'only in A' if r['_merge'] == 'left_only' else 'only in B'}: "
                 + ", ".join(f"{k}={r[k]}" for k in keys) for _, r in m[m._merge != "both"].iterrows()]
    both = m[m._merge == "both"]
    rows = []
    for controller, g in both.groupby("controller"):
        worst, where = 0.0, ""
        for c in metrics:
            x, y = g[f"{c}_a"].to_numpy(float), g[f"{c}_b"].to_numpy(float)
            same = (x == y) | (np.isnan(x) & np.isnan(y))
            scale = np.maximum(np.abs(x), np.abs(y))
            with np.errstate(invalid="ignore", divide="ignore"):
                rel = np.where(same, 0.0, np.abs(x - y) / np.where(scale > 0, scale, 1.0))
            rel = np.where(np.isnan(rel), np.inf, rel)
            if rel.size and rel.max() > worst:
                worst, where = float(rel.max()), c
        rows.append({"controller": controller, "rows": len(g), "metrics": len(metrics),
                     "max_rel_diff": worst, "worst_metric": where or "-"})
    return pd.DataFrame(rows), unmatched


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("a", type=Path, help="runs.csv A (e.g. the rerun)")
    ap.add_argument("b", type=Path, help="runs.csv B (e.g. the published one)")
    ap.add_argument("--controllers", nargs="+", help="compare these controllers only")
    ap.add_argument("--rtol", type=float, default=1e-9, help="largest relative difference allowed (default 1e-9)")
    args = ap.parse_args(argv)
    try:
        table, unmatched = compare(read_runs(args.a), read_runs(args.b), args.controllers)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if table.empty:
        print("error: no rows in common", file=sys.stderr)
        return 2
    print(table.to_string(index=False))
    for line in unmatched:
        print(line)
    bad = table[table.max_rel_diff > args.rtol]
    print(f"{int(table.rows.sum())} rows matched; "
          + ("every metric equal within rtol " + f"{args.rtol:g}" if bad.empty else
             f"{len(bad)} controller(s) differ beyond rtol {args.rtol:g}: {', '.join(bad.controller)}"))
    return 1 if not bad.empty else 0


if __name__ == "__main__":
    sys.exit(main())

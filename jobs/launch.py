#!/usr/bin/env python
"""Run a sweep file: the one entry point of every study (docs/sweeps.md).

    python jobs/launch.py tune_configs/quick.yaml              # run (resumes an interrupted sweep)
    python jobs/launch.py tune_configs/paper.yaml --dry-run    # print stages, trial counts, resources
    python jobs/launch.py SWEEP.yaml --address 127.0.0.1:6379  # on a running Ray cluster (or RAY_ADDRESS)
    python jobs/launch.py SWEEP.yaml --fresh                   # forget earlier results of this sweep

The sweep is validated before anything starts: an unknown key, a wrong type or an impossible
value is one line naming the field, exit status 2. Exit status 1 means the sweep finished but
some trials failed (they are listed in results/<name>/table.md and retried by a rerun).
Results: results/<name>/; tracking: mlruns/mlflow.db (``make ui``). See docs/sweeps.md.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from endurl.experiments.sweeps.loading import load_sweep
from endurl.experiments.sweeps.schema import SweepError


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sweep", type=Path, help="sweep file (YAML), e.g. tune_configs/quick.yaml")
    p.add_argument("--dry-run", action="store_true", help="print the plan (stages, trial counts) without running")
    p.add_argument("--address", help="address of a running Ray cluster, e.g. 127.0.0.1:6379 "
                                     "(default: $RAY_ADDRESS, then the sweep's ray.address, else a local Ray)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--resume", dest="fresh", action="store_false", default=False,
                   help="keep finished trials and run only the missing or failed ones (default)")
    g.add_argument("--fresh", dest="fresh", action="store_true",
                   help="start over: delete this sweep's results and MLflow runs first")
    p.add_argument("--verbose", action="store_true", help="show the trials' own output (Ray worker logs)")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    try:
        sweep = load_sweep(args.sweep)
    except SweepError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    address = args.address or os.environ.get("RAY_ADDRESS") or sweep.ray.address
    from endurl.experiments.sweeps.describe import describe_plan
    from endurl.experiments.sweeps.driver import _sigterm_as_interrupt, run_sweep
    from endurl.experiments.sweeps.plan import build_plan
    from endurl.experiments.sweeps.records import ResultStore, results_dir

    if args.dry_run:
        plan = build_plan(sweep)
        keys = [t.key for sp in plan for t in sp.trials]
        done = set() if args.fresh else ResultStore(results_dir(sweep)).finished(keys)
        cpus = None if address else float(sweep.ray.num_cpus or os.cpu_count() or 1)
        print(describe_plan(sweep, plan, done, cpus, address))
        return 0
    _sigterm_as_interrupt()
    try:
        failed = run_sweep(sweep, str(args.sweep), address=address, fresh=args.fresh, verbose=args.verbose)
    except SweepError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: finished trials are kept; run the same command again to resume", file=sys.stderr)
        return 130
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

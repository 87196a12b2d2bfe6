#!/usr/bin/env python
"""Train a Congestion Stage Classifier (docs/method.md §4) for one environment and log it to MLflow.

Collects data over a grid of densities (ring) or inflows (bottleneck) and seeds, each run in
its own process, trains with a held-out test split, logs the run (tags stage=csc, env,
config_key) and prints the held-out test accuracy. A CSC with the same configuration already
in the store is reused unless --force.

    python jobs/train_csc.py --env ring --preset quick
    python jobs/train_csc.py --env bottleneck --preset paper --tracking-uri sqlite:////abs/mlflow.db
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",") if x.strip()]


def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()]


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    from endurl.sim.networks import NETWORKS

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", required=True, help=" or ".join(NETWORKS))
    p.add_argument("--preset", default="quick", help="quick (minutes) or paper (the paper's budgets, docs/csc.md)")
    p.add_argument("--conditions", type=_floats, help="densities veh/km (ring) or inflows veh/h (bottleneck), comma-separated")
    p.add_argument("--seeds", type=_ints, help="collection seeds, comma-separated")
    p.add_argument("--steps", type=int, help="steps per collection run")
    p.add_argument("--epochs", type=int, help="training epochs")
    p.add_argument("--max-per-group", type=int, help="cap on samples per (transition, class) group")
    p.add_argument("--train-seed", type=int, help="seed of the split sampling and the training")
    p.add_argument("--tracking-uri", default=None, help="MLflow store (default sqlite:///<repo>/mlruns/mlflow.db)")
    p.add_argument("--artifact-root", type=Path, default=None,
                   help="artifact directory for a new experiment (default <repo>/mlruns/artifacts)")
    p.add_argument("--experiment", default="csc", help="MLflow experiment name")
    p.add_argument("--data-dir", type=Path, default=None, help="where the collected parquet files go "
                   "(default <repo>/results/csc_data/<env>-<config key>)")
    p.add_argument("--workers", type=int, default=2, help="collection processes")
    p.add_argument("--force", action="store_true", help="train even if this configuration exists")
    return p.parse_args(argv)


def build_config(args: argparse.Namespace):
    from endurl.csc.train import CSCConfig

    overrides = {k: v for k, v in {
        "conditions": args.conditions, "seeds": args.seeds, "steps": args.steps, "epochs": args.epochs,
        "max_per_group": args.max_per_group, "train_seed": args.train_seed}.items() if v is not None}
    if args.workers < 1:
        raise ValueError(f"workers: must be at least 1, got {args.workers}")
    return CSCConfig.preset(args.env, args.preset, **overrides)


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    try:
        config = build_config(args)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    from endurl.experiments.tracking.store import default_artifact_root, default_tracking_uri
    from endurl.experiments.training.csc import obtain_csc

    tracking_uri = args.tracking_uri or default_tracking_uri(ROOT)
    artifact_root = args.artifact_root or default_artifact_root(ROOT)
    data_dir = args.data_dir or ROOT / "results" / "csc_data" / f"{config.env}-{config.key()}"
    print(f"CSC {config.env} preset={args.preset} key={config.key()} runs={len(config.runs())} "
          f"steps={config.steps} epochs={config.epochs}", flush=True)
    t0 = time.perf_counter()

    def progress(row: dict) -> None:
        print(f"  epoch {row['epoch']:3d}  loss {row['train_loss']:.4f}  train {row['train_accuracy']:.4f}  "
              f"val {row['val_accuracy']:.4f}", flush=True)

    out = obtain_csc(config, tracking_uri, args.experiment, data_dir, workers=args.workers, reuse=not args.force,
                     artifact_root=artifact_root, log=lambda m: print(m, flush=True), progress=progress)
    wall = time.perf_counter() - t0
    if out.class_counts:
        for part, counts in out.class_counts.items():
            print(f"  {part:5s} " + "  ".join(f"{k}={v}" for k, v in counts.items()))
    if out.test_accuracy is not None:
        print(f"test_accuracy={out.test_accuracy:.4f}  training_wall_s={out.training_wall_s:.1f}  "
              f"collection_wall_s={out.collection_wall_s:.1f}  total_wall_s={wall:.1f}")
    print(f"model_uri={out.model_uri}")
    print(json.dumps({"env": out.env, "config_key": out.config_key, "run_id": out.run_id, "model_uri": out.model_uri,
                      "reused": out.reused, "test_accuracy": out.test_accuracy, "class_counts": out.class_counts,
                      "training_wall_s": out.training_wall_s, "collection_wall_s": out.collection_wall_s,
                      "total_wall_s": wall, "tracking_uri": tracking_uri}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python
"""Copy the policies a sweep trained into the shipped set (policies/), framework-free.

    python jobs/ship_policies.py results/ring-rl --out policies/ring
    python jobs/ship_policies.py results/bottleneck-rl --out policies/bottleneck

Each finished train trial's kept policy (the last finished of each name) becomes ``<out>/<name>/`` with ``policy.json``,
``actor.npz`` (endurl/rl/policy.py) and the CSC it observes with. ``policy.json`` gains the
observation and action spaces, the action mapping, the git commit the policy was trained at
(its MLflow training run's lineage), the trial it came from and a check: a fixed observation and
the deterministic action the policy gives on it (tests/test_policies.py holds every shipped
policy to it). A follower's ``leader`` names the leader shipped beside it. Names: ``safety-leader``,
``safety-follower``, ``efficiency-leader``, ``efficiency-follower``, ``rl-local`` in the ring;
``safety``, ``efficiency``, ``rl-global`` in the bottleneck.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from endurl.rl.policy import ship_policy

KIND = {"endurl_safety": "safety", "endurl_efficiency": "efficiency", "rl_local": "rl", "rl_global": "rl"}


def shipped_name(meta: dict) -> str:
    """``safety-leader`` etc. (module doc)."""
    kind, role = KIND[meta["controller"]], meta["role"]
    if meta["controller"].startswith("rl_"):
        return f"rl-{role}"
    return kind if meta["env"] == "bottleneck" else f"{kind}-{role}"


def training_lineage(store: Path, run_id: str | None) -> dict:
    """The git commit (and whether the checkout had changes) of the MLflow run that trained it."""
    from endurl.experiments.tracking.runs import run_lineage

    return run_lineage(store, run_id)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("results", type=Path, help="a sweep's results directory (results/<name>)")
    ap.add_argument("--out", type=Path, required=True, help="where the policies go, e.g. policies/ring")
    ap.add_argument("--store", type=Path, default=Path("mlruns"), help="the MLflow store the sweep tracked to")
    args = ap.parse_args(argv)
    trials = sorted((args.results / "trials").glob("train-*"))
    found = []
    for trial in trials:
        record = trial / "record.json"
        pdir = trial / "policy"
        if not (record.is_file() and (pdir / "policy.json").is_file()):
            continue
        rec = json.loads(record.read_text())
        if rec.get("status") != "finished":
            continue
        found.append((trial, pdir, rec))
    if not found:
        print(f"{args.results}: no finished train trials", file=sys.stderr)
        return 2
    # a results directory keeps the trials of earlier recipes too: per name, the last one finished
    newest: dict[str, tuple] = {}
    for item in found:
        name = shipped_name(json.loads((item[1] / "policy.json").read_text()))
        if name not in newest or str(item[2].get("ended_at")) > str(newest[name][2].get("ended_at")):
            newest[name] = item
    found = sorted(newest.values(), key=lambda item: item[0].name)
    shipped: dict[str, Path] = {}
    followers = []
    for trial, pdir, rec in found:
        meta = json.loads((pdir / "policy.json").read_text())
        name = shipped_name(meta)
        if meta.get("leader"):
            followers.append((name, trial, pdir, rec, meta))
            continue
        shipped[meta["key"]] = ship_policy(pdir, args.out / name, source=f"{args.results.name}/trials/{trial.name}",
                                           lineage=training_lineage(args.store, rec.get("run_id")))
    for name, trial, pdir, rec, meta in followers:
        leader_key = json.loads((pdir / meta["leader"] / "policy.json").read_text())["key"]
        if leader_key not in shipped:
            print(f"{trial}: its leader {leader_key} is not among the trials shipped", file=sys.stderr)
            return 2
        shipped[meta["key"]] = ship_policy(pdir, args.out / name, source=f"{args.results.name}/trials/{trial.name}",
                                           lineage=training_lineage(args.store, rec.get("run_id")),
                                           leader=Path("..") / shipped[leader_key].name)
    for path in shipped.values():
        size = sum(f.stat().st_size for f in path.iterdir())
        print(f"{path}: {size / 1024:.0f} KB")
    stale = [d for d in args.out.iterdir() if d.is_dir() and d not in shipped.values()] if args.out.is_dir() else []
    for d in stale:
        shutil.rmtree(d)
        print(f"{d}: removed (no such policy in {args.results})")
    return 0


if __name__ == "__main__":
    sys.exit(main())

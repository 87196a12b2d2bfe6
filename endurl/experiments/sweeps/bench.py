"""Evaluation throughput of the sweep driver: runs per hour of a fixed small evaluation grid, and
where each run's seconds go (``jobs/bench.py --evaluation``).

The grid is the robustness study's kind of run at the study's budgets: the 260 m ring and the
3600 veh/h bottleneck, IDM, FollowerStopper and a shipped learned policy on each, 5 % RVs, seeds
0-2 (18 runs, two at a time on 2 cores). It runs through ``jobs/launch.py`` of a checkout
(``code``: this one by default, or another, e.g. an older commit in a ``git worktree``, so that
two versions are measured back to back on the same machine) in a fresh store, and reads back
what the sweep wrote: the evaluate stage's wall time (``stage_times.json``) and each trial's
record and summary.

Seconds per run (means over the runs):

- ``slot_s``: the stage's wall time × trials at a time / runs;
- ``simulation_s``: SUMO and the controllers (the metrics' ``wall_s``);
- ``metrics_s``, ``figures_s``, ``setup_s`` (building the controller, loading a policy): from the
  record's ``timings`` where the checkout writes them;
- ``tracking_s``: the launcher's logging of the run (record, runs.csv, MLflow), where recorded;
- ``startup_s``: the rest of the slot (worker start, imports, Tune's scheduling);
- ``outside_trial_s`` (slot − the trial function's wall time) and ``inside_trial_other_s``
  (the trial function's time that is not simulation) are given for every checkout alike.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import yaml

CONCURRENCY = 2
SEEDS = [0, 1, 2]


def bench_sweep(work: Path, policies: Path) -> dict:
    """The benchmark's sweep: ring and bottleneck, classic and learned, 5 %, three seeds."""
    return {
        "name": "bench-evaluation",
        "description": "evaluation throughput benchmark (jobs/bench.py --evaluation)",
        "tracking": {"store": str(work / "mlruns")},
        "results_dir": str(work / "results"),
        "ray": {"num_cpus": CONCURRENCY, "cpus_per_trial": 1},
        "stages": {
            "evaluate": {
                "protocol": "perturbed",
                "envs": {"ring": {"densities": [84.615], "controllers": ["idm", "fs", "endurl_safety"]},
                         "bottleneck": {"inflows": [3600], "controllers": ["idm", "fs", "endurl_efficiency"]}},
                "controllers": ["idm", "fs", "endurl_safety", "endurl_efficiency"],
                "penetrations": [0.05],
                "seeds": SEEDS,
                "policies": {"endurl_safety": str(policies / "ring" / "safety-leader"),
                             "endurl_efficiency": str(policies / "bottleneck" / "efficiency")},
            },
            "report": {"figures": False},
        },
    }


def _mean(values: list[float | None]) -> float | None:
    known = [v for v in values if v is not None]
    return round(sum(known) / len(known), 3) if known and len(known) == len(values) else None


def seconds_per_run(records: list[dict], summaries: dict[str, dict], stage_wall_s: float, concurrency: int) -> dict:
    """The split of module docstring from the sweep's records (``timings``, ``tracking_s`` where
    the checkout wrote them) and summaries."""
    n = len(records)
    slot = stage_wall_s * concurrency / n
    timing = {part: _mean([(r.get("timings") or {}).get(f"{part}_s") for r in records])
              for part in ("setup", "metrics", "figures")}
    simulation = _mean([summaries[r["key"]].get("wall_s") for r in records])
    trial = _mean([r.get("wall_s") for r in records])
    tracking = _mean([r.get("tracking_s") for r in records])
    known = [v for v in (simulation, timing["metrics"], timing["figures"], tracking) if v is not None]
    return {"slot_s": round(slot, 3), "startup_s": round(max(0.0, slot - sum(known)), 3),
            "simulation_s": simulation, "metrics_s": timing["metrics"], "figures_s": timing["figures"],
            "setup_s": timing["setup"], "tracking_s": tracking,
            "outside_trial_s": round(slot - trial, 3) if trial is not None else None,
            "inside_trial_other_s": round(trial - simulation, 3) if None not in (trial, simulation) else None}


def bench_evaluation(code: Path, work: Path, policies: Path, python: str = sys.executable) -> dict:
    """Run the benchmark grid with ``code``'s launcher in ``work`` (its results and store) and
    measure it."""
    code, work = Path(code).resolve(), Path(work).resolve()
    work.mkdir(parents=True, exist_ok=True)
    sweep = work / "bench-evaluation.yaml"
    sweep.write_text(yaml.safe_dump(bench_sweep(work, Path(policies).resolve())))
    env = {**{k: v for k, v in os.environ.items() if k not in ("RAY_ADDRESS", "ENDURL_FAIL_TRIALS")},
           "PYTHONPATH": str(code)}
    t0 = time.perf_counter()
    done = subprocess.run([python, str(code / "jobs" / "launch.py"), str(sweep), "--fresh"], cwd=code, env=env,
                          capture_output=True, text=True, check=False)
    launch_wall = time.perf_counter() - t0
    if done.returncode != 0:
        raise RuntimeError(f"bench --evaluation: the sweep failed (exit {done.returncode}):\n{done.stdout[-2000:]}"
                           f"\n{done.stderr[-2000:]}")
    results = work / "results" / "bench-evaluation"
    trials = sorted((results / "trials").glob("*/record.json"))
    records = [json.loads(p.read_text()) for p in trials]
    summaries = {r["key"]: json.loads((p.parent / "summary.json").read_text()) for r, p in zip(records, trials)}
    stage_wall = json.loads((results / "stage_times.json").read_text())["evaluate"]
    by_kind: dict[str, list[dict]] = {}
    for r in records:
        learned = "learned" if str(r["params"]["controller"]).startswith(("endurl", "rl_")) else "classic"
        by_kind.setdefault(f"{r['params']['env']}_{learned}", []).append(r)
    return {
        "code": str(code),
        "runs": len(records),
        "trials_at_a_time": CONCURRENCY,
        "evaluate_stage_wall_s": stage_wall,
        "launch_wall_s": round(launch_wall, 1),
        "runs_per_hour": round(len(records) / stage_wall * 3600, 1),
        "seconds_per_run": seconds_per_run(records, summaries, stage_wall, CONCURRENCY),
        "trial_wall_s_by_kind": {k: _mean([r.get("wall_s") for r in v]) for k, v in sorted(by_kind.items())},
        "simulation_s_by_kind": {k: _mean([summaries[r["key"]].get("wall_s") for r in v])
                                 for k, v in sorted(by_kind.items())},
        "workers": len({(r.get("worker") or {}).get("pid") for r in records}) if records[0].get("worker") else None,
    }

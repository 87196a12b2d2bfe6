"""Warm workers: an evaluation run in a Ray actor that ran other runs before it gives the same
metrics as the same run in a fresh process (ring and bottleneck, classic and learned).

One real sweep (Ray, SUMO, MLflow) runs ten short evaluations in one worker
(``max_concurrent_trials: 1``); every run that was not the worker's first is then run again in a
fresh process of its own, through the same trial function, and its ``summary.json`` compared.
"""
from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest
import yaml
from conftest import PYTHON, ROOT

pytestmark = pytest.mark.integration

SHIPPED = ROOT / "policies"
# wall times and the paths of figures differ from run to run by nature; every other value must not
NOT_COMPARED = {"wall_s", "figures"}


def _sweep(tmp_path: Path) -> Path:
    data = {
        "name": "warm",
        "tracking": {"store": str(tmp_path / "store")},
        "results_dir": str(tmp_path / "results"),
        "ray": {"num_cpus": 1, "max_concurrent_trials": 1},
        "stages": {"evaluate": {
            "envs": {"ring": {"densities": [84.615], "controllers": ["idm", "fs", "endurl_safety"]},
                     "bottleneck": {"inflows": [3600], "controllers": ["idm", "endurl_efficiency"]}},
            "controllers": ["idm", "fs", "endurl_safety", "endurl_efficiency"],
            "penetrations": [0.05], "seeds": [0, 1], "steps_scale": 0.05,
            "policies": {"endurl_safety": str(SHIPPED / "ring" / "safety-leader"),
                         "endurl_efficiency": str(SHIPPED / "bottleneck" / "efficiency")}}},
    }
    path = tmp_path / "warm.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


FRESH = """
import json, sys
from pathlib import Path
from endurl.experiments.sweeps.loading import load_sweep
from endurl.experiments.sweeps.plan import build_plan
from endurl.experiments.sweeps.trials import evaluate_trial
sweep_file, key, out_dir, context = sys.argv[1], sys.argv[2], Path(sys.argv[3]), json.loads(sys.argv[4])
out_dir.mkdir(parents=True)
trial = next(t for sp in build_plan(load_sweep(sweep_file)) for t in sp.trials if t.key == key)
evaluate_trial(trial.params, out_dir, {**context, "request": trial.request, "figures": False})
"""


def _summary(path: Path) -> dict:
    return {k: v for k, v in json.loads(path.read_text()).items() if k not in NOT_COMPARED}


def test_a_reused_worker_gives_the_metrics_of_a_fresh_one(tmp_path):
    sweep = _sweep(tmp_path)
    done = subprocess.run([PYTHON, "jobs/launch.py", str(sweep)], cwd=ROOT, capture_output=True, text=True,
                          timeout=900, check=False)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    trials = tmp_path / "results" / "warm" / "trials"
    records = [json.loads(p.read_text()) for p in sorted(trials.glob("*/record.json"))]
    assert len(records) == 10 and all(r["status"] == "finished" for r in records)
    assert len({r["worker"]["pid"] for r in records}) == 1  # one worker ran them all
    assert sorted(r["worker"]["trials_before"] for r in records) == list(range(10))
    # the lowest seed draws its figures (the report's), the others do not
    assert all(bool(r["figures"]) == (r["params"]["seed"] == 0) for r in records)

    reused = [r for r in records if r["worker"]["trials_before"] > 0]
    kinds = {(r["params"]["env"], r["params"]["controller"]) for r in reused}
    assert kinds == {("ring", "idm"), ("ring", "fs"), ("ring", "endurl_safety"), ("bottleneck", "idm"),
                     ("bottleneck", "endurl_efficiency")}
    context = {"root": str(ROOT), "trials_dir": str(trials)}
    for r in reused:
        out = tmp_path / "fresh" / r["key"]
        fresh = subprocess.run([PYTHON, "-c", FRESH, str(sweep), r["key"], str(out), json.dumps(context)],
                               cwd=ROOT, capture_output=True, text=True, timeout=600, check=False)
        assert fresh.returncode == 0, fresh.stderr[-3000:]
        warm, cold = _summary(trials / r["key"] / "summary.json"), _summary(out / "summary.json")
        assert warm == cold, (r["key"], {k: (warm.get(k), cold.get(k)) for k in warm if warm.get(k) != cold.get(k)})

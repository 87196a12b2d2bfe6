"""The CSC on real SUMO (docs/method.md §4), small: collection, the quick job, and a forming wave.

Each simulation runs in its own process (libsumo: one per process).
"""
import json

import pandas as pd
import pytest
from conftest import run_job

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def quick_ring(tmp_path_factory):
    """The quick ring CSC, trained by the job into a fresh tracking store."""
    d = tmp_path_factory.mktemp("csc")
    uri = f"sqlite:///{d / 'mlflow.db'}"
    res = run_job("jobs/train_csc.py", "--env", "ring", "--preset", "quick", "--tracking-uri", uri,
                  "--artifact-root", str(d / "artifacts"), "--data-dir", str(d / "data"), timeout=400)
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    return {"dir": d, "uri": uri, "summary": summary, "stdout": res.stdout}


def test_quick_job_logs_a_usable_model(quick_ring):
    # (its wall time is a benchmark figure, not a test: see jobs/bench.py)
    s = quick_ring["summary"]
    assert not s["reused"] and s["test_accuracy"] >= 0.85
    assert f"test_accuracy={s['test_accuracy']:.4f}" in quick_ring["stdout"]
    assert set(s["class_counts"]["test"]) == {"leaving", "forming", "free_flow", "congested", "undefined", "no_vehicle"}
    code = (
        "import json, sys, mlflow, numpy as np\n"
        "from endurl.experiments.tracking.csc import find_existing_csc\n"
        "from endurl.experiments.tracking.fetch import load_csc\n"
        "from endurl.csc.train import CSCConfig\n"
        f"uri = {quick_ring['uri']!r}\n"
        "c = mlflow.MlflowClient(uri); run = c.get_run(sys.argv[1])\n"
        "hist = c.get_metric_history(run.info.run_id, 'val_accuracy')\n"
        "arts = [a.path for a in c.list_artifacts(run.info.run_id, 'figures')]\n"
        "clf = load_csc('runs:/' + sys.argv[1] + '/model', tracking_uri=uri)\n"
        "found = find_existing_csc(uri, 'ring', CSCConfig.preset('ring', 'quick').key())\n"
        "print(json.dumps({'tags': run.data.tags, 'test_accuracy': run.data.metrics['test_accuracy'],\n"
        "  'epochs': len(hist), 'figures': arts, 'pred': clf.predict(np.full((1, 20), -1, np.float32)).tolist(),\n"
        "  'found': found, 'params': run.data.params}))\n"
    )
    res = run_job("-c", code, s["run_id"])
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["tags"]["stage"] == "csc" and out["tags"]["env"] == "ring" and out["tags"]["config_key"] == s["config_key"]
    assert out["test_accuracy"] == pytest.approx(s["test_accuracy"])
    assert out["epochs"] == int(out["params"]["epochs"]) == 15
    assert sorted(out["figures"]) == ["figures/clusters.png", "figures/confusion_matrix.png"]
    assert out["pred"] == [5]  # an empty zone (the RV alone, padding −1 elsewhere) is No vehicle
    assert out["found"] == s["model_uri"]


def test_same_configuration_is_reused_not_retrained(quick_ring):
    d = quick_ring["dir"]
    res = run_job("jobs/train_csc.py", "--env", "ring", "--preset", "quick", "--tracking-uri", quick_ring["uri"],
                  "--data-dir", str(d / "data"))
    assert res.returncode == 0, res.stderr[-3000:]
    s = json.loads(res.stdout.strip().splitlines()[-1])
    assert s["reused"] and s["model_uri"] == quick_ring["summary"]["model_uri"]
    assert "collecting" not in res.stdout


FORMING_WAVE = r"""
import json, sys
import numpy as np
from endurl.csc.labels import CongestionStage as S
from endurl.csc.observation import zone_labels
from endurl.envs.scenario import Scenario, StepOverride
from endurl.experiments.tracking.fetch import load_csc
from endurl.sim.networks import RingNetwork

clf = load_csc(sys.argv[1], tracking_uri=sys.argv[2])
net = RingNetwork(length_m=260.0)
P = 300  # 30 s: the ring has settled into uniform flow, no wave yet
rows = []
with Scenario(net, 0.05, seed=0) as sc:   # one RV, rv_00; hv_01 is its leader
    for k in range(P + 80):
        # the 4th car ahead of the RV (≈ 47 m, inside the zone) brakes hard for 2 s
        ov = StepOverride(["hv_04"], np.array([-3.0])) if P <= k < P + 20 else None
        s = sc.step(override=ov)
        rv = s.index["rv_00"]
        lead = s.leader[rv]
        rows.append({"step": k, "pred": int(clf.predict_state(s, [rv], net.length_m)[0]),
                     "label": int(zone_labels(s, [rv], net.length_m, "ring")[0]),
                     "leader": s.ids[lead], "leader_accel": float(s.accel_mps2[lead])})
print(json.dumps(rows))
"""


def test_forming_is_reported_before_the_leader_brakes(quick_ring):
    res = run_job("-c", FORMING_WAVE, quick_ring["summary"]["model_uri"], quick_ring["uri"])
    assert res.returncode == 0, res.stderr[-3000:]
    df = pd.DataFrame(json.loads(res.stdout.strip().splitlines()[-1]))
    P, FORMING = 300, 1
    after = df[df.step >= P]
    assert (df.leader == "hv_01").all()
    assert not (df[(df.step >= P - 50) & (df.step < P)].pred == FORMING).any()  # nothing forming before
    brakes = after[after.leader_accel <= -0.5].step.min()  # the leader's first clear braking
    forming = after[after.pred == FORMING].step.min()
    assert pd.notna(forming) and pd.notna(brakes)  # both happen
    assert forming < brakes, (forming, brakes)
    assert (after[after.step < brakes].label == FORMING).any()  # it was a real forming wave


COLLECT = r"""
import json, sys
from endurl.envs.csc_collection import collect_run
df = collect_run(sys.argv[1], float(sys.argv[2]), 0, int(sys.argv[3]), record_from=int(sys.argv[4]))
df.to_parquet(sys.argv[5], index=False)
"""


@pytest.mark.parametrize("env,level,steps,record_from", [("ring", 100, 400, 0), ("bottleneck", 4000, 260, 200)])
def test_collect_run_every_vehicle_observes_and_targets_are_ten_steps_ahead(tmp_path, env, level, steps, record_from):
    path = tmp_path / "s.parquet"
    res = run_job("-c", COLLECT, env, str(level), str(steps), str(record_from), str(path))
    assert res.returncode == 0, res.stderr[-3000:]
    df = pd.read_parquet(path)
    assert df.step.min() == record_from and df.step.max() == steps - 1 - 10
    if env == "ring":
        assert df.groupby("step").size().eq(22).all()  # all 22 cars are observers
    else:
        assert df.groupby("step").size().min() > 50 and df.obs_01.max() > 0
    key = df.set_index(["vehicle_id", "step"])["label"]
    fut = df.set_index(["vehicle_id", "step"])["label_future"]
    both = fut.index.intersection(pd.MultiIndex.from_arrays([key.index.get_level_values(0),
                                                            key.index.get_level_values(1) - 10]))
    assert len(both) > 0
    shifted = key.copy()
    shifted.index = pd.MultiIndex.from_arrays([key.index.get_level_values(0), key.index.get_level_values(1) - 10])
    assert (fut.loc[both] == shifted.loc[both]).all()
    assert df["run_id"].nunique() == 1 and df.columns[:6].tolist() == ["run_id", "env", "condition", "seed", "step", "vehicle_id"]


@pytest.mark.parametrize("args,field", [
    (["--env", "highway"], "env"),
    (["--env", "ring", "--conditions", "250"], "conditions"),
    (["--env", "ring", "--epochs", "0"], "epochs"),
    (["--env", "bottleneck", "--preset", "huge"], "preset"),
])
def test_job_bad_input_is_one_clear_line(tmp_path, args, field):
    res = run_job("jobs/train_csc.py", *args, "--tracking-uri", f"sqlite:///{tmp_path / 'm.db'}",
                  "--data-dir", str(tmp_path / "d"))
    assert res.returncode == 2
    lines = [ln for ln in res.stderr.strip().splitlines() if ln]
    assert len(lines) == 1 and lines[0].startswith(f"error: {field}"), res.stderr
    assert not (tmp_path / "d").exists() and not (tmp_path / "m.db").exists()

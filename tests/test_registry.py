"""The model registry on a real sqlite store (docs/sweeps.md, "Model registry"): CSCs and policies
as registered versions with their configuration key, budget, lineage and aliases; no second
version for a reused model; ``models:/NAME@ALIAS`` and ``models:/NAME/VERSION`` resolved to
directories the loaders read; a sweep naming a version that does not exist refused in one line
before anything starts. The end-to-end sweep with a tiny training is the integration test below."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from conftest import PYTHON, ROOT
from test_launch_integration import _alive, _descendants

from endurl.experiments.sweeps.loading import parse_sweep
from endurl.experiments.sweeps.plan import build_plan
from endurl.experiments.sweeps.schema import SweepError
from endurl.experiments.tracking.registry import CHAMPION, resolve_references
from endurl.experiments.tracking.runs import KIND, PARENT, Tracker

LEADER = "endurl-ring-safety-leader"


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """A store with one experiment, shared by the unit tests (creating a store takes seconds)."""
    root = tmp_path_factory.mktemp("lab")
    return root, Tracker(root / "mlruns", "lab", "lab")


def fake_policy(root: Path, key: str, csc: str | None = None) -> Path:
    """A policy directory as ``endurl.rl.train`` writes it, without the weights."""
    d = root / key
    (d / "checkpoint" / "learner_group" / "learner" / "rl_module" / "leader").mkdir(parents=True)
    (d / "policy.json").write_text(json.dumps({
        "controller": "endurl_safety", "role": "leader", "env": "ring", "penetration": 0.05, "obs_size": 9,
        "module_id": "leader", "key": key, "csc": csc, "spec": {"iterations": 3, "train_batch_size": 200}}))
    return d


def train_record(tracker: Tracker, policy_dir: Path, reused: bool) -> dict:
    """A finished train trial as the driver records it: the training run logged the policy directory."""
    run_id = tracker.start(f"train-{policy_dir.name}-{time.time_ns()}", {"stage": "train"})
    tracker.client.log_artifacts(run_id, str(policy_dir), artifact_path="policy")
    tracker.client.set_terminated(run_id)
    return {"key": "train-ring-endurl_safety-p5-x", "run_id": run_id, "status": "finished",
            "params": {"policy": "endurl_safety", "env": "ring", "penetration": 0.05, "iterations": 3},
            "metrics": {"role": "leader", "policy_key": policy_dir.name, "trained_penetration": 0.05,
                        "reused": reused, "iterations_done": 3, "env_steps": 600.0}}


def fake_csc(tracker: Tracker) -> dict:
    """A CSC logged by ``endurl.experiments.tracking.csc.log_csc_run`` into the tracker's experiment (an
    untrained network, a few samples; tags ``stage=csc``, ``env``: the train stage's ``csc: auto``
    finds it) and the driver's record of its train trial."""
    from endurl.csc.model import CongestionStageClassifier, CSCNet
    from endurl.csc.train import CSCConfig, CSCTrainResult
    from endurl.experiments.tracking.csc import log_csc_run

    rng = np.random.default_rng(0)
    config = CSCConfig.preset("ring", "quick")
    samples = pd.DataFrame(rng.uniform(size=(60, 20)), columns=[f"obs_{i:02d}" for i in range(20)])
    samples["label_future"] = np.arange(60) % 6
    history = pd.DataFrame({"epoch": [0], "train_loss": [1.0], "train_accuracy": [0.2], "val_loss": [1.0],
                            "val_accuracy": [0.2]})
    result = CSCTrainResult(env="ring", classifier=CongestionStageClassifier(CSCNet()), history=history, best_epoch=0,
                            test_accuracy=0.2, confusion=np.eye(6, dtype=int), class_counts={"train": {"leaving": 60}},
                            balance_info={}, splits={}, wall_s=1.0, test_X=samples.iloc[:, :20].to_numpy(np.float32),
                            test_y=samples["label_future"].to_numpy(), test_pred=samples["label_future"].to_numpy())
    experiment = tracker.client.get_experiment(tracker.experiment_id).name
    run_id = log_csc_run(result, config, tracker.uri, experiment, tags={"trial_key": "csc-ring-train-x"},
                         cluster_points=30, samples=samples, samples_source=str(tracker.store_dir))
    return {"key": "csc-ring-train-x", "status": "finished", "model_uri": f"runs:/{run_id}/model",
            "params": {"env": "ring", "config": config.to_dict(), "collection_trials": ["a", "b"]},
            "tags": {"csc_config_key": config.key()}}


def test_csc_is_a_version_with_its_dataset_key_budget_and_lineage_and_loads_from_the_registry(lab):
    from endurl.csc.model import CongestionStageClassifier
    from endurl.experiments.tracking.registry import registered_model_dir

    _, t = lab
    rec = fake_csc(t)
    run = t.client.get_run(rec["model_uri"].split("/")[1])
    (inp,) = run.inputs.dataset_inputs
    counts = {tag.key: tag.value for tag in inp.tags}
    assert counts["samples"] == "60" and counts["count.leaving"] == "10" and counts["mlflow.data.context"] == "training"
    assert inp.dataset.digest == run.data.tags["csc.dataset_digest"] and len(inp.dataset.digest) == 16

    mv, new = t.registry.register_csc(rec)
    assert new and mv.name == "csc-ring" and mv.run_id == run.info.run_id
    assert mv.tags["config_key"] == rec["tags"]["csc_config_key"] and mv.tags["budget.collection_runs"] == "2"
    assert mv.tags["budget.epochs"] == str(rec["params"]["config"]["epochs"]) and mv.tags["kind"] == "csc"
    assert mv.tags["dataset_digest"] == inp.dataset.digest
    assert t.client.get_registered_model("csc-ring").aliases == {CHAMPION: int(mv.version), "lab": int(mv.version)}
    assert t.registry.register_csc(rec)[1] is False  # a rerun, or a CSC reused by configuration
    assert len(t.client.search_model_versions("name = 'csc-ring'")) == 1
    path = registered_model_dir("models:/csc-ring@champion", t.uri)
    assert (path / "MLmodel").is_file()
    assert CongestionStageClassifier.load(path).net is not None
    assert t.registry.describe_csc(f"runs:/{mv.run_id}/csc/csc_state.pt") == f"csc-ring/{mv.version}"


def test_policy_versions_one_per_trained_policy_never_one_per_reuse(lab):
    from endurl.experiments.tracking.fetch import local_policy
    from endurl.experiments.tracking.registry import registered_model_dir
    from endurl.rl.controller import resolve_policies

    root, t = lab
    policy = fake_policy(root, "ring-endurl_safety-leader-p5-aaaa", csc="runs:/0123/csc/csc_state.pt")
    first = train_record(t, policy, reused=False)
    mv, new = t.registry.register_policy(first)
    assert new and mv.name == LEADER and mv.tags["policy_key"] == policy.name
    assert mv.tags["budget.iterations"] == "3" and mv.tags["budget.train_batch_size"] == "200"
    assert mv.tags["selection"] == "last checkpoint" and mv.tags["csc"].startswith("unregistered")
    assert mv.source.endswith(f"{first['run_id']}/artifacts/policy")
    assert t.registry.register_policy(first)[1] is False  # the rerun of the same trial
    assert t.registry.register_policy(train_record(t, policy, reused=True))[1] is False  # reused from the cache
    retrained, new = t.registry.register_policy(train_record(t, policy, reused=False), champion=False)
    assert new and int(retrained.version) == int(mv.version) + 1  # trained anew: another version
    assert t.client.get_registered_model(LEADER).aliases[CHAMPION] == int(mv.version)

    for ref in (f"models:/{LEADER}@champion", f"models:/{LEADER}/{mv.version}"):
        d = registered_model_dir(ref, t.uri)
        assert json.loads((d / "policy.json").read_text())["key"] == policy.name
        assert resolve_policies("endurl_safety", "ring", local_policy(ref, t.uri)) == {"leader": d}
    used = {"policies": {"leader": {"key": policy.name, "csc": None}}, "pinned": f"{LEADER}/{retrained.version}"}
    assert t.registry.describe_used(used) == {"policy.leader": f"{LEADER}/{retrained.version}",
                                              "csc": "none (ground-truth labels)"}


def _sweep(store: Path, results: Path, name: str, policy: str) -> dict:
    return {"name": name, "tracking": {"store": str(store)}, "results_dir": str(results),
            "stages": {"evaluate": {"envs": {"ring": {}}, "controllers": ["idm", "endurl_safety"],
                                    "penetrations": [0.05], "seeds": [0], "policies": {"endurl_safety": policy}}}}


def test_references_are_pinned_and_bad_ones_refused_before_anything_starts(lab, tmp_path):
    from endurl.experiments.sweeps.driver import run_sweep

    root, t = lab
    if not t.client.search_model_versions(f"name = '{LEADER}'"):
        t.registry.register_policy(train_record(t, fake_policy(root, "ring-endurl_safety-leader-p5-bbbb"), False))
    champion = t.client.get_registered_model(LEADER).aliases[CHAMPION]
    sweep = parse_sweep(_sweep(t.store_dir, tmp_path, "pinned", f"models:/{LEADER}@champion"))
    pins = resolve_references(sweep, t.store_dir)
    assert pins == {f"models:/{LEADER}@champion": f"{LEADER}/{champion}"}
    plain, pinned = (next(sp for sp in build_plan(sweep, False, models) if sp.name == "evaluate").trials
                     for models in (None, pins))
    learned = [(a, b) for a, b in zip(plain, pinned) if a.params["controller"] == "endurl_safety"]
    assert learned and all(b.params["policy_version"] == f"{LEADER}/{champion}" and a.key != b.key for a, b in learned)
    assert [a.key for a in plain if a.params["controller"] == "idm"] == [b.key for b in pinned
                                                                        if b.params["controller"] == "idm"]

    bad = {f"models:/{LEADER}@nope": f"has no alias 'nope' (its aliases: {CHAMPION}, lab)",
           "models:/endurl-ring-safety-lead@champion": "no registered model 'endurl-ring-safety-lead'",
           f"models:/{LEADER}/99": f"registered model '{LEADER}' has no version 99",
           "models:/csc-ring@champion": "a CSC, not a endurl_safety policy",
           "models:/x@": "not a registered-model reference"}
    for ref, words in bad.items():
        if "csc-ring" in ref and not t.client.search_model_versions("name = 'csc-ring'"):
            continue  # the CSC test did not run first
        with pytest.raises(SweepError) as e:
            run_sweep(parse_sweep(_sweep(t.store_dir, tmp_path, "refused", ref)), "s.yaml", echo=lambda m: None)
        msg = str(e.value)
        assert msg.startswith(f"s.yaml: stages.evaluate.policies.endurl_safety: {ref}") and words in msg, msg
        assert "\n" not in msg
    assert not (tmp_path / "refused").exists() and not (tmp_path / ".refused.lock").exists()
    with pytest.raises(SweepError, match="there is no MLflow store at"):
        run_sweep(parse_sweep(_sweep(tmp_path / "none", tmp_path, "refused", f"models:/{LEADER}@champion")), "s.yaml")


# -- end to end: a tiny training, its registration, evaluation by alias, kill and rerun ----------
TINY_TRAIN = {"policies": ["endurl_safety"], "envs": ["ring"], "penetrations": [0.05], "iterations": 1,
              "num_env_runners": 0, "ppo": {"train_batch_size": 200, "minibatch_size": 100,
                                            "num_envs_per_env_runner": 1}}


def _write(tmp_path: Path, store: Path, name: str, stages: dict) -> Path:
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump({"name": name, "description": f"{name}: registry end to end",
                                    "tracking": {"store": str(store)}, "results_dir": str(tmp_path / "results"),
                                    "ray": {"num_cpus": 2}, "stages": stages}))
    return path


def _launch(path: Path, timeout: float = 600) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("RAY_ADDRESS", "ENDURL_FAIL_TRIALS")}
    return subprocess.run([PYTHON, "jobs/launch.py", str(path)], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, env=env, check=False)


@pytest.mark.integration
def test_trained_policy_is_registered_evaluated_by_alias_and_a_killed_rerun_duplicates_nothing(tmp_path):
    store = tmp_path / "mlruns"
    evaluate = {"envs": {"ring": {"densities": [85]}}, "controllers": ["idm", "endurl_safety"],
                "penetrations": [0.05], "seeds": [0], "steps_scale": 0.05}
    # a registered CSC in the sweep's experiment: the train stage trains with it (csc: auto)
    tracker = Tracker(store, "reg-a", "reg-a")
    tracker.registry.register_csc(fake_csc(tracker))
    a = _write(tmp_path, store, "reg-a", {"train": TINY_TRAIN, "evaluate": evaluate, "report": {"figures": False}})
    env = {k: v for k, v in os.environ.items() if k not in ("RAY_ADDRESS", "ENDURL_FAIL_TRIALS")}
    proc = subprocess.Popen([PYTHON, "jobs/launch.py", str(a)], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    trials = tmp_path / "results" / "reg-a" / "trials"
    try:  # kill the sweep once the evaluation has started (the policy is trained and registered)
        deadline = time.time() + 400
        while time.time() < deadline and proc.poll() is None and not list(trials.glob("ring-d85-*")):
            time.sleep(0.2)
        assert proc.poll() is None, proc.stdout.read()
        children = _descendants(proc.pid)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    deadline = time.time() + 30  # Ray's processes follow the launcher; none of ours is left behind
    while time.time() < deadline and any(_alive(p) for p in children):
        time.sleep(0.5)
    for p in children:
        if _alive(p):
            os.kill(p, signal.SIGKILL)
    r = _launch(a)
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"registered before: {LEADER} version 1" in r.stdout

    c = tracker.client
    runs = c.search_runs([tracker.experiment_id], max_results=500)
    sweeps = [x for x in runs if x.data.tags.get(KIND) == "sweep"]
    assert len(sweeps) == 1 and sweeps[0].info.status == "FINISHED"
    stages = {x.data.tags["stage"]: x for x in runs if x.data.tags.get(KIND) == "stage"}
    assert sorted(stages) == ["evaluate", "report", "train"]
    assert all(x.data.tags[PARENT] == sweeps[0].info.run_id for x in stages.values())
    trial_runs = [x for x in runs if x.data.tags.get(KIND) == "trial"]
    assert {x.data.tags["stage"] for x in trial_runs} == {"train", "evaluate"}
    for x in trial_runs:  # grandparent: the sweep
        assert x.data.tags[PARENT] == stages[x.data.tags["stage"]].info.run_id
        assert x.data.tags["lineage.lock_sha256"] and x.data.tags["lineage.sumo"]
    (leader,) = c.search_model_versions(f"name = '{LEADER}'")
    assert c.get_registered_model(LEADER).aliases == {CHAMPION: 1, "reg-a": 1}
    assert leader.tags["csc"] == "csc-ring/1" and leader.tags["budget.train_batch_size"] == "200"
    learned = [x for x in trial_runs if x.data.tags.get("controller") == "endurl_safety"]
    assert [(x.data.tags["model.policy.leader"], x.data.tags["model.csc"]) for x in learned] == [(f"{LEADER}/1",
                                                                                                  "csc-ring/1")]

    b = _write(tmp_path, store, "reg-b", {"evaluate": {**evaluate, "controllers": ["endurl_safety"],
                                                       "policies": {"endurl_safety": f"models:/{LEADER}@champion"}}})
    r = _launch(b)
    assert r.returncode == 0, r.stdout + r.stderr
    exp = c.get_experiment_by_name("reg-b")
    (run,) = c.search_runs([exp.experiment_id], filter_string=f"tags.{KIND} = 'trial'")
    assert run.data.params["policy_version"] == f"{LEADER}/1" and run.data.tags["model.policy.leader"] == f"{LEADER}/1"
    assert run.data.tags["model.csc"] == "csc-ring/1" and run.info.status == "FINISHED"
    assert len(c.search_model_versions(f"name = '{LEADER}'")) == 1

    bad = Path(str(b).replace("reg-b", "reg-c"))
    bad.write_text(b.read_text().replace("reg-b", "reg-c").replace("@champion", "@best"))
    r = _launch(bad, timeout=120)
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0, r.stdout + r.stderr
    assert "stages.evaluate.policies.endurl_safety" in r.stderr and "no alias 'best'" in r.stderr
    assert not (tmp_path / "results" / "reg-c").exists()


"""launch.py end to end on real SUMO and Ray, each run in its own process: a complete sweep,
a failed trial, a killed sweep resumed, a sweep on an existing Ray cluster.

Sweeps are tiny (ring only, ``steps_scale`` 0.05); results are under ``tmp_path`` and the tests
share one MLflow store (one experiment each) under a module temporary directory. Each launcher
run starts its own Ray (about 5 s), so there are only a few of them.
"""
from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from pathlib import Path

import pandas as pd
import pytest
import yaml
from conftest import PYTHON, ROOT

pytestmark = pytest.mark.integration
STORE: Path | None = None


@pytest.fixture(scope="module", autouse=True)
def _store(tmp_path_factory):
    global STORE
    STORE = tmp_path_factory.mktemp("mlruns")
    yield
    STORE = None


def write_sweep(tmp_path: Path, name: str, controllers=("idm", "fs"), penetrations=(0.05, 0.2), seeds=(0,)) -> Path:
    data = {
        "name": name,
        "tracking": {"store": str(STORE)},
        "results_dir": str(tmp_path / "results"),
        "ray": {"num_cpus": 2},
        "stages": {
            "csc": {"enabled": False},
            "train": {"enabled": False, "policies": ["endurl_safety"]},
            "evaluate": {"envs": {"ring": {"densities": [85]}}, "controllers": list(controllers),
                         "penetrations": list(penetrations), "seeds": list(seeds), "steps_scale": 0.05},
            "report": {"figures": True},
        },
    }
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def launch(*args: str, env_extra: dict | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("RAY_ADDRESS", "ENDURL_FAIL_TRIALS")}
    env.update(env_extra or {})
    return subprocess.run([PYTHON, "jobs/launch.py", *args], check=False, cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, env=env)


def mlflow_runs(tmp_path: Path, experiment: str) -> list:
    from mlflow import MlflowClient

    client = MlflowClient(tracking_uri=f"sqlite:///{STORE / 'mlflow.db'}")
    exp = client.get_experiment_by_name(experiment)
    runs = client.search_runs([exp.experiment_id], max_results=1000)
    # the trials and the report (the sweep's and the stages' runs, their parents, have no trial key)
    return [r for r in runs if "trial_key" in r.data.tags], client


def check_complete(tmp_path: Path, name: str, n_trials: int) -> pd.DataFrame:
    """runs.csv has each grid point once, all finished; MLflow has one finished run per trial + report."""
    runs = pd.read_csv(tmp_path / "results" / name / "runs.csv")
    assert len(runs) == n_trials and runs["key"].is_unique
    assert not runs.duplicated(["env", "controller", "penetration", "density", "seed"]).any()
    assert (runs["status"] == "finished").all(), runs[["key", "status", "error"]]
    found, client = mlflow_runs(tmp_path, name)
    keys = [r.data.tags["trial_key"] for r in found]
    assert len(keys) == len(set(keys)) == n_trials + 1 and "report" in keys
    assert all(r.info.status == "FINISHED" for r in found)
    lowest_seed = int(runs["seed"].min())
    for r in found:
        if r.data.tags["trial_key"] == "report":
            continue
        assert {"stage", "env", "controller", "penetration", "density", "seed"} <= set(r.data.tags)
        assert {"fuel_mpg", "ttc_worst_s", "throughput_veh_per_h", "cav"} <= set(r.data.metrics)
        figures = [a.path for a in client.list_artifacts(r.info.run_id, "figures")]
        # the runs of the lowest seed draw their figures (the report's), the others none (run_figures)
        assert bool(figures) == (int(r.data.tags["seed"]) == lowest_seed), (r.data.tags["seed"], figures)
    assert set(runs["run_id"]) == {r.info.run_id for r in found if r.data.tags["trial_key"] != "report"}
    return runs


def test_failed_trial_is_reported(tmp_path):
    """One trial fails, the others finish, the failure is reported."""
    path = write_sweep(tmp_path, "failing")
    r = launch(str(path), env_extra={"ENDURL_FAIL_TRIALS": "ring-d85-fs-p20-*"})
    assert r.returncode == 1, r.stdout + r.stderr
    assert "FAILED ring-d85-fs-p20-s0-" in r.stdout and "InjectedFailure" in r.stdout
    assert "1 trial(s) FAILED" in r.stdout
    runs = pd.read_csv(tmp_path / "results" / "failing" / "runs.csv")
    assert sorted(runs["status"]) == ["failed", "finished", "finished", "finished"]
    assert runs.loc[runs["status"] == "failed", "error"].str.contains("injected failure").all()
    md = (tmp_path / "results" / "failing" / "table.md").read_text()
    assert "1 failed trial(s)" in md and "ring-d85-fs-p20-s0-" in md
    found, _ = mlflow_runs(tmp_path, "failing")
    failed = [x for x in found if x.info.status == "FAILED"]
    assert len(failed) == 1 and "injected failure" in failed[0].data.tags["error"]
    # the retry of a failed trial is shown by the kill-and-resume test below


def _wait_for_rows(csv: Path, n: int, proc: subprocess.Popen, timeout: float) -> int:
    t0 = time.time()
    while time.time() - t0 < timeout:
        if proc.poll() is not None:
            return -1
        if csv.exists():
            try:
                rows = len(pd.read_csv(csv))
            except (pd.errors.EmptyDataError, ValueError):
                rows = 0
            if rows >= n:
                return rows
        time.sleep(0.2)
    return 0


def test_killed_sweep_resumes_only_the_missing_trials(tmp_path):
    """SIGKILL the launcher mid-sweep; the rerun runs only the missing trials, and
    retries the one that failed (its MLflow run is reused: no duplicate)."""
    path = write_sweep(tmp_path, "killed", controllers=("idm", "fs", "bcm"), penetrations=(0.05, 0.2), seeds=(0,))
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    env["ENDURL_FAIL_TRIALS"] = "ring-d85-idm-p5-*"  # the first grid point: it fails at once
    proc = subprocess.Popen([PYTHON, "jobs/launch.py", str(path)], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    csv = tmp_path / "results" / "killed" / "runs.csv"
    try:
        rows = _wait_for_rows(csv, 2, proc, timeout=240)
        output = proc.stdout.read() if rows < 0 else ""
        assert rows >= 2, f"launcher ended or stalled before the kill ({rows}): {output}"
        children = _descendants(proc.pid)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    # Ray's processes share the launcher's fate; make sure none of ours is left behind
    deadline = time.time() + 30
    while time.time() < deadline and any(_alive(p) for p in children):
        time.sleep(0.5)
    left = [p for p in children if _alive(p)]
    for p in left:
        os.kill(p, signal.SIGKILL)
    before = pd.read_csv(csv)
    finished_before = int((before["status"] == "finished").sum())
    assert len(before) >= 2 and finished_before < 5 and "failed" in set(before["status"])
    failed_run = before.loc[before["status"] == "failed", "run_id"].iloc[0]

    r = launch(str(path))
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"[evaluate] {6 - finished_before} of 6 trials to run (1 failed before, retried)" in r.stdout
    runs = check_complete(tmp_path, "killed", 6)
    assert failed_run in set(runs["run_id"])  # the failed trial's run, reused and now finished
    r = launch(str(path), "--dry-run")
    assert "evaluate   6 trials (6 done, 0 to run)" in r.stdout


def _descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (from /proc: parent links)."""
    parent = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            parent[int(d.name)] = int(stat.rsplit(")", 1)[1].split()[1])
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        kids = [c for c, pp in parent.items() if pp == p]
        out += kids
        todo += kids
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_sweep_runs_on_an_existing_ray_cluster(tmp_path):
    """``ray start --head`` (on 127.0.0.1), then ``--address``; the head is stopped after."""
    port = _free_port()
    ray_bin = str(Path(PYTHON).parent / "ray")
    temp = Path(tempfile.mkdtemp(prefix="ray-", dir="/tmp"))  # Ray's socket paths must stay short
    head = subprocess.Popen([ray_bin, "start", "--head", "--block", "--port", str(port), "--num-cpus", "2",
                             "--include-dashboard", "false", "--node-ip-address", "127.0.0.1",
                             "--temp-dir", str(temp)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        path = write_sweep(tmp_path, "cluster", controllers=("fs",), penetrations=(0.05,), seeds=(0, 1))
        for _ in range(120):  # wait for the head's GCS to listen
            if head.poll() is not None:
                pytest.fail(f"ray start --head ended: {head.stdout.read()}")
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.5)
        time.sleep(2)  # the raylet registers right after the GCS
        r = launch(str(path), "--address", f"127.0.0.1:{port}")
        assert r.returncode == 0, r.stdout + r.stderr
        assert f"Ray: cluster at 127.0.0.1:{port}, 2 CPUs" in r.stdout
        check_complete(tmp_path, "cluster", 2)
    finally:
        head.send_signal(signal.SIGTERM)  # --block: stops the processes this head started
        try:
            head.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(head.pid, signal.SIGKILL)
        shutil.rmtree(temp, ignore_errors=True)

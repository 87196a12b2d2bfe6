"""Where a sweep's results live: per-trial records on disk and the MLflow store (PLATFORM.md, Outputs).

Two stores, one writer (the driver):

- :class:`ResultStore`: ``results/<sweep>/trials/<key>/`` is a trial's own directory (the trial
  writes its figures there; nothing else writes into it) and ``record.json`` in it is the
  trial's outcome, written atomically by the driver. The records are the source of truth for
  resume: a trial is done when its record says ``finished``. ``runs.csv`` is regenerated from
  the records (atomically), so it has each grid point exactly once whatever was interrupted.
- :class:`Tracker`: MLflow on sqlite (``<store>/mlflow.db``, artifacts in ``<store>/artifacts``,
  absolute paths), one experiment per sweep created here in the driver, one run per trial found
  again by its ``trial_key`` tag, so a rerun reuses the run instead of adding one.
  :meth:`Tracker.reconcile` brings MLflow in line with the records after an interruption.
"""
from __future__ import annotations

import json
import logging
import math
import os
import shutil
import tempfile
import time
from pathlib import Path

RUN_COLUMNS = ("stage", "env", "controller", "penetration", "density", "inflow", "seed",
               "protocol", "status")


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` so that a crash leaves either the old or the new file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}-", dir=path.parent)
    try:
        os.fchmod(fd, 0o644)
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


class ResultStore:
    """``results/<sweep>/``: trial directories with their ``record.json``, and ``runs.csv``."""

    def __init__(self, results_dir: Path) -> None:
        self.dir = Path(results_dir).resolve()
        self.trials_dir = self.dir / "trials"

    def out_dir(self, key: str) -> Path:
        return self.trials_dir / key

    def record_path(self, key: str) -> Path:
        return self.out_dir(key) / "record.json"

    def load(self, key: str) -> dict | None:
        path = self.record_path(key)
        try:
            return json.loads(path.read_text())
        except FileNotFoundError:
            return None
        except (OSError, ValueError):
            return None  # unreadable record: the trial is simply run again

    def load_all(self, keys) -> dict[str, dict]:
        out = {}
        for key in keys:
            rec = self.load(key)
            if rec is not None:
                out[key] = rec
        return out

    def finished(self, keys) -> set[str]:
        return {k for k, r in self.load_all(keys).items() if r.get("status") == "finished"}

    def write(self, record: dict) -> None:
        atomic_write_text(self.record_path(record["key"]), json.dumps(record, indent=1, sort_keys=True))

    def write_runs_csv(self, records: list[dict]) -> Path:
        """One row per evaluation trial (evaluate and stability stages): grid point, metrics, status, run id."""
        import pandas as pd

        rows = []
        for r in records:
            if r["stage"] not in ("evaluate", "stability"):
                continue
            p = r["params"]
            row = {c: p.get(c) for c in RUN_COLUMNS if c in p}
            row.update(stage=r["stage"], status=r["status"])
            row.update(r.get("metrics") or {})
            row.update(error=r.get("error"), run_id=r.get("run_id"), key=r["key"], wall_s=r.get("wall_s"))
            rows.append(row)
        df = pd.DataFrame(rows)
        if len(df):
            front = [c for c in RUN_COLUMNS if c in df.columns]
            back = ["error", "run_id", "key", "wall_s"]
            df = df[front + [c for c in df.columns if c not in front + back] + back]
        path = self.dir / "runs.csv"
        atomic_write_text(path, df.to_csv(index=False))
        return path


# -- MLflow --------------------------------------------------------------------------------------
def tracking_uri(store_dir: Path) -> str:
    return f"sqlite:///{Path(store_dir).resolve() / 'mlflow.db'}"


def _metric_items(metrics: dict) -> tuple[dict[str, float], dict[str, str]]:
    """Numbers (bool → 0/1, ±inf kept) as MLflow metrics; strings (e.g. WAR "Unstable") as tags."""
    nums, strs = {}, {}
    for k, v in (metrics or {}).items():
        if isinstance(v, bool):
            nums[k] = float(v)
        elif isinstance(v, (int, float)):
            if not (isinstance(v, float) and math.isnan(v)):
                nums[k] = float(v)
        elif isinstance(v, str):
            strs[f"metric.{k}"] = v[:5000]
    return nums, strs


class Tracker:
    """One MLflow experiment per sweep on the local sqlite store; one run per trial."""

    def __init__(self, store_dir: Path, experiment: str, sweep_name: str) -> None:
        from mlflow import MlflowClient

        for name in ("alembic", "mlflow"):
            logging.getLogger(name).setLevel(logging.WARNING)

        self.store_dir = Path(store_dir).resolve()
        self.store_dir.mkdir(parents=True, exist_ok=True)
        self.uri = tracking_uri(self.store_dir)
        self.client = MlflowClient(tracking_uri=self.uri)
        self.sweep_name = sweep_name
        exp = self.client.get_experiment_by_name(experiment)
        self.artifact_root = str(self.store_dir / "artifacts" / experiment)
        if exp is None:
            location = Path(self.artifact_root).as_uri()
            self.experiment_id = self.client.create_experiment(experiment, artifact_location=location,
                                                               tags={"sweep": sweep_name})
        else:
            self.experiment_id = exp.experiment_id
            if exp.lifecycle_stage == "deleted":
                self.client.restore_experiment(exp.experiment_id)

    # -- lookup ----------------------------------------------------------------------------------
    def runs(self) -> dict[str, object]:
        """Active runs of the experiment by ``trial_key`` (the newest one if ever duplicated)."""
        out: dict[str, object] = {}
        token = None
        while True:
            page = self.client.search_runs([self.experiment_id], max_results=1000, page_token=token,
                                           order_by=["attributes.start_time ASC"])
            for run in page:
                key = run.data.tags.get("trial_key")
                if key:
                    out[key] = run
            token = page.token
            if not token:
                return out

    # -- writing ----------------------------------------------------------------------------------
    def start(self, trial_key: str, tags: dict[str, str], run_name: str | None = None,
              existing: object | None = None) -> str:
        """Open (or reopen, on resume) the run of ``trial_key``; returns its id."""
        from mlflow.entities import RunTag

        all_tags = {**tags, "trial_key": trial_key, "sweep": self.sweep_name}
        if existing is not None:
            run_id = existing.info.run_id
            if "error" in existing.data.tags:
                self.client.delete_tag(run_id, "error")
            self.client.update_run(run_id, status="RUNNING")
            self.client.log_batch(run_id, tags=[RunTag(k, str(v)) for k, v in all_tags.items()])
            return run_id
        run = self.client.create_run(self.experiment_id, tags={k: str(v) for k, v in all_tags.items()},
                                     run_name=run_name or trial_key)
        return run.info.run_id

    def finish(self, run_id: str, record: dict, files: list[Path]) -> None:
        """Params, metrics, figures and the record of a finished trial; status FINISHED."""
        from mlflow.entities import Metric, Param, RunTag

        now = int(time.time() * 1000)
        nums, strs = _metric_items(record.get("metrics"))
        params = [Param(k, json.dumps(v) if isinstance(v, (list, dict)) else str(v))
                  for k, v in sorted(record["params"].items())]
        metrics = [Metric(k, v, now, 0) for k, v in nums.items()]
        tags = [RunTag(k, v) for k, v in strs.items()] + [RunTag("status", record["status"])]
        if record.get("wall_s") is not None:
            metrics.append(Metric("wall_s", float(record["wall_s"]), now, 0))
        for i in range(0, max(len(metrics), 1), 900):
            self.client.log_batch(run_id, metrics=metrics[i:i + 900], params=params if i == 0 else [],
                                  tags=tags if i == 0 else [])
        for f in files:
            if Path(f).is_file():
                self.client.log_artifact(run_id, str(f), artifact_path="figures" if f.suffix == ".png" else None)
        self.client.set_terminated(run_id, status="FINISHED")

    def fail(self, run_id: str, record: dict, files: list[Path] = ()) -> None:
        from mlflow.entities import Param, RunTag

        params = [Param(k, json.dumps(v) if isinstance(v, (list, dict)) else str(v))
                  for k, v in sorted(record["params"].items())]
        tags = [RunTag("error", (record.get("error") or "unknown error")[:5000]), RunTag("status", "failed")]
        self.client.log_batch(run_id, params=params, tags=tags)
        for f in files:
            if Path(f).is_file():
                self.client.log_artifact(run_id, str(f))
        self.client.set_terminated(run_id, status="FAILED")

    def log_report(self, files: list[Path], metrics: dict[str, float] | None = None) -> str:
        """The sweep's report files as one ``report`` run (reused on every rerun)."""
        from mlflow.entities import Metric

        existing = self.runs().get("report")
        run_id = self.start("report", {"stage": "report"}, "report", existing)
        now = int(time.time() * 1000)
        if metrics:
            self.client.log_batch(run_id, metrics=[Metric(k, float(v), now, 0) for k, v in metrics.items()])
        for f in files:
            f = Path(f)
            if f.is_file():
                self.client.log_artifact(run_id, str(f), artifact_path="figures" if f.suffix == ".png" else None)
        self.client.set_terminated(run_id, status="FINISHED")
        return run_id

    def delete_runs(self) -> int:
        """Soft-delete every run of the experiment (``--fresh``); ``mlflow gc`` purges them."""
        runs = self.runs()
        for run in runs.values():
            self.client.delete_run(run.info.run_id)
        return len(runs)

    def reconcile(self, store: ResultStore, keys) -> int:
        """Log to MLflow every recorded trial whose run is missing or not closed (after a kill)."""
        runs = self.runs()
        fixed = 0
        for key, rec in store.load_all(keys).items():
            run = runs.get(key)
            want = {"finished": "FINISHED", "failed": "FAILED"}.get(rec.get("status"))
            if want is None or (run is not None and run.info.status == want):
                continue
            run_id = self.start(key, rec.get("tags", {}), key, run)
            if want == "FINISHED":
                self.finish(run_id, rec, record_files(store, rec))
            else:
                self.fail(run_id, rec)
            if rec.get("run_id") != run_id:
                rec["run_id"] = run_id
                store.write(rec)
            fixed += 1
        return fixed


def record_files(store: ResultStore, record: dict) -> list[Path]:
    """The files of a finished trial to log: its figures (inside its own directory), the JSON
    summaries the trial wrote, and its record."""
    out_dir = store.out_dir(record["key"])
    files = []
    for rel in (record.get("figures") or {}).values():
        p = (out_dir / rel).resolve()
        if p.is_file() and out_dir in p.parents:
            files.append(p)
    files += sorted(p for p in out_dir.glob("*.json") if p.name != "record.json")
    files.append(store.record_path(record["key"]))
    return files


def remove_results(results_dir: Path) -> None:
    """``--fresh``: remove a sweep's results directory."""
    if Path(results_dir).exists():
        shutil.rmtree(results_dir)

"""A sweep's runs in MLflow (docs/sweeps.md, "Finding things in MLflow").

:class:`Tracker`: MLflow on sqlite (``<store>/mlflow.db``, artifacts in ``<store>/artifacts``,
absolute paths), one experiment per sweep created here in the driver (its description the
sweep's), its runs a tree: the sweep's run, a run per stage under it, a run per trial under its
stage, each found again by its tags (``sweep_digest``, ``stage``, ``trial_key``), so a rerun
reuses the runs instead of adding any; every run carries
:func:`endurl.experiments.tracking.lineage.lineage_tags`. :meth:`Tracker.reconcile` brings
MLflow in line with the sweep's records (:class:`endurl.experiments.sweeps.records.ResultStore`)
after an interruption. The store's model registry is :class:`.registry.Registry`.
"""
from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path

from endurl.experiments.tracking.lineage import lineage_tags
from endurl.experiments.tracking.registry import Registry
from endurl.experiments.tracking.store import tracking_uri

NOTE = "mlflow.note.content"  # the description the MLflow UI shows for an experiment, a run, a model
PARENT = "mlflow.parentRunId"  # nests a run under another in the UI's runs table
KIND = "run_kind"  # sweep | stage | trial
EXPERIMENT_KIND = {"mlflow.experimentKind": "custom_model_development"}  # the UI opens on its training runs
MODEL_TAG = "model."  # prefix of the run tags naming the registered versions a trial used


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


def _params(record: dict) -> list:
    from mlflow.entities import Param

    return [Param(k, json.dumps(v) if isinstance(v, (list, dict)) else str(v)) for k, v in sorted(record["params"].items())]


class Tracker:
    """One MLflow experiment per sweep on the local sqlite store, its runs a tree (docs/sweeps.md,
    "Finding things in MLflow"): the sweep's run, one run per stage under it and the trials under
    their stage, each found again on a rerun; plus the :class:`Registry` of the store."""

    def __init__(self, store_dir: Path, experiment: str, sweep_name: str, description: str = "",
                 source: str | None = None) -> None:
        from mlflow import MlflowClient

        for name in ("alembic", "mlflow"):
            logging.getLogger(name).setLevel(logging.WARNING)

        self.store_dir = Path(store_dir).resolve()
        self.store_dir.mkdir(parents=True, exist_ok=True)
        self.uri = tracking_uri(self.store_dir)
        self.client = MlflowClient(tracking_uri=self.uri, registry_uri=self.uri)
        self.sweep_name = sweep_name
        self.lineage = {**lineage_tags(), **({"mlflow.source.name": source} if source else {})}
        self.sweep_run_id: str | None = None
        self._stage_runs: dict[str, str] = {}
        exp = self.client.get_experiment_by_name(experiment)
        self.artifact_root = str(self.store_dir / "artifacts" / experiment)
        if exp is None:
            location = Path(self.artifact_root).as_uri()
            self.experiment_id = self.client.create_experiment(
                experiment, artifact_location=location,
                tags={"sweep": sweep_name, **EXPERIMENT_KIND, **({NOTE: description} if description else {})})
        else:
            self.experiment_id = exp.experiment_id
            if exp.lifecycle_stage == "deleted":
                self.client.restore_experiment(exp.experiment_id)
            for key, value in {**EXPERIMENT_KIND, **({NOTE: description} if description else {})}.items():
                if exp.tags.get(key) != value:
                    self.client.set_experiment_tag(exp.experiment_id, key, value)
        self.registry = Registry(self.client, sweep_name)

    # -- lookup ----------------------------------------------------------------------------------
    def _all_runs(self) -> list:
        out, token = [], None
        while True:
            page = self.client.search_runs([self.experiment_id], max_results=1000, page_token=token,
                                           order_by=["attributes.start_time ASC"])
            out += list(page)
            token = page.token
            if not token:
                return out

    def runs(self) -> dict[str, object]:
        """Active runs of the experiment by ``trial_key`` (the newest one if ever duplicated)."""
        return {run.data.tags["trial_key"]: run for run in self._all_runs() if run.data.tags.get("trial_key")}

    def _find(self, filter_string: str):
        found = self.client.search_runs([self.experiment_id], filter_string=filter_string,
                                        order_by=["attributes.start_time DESC"], max_results=1)
        return found[0] if found else None

    # -- the tree ----------------------------------------------------------------------------------
    def run_tags(self, parent: str | None, kind: str = "trial") -> dict[str, str]:
        """The tags every run of the sweep carries: lineage, its kind, the sweep and its parent run."""
        return {**self.lineage, KIND: kind, "sweep": self.sweep_name, **({PARENT: parent} if parent else {})}

    def _reopen(self, run, tags: dict[str, str], run_name: str, files=()) -> str:
        from mlflow.entities import RunTag

        if run is None:
            run_id = self.client.create_run(self.experiment_id, tags=tags, run_name=run_name).info.run_id
            for f in files:
                if Path(f).is_file():
                    self.client.log_artifact(run_id, str(f))
            return run_id
        run_id = run.info.run_id
        self.client.update_run(run_id, status="RUNNING")
        self.client.log_batch(run_id, tags=[RunTag(k, v) for k, v in tags.items()])
        return run_id

    def open_sweep(self, digest: str, note: str = "", files=()) -> str:
        """The sweep's run: that of an earlier run of the same sweep content (tags ``sweep`` and
        ``sweep_digest``), reopened, else a new one carrying ``files`` (the sweep file)."""
        run = self._find(f"tags.{KIND} = 'sweep' AND tags.sweep = '{self.sweep_name}' "
                         f"AND tags.sweep_digest = '{digest}'")
        tags = {**self.run_tags(None, "sweep"), "sweep_digest": digest, **({NOTE: note} if note else {})}
        self.sweep_run_id = self._reopen(run, tags, self.sweep_name, files)
        self._stage_runs = {}
        return self.sweep_run_id

    def stage_run(self, stage: str) -> str:
        """The run of ``stage`` under the sweep's run (found again on a rerun), open. The report
        stage's run is the sweep's ``report`` run."""
        if stage in self._stage_runs:
            return self._stage_runs[stage]
        if self.sweep_run_id is None:
            raise RuntimeError("Tracker.open_sweep must come before the stages")
        if stage == "report":
            run = self._find(f"tags.trial_key = 'report' AND tags.sweep = '{self.sweep_name}'")
        else:
            run = self._find(f"tags.{KIND} = 'stage' AND tags.stage = '{stage}' "
                             f"AND tags.`{PARENT}` = '{self.sweep_run_id}'")
        tags = {**self.run_tags(self.sweep_run_id, "stage"), "stage": stage,
                **({"trial_key": "report"} if stage == "report" else {})}
        self._stage_runs[stage] = self._reopen(run, tags, stage)
        return self._stage_runs[stage]

    def adopt(self, stage: str, keys, runs: dict | None = None) -> int:
        """Hang the existing runs of ``keys`` under this sweep run's ``stage`` run (after the
        sweep file changed, its trials move to the new sweep run); returns how many moved."""
        parent = self.stage_run(stage)
        runs = self.runs() if runs is None else runs
        moved = 0
        for key in keys:
            run = runs.get(key)
            if run is not None and run.data.tags.get(PARENT) != parent:
                self.client.set_tag(run.info.run_id, PARENT, parent)
                moved += 1
        return moved

    def close_stage(self, stage: str, metrics: dict[str, float] | None = None) -> None:
        run_id = self._stage_runs.pop(stage, None)
        if run_id is not None:
            self._close(run_id, "FINISHED", metrics)

    def close_sweep(self, status: str = "FINISHED", metrics: dict[str, float] | None = None) -> None:
        """End the open stage runs and the sweep's run (``KILLED`` when interrupted)."""
        for stage in list(self._stage_runs):
            self._close(self._stage_runs.pop(stage), status)
        if self.sweep_run_id is not None:
            self._close(self.sweep_run_id, status, metrics)

    def _close(self, run_id: str, status: str, metrics: dict[str, float] | None = None) -> None:
        from mlflow.entities import Metric

        if metrics:
            now = int(time.time() * 1000)
            self.client.log_batch(run_id, metrics=[Metric(k, float(v), now, 0) for k, v in metrics.items()])
        self.client.set_terminated(run_id, status=status)

    # -- writing ----------------------------------------------------------------------------------
    def start(self, trial_key: str, tags: dict[str, str], run_name: str | None = None,
              existing: object | None = None, parent: str | None = None) -> str:
        """Open (or reopen, on resume) the run of ``trial_key`` under ``parent``; returns its id."""
        from mlflow.entities import RunTag

        all_tags = {k: str(v) for k, v in {**tags, **self.run_tags(parent), "trial_key": trial_key}.items()}
        if existing is not None:
            run_id = existing.info.run_id
            if "error" in existing.data.tags:
                self.client.delete_tag(run_id, "error")
            self.client.update_run(run_id, status="RUNNING")
            self.client.log_batch(run_id, tags=[RunTag(k, v) for k, v in all_tags.items()])
            return run_id
        return self.client.create_run(self.experiment_id, tags=all_tags, run_name=run_name or trial_key).info.run_id

    def finish(self, run_id: str, record: dict, files: list[Path]) -> None:
        """Params, metrics, figures, the registered models used and the record of a finished
        trial; status FINISHED."""
        from mlflow.entities import Metric, RunTag

        now = int(time.time() * 1000)
        nums, strs = _metric_items(record.get("metrics"))
        metrics = [Metric(k, v, now, 0) for k, v in nums.items()]
        strs.update({f"{MODEL_TAG}{k}": v for k, v in (record.get("models") or {}).items()})
        tags = [RunTag(k, v) for k, v in strs.items()] + [RunTag("status", record["status"])]
        if record.get("wall_s") is not None:
            metrics.append(Metric("wall_s", float(record["wall_s"]), now, 0))
        params = _params(record)
        for i in range(0, max(len(metrics), 1), 900):
            self.client.log_batch(run_id, metrics=metrics[i:i + 900], params=params if i == 0 else [],
                                  tags=tags if i == 0 else [])
        for f in files:
            if Path(f).is_file():
                self.client.log_artifact(run_id, str(f), artifact_path="figures" if f.suffix == ".png" else None)
        self.client.set_terminated(run_id, status="FINISHED")

    def fail(self, run_id: str, record: dict, files: list[Path] = ()) -> None:
        from mlflow.entities import RunTag

        tags = [RunTag("error", (record.get("error") or "unknown error")[:5000]), RunTag("status", "failed")]
        self.client.log_batch(run_id, params=_params(record), tags=tags)
        for f in files:
            if Path(f).is_file():
                self.client.log_artifact(run_id, str(f))
        self.client.set_terminated(run_id, status="FAILED")

    def log_report(self, files: list[Path], metrics: dict[str, float] | None = None, note: str = "") -> str:
        """The sweep's report files (figures under ``figures/``) as the report stage's run, with
        ``note`` (the main table as markdown) as its description."""
        from mlflow.entities import Metric

        run_id = self.stage_run("report")
        now = int(time.time() * 1000)
        if metrics:
            self.client.log_batch(run_id, metrics=[Metric(k, float(v), now, 0) for k, v in metrics.items()])
        if note:
            self.client.set_tag(run_id, NOTE, note if len(note) <= 7900 else note[:7900] + "\n\n… (truncated: see table.md)")
        for f in files:
            f = Path(f)
            if f.is_file():
                self.client.log_artifact(run_id, str(f), artifact_path="figures" if f.suffix == ".png" else None)
        return run_id

    def delete_runs(self) -> int:
        """Soft-delete every run of the sweep in the experiment (``--fresh``); ``mlflow gc`` purges them."""
        runs = [r for r in self._all_runs() if "trial_key" in r.data.tags or KIND in r.data.tags]
        for run in runs:
            self.client.delete_run(run.info.run_id)
        return len(runs)

    def reconcile(self, store, keys) -> int:
        """Log to MLflow every recorded trial of ``store`` (a sweep's
        :class:`endurl.experiments.sweeps.records.ResultStore`) whose run is missing or not
        closed (after a kill)."""
        runs = self.runs()
        fixed = 0
        for key, rec in store.load_all(keys).items():
            run = runs.get(key)
            want = {"finished": "FINISHED", "failed": "FAILED"}.get(rec.get("status"))
            if want is None or (run is not None and run.info.status == want):
                continue
            run_id = self.start(key, rec.get("tags", {}), key, run, parent=self.stage_run(rec["stage"]))
            if want == "FINISHED":
                self.finish(run_id, rec, store.record_files(rec))
            else:
                self.fail(run_id, rec)
            if rec.get("run_id") != run_id:
                rec["run_id"] = run_id
                store.write(rec)
            fixed += 1
        return fixed


def run_lineage(store_dir: Path, run_id: str | None) -> dict[str, str]:
    """The git commit (``git_commit``) and, when recorded, whether the checkout had changes
    (``git_dirty``) of run ``run_id`` in the store at ``store_dir``; empty when unknown."""
    db = Path(store_dir) / "mlflow.db"
    if not run_id or not db.is_file():
        return {}
    from mlflow import MlflowClient
    from mlflow.exceptions import MlflowException

    try:
        tags = MlflowClient(tracking_uri=f"sqlite:///{db.resolve()}").get_run(run_id).data.tags
    except MlflowException:
        return {}
    out = {"git_commit": tags.get("mlflow.source.git.commit")}
    if tags.get("lineage.git_dirty"):
        out["git_dirty"] = tags["lineage.git_dirty"]
    return {k: v for k, v in out.items() if v}

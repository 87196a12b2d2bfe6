"""Where a sweep's results live: per-trial records on disk and the MLflow store (docs/sweeps.md).

Two stores, one writer (the driver):

- :class:`ResultStore`: ``results/<sweep>/trials/<key>/`` is a trial's own directory (the trial
  writes its figures there; nothing else writes into it) and ``record.json`` in it is the
  trial's outcome, written atomically by the driver. The records are the source of truth for
  resume: a trial is done when its record says ``finished``. ``runs.csv`` is regenerated from
  the records (atomically), so it has each grid point exactly once whatever was interrupted.
- :class:`Tracker`: MLflow on sqlite (``<store>/mlflow.db``, artifacts in ``<store>/artifacts``,
  absolute paths), one experiment per sweep created here in the driver (its description the
  sweep's), its runs a tree: the sweep's run, a run per stage under it, a run per trial under its
  stage, each found again by its tags (``sweep_digest``, ``stage``, ``trial_key``), so a rerun
  reuses the runs instead of adding any; every run carries :func:`lineage_tags`.
  :meth:`Tracker.reconcile` brings MLflow in line with the records after an interruption.
- :class:`Registry`: the MLflow model registry of the CSCs and policies the sweeps train, with
  aliases; :func:`resolve_references` checks a sweep's ``models:/`` policies before it starts.

What a researcher finds where: docs/sweeps.md, "Finding things in MLflow" and "Model registry".
"""
from __future__ import annotations

import functools
import json
import logging
import math
import os
import re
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
REPO_ROOT = Path(__file__).resolve().parents[2]
NOTE = "mlflow.note.content"  # the description the MLflow UI shows for an experiment, a run, a model
PARENT = "mlflow.parentRunId"  # nests a run under another in the UI's runs table
KIND = "run_kind"  # sweep | stage | trial
EXPERIMENT_KIND = {"mlflow.experimentKind": "custom_model_development"}  # the UI opens on its training runs
CHAMPION = "champion"
SHIPPED = "shipped"  # alias of a policy directory a sweep named, registered on first use
MODEL_TAG = "model."  # prefix of the run tags naming the registered versions a trial used


BUILD_LINEAGE = ".lineage.json"  # the commit and dirty flag of a tree without .git (the image, Dockerfile)
_COMMIT = re.compile(r"[0-9a-f]{40}([0-9a-f]{24})?")  # a SHA-1 or SHA-256 object name


def tracking_uri(store_dir: Path) -> str:
    return f"sqlite:///{Path(store_dir).resolve() / 'mlflow.db'}"


def _build_lineage(root: Path) -> dict[str, str]:
    """The git tags recorded in ``root/.lineage.json`` when the tree was built without its .git
    (the Dockerfile writes it from the build context's .git or its GIT_COMMIT / GIT_DIRTY build
    arguments); only a well-formed commit, and a dirty flag ``true`` / ``false`` beside it."""
    try:
        data = json.loads((root / BUILD_LINEAGE).read_text())
    except (OSError, ValueError):
        return {}
    commit = data.get("mlflow.source.git.commit") if isinstance(data, dict) else None
    if not isinstance(commit, str) or not _COMMIT.fullmatch(commit):
        return {}
    dirty = data.get("lineage.git_dirty")
    return {"mlflow.source.git.commit": commit, **({"lineage.git_dirty": dirty} if dirty in ("true", "false") else {})}


@functools.cache
def _lineage(root: Path) -> tuple[tuple[str, str], ...]:
    import hashlib
    import importlib.metadata
    import platform
    import subprocess

    def git(*args: str) -> str | None:
        try:
            out = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10,
                                 check=False)
        except (OSError, subprocess.SubprocessError):
            return None
        return out.stdout.strip() if out.returncode == 0 else None

    tags: dict[str, str] = {}
    commit = git("rev-parse", "HEAD")
    if commit:
        tags["mlflow.source.git.commit"] = commit
        changes = git("status", "--porcelain", "--untracked-files=no")
        if changes is not None:
            tags["lineage.git_dirty"] = "true" if changes else "false"
    else:
        tags.update(_build_lineage(root))
    lock = root / "requirements.lock"
    if lock.is_file():
        tags["lineage.lock_sha256"] = hashlib.sha256(lock.read_bytes()).hexdigest()
    for tag, dists in (("sumo", ("libsumo", "eclipse-sumo")), ("ray", ("ray",)), ("torch", ("torch",)),
                       ("mlflow", ("mlflow",))):
        for dist in dists:
            try:
                tags[f"lineage.{tag}"] = importlib.metadata.version(dist)
                break
            except importlib.metadata.PackageNotFoundError:
                continue
    tags["lineage.python"] = platform.python_version()
    return tuple(tags.items())


def lineage_tags(root: Path = REPO_ROOT) -> dict[str, str]:
    """What made a run (docs/sweeps.md, "Lineage"): the checkout's git commit
    (``mlflow.source.git.commit``; ``lineage.git_dirty`` when tracked files had changes), read
    from ``.lineage.json`` where there is no git checkout (the Docker image), the sha256 of
    ``requirements.lock`` and the SUMO (libsumo), Ray, torch, MLflow and Python versions."""
    return dict(_lineage(Path(root).resolve()))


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

    def reconcile(self, store: ResultStore, keys) -> int:
        """Log to MLflow every recorded trial whose run is missing or not closed (after a kill)."""
        runs = self.runs()
        fixed = 0
        for key, rec in store.load_all(keys).items():
            run = runs.get(key)
            want = {"finished": "FINISHED", "failed": "FAILED"}.get(rec.get("status"))
            if want is None or (run is not None and run.info.status == want):
                continue
            run_id = self.start(key, rec.get("tags", {}), key, run, parent=self.stage_run(rec["stage"]))
            if want == "FINISHED":
                self.finish(run_id, rec, record_files(store, rec))
            else:
                self.fail(run_id, rec)
            if rec.get("run_id") != run_id:
                rec["run_id"] = run_id
                store.write(rec)
            fixed += 1
        return fixed


# -- the model registry ---------------------------------------------------------------------------
_POLICY_SHORT = {"endurl_safety": "safety", "endurl_efficiency": "efficiency"}


def csc_model_name(env: str) -> str:
    """``csc-ring``, ``csc-bottleneck``."""
    return f"csc-{env}"


def policy_model_name(env: str, controller: str, role: str) -> str:
    """``endurl-<env>-<controller>[-<role>]``: e.g. ``endurl-ring-safety-leader``,
    ``endurl-ring-safety-follower``, ``endurl-bottleneck-efficiency``, ``endurl-ring-rl-local``
    (the ring's EnduRL policies come as a 5 % leader and a platoon follower)."""
    base = f"endurl-{env}-{_POLICY_SHORT.get(controller, controller.replace('_', '-'))}"
    return f"{base}-{role}" if role in ("leader", "follower") else base


def sweep_alias(sweep_name: str) -> str:
    """The alias naming a sweep's own version of a model (MLflow aliases: letters, digits, ``_ -``)."""
    alias = re.sub(r"[^\w\-]", "_", sweep_name)
    reserved = alias.lower() in ("latest", CHAMPION) or re.fullmatch(r"[vV]\d+", alias)
    return f"sweep-{alias}" if reserved else alias


def _tag_text(value) -> str:
    """A tag value as text: whole numbers without ``.0``, other floats to 6 significant digits."""
    if isinstance(value, float):
        return str(int(value)) if value.is_integer() else f"{value:.6g}"
    return str(value)


def _lineage_of(run) -> dict[str, str]:
    return {k: v for k, v in run.data.tags.items() if k.startswith("lineage.") or k == "mlflow.source.git.commit"}


def _local_dir(uri: str) -> Path | None:
    from urllib.parse import unquote, urlparse

    parsed = urlparse(uri)
    path = Path(unquote(parsed.path))
    return path if parsed.scheme in ("", "file") and path.is_dir() else None


class Registry:
    """The store's model registry (docs/sweeps.md, "Model registry"): a registered model per kind
    of CSC and policy, one version per distinct trained model (a reused one is never registered
    twice), tagged with its configuration key, budget and lineage; the sweep points the aliases
    ``champion`` and its own name at the version it trained or reused."""

    def __init__(self, client, sweep_name: str) -> None:
        self.client = client
        self.sweep_name = sweep_name
        self.alias = sweep_alias(sweep_name)

    # -- lookup ----------------------------------------------------------------------------------
    def _run(self, run_id: str | None):
        from mlflow.exceptions import MlflowException

        if not run_id:
            return None
        try:
            run = self.client.get_run(run_id)
        except MlflowException:  # a run purged by `mlflow gc`
            return None
        return run if run.info.lifecycle_stage == "active" else None

    def _versions(self, filter_string: str) -> list:
        """Versions matching the filter whose run is still active, newest first."""
        found = self.client.search_model_versions(filter_string)
        return sorted((v for v in found if self._run(v.run_id) is not None), key=lambda v: -int(v.version))

    def find(self, name: str, key_tag: str, key: str, run_id: str, reused: bool):
        """The version already holding this model: same configuration key, and the same run (any
        run when the trial reused a model trained before), or None."""
        for v in self._versions(f"name = '{name}' AND tags.{key_tag} = '{key}'"):
            if reused or v.run_id == run_id:
                return v
        return None

    def describe_csc(self, ref: str | None) -> str:
        """``csc-ring/3`` for the CSC reference a policy was trained with (``runs:/…``, ``models:/…``)."""
        if not ref:
            return "none (ground-truth labels)"
        ref = str(ref)
        if ref.startswith("models:/"):
            from endurl.rl.controller import registered_version

            try:
                mv = registered_version(ref, self.client.tracking_uri)
                return f"{mv.name}/{mv.version}"
            except ValueError:
                return f"unregistered ({ref})"
        if ref.startswith("runs:/"):
            found = [v for v in self._versions(f"run_id = '{ref.split('/')[1]}'") if v.tags.get("kind") == "csc"]
            if found:
                return f"{found[0].name}/{found[0].version}"
        return f"unregistered ({ref})"

    def describe_policy(self, key: str, pinned: str | None = None) -> str:
        """``endurl-ring-safety-leader/2`` for the policy of configuration ``key`` (``pinned``: the
        ``NAME/VERSION`` the sweep named, when it holds that key)."""
        if pinned:
            name, version = pinned.split("/")
            if self.client.get_model_version(name, version).tags.get("policy_key") in (None, key):
                return pinned
        found = self._versions(f"tags.policy_key = '{key}'")
        return f"{found[0].name}/{found[0].version}" if found else f"unregistered (policy key {key})"

    def describe_used(self, used: dict) -> dict[str, str]:
        """Run tags (without the ``model.`` prefix) naming the registered versions an evaluation
        loaded: ``policy.<role>`` per policy, ``csc`` (``csc.<role>`` when the policies differ)."""
        out: dict[str, str] = {}
        cscs: dict[str, str] = {}
        for role, info in sorted((used.get("policies") or {}).items()):
            out[f"policy.{role}"] = self.describe_policy(info["key"], used.get("pinned"))
            if role not in ("local", "global"):  # RL+L and RL+G observe no congestion stage
                cscs[role] = self.describe_csc(info.get("csc"))
        if len(set(cscs.values())) == 1:
            out["csc"] = next(iter(cscs.values()))
        else:
            out.update({f"csc.{role}": v for role, v in cscs.items()})
        return out

    # -- writing ----------------------------------------------------------------------------------
    def _ensure_model(self, name: str, description: str, tags: dict[str, str]) -> None:
        from mlflow.exceptions import MlflowException

        try:
            self.client.get_registered_model(name)
        except MlflowException:
            self.client.create_registered_model(name, tags=tags, description=description)

    def register(self, name: str, *, key_tag: str, run_id: str, source: str, tags: dict, description: str,
                 model_description: str, model_tags: dict[str, str], reused: bool = False,
                 model_id: str | None = None, champion: bool = True) -> tuple[object, bool]:
        """The version of this model (found, or created from ``source``), with the aliases
        ``champion`` and the sweep's when ``champion``; returns it and whether it is new."""
        tags = {k: _tag_text(v) for k, v in tags.items() if v is not None}
        mv = self.find(name, key_tag, tags[key_tag], run_id, reused)
        new = mv is None
        if new:
            self._ensure_model(name, model_description, model_tags)
            mv = self.client.create_model_version(name, source, run_id=run_id, tags=tags, description=description,
                                                  model_id=model_id)
        if champion:
            for alias in (CHAMPION, self.alias):
                self.client.set_registered_model_alias(name, alias, mv.version)
        return mv, new

    def register_csc(self, record: dict, champion: bool = True) -> tuple[object, bool]:
        """The CSC of a finished ``csc`` train trial (trained or reused) as a version of
        ``csc-<env>``: source its logged MLflow model (carrying ``csc_state.pt``)."""
        params = record["params"]
        env, conf = params["env"], params["config"]
        run_id = str(record["model_uri"]).split("/")[1]
        run = self.client.get_run(run_id)
        source, model_id = f"{run.info.artifact_uri.rstrip('/')}/csc", None
        for out in (run.outputs.model_outputs if run.outputs else []):
            logged = self.client.get_logged_model(out.model_id)
            if logged.name == "model":
                source, model_id = logged.artifact_location, logged.model_id
        m = run.data.metrics
        tags = {"kind": "csc", "env": env, "config_key": record["tags"]["csc_config_key"],
                "budget.epochs": conf.get("epochs"), "budget.collection_runs": len(params.get("collection_trials", [])),
                "budget.steps_per_run": conf.get("steps"), "test_accuracy": m.get("test_accuracy"),
                "train_samples": m.get("train_samples"), "dataset_digest": run.data.tags.get("csc.dataset_digest"),
                "sweep": self.sweep_name, "trial_key": record["key"], **_lineage_of(run)}
        return self.register(
            csc_model_name(env), key_tag="config_key", run_id=run_id, source=source, tags=tags, model_id=model_id,
            description=f"CSC of the {env}, configuration {tags['config_key']}, trained by run {run_id}",
            model_description=f"Congestion Stage Classifier of the {env} (docs/method.md §4, docs/csc.md)",
            model_tags={"kind": "csc", "env": env}, champion=champion)

    def register_policy(self, record: dict, champion: bool = True) -> tuple[object, bool]:
        """The policy of a finished ``train`` trial as a version of its model (see
        :func:`policy_model_name`): source the ``policy`` directory its training run logged."""
        params, m = record["params"], record["metrics"]
        run_id = record["run_id"]
        run = self.client.get_run(run_id)
        source = f"{run.info.artifact_uri.rstrip('/')}/policy"
        local = _local_dir(source)
        meta = json.loads((local / "policy.json").read_text()) if local and (local / "policy.json").is_file() else {}
        spec = meta.get("spec") or {}
        controller, env, role = params["policy"], params["env"], m["role"]
        tags = {"kind": "policy", "controller": controller, "env": env, "role": role,
                "penetration": f"{float(m['trained_penetration']):g}", "policy_key": m["policy_key"],
                "budget.iterations": spec.get("iterations", params.get("iterations")),
                "budget.train_batch_size": spec.get("train_batch_size", params.get("train_batch_size")),
"iterations_done": m.get("iterations_done"),
                "env_steps": m.get("env_steps"), "train_time_s": m.get("train_time_s"),
                "selection": (f"validation seeds {params['select_seeds']}, kept iteration {m.get('selected_iteration')}"
                              if params.get("select_seeds") and role == "leader" else "last checkpoint"),
                "csc": self.describe_csc(meta.get("csc")) if meta.get("csc") else "none (ground-truth labels)",
                "sweep": self.sweep_name, "trial_key": record["key"], **_lineage_of(run)}
        if role in ("local", "global"):
            tags.pop("csc")  # RL+L and RL+G observe no congestion stage
        name = policy_model_name(env, controller, role)
        return self.register(
            name, key_tag="policy_key", run_id=run_id, source=source, tags=tags, reused=bool(m.get("reused")),
            description=f"{controller} {role} policy of the {env} at {tags['penetration']}, "
                        f"{tags['budget.iterations']} PPO iterations, trained by run {run_id}",
            model_description=f"PPO policy of {controller} ({role}) in the {env} (docs/method.md §5, docs/rl.md)",
            model_tags={"kind": "policy", "controller": controller, "env": env, "role": role}, champion=champion)

    def register_shipped(self, policy_dir: Path, experiment_id: str) -> tuple[object, bool]:
        """A policy directory a sweep names (e.g. one of the shipped set, policies/) as a version
        of its model with the alias ``shipped``, on first use: its files are logged to a run of
        their own (a follower with its leader inside, as ``leader/``), so that
        ``models:/NAME@shipped`` resolves in this store. The same files (by the sha256 of their
        ``actor.npz``) are registered once."""
        import hashlib

        from endurl.rl.policy import ACTOR_FILE, read_policy_info

        info = read_policy_info(policy_dir)
        meta = info.meta
        digest = hashlib.sha256(info.actor_file.read_bytes()).hexdigest()
        name = policy_model_name(meta["env"], meta["controller"], meta["role"])
        found = self._versions(f"name = '{name}' AND tags.actor_sha256 = '{digest}'")
        if found:
            mv, new = found[0], False
        else:
            with tempfile.TemporaryDirectory() as tmp:
                files = Path(tmp) / "policy"
                shutil.copytree(info.path, files, ignore=shutil.ignore_patterns("checkpoint", "selected_checkpoint"))
                if meta.get("leader"):  # inside, so that the registered files stand alone
                    leader = (info.path / meta["leader"]).resolve()
                    shutil.rmtree(files / "leader", ignore_errors=True)
                    shutil.copytree(leader, files / "leader",
                                    ignore=shutil.ignore_patterns("checkpoint", "selected_checkpoint"))
                    (files / "policy.json").write_text(json.dumps({**meta, "leader": "leader"}, indent=1) + "\n")
                trained = meta.get("trained_at") or {}
                run = self.client.create_run(experiment_id, run_name=f"shipped {name}", tags={
                    "kind": "shipped_policy", "policy_dir": str(info.path), "policy_key": meta["key"],
                    **({"mlflow.source.git.commit": trained["git_commit"]} if trained.get("git_commit") else {})})
                self.client.log_artifacts(run.info.run_id, str(files), artifact_path="policy")
                self.client.set_terminated(run.info.run_id)
            self._ensure_model(name, f"PPO policy of {meta['controller']} ({meta['role']}) in the {meta['env']} "
                                     "(docs/method.md §5, docs/rl.md)",
                               {"kind": "policy", "controller": meta["controller"], "env": meta["env"],
                                "role": meta["role"]})
            tags = {"kind": "policy", "controller": meta["controller"], "env": meta["env"], "role": meta["role"],
                    "penetration": f"{float(meta['penetration']):g}", "policy_key": meta["key"],
                    "actor_sha256": digest, "shipped": str(info.path), "source_trial": meta.get("source"),
                    "trained_at_commit": trained.get("git_commit")}
            mv = self.client.create_model_version(
                name, f"{run.info.artifact_uri.rstrip('/')}/policy", run_id=run.info.run_id,
                tags={k: _tag_text(v) for k, v in tags.items() if v is not None},
                description=f"{info.path.name}: {ACTOR_FILE} and policy.json from {info.path}")
            new = True
        self.client.set_registered_model_alias(name, SHIPPED, mv.version)
        return mv, new


def model_references(sweep) -> list[tuple[str, str, str]]:
    """``(field, controller, reference)`` for every ``models:/`` policy the sweep names."""
    out = []
    for stage_name in ("evaluate", "stability"):
        stage = getattr(sweep.stages, stage_name)
        if stage is None or not stage.enabled:
            continue
        for controller, ref in stage.policies.items():
            if str(ref).startswith("models:"):
                out.append((f"stages.{stage_name}.policies.{controller}", controller, str(ref)))
    return out


def local_policy_path(ref: str, root: Path) -> Path | None:
    """The directory a policy reference names on disk (a relative one from ``root``, where the
    sweep's results and store live too), or None for ``train:``, ``models:/`` and MLflow run ids."""
    text = str(ref)
    if text.startswith(("train:", "models:")) or re.fullmatch(r"[0-9a-f]{32}", text):
        return None
    path = Path(text)
    return path if path.is_absolute() else Path(root) / path


def local_policy_dirs(sweep, root: Path) -> list[tuple[str, str, Path]]:
    """``(field: reference, controller, directory)`` of every policy directory the sweep's stages name."""
    out = []
    for stage_name in ("evaluate", "stability"):
        stage = getattr(sweep.stages, stage_name)
        if stage is None or not stage.enabled:
            continue
        for controller, ref in stage.policies.items():
            path = local_policy_path(ref, root)
            if path is not None:
                out.append((f"stages.{stage_name}.policies.{controller}: {ref}", controller, path))
    return out


def check_policy_paths(sweep, root: Path) -> None:
    """``ValueError`` "<field>: <what is wrong>" for the first policy directory the sweep names
    that does not exist, or whose files (``policy.json``, ``actor.npz``, its CSC, a follower's
    leader) are missing or corrupt: checked before anything starts."""
    from endurl.drivers.registry import policy_of
    from endurl.rl.controller import resolve_policies
    from endurl.rl.policy import read_actor, read_policy_info

    for field_name, controller, path in local_policy_dirs(sweep, root):
        if not path.exists():
            raise ValueError(f"{field_name}: there is no such policy directory (relative paths start at {root})")
        try:
            dirs = resolve_policies(policy_of(controller), _policy_env(path), str(path))
            for pdir in dirs.values():
                info = read_policy_info(pdir)
                if info.actor_file.is_file():
                    read_actor(info.actor_file, int(info.meta["obs_size"]))
                csc = info.meta.get("csc_file")
                if csc and not (info.path / csc).is_file():
                    raise FileNotFoundError(f"policy: {info.path / csc} is missing (the CSC {info.path} observes with)")
        except (ValueError, OSError) as e:
            raise ValueError(f"{field_name}: {e}") from None


def _policy_env(path: Path) -> str:
    """The env a policy directory (or a trial directory holding one) was trained in."""
    for d in (path, path / "policy"):
        if (d / "policy.json").is_file():
            try:
                return str(json.loads((d / "policy.json").read_text()).get("env", "ring"))
            except ValueError:
                break
    return "ring"


def resolve_references(sweep, store_dir: Path) -> dict[str, str]:
    """``reference → NAME/VERSION`` for every ``models:/`` policy of ``sweep`` in the store at
    ``store_dir``; ``ValueError`` "<field>: <what is wrong>" for the first one that does not resolve
    to a policy of its controller (checked before anything starts)."""
    refs = model_references(sweep)
    if not refs:
        return {}
    from endurl.drivers.registry import policy_of
    from endurl.rl.controller import registered_version

    db = Path(store_dir) / "mlflow.db"
    out: dict[str, str] = {}
    for field_name, controller, ref in refs:
        if not db.is_file():
            raise ValueError(f"{field_name}: {ref}: there is no MLflow store at {db} (tracking.store)")
        try:
            mv = registered_version(ref, tracking_uri(store_dir))
        except ValueError as e:
            raise ValueError(f"{field_name}: {e}") from None
        want = policy_of(controller)
        kind, trained_for = mv.tags.get("kind", "policy"), mv.tags.get("controller", want)
        if kind != "policy" or trained_for != want:
            raise ValueError(f"{field_name}: {ref} is version {mv.version} of {mv.name}, "
                             f"{'a CSC' if kind == 'csc' else f'a {trained_for} policy'}, not a {want} policy")
        out[ref] = f"{mv.name}/{mv.version}"
    return out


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

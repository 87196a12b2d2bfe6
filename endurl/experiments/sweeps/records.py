"""Where a sweep's results live on disk (docs/sweeps.md): ``results/<sweep>/`` and its trials.

:class:`ResultStore`: ``results/<sweep>/trials/<key>/`` is a trial's own directory (the trial
writes its figures there; nothing else writes into it) and ``record.json`` in it is the
trial's outcome, written atomically by the driver. The records are the source of truth for
resume: a trial is done when its record says ``finished``. ``runs.csv`` is regenerated from
the records (atomically), so it has each grid point exactly once whatever was interrupted.
The driver is their one writer; MLflow follows them
(:meth:`endurl.experiments.tracking.runs.Tracker.reconcile`).
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

from endurl.experiments.reports.files import atomic_write_text

REPO_ROOT = Path(__file__).resolve().parents[3]
RUN_COLUMNS = ("stage", "env", "controller", "penetration", "density", "inflow", "seed", "train_seed",
               "protocol", "status")


def results_dir(sweep, root: Path = REPO_ROOT) -> Path:
    """``<results_dir>/<name>`` of ``sweep`` (a relative ``results_dir`` from ``root``)."""
    base = Path(sweep.results_dir)
    return (base if base.is_absolute() else root / base).resolve() / sweep.name


def store_dir(sweep, root: Path = REPO_ROOT) -> Path:
    """The MLflow store directory of ``sweep`` (``tracking.store``; a relative one from ``root``)."""
    base = Path(sweep.tracking.store)
    return (base if base.is_absolute() else root / base).resolve()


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

    def record_files(self, record: dict) -> list[Path]:
        """The files of a finished trial to log: its figures (inside its own directory), the JSON
        summaries the trial wrote, and its record."""
        out_dir = self.out_dir(record["key"])
        files = []
        for rel in (record.get("figures") or {}).values():
            p = (out_dir / rel).resolve()
            if p.is_file() and out_dir in p.parents:
                files.append(p)
        files += sorted(p for p in out_dir.glob("*.json") if p.name != "record.json")
        files.append(self.record_path(record["key"]))
        return files


def remove_results(results_dir: Path) -> None:
    """``--fresh``: remove a sweep's results directory."""
    if Path(results_dir).exists():
        shutil.rmtree(results_dir)

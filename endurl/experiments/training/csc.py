"""A CSC from its configuration: collect (one process per run), train, log — or reuse (docs/method.md §4).

These are the pieces the sweep's ``csc`` stage and ``jobs/train_csc.py`` share:
:func:`collect_to_parquet` is one collection run (a Tune trial, or a pool task here),
:func:`train_and_log` trains on the runs' files and logs the MLflow run, and
:func:`obtain_csc` does the whole thing unless a CSC with the same :meth:`CSCConfig.key` is
already in the tracking store.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from endurl.csc.dataset import read_samples, run_id_for, write_samples
from endurl.csc.train import CSCConfig, train_csc
from endurl.envs.csc_collection import collect_run


def sample_path(data_dir: str | Path, config: CSCConfig, condition: float, seed: int) -> Path:
    return Path(data_dir) / f"{run_id_for(config.env, condition, seed)}.parquet"


def collect_to_parquet(config: CSCConfig, condition: float, seed: int, data_dir: str | Path) -> Path:
    """One collection run of ``config`` in this process, written to ``data_dir`` (atomic)."""
    df = collect_run(config.env, condition, seed, **config.collect_kwargs())
    return write_samples(df, sample_path(data_dir, config, condition, seed))


def _collect_task(args) -> tuple[str, float]:
    config, condition, seed, data_dir = args
    t0 = time.perf_counter()
    path = collect_to_parquet(config, condition, seed, data_dir)
    return str(path), time.perf_counter() - t0


def collect_all(config: CSCConfig, data_dir: str | Path, workers: int = 2,
                log: Callable[[str], None] = print) -> list[Path]:
    """Every run of ``config``, each in a fresh process (libsumo: one simulation per process);
    files already in ``data_dir`` are kept (an interrupted collection resumes)."""
    if workers < 1:
        raise ValueError(f"workers: must be at least 1, got {workers}")
    data_dir = Path(data_dir)
    paths = [sample_path(data_dir, config, c, s) for c, s in config.runs()]
    todo = [(config, c, s, data_dir) for (c, s), p in zip(config.runs(), paths) if not p.exists()]
    if todo:
        log(f"collecting {len(todo)} of {len(paths)} runs on {workers} processes")
        ctx = mp.get_context("spawn")
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, max_tasks_per_child=1) as pool:
            for i, (path, wall) in enumerate(pool.map(_collect_task, todo), 1):
                log(f"  [{i}/{len(todo)}] {Path(path).name} ({wall:.1f} s)")
    return paths


@dataclass
class CSCOutcome:
    env: str
    config_key: str
    run_id: str | None
    model_uri: str
    reused: bool
    test_accuracy: float | None
    class_counts: dict | None = None
    training_wall_s: float | None = None
    collection_wall_s: float | None = None


def train_and_log(config: CSCConfig, sample_paths, tracking_uri: str, experiment: str,
                  artifact_root: str | Path | None = None, tags: dict | None = None,
                  collection_wall_s: float | None = None,
                  progress: Callable[[dict], None] | None = None) -> CSCOutcome:
    """Train ``config``'s CSC on the collected files and log it to MLflow."""
    from endurl.experiments.tracking.csc import log_csc_run, model_uri

    sample_paths = [Path(p) for p in sample_paths]
    samples = read_samples(sample_paths)
    result = train_csc(samples, config.env, progress=progress, **config.train_kwargs())
    source = str(Path(os.path.commonpath([p.resolve() for p in sample_paths]))) if sample_paths else None
    run_id = log_csc_run(result, config, tracking_uri, experiment, artifact_root=artifact_root, tags=tags,
                         collection_wall_s=collection_wall_s, samples=samples, samples_source=source)
    del samples
    return CSCOutcome(config.env, config.key(), run_id, model_uri(run_id), False, result.test_accuracy,
                      result.class_counts, result.wall_s, collection_wall_s)


def obtain_csc(config: CSCConfig, tracking_uri: str, experiment: str, data_dir: str | Path, workers: int = 2,
               reuse: bool = True, artifact_root: str | Path | None = None,
               log: Callable[[str], None] = print, progress: Callable[[dict], None] | None = None) -> CSCOutcome:
    """The CSC of ``config``: found in the store by its key, or collected, trained and logged."""
    from endurl.experiments.tracking.csc import find_existing_csc

    if reuse:
        uri = find_existing_csc(tracking_uri, config.env, config.key())
        if uri is not None:
            log(f"reusing CSC {uri} (config key {config.key()})")
            return CSCOutcome(config.env, config.key(), uri.split("/")[1], uri, True, None)
    t0 = time.perf_counter()
    paths = collect_all(config, data_dir, workers, log)
    collection_wall = time.perf_counter() - t0
    log(f"collected in {collection_wall:.1f} s; training ({config.epochs} epochs, batch {config.batch_size}, "
        f"lr {config.lr})")
    return train_and_log(config, paths, tracking_uri, experiment, artifact_root=artifact_root,
                         collection_wall_s=collection_wall, progress=progress)

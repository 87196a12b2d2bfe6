"""Checkpoint selection of a training run on validation seeds (docs/rl.md, "Checkpoint
selection"): :class:`Selection` hands each checkpoint, as a policy directory, to the caller's
validator and keeps the best one (the criteria: :mod:`endurl.experiments.protocol.selection`)."""
from __future__ import annotations

import math
import os
import shutil
import time
from pathlib import Path

from endurl.rl.config import TrainSpec
from endurl.rl.meta import CSC_FILE, SELECTED_DIR, SELECTION_FILE, SNAPSHOT_DIR, write_meta
from endurl.rl.policy import CHECKPOINT_DIR


def _without_touching_rngs(fn, *args) -> dict:
    """``fn(*args)`` with the global torch, numpy and Python RNG states put back afterwards: the
    validator builds RLModules (whose initialisation draws from torch's global RNG, which the
    env runner samples its actions from), so without this a run with selection would follow
    another training trajectory than the same run without it (measured: identical up to the
    first validation, then diverging)."""
    import random

    import numpy as np
    import torch

    py_state, np_state = random.getstate(), np.random.get_state()
    try:
        with torch.random.fork_rng(devices=[]):
            return dict(fn(*args))
    finally:
        random.setstate(py_state)
        np.random.set_state(np_state)


class Selection:
    """Checkpoint selection on validation seeds: each checkpoint of the run, as a policy
    directory, goes to ``validator`` (supplied by the caller, e.g. the evaluation protocol of
    :mod:`endurl.experiments.protocol.selection`), which returns its metrics with a ``score`` (None: not
    eligible). The best score so far (ties: the later checkpoint) is kept in ``selected_checkpoint/``;
    every row is in ``selection.csv``, so a finished run restored from its checkpoint knows its best."""

    def __init__(self, spec: TrainSpec, policy_dir: Path, validator, echo, leader_dir: Path | None = None) -> None:
        import pandas as pd

        self.spec, self.dir, self.validator, self.echo = spec, policy_dir, validator, echo
        self.leader_dir = leader_dir  # a follower's checkpoints drive the platoon behind this leader
        f = policy_dir / SELECTION_FILE
        self.rows = pd.read_csv(f).to_dict("records") if f.is_file() else []

    @property
    def validation_s(self) -> float:
        """Seconds spent validating the checkpoints in ``rows``."""
        return sum(float(r.get("validation_s", 0.0)) for r in self.rows)

    def best(self) -> dict | None:
        scored = [r for r in self.rows if r.get("score") is not None and math.isfinite(float(r["score"]))]
        return max(reversed(scored), key=lambda r: float(r["score"])) if scored else None

    def forget_after(self, iteration: int) -> None:
        """Drop the validations of checkpoints after ``iteration`` (0: a training that starts again)."""
        self.rows = [r for r in self.rows if int(r["iteration"]) <= iteration]
        if not self.rows:
            shutil.rmtree(self.dir / SELECTED_DIR, ignore_errors=True)

    def validate(self, iteration: int, ckpt: Path, csc_path: str | None) -> None:
        import pandas as pd

        t0 = time.perf_counter()
        snap = self.dir / SNAPSHOT_DIR
        shutil.rmtree(snap, ignore_errors=True)
        snap.mkdir(parents=True)
        shutil.copytree(ckpt, snap / CHECKPOINT_DIR)
        if csc_path:
            shutil.copyfile(csc_path, snap / CSC_FILE)
        if self.leader_dir is not None:
            os.symlink(self.leader_dir.resolve(), snap / "leader", target_is_directory=True)
        write_meta(self.spec, snap, {"iterations_done": iteration}, self.leader_dir)
        out = _without_touching_rngs(self.validator, snap)
        score = out.get("score")
        best = self.best()
        row = {"iteration": iteration, **out, "validation_s": time.perf_counter() - t0}
        self.rows.append(row)
        if score is not None and math.isfinite(score) and (best is None or score >= float(best["score"])):
            tmp = self.dir / f".{SELECTED_DIR}.tmp"
            shutil.rmtree(tmp, ignore_errors=True)
            os.replace(snap / CHECKPOINT_DIR, tmp)
            shutil.rmtree(self.dir / SELECTED_DIR, ignore_errors=True)
            os.replace(tmp, self.dir / SELECTED_DIR)
        shutil.rmtree(snap, ignore_errors=True)
        pd.DataFrame(self.rows).to_csv(self.dir / SELECTION_FILE, index=False)
        kept = self.best()
        self.echo(f"  validation at iteration {iteration}: score {score if score is not None else 'not eligible'}"
                  f" ({out.get('note', '')}); kept: {kept['iteration'] if kept else 'none yet'}")

    def summary(self) -> dict:
        best = self.best()
        if best is None:
            return {"selected_iteration": None, "validation_time_s": self.validation_s,
                    "selection_note": "no checkpoint was eligible on the validation seeds: the last one is kept"}
        return {"selected_iteration": int(best["iteration"]), "selected_score": float(best["score"]),
                "validation_time_s": self.validation_s, "checkpoint": SELECTED_DIR}

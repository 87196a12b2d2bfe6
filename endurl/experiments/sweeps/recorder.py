"""The driver's record of each trial as Tune runs it (:class:`TrialRecorder`): its MLflow run
opened at its start, its record written at its end, the phase's progress printed."""
from __future__ import annotations

import time
from collections.abc import Callable
from contextlib import suppress
from pathlib import Path

from endurl.experiments.sweeps.plan import Trial
from endurl.experiments.sweeps.progress import Progress, training_work

HEARTBEAT_S = 20.0


def short_error(text: str) -> str:
    """The exception line of a (remote) traceback: ``ValueError: ...``."""
    lines = [ln.strip() for ln in (text or "").strip().splitlines() if ln.strip()]
    for ln in reversed(lines):
        head = ln.split(":", 1)[0]
        if head and (head.endswith(("Error", "Exception", "Failure", "Interrupt")) or "Error" in head.split(".")[-1]):
            return ln[:500]
    return (lines[-1] if lines else "unknown error")[:500]


def _trial_error_text(trial) -> str:
    """The traceback Tune wrote for a failed trial (its local error file, else its storage copy)."""
    path = Path(trial.error_file) if trial.error_file else None
    with suppress(OSError):  # an unreadable file: Tune's copy below
        if path is not None and path.is_file():
            return path.read_text()
    try:
        return str(trial.get_error() or "") or "unknown error (no traceback recorded)"
    except Exception:  # noqa: BLE001 -- whatever Tune raises, the failure is still recorded
        return "unknown error (no traceback recorded)"


class TrialRecorder:
    """Records each trial of a phase the moment it starts and ends, and prints the phase's
    progress (every trial's end, else every ``HEARTBEAT_S``) through ``driver`` (the sweep's
    :class:`endurl.experiments.sweeps.driver.Driver`). Tune calls it in the driver's process
    (:func:`tune_recorder`); its trials are anything with Tune's ``config``, ``last_result``,
    ``error_file`` and ``get_error()``."""

    def __init__(self, driver, trials: dict[str, Trial], progress: Progress, runs: dict,
                 parent: str | None, self_tracked: bool = False, clock: Callable[[], float] = time.monotonic) -> None:
        self.driver = driver
        self.trials = trials
        self.progress = progress
        self.runs = runs  # trial key → its MLflow run from an earlier run of the sweep
        self.parent = parent
        self.self_tracked = self_tracked
        self.clock = clock
        self.run_ids: dict[str, str] = {}
        self.last_print = clock()

    @staticmethod
    def key(trial) -> str:
        return trial.config["trial"]["key"]

    def print_progress(self, force: bool = False) -> None:
        now = self.clock()
        if force or now - self.last_print >= HEARTBEAT_S:
            self.last_print = now
            self.driver.echo(self.progress.line(now))

    def on_trial_start(self, iteration, trials, trial, **info) -> None:
        key = self.key(trial)
        self.progress.start(key, self.clock())
        if self.self_tracked:
            return
        try:
            self.run_ids[key] = self.driver.tracker.start(key, self.trials[key].tags, key, self.runs.get(key),
                                                          parent=self.parent)
        except Exception as e:  # noqa: BLE001 -- tracking trouble must not stop the sweep; reconciled next run
            self.driver.echo(f"  warning: MLflow could not open the run of {key}: {e}")

    def on_trial_complete(self, iteration, trials, trial, **info) -> None:
        key = self.key(trial)
        result = (trial.last_result or {}).get("endurl")
        try:
            if result is None:
                self.driver.on_failed(self.trials[key], self.run_ids.get(key),
                                      "RuntimeError: the trial returned no result")
            else:
                self.driver.on_finished(self.trials[key], self.run_ids.get(key), result, self.self_tracked)
        except Exception as e:  # noqa: BLE001 -- a finished trial's record is reconciled on the next run
            self.driver.echo(f"  warning: recording {key} failed: {e} (it is reconciled on the next run)")
        self.progress.finish(key, self.clock(), ok=result is not None)
        if result is None:
            self.driver.echo(f"  FAILED {key}: the trial returned no result")
        self.print_progress(force=True)

    def on_trial_error(self, iteration, trials, trial, **info) -> None:
        key = self.key(trial)
        text = _trial_error_text(trial)
        try:
            self.driver.on_failed(self.trials[key], self.run_ids.get(key), str(text))
        except Exception as e:  # noqa: BLE001 -- the failure is still counted and printed
            self.driver.echo(f"  warning: recording the failure of {key} failed: {e}")
        self.progress.finish(key, self.clock(), ok=False)
        self.driver.echo(f"  FAILED {key}: {short_error(str(text))}")
        self.print_progress(force=True)

    def on_trial_result(self, iteration, trials, trial, result, **info) -> None:
        """A long trial's report of how far it is (a training's iterations and env steps)."""
        progress = (result or {}).get("progress")
        if progress:
            self.progress.advance(self.key(trial), *training_work(progress))

    def on_step_end(self, iteration, trials, **info) -> None:
        self.print_progress()

    def interrupted(self) -> None:
        """Mark the MLflow runs of the trials still running as KILLED."""
        for key, run_id in self.run_ids.items():
            if key in self.progress.started_at:
                try:
                    self.driver.tracker.client.set_terminated(run_id, status="KILLED")
                except Exception as e:  # noqa: BLE001 -- the interrupt goes on; the next run reconciles
                    self.driver.echo(f"  warning: could not mark the MLflow run of {key} KILLED: {e}")


def tune_recorder(*args, **kwargs) -> TrialRecorder:
    """A :class:`TrialRecorder` that is also a ``ray.tune.Callback`` (imports Ray)."""
    from ray import tune

    return type("TuneTrialRecorder", (TrialRecorder, tune.Callback), {"__module__": __name__})(*args, **kwargs)

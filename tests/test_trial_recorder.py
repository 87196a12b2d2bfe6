"""The sweep's trial recorder (endurl.experiments.sweeps.recorder.TrialRecorder) driven by hand, as Tune
would call it, with fake trials, a fake driver and a fake clock: no Ray, no MLflow."""
from __future__ import annotations

from types import SimpleNamespace

from endurl.experiments.sweeps.plan import Trial
from endurl.experiments.sweeps.progress import Progress
from endurl.experiments.sweeps.recorder import HEARTBEAT_S, TrialRecorder


class FakeTracker:
    def __init__(self, fail_start: bool = False) -> None:
        self.started, self.killed, self.fail_start = [], [], fail_start
        self.client = SimpleNamespace(set_terminated=lambda run_id, status: self.killed.append((run_id, status)))

    def start(self, key, tags, name, previous, parent=None):
        if self.fail_start:
            raise ConnectionError("store is down")
        self.started.append((key, previous, parent))
        return f"run-{key}"


class FakeDriver:
    def __init__(self, tracker: FakeTracker) -> None:
        self.tracker, self.lines, self.finished, self.failed = tracker, [], [], []

    def echo(self, line: str) -> None:
        self.lines.append(line)

    def on_finished(self, t, run_id, result, self_tracked=False):
        self.finished.append((t.key, run_id, result))

    def on_failed(self, t, run_id, error_text):
        self.failed.append((t.key, run_id, error_text))


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def fake_trial(key: str, result: dict | None = None, error: str = "") -> SimpleNamespace:
    return SimpleNamespace(config={"trial": {"key": key}}, last_result={"endurl": result} if result else {},
                           error_file=None, get_error=lambda: error)


def recorder(keys, self_tracked=False, tracker=None):
    trials = {k: Trial("evaluate", "evaluate", "evaluate", k, {}, {"stage": "evaluate"}) for k in keys}
    driver, clock = FakeDriver(tracker or FakeTracker()), Clock()
    rec = TrialRecorder(driver, trials, Progress("evaluate", len(keys), concurrency=2), {"a": "old-run"},
                        parent="stage-run", self_tracked=self_tracked, clock=clock)
    return rec, driver, clock


def test_finished_and_failed_trials_are_recorded_and_counted():
    rec, driver, clock = recorder(["a", "b", "c"])
    for key in "abc":
        rec.on_trial_start(0, [], fake_trial(key))
    assert driver.tracker.started == [("a", "old-run", "stage-run"), ("b", None, "stage-run"),
                                      ("c", None, "stage-run")]
    clock.now += 30
    rec.on_trial_complete(1, [], fake_trial("a", {"metrics": {"war": 1.0}}))
    rec.on_trial_complete(2, [], fake_trial("b"))  # no result: a failure
    rec.on_trial_error(3, [], fake_trial("c", error="Traceback ...\nValueError: policy: no such run"))
    assert driver.finished == [("a", "run-a", {"metrics": {"war": 1.0}})]
    assert driver.failed == [("b", "run-b", "RuntimeError: the trial returned no result"),
                             ("c", "run-c", "Traceback ...\nValueError: policy: no such run")]
    assert (rec.progress.done, rec.progress.failed, rec.progress.running) == (1, 2, 0)
    assert "  FAILED b: the trial returned no result" in driver.lines
    assert "  FAILED c: ValueError: policy: no such run" in driver.lines
    assert driver.lines[-1].startswith("[evaluate] 1/3 done, 0 running, 2 failed")


def test_progress_lines_on_each_end_and_every_heartbeat():
    rec, driver, clock = recorder(["a", "b"])
    rec.on_trial_start(0, [], fake_trial("a"))
    rec.on_step_end(1, [])
    assert driver.lines == []
    clock.now += HEARTBEAT_S
    rec.on_step_end(2, [])
    assert driver.lines == ["[evaluate] 0/2 done, 1 running, 0 failed, ETA ?"]


def test_self_tracked_trials_open_no_run_and_tracking_trouble_does_not_stop_the_phase():
    rec, driver, _ = recorder(["a"], self_tracked=True)
    rec.on_trial_start(0, [], fake_trial("a"))
    assert driver.tracker.started == [] and rec.progress.running == 1
    rec, driver, _ = recorder(["a"], tracker=FakeTracker(fail_start=True))
    rec.on_trial_start(0, [], fake_trial("a"))
    assert driver.lines == ["  warning: MLflow could not open the run of a: store is down"]
    rec.on_trial_complete(1, [], fake_trial("a", {"metrics": {}}))
    assert driver.finished == [("a", None, {"metrics": {}})]


def test_an_interrupt_marks_the_running_trials_killed():
    rec, driver, _ = recorder(["a", "b"])
    rec.on_trial_start(0, [], fake_trial("a"))
    rec.on_trial_start(0, [], fake_trial("b"))
    rec.on_trial_complete(1, [], fake_trial("a", {"metrics": {}}))
    rec.interrupted()
    assert driver.tracker.killed == [("run-b", "KILLED")]


def test_a_training_trials_reports_give_it_a_progress_line_and_an_eta():
    rec, driver, clock = recorder(["train-a"], self_tracked=True)
    t = fake_trial("train-a")
    rec.on_trial_start(0, [], t)
    clock.now += 30
    rec.on_trial_result(0, [], t, {"progress": {"iterations_done": 5, "iterations": 20, "env_steps": 45_000,
                                                "env_steps_budget": 180_000}})
    rec.on_trial_result(0, [], t, {"done": False})  # a result without progress changes nothing
    clock.now += HEARTBEAT_S
    rec.on_step_end(0, [])
    # a quarter of the budget after 50 s: 150 s to go, the phase's ETA too (its only trial)
    assert driver.lines[-1].splitlines() == ["[evaluate] 0/1 done, 1 running, 0 failed, ETA 2m30s",
                                             "  train-a: iteration 5/20, 45k/180k env steps, ETA 2m30s"]

"""jobs/bench.py's arguments and endurl.rl.bench's checks: bad input fails before any measurement."""
from __future__ import annotations

import importlib.util

import pytest
from conftest import ROOT

from endurl.rl.bench import bench_training

spec = importlib.util.spec_from_file_location("bench_job", ROOT / "jobs" / "bench.py")
bench_job = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bench_job)


@pytest.mark.parametrize(("argv", "says"), [(["--env", "bottleneck"], "--env"), (["--training", "0"], "--training"),
                                          (["--training", "--env", "city"], "--env")])
def test_bad_arguments_are_one_clear_error(argv, says, capsys):
    with pytest.raises(SystemExit) as e:
        bench_job.main(argv)
    assert e.value.code == 2 and says in capsys.readouterr().err


def test_training_bench_names_each_env_and_checks_it_before_ray_starts():
    assert set(bench_job.TRAINING_KEYS) == {"ring", "bottleneck"}
    with pytest.raises(ValueError, match="env"):
        bench_training(10, env="city")
    with pytest.raises(ValueError, match="seconds"):
        bench_training(0, env="bottleneck")


def test_evaluation_bench_refuses_a_directory_that_is_no_checkout(tmp_path):
    with pytest.raises(SystemExit, match="no jobs/launch.py"):
        bench_job.main(["--evaluation", "--code", str(tmp_path)])


def test_evaluation_seconds_per_run_split_the_slot():
    from endurl.experiments.sweeps.bench import seconds_per_run

    records = [{"key": "a", "wall_s": 6.0, "tracking_s": 0.5,
                "timings": {"setup_s": 0.5, "metrics_s": 1.0, "figures_s": 2.0}},
               {"key": "b", "wall_s": 4.0, "tracking_s": 0.5,
                "timings": {"setup_s": 0.5, "metrics_s": 1.0, "figures_s": 0.0}}]
    summaries = {"a": {"wall_s": 2.0}, "b": {"wall_s": 2.0}}
    split = seconds_per_run(records, summaries, stage_wall_s=10.0, concurrency=2)  # a slot of 10 s per run
    assert split["slot_s"] == 10.0 and split["simulation_s"] == 2.0 and split["figures_s"] == 1.0
    assert split["startup_s"] == 10.0 - 2.0 - 1.0 - 1.0 - 0.5
    assert split["outside_trial_s"] == 5.0 and split["inside_trial_other_s"] == 3.0
    old = [{"key": k, "wall_s": 5.0} for k in ("a", "b")]  # a checkout that records no timings
    split = seconds_per_run(old, summaries, stage_wall_s=10.0, concurrency=2)
    assert split["figures_s"] is None and split["tracking_s"] is None and split["startup_s"] == 8.0


def test_what_a_measurement_prints_goes_to_stderr_so_json_stays_one_object(monkeypatch, capsys):
    import queue

    def noisy(name, mode, q):  # what TraCI prints while SUMO starts
        print(" Retrying in 1 seconds")
        q.put(1.0)

    monkeypatch.setattr(bench_job, "_time_scenario", noisy)
    q = queue.Queue()
    bench_job._measure("ring", "traci", q)
    out = capsys.readouterr()
    assert q.get_nowait() == 1.0 and out.out == "" and "Retrying" in out.err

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

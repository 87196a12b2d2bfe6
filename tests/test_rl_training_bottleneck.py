"""A tiny end-to-end training in the bottleneck (docs/method.md §5, §3): the dispersed RVs' shared policy
and RL+G for a few iterations on short episodes, checkpoint, reload without Ray and evaluation
in the docs/method.md §7 protocol. One subprocess: Ray, the sub-env processes and SUMO live and die with it."""

import pytest
from conftest import run_result_script

SCRIPT = r'''
import json, sys
from pathlib import Path
import numpy as np

def main(tmp):
    import ray
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    from endurl.rl.train import train_policy
    tiny = dict(train_batch_size=300, minibatch_size=100, warmup_steps=40, horizon_steps=150,
                cache_dir=str(tmp / "cache"), echo=lambda m: None)
    out = {}
    for name, p, extra in (("endurl_efficiency", 0.2, {}), ("endurl_efficiency", 0.4, {}),
                           ("rl_global", 0.2, {"num_envs_per_env_runner": 2})):
        r = train_policy(name, env="bottleneck", penetration=p, iterations=2, out_dir=tmp / "trials" /
                         f"train-bottleneck-{name}-p{int(p * 100)}-x", **tiny, **extra)
        (tmp / "trials" / f"train-bottleneck-{name}-p{int(p * 100)}-x" / "record.json").write_text('{"status": "finished"}')
        out[f"{name}@{p}"] = r.metrics
    ray.shutdown()
    from endurl.rl.controller import resolve_policies
    trials = tmp / "trials"
    out["nearest"] = {str(q): str(resolve_policies("endurl_efficiency", "bottleneck", "train:endurl_efficiency",
                                                   trials, penetration=q)["dispersed"]) for q in (0.05, 0.3, 0.6)}
    from endurl.experiments.protocol import evaluate
    budget = dict(warmup_steps=40, fill_steps=80, window_s=15, response_s=5)
    evals = {}
    for name in ("endurl_efficiency", "rl_global"):
        r = evaluate("bottleneck", name, 0.2, 0, policy=f"train:{name}", trials_dir=str(trials), **budget)
        m = r.metrics.as_dict()
        evals[name] = {k: m[k] for k in ("throughput_veh_per_h", "mean_speed", "collisions", "steps", "cav")}
        again = evaluate("bottleneck", name, 0.2, 0, policy=f"train:{name}", trials_dir=str(trials), **budget)
        evals[name]["repeat_same"] = again.metrics.window.mean_speed == r.metrics.window.mean_speed
    out["evals"] = evals
    print("RESULT" + json.dumps(out, default=str))

if __name__ == "__main__":
    main(Path(sys.argv[1]))
'''


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("rlb")
    return run_result_script(SCRIPT, str(tmp), file=tmp / "run.py")


@pytest.mark.integration
def test_bottleneck_policies_train_with_their_roles(trained):
    eff = trained["endurl_efficiency@0.2"]
    assert eff["role"] == "dispersed" and eff["iterations_done"] == 2 and eff["env_steps"] >= 600
    assert trained["endurl_efficiency@0.4"]["trained_penetration"] == 0.4
    glob = trained["rl_global@0.2"]
    assert glob["role"] == "global" and glob["iterations_done"] == 2


@pytest.mark.integration
def test_evaluation_takes_the_policy_trained_nearest_its_penetration(trained):
    near = trained["nearest"]
    assert "p20" in near["0.05"] and "p20" in near["0.3"] and "p40" in near["0.6"]


@pytest.mark.integration
def test_reloaded_bottleneck_policies_run_in_the_protocol(trained):
    for name, e in trained["evals"].items():
        assert e["steps"] > 80 and e["mean_speed"] > 0, name
        assert e["repeat_same"], name  # seeded: the same run twice

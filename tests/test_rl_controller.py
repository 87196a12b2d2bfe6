"""Finding and validating trained policies for evaluation (pure file-system logic, no Ray)."""
import json

import pytest

from endurl.rl.controller import make_learned_controller, resolve_policies
from endurl.rl.train import train_policy
from endurl.sim.networks import RingNetwork


def fake_policy(d, controller, role, penetration, status="finished"):
    pol = d / "policy"
    (pol / "checkpoint" / "learner_group" / "learner" / "rl_module" / "default_policy").mkdir(parents=True)
    (pol / "policy.json").write_text(json.dumps({"controller": controller, "role": role, "penetration": penetration,
                                                 "module_id": "default_policy", "obs_size": 9}))
    (d / "record.json").write_text(json.dumps({"status": status}))
    return pol


def test_train_references_resolve_to_the_sweeps_trained_leader_and_lowest_follower(tmp_path):
    lead = fake_policy(tmp_path / "train-ring-endurl_safety-p5-aaaa", "endurl_safety", "leader", 0.05)
    f20 = fake_policy(tmp_path / "train-ring-endurl_safety-p20-bbbb", "endurl_safety", "follower", 0.2)
    fake_policy(tmp_path / "train-ring-endurl_safety-p40-cccc", "endurl_safety", "follower", 0.4)
    fake_policy(tmp_path / "train-ring-endurl_safety-p60-dddd", "endurl_safety", "follower", 0.6, status="failed")
    fake_policy(tmp_path / "train-ring-endurl_efficiency-p5-eeee", "endurl_efficiency", "leader", 0.05)
    got = resolve_policies("endurl_safety", "ring", "train:endurl_safety", trials_dir=tmp_path)
    assert got == {"leader": lead, "follower": f20}
    assert resolve_policies("endurl_safety", "ring", str(lead.parent)) == {"leader": lead}  # a trial directory


@pytest.mark.parametrize("policy, kwargs, field", [
    (None, {}, "policy"),
    ("train:endurl_safety", {}, "trials_dir"),
    ("train:endurl_efficiency", {"trials_dir": "/nonexistent"}, "another controller"),
    ("/nonexistent/policy", {}, "policy"),
])
def test_bad_policy_references_are_clear_errors(policy, kwargs, field):
    with pytest.raises(ValueError, match=field):
        resolve_policies("endurl_safety", "ring", policy, **kwargs)


def test_no_finished_train_trial_is_an_error(tmp_path):
    fake_policy(tmp_path / "train-ring-rl_local-p5-aaaa", "rl_local", "local", 0.05, status="failed")
    with pytest.raises(ValueError, match="no finished train trial"):
        resolve_policies("rl_local", "ring", "train:rl_local", trials_dir=tmp_path)


def test_a_policy_of_another_controller_is_refused(tmp_path):
    pol = fake_policy(tmp_path / "t", "endurl_efficiency", "leader", 0.05)
    with pytest.raises(ValueError, match="not endurl_safety"):
        resolve_policies("endurl_safety", "ring", str(pol))


def test_factory_rejects_unknown_options_and_the_wrong_environment():
    with pytest.raises(ValueError, match="colour"):
        make_learned_controller("endurl_safety", "ring", RingNetwork(), policy="x", colour="red")
    # RL+L is a ring controller, RL+G a bottleneck one (docs/method.md §3)
    with pytest.raises(ValueError, match="env"):
        make_learned_controller("rl_local", "bottleneck", None, policy="x")
    with pytest.raises(ValueError, match="env"):
        make_learned_controller("rl_global", "ring", RingNetwork(), policy="x")


def test_learned_controllers_are_registered():
    from endurl.experiments.protocol.controllers import controller_names

    assert {"endurl_safety", "endurl_efficiency", "rl_local", "rl_global"} <= set(controller_names())


def test_train_policy_validates_before_training(tmp_path):
    with pytest.raises(ValueError, match="colour"):
        train_policy("endurl_safety", out_dir=tmp_path, colour="red")
    with pytest.raises(ValueError, match="time_budget_s: unknown training option"):  # budgets are env steps
        train_policy("endurl_safety", out_dir=tmp_path, time_budget_s=600)
    with pytest.raises(ValueError, match="penetration"):
        train_policy("endurl_safety", penetration=1.5, out_dir=tmp_path)


def test_train_stage_finds_the_csc_its_sweep_trained_or_reused(tmp_path):
    """A sweep whose csc stage reused another sweep's CSC records only its configuration key; the
    train stage must follow it to the run that holds the classifier."""
    from mlflow import MlflowClient

    from endurl.experiments.tracking.csc import find_csc

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    c = MlflowClient(uri)
    first = c.create_run(c.create_experiment("first"), tags={"stage": "csc", "env": "ring", "phase": "train",
                                                              "config_key": "abc123"})
    c.log_metric(first.info.run_id, "test_accuracy", 0.96)
    c.set_terminated(first.info.run_id)
    second_exp = c.create_experiment("second")
    reuse = c.create_run(second_exp, tags={"stage": "csc", "env": "ring", "phase": "train", "csc_config_key": "abc123"})
    c.log_metric(reuse.info.run_id, "reused", 1.0)
    c.set_terminated(reuse.info.run_id)
    collect = c.create_run(second_exp, tags={"stage": "csc", "env": "ring", "phase": "collect"})  # newest, no model
    c.set_terminated(collect.info.run_id)
    assert find_csc(uri, "first", "ring") == f"runs:/{first.info.run_id}/csc/csc_state.pt"
    assert find_csc(uri, "second", "ring") == f"runs:/{first.info.run_id}/csc/csc_state.pt"
    assert find_csc(uri, "second", "bottleneck") is None

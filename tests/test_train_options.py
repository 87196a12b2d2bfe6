"""The training options model (endurl/rl/options.py): defaults, errors naming the field, the role
table, policy keys of configurations trained before, env kwargs per role, the sweep's train stage
and the CLI built from it. No SUMO, no Ray."""
from __future__ import annotations

import importlib.util
import itertools
from typing import get_args

import pytest
from conftest import ROOT
from pydantic import ValidationError

from endurl.envs.adapters import GLOBAL_ACTIONS
from endurl.envs.rewards import ACCEL_CHARGES, FOLLOWER_REWARDS, FORMING_PENALTIES, REWARD_ACCELS, RISKY_SPEEDS
from endurl.envs.rewards import FOLLOWER_TIME_HEADWAY_S as REWARDS_FOLLOWER_TIME_HEADWAY_S
from endurl.envs.rewards import RL_LOCAL_ACCEL_WEIGHT as REWARDS_LOCAL_ACCEL_WEIGHT
from endurl.envs.rewards import SAFETY_SPEED_WEIGHT as REWARDS_SAFETY_SPEED_WEIGHT
from endurl.experiments.sweeps.loading import parse_sweep
from endurl.experiments.sweeps.plan import plan_train
from endurl.experiments.sweeps.schema import PPOOptions, SweepError, TrainStage
from endurl.metrics.safety import CRITICAL_TTC_S
from endurl.rl.config import TrainSpec
from endurl.rl.options import (
    ROLE_OPTIONS,
    ROLES,
    SAFETY_SPEED_WEIGHT,
    TTC_PENALTY_BELOW_S,
    AccelCharge,
    FollowerReward,
    FormingPenalty,
    GlobalAction,
    RewardAccel,
    RiskySpeed,
    TrainOptions,
)

# one value off the default per option (a new option needs one here)
SET = {"lr": {"lr": 1e-4}, "critic_lr": {"critic_lr": 1e-3}, "entropy_coeff": {"entropy_coeff": (0.01, 0.001)},
       "initial_action_std": {"initial_action_std": 0.3}, "reward_scale": {"reward_scale": 0.05},
       "perturb": {"perturb": True}, "reward_accel": {"reward_accel": "larger"},
       "forming_penalty": {"forming_penalty": "accelerating"}, "speed_weight": {"speed_weight": 0.5},
       "accel_charge": {"accel_charge": "square"}, "risky_speed": {"risky_speed": "closing"},
       "ttc_penalty": {"ttc_penalty": True},
       "ttc_penalty_below_s": {"ttc_penalty": True, "ttc_penalty_below_s": 3.0},
       "ttc_penalty_weight": {"ttc_penalty": True, "ttc_penalty_weight": 5.0},
       "long_gap_penalty_m": {"long_gap_penalty_m": 25.0}, "override_penalty": {"override_penalty": 2.0}, "ring_length_range_m": {"ring_length_range_m": (220.0, 270.0)},
       "local_accel_weight": {"local_accel_weight": 0.25},
       "follower_reward": {"follower_reward": "headway"},
       "follower_time_headway_s": {"follower_reward": "headway", "follower_time_headway_s": 1.0},
       "follower_override_penalty": {"follower_override_penalty": 10.0},
       "platoon_penetrations": {"platoon_penetrations": (0.2, 0.4, 0.6)}, "global_action": {"global_action": "centred"},
       "sampler": {"sampler": "multi_agent"}, "select_seeds": {"select_seeds": (1000,)},
       "checkpoint_every": {"checkpoint_every": 5},
       "select_penetrations": {"select_seeds": (1000,), "select_penetrations": (0.2, 0.4)}}
# (controller, env, penetration) → role
POLICIES = {("endurl_safety", "ring", 0.05): "leader", ("endurl_efficiency", "ring", 0.05): "leader",
            ("endurl_safety", "ring", 0.2): "follower", ("endurl_efficiency", "ring", 0.4): "follower",
            ("rl_local", "ring", 0.2): "local", ("endurl_safety", "bottleneck", 0.2): "dispersed",
            ("rl_global", "bottleneck", 0.05): "global"}
CACHED = "runs:/5523aaf46dae4c38aa8f2c26f3854ba4/csc/csc_state.pt"


def test_defaults_and_one_row_per_option():
    o = TrainOptions()
    assert (o.lr, o.entropy_coeff, o.initial_action_std, o.reward_scale) == (5e-5, (0.1, 0.01), None, None)
    assert (o.perturb, o.reward_accel, o.forming_penalty, o.ttc_penalty, o.ttc_penalty_below_s) == \
        (False, "commanded", "always", False, 4.0)
    assert (o.follower_reward, o.select_seeds, o.checkpoint_every) == ("paper", (), 10)
    assert list(ROLE_OPTIONS) == list(TrainOptions.model_fields) == list(SET)
    assert all(set(use.roles) <= set(ROLES) and set(use.env) <= set(use.roles) for use in ROLE_OPTIONS.values())
    # the enumerations are the envs' (which keep their own cheap check)
    assert (get_args(RewardAccel), get_args(FormingPenalty), get_args(AccelCharge), get_args(RiskySpeed),
            get_args(FollowerReward), get_args(GlobalAction)) == \
        (REWARD_ACCELS, FORMING_PENALTIES, ACCEL_CHARGES, RISKY_SPEEDS, FOLLOWER_REWARDS, GLOBAL_ACTIONS)
    assert TTC_PENALTY_BELOW_S == CRITICAL_TTC_S
    assert TrainOptions().local_accel_weight == REWARDS_LOCAL_ACCEL_WEIGHT
    assert TrainOptions().follower_time_headway_s == REWARDS_FOLLOWER_TIME_HEADWAY_S
    assert TrainOptions().speed_weight == SAFETY_SPEED_WEIGHT == REWARDS_SAFETY_SPEED_WEIGHT
    # TrainSpec is the options plus the structure; lists are taken for tuples
    spec = TrainSpec("endurl_safety", select_seeds=[1000, 1001], entropy_coeff=[1, 0])
    assert spec.options() == {**TrainOptions().options(), "select_seeds": (1000, 1001), "entropy_coeff": (1.0, 0.0)}
    assert list(spec.fields())[:3] == ["controller", "env", "penetration"]
    with pytest.raises(ValidationError, match="frozen"):
        spec.perturb = True


@pytest.mark.parametrize("kwargs, where", [
    ({"lr": 0}, "lr:"), ({"lr": 1}, "lr:"), ({"lr": True}, "lr:"), ({"lr": "0.1"}, "lr:"),
    ({"entropy_coeff": (0.1,)}, "entropy_coeff:"), ({"entropy_coeff": (0.1, -1)}, "entropy_coeff[1]:"),
    ({"entropy_coeff": 0.1}, "entropy_coeff:"),
    ({"initial_action_std": 0}, "initial_action_std:"), ({"initial_action_std": 3.5}, "initial_action_std:"),
    ({"initial_action_std": True}, "initial_action_std:"),
    ({"reward_scale": 0}, "reward_scale:"), ({"reward_scale": float("inf")}, "reward_scale:"),
    ({"reward_scale": True}, "reward_scale:"),
    ({"perturb": "yes"}, "perturb:"), ({"perturb": 1}, "perturb:"),
    ({"reward_accel": "sumo"}, "reward_accel:"), ({"forming_penalty": "never"}, "forming_penalty:"),
    ({"accel_charge": "cube"}, "accel_charge:"),
    ({"ttc_penalty": 1}, "ttc_penalty:"),
    ({"ttc_penalty": True, "ttc_penalty_below_s": -1}, "ttc_penalty_below_s:"),
    ({"ttc_penalty": True, "ttc_penalty_below_s": 61}, "ttc_penalty_below_s:"),
    ({"ttc_penalty_below_s": 3}, "ttc_penalty_below_s: sets the TTC penalty's threshold: turn on ttc_penalty"),
    ({"ttc_penalty_weight": 5.0}, "ttc_penalty_weight: sets the TTC penalty's weight: turn on ttc_penalty"),
    ({"follower_time_headway_s": 1.0}, "follower_time_headway_s: sets the headway reward's time headway"),
    ({"follower_reward": "headway", "follower_time_headway_s": 0.0}, "follower_time_headway_s:"),
    ({"ttc_penalty": True, "ttc_penalty_weight": -1.0}, "ttc_penalty_weight:"),
    ({"follower_reward": "tight"}, "follower_reward:"),
    ({"select_seeds": 5}, "select_seeds:"), ({"select_seeds": [1, 1]}, "select_seeds: repeated entries [1]"),
    ({"select_seeds": [-1]}, "select_seeds[0]:"), ({"select_seeds": [True]}, "select_seeds[0]:"),
    ({"checkpoint_every": 0}, "checkpoint_every:"),
    ({"colour": "red"}, "colour:"),
])
def test_each_bad_value_names_its_field_on_one_line(kwargs, where):
    for model in (TrainOptions, lambda **kw: TrainSpec("endurl_safety", **kw)):
        with pytest.raises(ValueError) as e:
            model(**kwargs)
        assert str(e.value).startswith(where) and "\n" not in str(e.value)


@pytest.mark.parametrize("option, policy", list(itertools.product(SET, POLICIES)))
def test_role_rules_come_from_the_one_table(option, policy):
    controller, env, penetration = policy
    role = POLICIES[policy]
    use = ROLE_OPTIONS[option]
    allowed = role in use.roles and (not use.controllers or controller in use.controllers)
    kwargs = {"controller": controller, "env": env, "penetration": penetration, **SET[option]}
    if allowed:
        assert TrainSpec(**kwargs).role == role
    else:
        with pytest.raises(ValueError, match=f"(^|; ){option}: only [^;]* uses it, not "):
            TrainSpec(**kwargs)


def test_role_errors_say_who_uses_the_option():
    with pytest.raises(ValueError) as e:
        TrainSpec("rl_local", ttc_penalty=True)
    assert str(e.value) == "ttc_penalty: only the ring leader (and a platoon's leader) uses it, not role 'local'"
    with pytest.raises(ValueError) as e:
        TrainSpec("rl_global", env="bottleneck", reward_accel="larger")
    assert str(e.value) == ("reward_accel: only the ring leader (and a platoon's leader) or RL+L uses it, "
                            "not role 'global'")
    with pytest.raises(ValueError) as e:
        TrainSpec("endurl_efficiency", forming_penalty="accelerating")
    assert str(e.value) == ("forming_penalty: only the ring safety+stability leader (and a platoon's leader) uses "
                            "it, not endurl_efficiency (role 'leader')")
    with pytest.raises(ValueError) as e:
        TrainSpec("endurl_safety", follower_reward="headway")
    assert str(e.value) == "follower_reward: only a platoon follower uses it, not role 'leader'"
    with pytest.raises(ValueError, match="^perturb: only a ring role .* not role 'dispersed'"):
        TrainSpec("endurl_safety", env="bottleneck", penetration=0.2, perturb=True)


def test_keys_of_cached_policies_stay_as_they_were():
    # results/.policies/<key>/policy.json: the spec each was trained with
    common = {"csc": CACHED, "entropy_coeff": (0.01, 0.001), "initial_action_std": 0.3, "perturb": True,
              "reward_accel": "larger"}
    assert TrainSpec("endurl_safety", penetration=0.05, iterations=120, checkpoint_every=20,
                     select_seeds=(1000, 1001, 1002, 1003), **common).key() == "ring-endurl_safety-leader-p5-9d021aec14"
    assert TrainSpec("endurl_safety", penetration=0.05, iterations=20, **common).key() == \
        "ring-endurl_safety-leader-p5-0e1a216911"


@pytest.mark.parametrize("kwargs, key", [
    # keys computed before the options model existed (every role, most options); the followers' as of their
    # format 5 (they select their own checkpoints, trained under a fixed hash seed, the TTC bar in the selection bonus), the bottleneck RVs' 3
    ({"controller": "endurl_safety"}, "ring-endurl_safety-leader-p5-c01c146082"),
    ({"controller": "endurl_safety", "perturb": True}, "ring-endurl_safety-leader-p5-c5088a7254"),
    ({"controller": "endurl_safety", "forming_penalty": "accelerating"}, "ring-endurl_safety-leader-p5-49fa58799c"),
    ({"controller": "endurl_safety", "ttc_penalty": True}, "ring-endurl_safety-leader-p5-370cb0e156"),
    ({"controller": "endurl_safety", "ttc_penalty": True, "ttc_penalty_below_s": 2.5},
     "ring-endurl_safety-leader-p5-2abbd5abf7"),
    ({"controller": "endurl_safety", "select_seeds": [1000], "checkpoint_every": 5},
     "ring-endurl_safety-leader-p5-a50726f32a"),
    ({"controller": "endurl_safety", "perturb": True, "ttc_penalty": True, "forming_penalty": "accelerating",
      "reward_scale": 0.01}, "ring-endurl_safety-leader-p5-da6accb14f"),
    ({"controller": "endurl_safety", "penetration": 0.2}, "ring-endurl_safety-follower-p20-53b518783c"),
    ({"controller": "endurl_safety", "penetration": 0.2, "csc": "x"}, "ring-endurl_safety-follower-p20-74d52b9936"),
    ({"controller": "endurl_safety", "penetration": 0.2, "reward_accel": "larger"},
     "ring-endurl_safety-follower-p20-69aebf342b"),
    ({"controller": "endurl_safety", "penetration": 0.2, "perturb": True, "reward_accel": "larger",
      "initial_action_std": 0.3, "entropy_coeff": (0.01, 0.001), "select_seeds": (1000, 1001, 1002, 1003),
      "checkpoint_every": 20, "iterations": 120}, "ring-endurl_safety-follower-p20-e2ee7f27f6"),
    ({"controller": "endurl_efficiency", "penetration": 0.4, "select_seeds": [1000], "checkpoint_every": 5},
     "ring-endurl_efficiency-follower-p40-7463e518a8"),
    ({"controller": "endurl_efficiency", "penetration": 0.4, "reward_scale": 0.05},
     "ring-endurl_efficiency-follower-p40-f4dbd8bb03"),
    ({"controller": "rl_local", "penetration": 0.2}, "ring-rl_local-local-p5-509bf84b01"),
    ({"controller": "rl_local", "penetration": 0.2, "perturb": True}, "ring-rl_local-local-p5-d301df316c"),
    ({"controller": "rl_local", "penetration": 0.2, "initial_action_std": 0.3}, "ring-rl_local-local-p5-438efc443e"),
    ({"controller": "endurl_efficiency", "env": "bottleneck", "penetration": 0.4},
     "bottleneck-endurl_efficiency-dispersed-p40-eca2a20554"),  # the fleet sampler: 8 sub-envs, 10,400-step batches
    ({"controller": "endurl_efficiency", "env": "bottleneck", "penetration": 0.4, "iterations": 7, "seed": 3},
     "bottleneck-endurl_efficiency-dispersed-p40-75148f745e"),
    ({"controller": "rl_global", "env": "bottleneck"}, "bottleneck-rl_global-global-p5-002ccb9b6b"),
    ({"controller": "rl_global", "env": "bottleneck", "penetration": 0.1, "reward_scale": 0.05},
     "bottleneck-rl_global-global-p10-2f9f5f8e62"),
])
def test_keys_of_configurations_from_before_the_options_model(kwargs, key):
    assert TrainSpec(**kwargs).key() == key
    # the new option at its default leaves the key alone, for every role
    assert TrainSpec(**kwargs, follower_reward="paper").key() == key


def test_key_takes_options_by_their_key_rule():
    a = TrainSpec("endurl_safety", iterations=10)
    assert a.key() == TrainSpec("endurl_safety", iterations=10, checkpoint_every=3).key()  # only with selection
    assert a.key() != TrainSpec("endurl_safety", iterations=10, lr=1e-4).key()
    f = TrainSpec("endurl_safety", penetration=0.2)
    headway = TrainSpec("endurl_safety", penetration=0.2, follower_reward="headway")
    assert headway.key() != f.key() and headway.key().startswith("ring-endurl_safety-follower-p20-")
    # the leader takes the options a leader uses: not the followers' reward
    assert headway.leader_spec().key() == f.leader_spec().key() == TrainSpec("endurl_safety").key()
    assert headway.leader_spec().follower_reward == "paper"
    assert headway.replace(follower_reward="paper").key() == f.key()


def test_a_reward_scale_set_to_the_roles_own_is_the_default_in_the_key():
    # a sweep recipe may set a ring leader's scale and give the bottleneck's RVs theirs back
    assert TrainSpec("endurl_safety", env="bottleneck", reward_scale=0.01).key() == \
        TrainSpec("endurl_safety", env="bottleneck").key()
    leader = TrainSpec("endurl_safety", reward_scale=0.002)
    assert leader.key() != TrainSpec("endurl_safety").key()
    # a follower at its own scale (0.002) still holds its leader's
    follower = TrainSpec("endurl_safety", penetration=0.2, reward_scale=0.002)
    assert follower.leader_spec().key() == leader.key()
    assert follower.key() != TrainSpec("endurl_safety", penetration=0.2).key()


def test_env_config_gets_the_options_the_roles_env_takes():
    everything = {"perturb": True, "reward_accel": "larger", "ttc_penalty": True, "ttc_penalty_below_s": 3.0,
                  "initial_action_std": 0.3, "select_seeds": (1000,), "lr": 1e-4}
    leader = TrainSpec("endurl_safety", forming_penalty="accelerating", **everything).env_config()
    assert leader == {"kind": "ring_leader", "warmup_steps": 2500, "horizon_steps": 4500, "reward_scale": 0.02,
                      "ring_length_m": 260.0, "csc": None, "reward": "safety", "perturb": True,
                      "reward_accel": "larger", "forming_penalty": "accelerating", "ttc_penalty": True,
                      "ttc_penalty_below_s": 3.0}
    # a follower's reward options are its leader's; its own env takes perturb and follower_reward
    follower = TrainSpec("endurl_safety", penetration=0.2, follower_reward="headway", **everything)
    assert follower.env_config(leader_policy_dir="L") == {
        "kind": "ring_platoon", "warmup_steps": 2500, "horizon_steps": 4500, "reward_scale": 0.002,
        "ring_length_m": 260.0, "csc": None, "perturb": True, "follower_reward": "headway",
        "leader_policy_dir": "L", "penetration": 0.2}
    assert "follower_reward" not in TrainSpec("endurl_safety", penetration=0.2).env_config(leader_policy_dir="L")
    local = TrainSpec("rl_local", perturb=True, initial_action_std=0.3).env_config()
    assert local == {"kind": "ring_local", "warmup_steps": 2500, "horizon_steps": 4500, "reward_scale": 0.02,
                     "ring_length_m": 260.0, "perturb": True}
    dispersed = TrainSpec("endurl_efficiency", env="bottleneck", penetration=0.2, reward_scale=0.05).env_config()
    assert dispersed == {"kind": "bottleneck_rv", "warmup_steps": 100, "horizon_steps": 1300, "reward_scale": 0.05,
                         "inflow_veh_per_h": 3600.0, "penetration": 0.2, "csc": None, "reward": "efficiency"}
    assert TrainSpec("rl_global", env="bottleneck").env_config() == {
        "kind": "bottleneck_global", "warmup_steps": 100, "horizon_steps": 1300, "reward_scale": 0.01,
        "inflow_veh_per_h": 3600.0, "penetration": 0.05}


def _train_trials(**train):
    sweep = parse_sweep({"name": "t", "stages": {"train": train}})
    return {(t.params["policy"], t.params["env"], t.params["penetration"]): t for ph in plan_train(sweep)
            for t in ph.trials}


def test_sweep_train_stage_takes_its_options_from_the_model():
    fields = set(TrainStage.model_fields) | set(PPOOptions.model_fields)
    assert set(TrainOptions.model_fields) <= fields
    assert TrainStage.model_fields["follower_reward"].description == TrainOptions.model_fields["follower_reward"].description
    trials = _train_trials(policies=["endurl_safety", "rl_local", "rl_global"], envs=["ring", "bottleneck"],
                           penetrations=[0.05, 0.2], follower_reward="headway", reward_accel="larger", perturb=True,
                           ppo={"initial_action_std": 0.3, "train_batch_size": 4500})
    # each trial gets the options its role uses (ROLE_OPTIONS)
    assert trials["endurl_safety", "ring", 0.2].params["follower_reward"] == "headway"
    assert all("follower_reward" not in t.params for k, t in trials.items() if k != ("endurl_safety", "ring", 0.2))
    assert trials["endurl_safety", "ring", 0.05].params["reward_accel"] == "larger"
    assert trials["rl_local", "ring", 0.05].params["reward_accel"] == "larger"  # RL+L charges its a the same way
    assert "reward_accel" not in trials["rl_global", "bottleneck", 0.05].params
    assert trials["rl_local", "ring", 0.05].params["perturb"] is True
    assert "perturb" not in trials["endurl_safety", "bottleneck", 0.2].params
    assert all(t.params["initial_action_std"] == 0.3 and t.params["train_batch_size"] == 4500
               for t in trials.values())
    # the trial's params build its TrainSpec
    p = trials["endurl_safety", "ring", 0.2].params
    spec = TrainSpec(p["policy"], **{k: v for k, v in p.items() if k not in ("policy", "reuse")})
    assert spec.follower_reward == "headway" and spec.leader_spec().reward_accel == "larger"
    with pytest.raises(SweepError, match=r"stages\.train\.follower_reward: Input should be 'paper' or 'headway'"):
        parse_sweep({"name": "t", "stages": {"train": {"policies": ["endurl_safety"], "follower_reward": "x"}}})
    with pytest.raises(SweepError, match=r"stages\.train\.ppo\.lr: Input should be less than 1"):
        parse_sweep({"name": "t", "stages": {"train": {"policies": ["endurl_safety"], "ppo": {"lr": 2}}}})


def test_sweep_train_trial_keys_stay_as_they_were():
    # the train stages of results/quick and results/ring-leader-probe
    quick = {"policies": ["endurl_safety"], "envs": ["ring"], "penetrations": [0.05], "iterations": 20,
             "num_env_runners": 0, "perturb": True, "reward_accel": "larger",
             "ppo": {"entropy_coeff": [0.01, 0.001], "initial_action_std": 0.3}}
    assert _train_trials(**quick)["endurl_safety", "ring", 0.05].key == "train-ring-endurl_safety-p5-26df8515"
    probe = {**quick, "iterations": 120, "checkpoint_every": 20, "select_seeds": [1000, 1001, 1002, 1003]}
    assert _train_trials(**probe)["endurl_safety", "ring", 0.05].key == "train-ring-endurl_safety-p5-6212a957"
    # defaults written out: unchanged keys (the PPO options and checkpoint_every: a value given reaches the trial)
    same = {**quick, "forming_penalty": "always", "ttc_penalty": False, "follower_reward": "paper", "select_seeds": []}
    assert _train_trials(**same)["endurl_safety", "ring", 0.05].key == "train-ring-endurl_safety-p5-26df8515"
    assert _train_trials(**quick, checkpoint_every=10)["endurl_safety", "ring", 0.05].params["checkpoint_every"] == 10


def _job():
    spec = importlib.util.spec_from_file_location("train_policy_job", ROOT / "jobs" / "train_policy.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_cli_has_a_flag_per_option_and_passes_only_those_given(monkeypatch):
    job = _job()
    args = job.parse(["--policy", "endurl_safety", "--penetration", "0.2", "--follower-reward", "headway",
                      "--entropy-coeff", "0.01", "0.001", "--select-seeds", "1000", "1001", "--perturb",
                      "--ttc-penalty", "--ttc-penalty-below", "3"])
    assert (args.follower_reward, args.entropy_coeff, args.select_seeds, args.perturb) == \
        ("headway", [0.01, 0.001], [1000, 1001], True)
    assert args.ttc_penalty_below_s == 3.0 and args.lr is None and args.reward_accel is None
    assert all(hasattr(args, name) for name in TrainOptions.model_fields)
    seen = {}

    def fake_train_policy(policy, **kwargs):
        seen.update(kwargs, policy=policy)
        raise SystemExit(0)

    import endurl.experiments.training.policy

    monkeypatch.setattr(endurl.experiments.training.policy, "train_and_log", fake_train_policy)
    with pytest.raises(SystemExit):
        job.main(["--policy", "endurl_safety", "--penetration", "0.2", "--follower-reward", "headway", "--no-mlflow",
                  "--out", "unused"])
    assert seen["follower_reward"] == "headway" and "reward_accel" not in seen and "perturb" not in seen
    assert job.main(["--policy", "rl_local", "--ttc-penalty", "--no-mlflow"]) == 2  # refused by the table

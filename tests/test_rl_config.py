"""PPO configuration of docs/method.md §5 and the training request's validation (no Ray started)."""
import pytest

from endurl.rl.config import HIDDEN, TrainSpec, entropy_schedule, model_config, ppo_config


def test_roles_follow_controller_and_penetration():
    assert TrainSpec("endurl_safety").role == "leader"
    assert TrainSpec("endurl_efficiency", penetration=0.2).role == "follower"
    assert TrainSpec("endurl_safety", penetration=0.2).n_rv == 4
    assert TrainSpec("rl_local", penetration=0.4).role == "local"
    assert TrainSpec("rl_local", penetration=0.4).trained_penetration == 0.05
    # the bottleneck: dispersed RVs sharing one policy, trained at the spec's penetration (docs/method.md §5)
    b = TrainSpec("endurl_efficiency", env="bottleneck", penetration=0.4)
    assert (b.role, b.fleet, b.multi_agent, b.trained_penetration) == ("dispersed", True, False, 0.4)
    assert TrainSpec("endurl_efficiency", env="bottleneck", penetration=0.4, sampler="multi_agent").multi_agent
    assert (b.warmup_steps, b.horizon_steps) == (100, 1300)  # docs/method.md §1.2
    # the fleet runner's batch: one episode of each of its eight sub-envs (docs/method.md §8)
    assert (b.num_envs_per_env_runner, b.train_batch_size, b.minibatch_size) == (8, 10400, 1024)
    assert TrainSpec("rl_global", env="bottleneck").train_batch_size == 2600  # two episodes
    assert TrainSpec("rl_global", env="bottleneck").role == "global"
    assert TrainSpec("endurl_safety").horizon_steps == 4500  # the ring's defaults are untouched


def test_followers_train_behind_the_five_percent_leader_of_the_same_kind():
    f = TrainSpec("endurl_efficiency", penetration=0.4, iterations=7, seed=3)
    lead = f.leader_spec()
    assert (lead.role, lead.controller, lead.iterations, lead.seed, lead.penetration) == \
        ("leader", "endurl_efficiency", 7, 3, 0.05)


def test_key_changes_with_what_changes_the_policy_only():
    a = TrainSpec("endurl_safety", iterations=10)
    assert a.key() == TrainSpec("endurl_safety", iterations=10, checkpoint_every=3).key()
    assert a.key() != TrainSpec("endurl_safety", iterations=11).key()
    assert a.key() != TrainSpec("endurl_efficiency", iterations=10).key()
    assert a.key().startswith("ring-endurl_safety-leader-p5-")
    # RL+L at any penetration is the one-RV policy
    assert TrainSpec("rl_local", penetration=0.2).key() == TrainSpec("rl_local", penetration=0.05).key()
    # the initial action std and training under perturbations change the policy
    assert a.key() != TrainSpec("endurl_safety", iterations=10, initial_action_std=0.3).key()
    assert a.key() != TrainSpec("endurl_safety", iterations=10, perturb=True).key()
    realised = TrainSpec("endurl_safety", iterations=10, reward_accel="realised")
    assert a.key() != realised.key() and realised.env_config()["reward_accel"] == "realised"
    # a follower carries its leader's reward choice (into the leader's key), its own reward has none
    follower = TrainSpec("endurl_safety", penetration=0.2, reward_accel="realised")
    assert follower.leader_spec().key() == TrainSpec("endurl_safety", reward_accel="realised").key()
    assert "reward_accel" not in follower.env_config(leader_policy_dir="x")
    # the Forming-penalty rule and checkpoint selection change the policy; a follower carries them
    assert a.key() != TrainSpec("endurl_safety", iterations=10, forming_penalty="accelerating").key()
    assert TrainSpec("endurl_safety", forming_penalty="accelerating").env_config()["forming_penalty"] == "accelerating"
    sel = TrainSpec("endurl_safety", iterations=10, select_seeds=[1000, 1001])
    assert sel.select_seeds == (1000, 1001) and a.key() != sel.key()
    # with selection the snapshot interval matters, without it not
    assert sel.key() != TrainSpec("endurl_safety", iterations=10, select_seeds=[1000, 1001], checkpoint_every=5).key()
    ttc = TrainSpec("endurl_safety", iterations=10, ttc_penalty=True)
    assert a.key() != ttc.key() and ttc.env_config()["ttc_penalty"] is True and "ttc_penalty" not in a.env_config()
    ttc3 = TrainSpec("endurl_safety", iterations=10, ttc_penalty=True, ttc_penalty_below_s=3)
    assert ttc3.key() not in (a.key(), ttc.key()) and ttc3.env_config()["ttc_penalty_below_s"] == 3.0
    assert "ttc_penalty_below_s" not in ttc.env_config()  # the default 4 s: the env's own default
    # the critic's reward scale: the role's by default, in the key and the env config
    assert a.effective_reward_scale == 0.02 and a.env_config()["reward_scale"] == 0.02
    assert TrainSpec("endurl_safety", penetration=0.2).env_config(leader_policy_dir="x")["reward_scale"] == 0.002
    scaled = TrainSpec("endurl_safety", iterations=10, reward_scale=0.05)
    assert scaled.key() != a.key() and scaled.env_config()["reward_scale"] == 0.05
    f2 = TrainSpec("endurl_safety", penetration=0.2, select_seeds=[1000])
    assert f2.leader_spec().key() == TrainSpec("endurl_safety", select_seeds=[1000]).key()


def test_options_added_later_keep_the_keys_of_policies_trained_before():
    # keys of the policy format 2 (no value clip, scaled rewards; followers 5, bottleneck RVs 3): options added since
    # at their defaults leave them alone, so cached policies stay valid
    assert TrainSpec("endurl_safety").key() == "ring-endurl_safety-leader-p5-c01c146082"
    assert TrainSpec("endurl_safety", penetration=0.2, csc="x").key() == "ring-endurl_safety-follower-p20-74d52b9936"
    assert TrainSpec("rl_global", env="bottleneck").key() == "bottleneck-rl_global-global-p5-002ccb9b6b"


def test_perturbed_training_reaches_the_env_config():
    assert TrainSpec("endurl_safety", perturb=True).env_config()["perturb"] is True
    assert "perturb" not in TrainSpec("endurl_safety").env_config()


@pytest.mark.parametrize("kwargs, field", [
    ({"controller": "fs"}, "controller"),
    ({"controller": "rl_local", "env": "bottleneck"}, "env"),
    ({"controller": "rl_global", "env": "ring"}, "env"),
    ({"controller": "endurl_safety", "env": "bottleneck", "inflow_veh_per_h": 0}, "inflow_veh_per_h"),
    ({"controller": "endurl_safety", "penetration": 1.0}, "penetration"),
    ({"controller": "endurl_safety", "iterations": 0}, "iterations"),
    ({"controller": "endurl_safety", "num_envs_per_env_runner": 0}, "num_envs_per_env_runner"),
    ({"controller": "endurl_safety", "train_batch_size": 100, "minibatch_size": 200}, "minibatch_size"),
    ({"controller": "endurl_safety", "initial_action_std": 0}, "initial_action_std"),
    ({"controller": "endurl_safety", "initial_action_std": 3.5}, "initial_action_std"),
    ({"controller": "endurl_safety", "initial_action_std": True}, "initial_action_std"),
    ({"controller": "endurl_safety", "perturb": "yes"}, "perturb"),
    ({"controller": "endurl_safety", "reward_accel": "sumo"}, "reward_accel"),
    ({"controller": "rl_global", "env": "bottleneck", "reward_accel": "realised"}, "reward_accel"),
    ({"controller": "rl_local", "local_accel_weight": -1.0}, "local_accel_weight"),
    ({"controller": "endurl_safety", "local_accel_weight": 1.0}, "local_accel_weight"),
    ({"controller": "endurl_safety", "env": "bottleneck", "perturb": True}, "perturb"),
    ({"controller": "endurl_safety", "forming_penalty": "never"}, "forming_penalty"),
    ({"controller": "endurl_efficiency", "forming_penalty": "accelerating"}, "forming_penalty"),
    ({"controller": "endurl_safety", "select_seeds": 5}, "select_seeds"),
    ({"controller": "endurl_safety", "select_seeds": [1, 1]}, "select_seeds"),
    ({"controller": "endurl_safety", "select_seeds": [-1]}, "select_seeds"),
    ({"controller": "rl_global", "env": "bottleneck", "global_action": "symmetric"}, "global_action"),
    ({"controller": "endurl_safety", "global_action": "centred"}, "global_action"),
    ({"controller": "endurl_efficiency", "env": "bottleneck", "override_penalty": 1.0}, "override_penalty"),
    ({"controller": "endurl_safety", "ttc_penalty": 1}, "ttc_penalty"),
    ({"controller": "rl_local", "ttc_penalty": True}, "ttc_penalty"),
    ({"controller": "endurl_safety", "ttc_penalty": True, "ttc_penalty_below_s": -1}, "ttc_penalty_below_s"),
    ({"controller": "endurl_safety", "ttc_penalty_below_s": 3}, "ttc_penalty_below_s"),  # without the penalty
    ({"controller": "endurl_safety", "reward_scale": 0}, "reward_scale"),
    ({"controller": "endurl_safety", "reward_scale": True}, "reward_scale"),
    ({"controller": "endurl_safety", "critic_lr": 0}, "critic_lr"),
    ({"controller": "endurl_safety", "critic_lr": 1}, "critic_lr"),
    ({"controller": "endurl_safety_shielded"}, "controller"),  # not trainable: it drives endurl_safety's policy
])
def test_bad_requests_name_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        TrainSpec(**kwargs)


def test_ppo_config_has_the_spec_hyperparameters():
    cfg = ppo_config(TrainSpec("endurl_safety", iterations=10, train_batch_size=9000))
    assert cfg.lr == 5e-5 and cfg.gamma == 0.999 and cfg.lambda_ == 0.97
    # no value clip (RLlib 2.x clamps the squared error): the critic fits scaled rewards instead
    assert cfg.kl_target == 0.02 and cfg.vf_clip_param == float("inf") and cfg.num_epochs == 2
    assert cfg.entropy_coeff == [[0, 0.1], [90000, 0.01]]
    assert cfg.model_config["fcnet_hiddens"] == [64, 32, 16]
    assert cfg.model_config["fcnet_activation"] == "tanh"
    assert cfg.model_config["vf_share_layers"] is False
    assert cfg.gym_env_vectorize_mode == "vector_entry_point"  # sub-envs in their own processes
    assert cfg.env_config["reward"] == "safety" and cfg.env_config["kind"] == "ring_leader"
    local = ppo_config(TrainSpec("rl_local"))
    assert local.model_config["fcnet_hiddens"] == list(HIDDEN["local"]) == [32, 32, 32]
    # the critic steps at lr unless critic_lr gives it an Adam of its own (endurl/rl/learner.py)
    assert "critic_lr" not in cfg.learner_config_dict
    critic = ppo_config(TrainSpec("endurl_safety", critic_lr=1e-3))
    assert critic.learner_config_dict["critic_lr"] == 1e-3 and critic.lr == 5e-5
    assert TrainSpec("endurl_safety", critic_lr=1e-3).key() != TrainSpec("endurl_safety").key()


def test_follower_config_is_multi_agent_with_one_shared_policy():
    cfg = ppo_config(TrainSpec("endurl_safety", penetration=0.6), leader_policy_dir="/x/leader")
    assert cfg.is_multi_agent
    assert set(cfg.policies) == {"follower"}
    assert cfg.policy_mapping_fn("follower_7", None) == "follower"
    assert cfg.env_config["leader_policy_dir"] == "/x/leader" and cfg.env_config["penetration"] == 0.6
    with pytest.raises(ValueError, match="leader_policy_dir"):
        ppo_config(TrainSpec("endurl_safety", penetration=0.6))


def test_entropy_schedule_and_model_config():
    assert entropy_schedule(1000) == [[0, 0.1], [1000, 0.01]]
    assert model_config("follower")["fcnet_hiddens"] == [64, 32, 16]


def test_bottleneck_configs_one_shared_rv_policy_and_rl_global():
    from endurl.rl.fleet_runner import FleetEnvRunner

    fleet = ppo_config(TrainSpec("endurl_safety", env="bottleneck", penetration=0.2))
    # the batched sampler: a single-agent config, one module, the fleet runner, two sub-envs
    assert not fleet.is_multi_agent and fleet.env_runner_cls is FleetEnvRunner
    assert fleet.num_envs_per_env_runner == 8 and fleet.minibatch_size == 1024
    assert fleet.model_config["fcnet_hiddens"] == [32, 16, 8] and fleet.observation_space.shape == (9,)
    assert TrainSpec("endurl_safety", env="bottleneck", penetration=0.2).module_id == "default_policy"
    cfg = ppo_config(TrainSpec("endurl_safety", env="bottleneck", penetration=0.2, sampler="multi_agent"))
    assert cfg.is_multi_agent and set(cfg.policies) == {"rv"}
    assert cfg.policy_mapping_fn("rv.17", None) == "rv"  # every RV, whenever it enters, shares the policy
    spec = cfg.rl_module_spec.rl_module_specs["rv"]
    assert spec.model_config["fcnet_hiddens"] == [32, 16, 8]  # docs/method.md §5
    assert spec.observation_space.shape == (9,) and spec.action_space.shape == (1,)
    env = cfg.env_config
    assert (env["kind"], env["reward"], env["penetration"], env["inflow_veh_per_h"]) == ("bottleneck_rv", "safety",
                                                                                         0.2, 3600.0)
    g = ppo_config(TrainSpec("rl_global", env="bottleneck"))
    assert not g.is_multi_agent and g.model_config["fcnet_hiddens"] == [256, 256]
    assert g.env_config["kind"] == "bottleneck_global" and "reward" not in g.env_config


def test_a_csc_does_not_change_the_policies_that_observe_no_stage():
    for controller, env in (("rl_local", "ring"), ("rl_global", "bottleneck")):
        plain = TrainSpec(controller, env=env)
        assert TrainSpec(controller, env=env, csc="runs:/abc/csc/csc_state.pt").key() == plain.key()
    assert TrainSpec("endurl_safety", csc="x").key() != TrainSpec("endurl_safety").key()


def test_a_follower_may_train_for_fewer_iterations_than_its_leader():
    lead = TrainSpec("endurl_safety", iterations=50)
    f = TrainSpec("endurl_safety", penetration=0.2, iterations=20, leader_iterations=50)
    assert f.leader_spec().key() == lead.key() and f.leader_spec().iterations == 50
    assert f.key() != TrainSpec("endurl_safety", penetration=0.2, iterations=20).key()
    # without it the leader trains as long as the follower: keys as before
    assert TrainSpec("endurl_safety", penetration=0.2, iterations=50, leader_iterations=None).leader_spec().key() == lead.key()
    with pytest.raises(ValueError, match="leader_iterations"):
        TrainSpec("endurl_safety", iterations=20, leader_iterations=50)

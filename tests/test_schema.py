"""Sweep files: validation (one line naming the field), the plans of quick.yaml and paper.yaml."""
from __future__ import annotations

import copy
import time

import pytest
import yaml
from conftest import ROOT, run_job

from endurl.experiments.sweeps.loading import load_sweep, parse_sweep
from endurl.experiments.sweeps.plan import build_plan, trial_key
from endurl.experiments.sweeps.schema import SweepError

BASE = {
    "name": "t",
    "stages": {
        "evaluate": {"envs": {"ring": {"densities": [85]}}, "controllers": ["idm", "fs"],
                     "penetrations": [0.05, 0.2], "seeds": [0, 1]},
    },
}


def with_(path: str, value):
    """BASE with the dotted ``path`` set to ``value``."""
    data = copy.deepcopy(BASE)
    node = data
    *parents, last = path.split(".")
    for p in parents:
        node = node.setdefault(p, {})
    node[last] = value
    return data


def error_of(data) -> str:
    with pytest.raises(SweepError) as e:
        parse_sweep(data, "s.yaml")
    msg = str(e.value)
    assert "\n" not in msg
    return msg


def test_base_is_valid():
    s = parse_sweep(BASE)
    assert s.stages.evaluate.penetrations == [0.05, 0.2]
    assert s.experiment == "t"


@pytest.mark.parametrize("path, value, field, words", [
    ("stages.evaluate.penetrations", [0.05, 1.5], "stages.evaluate.penetrations[1]", "(0, 1)"),
    ("stages.evaluate.penetrations", [0.0], "stages.evaluate.penetrations[0]", "(0, 1)"),
    ("stages.evaluate.envs", {"ring": {"densities": [250]}}, "stages.evaluate.envs.ring.densities[0]", "jam density"),
    ("stages.evaluate.envs", {"ring": {"densities": [200]}}, "stages.evaluate.envs.ring.densities[0]", "jam density"),
    ("stages.evaluate.colour", "red", "stages.evaluate.colour", "unknown key"),
    ("stages.evaluat", {}, "stages.evaluat", "unknown key"),
    ("stages.evaluate.seeds", ["a"], "stages.evaluate.seeds[0]", "integer"),
    ("stages.evaluate.seeds", [0, 0], "stages.evaluate.seeds", "duplicate"),
    ("stages.evaluate.seeds", [True], "stages.evaluate.seeds[0]", "integer"),
    ("stages.evaluate.penetrations", "0.2", "stages.evaluate.penetrations", "list"),
    ("stages.evaluate.controllers", ["fs", "magic"], "stages.evaluate.controllers[1]", "'idm'"),
    ("stages.evaluate.steps_scale", 0, "stages.evaluate.steps_scale", "greater than 0"),
    ("stages.evaluate.envs", {}, "stages.evaluate.envs", "at least one environment"),
    ("stages.evaluate.envs", {"bottleneck": {"inflows": [-5]}}, "stages.evaluate.envs.bottleneck.inflows[0]",
     "greater"),
    ("stages.stability", {"min_rvs": 5, "max_rvs": 3}, "stages.stability.min_rvs", "max_rvs"),
    ("stages.stability", {"max_rvs": 22}, "stages.stability.max_rvs", "21"),
    ("ray.num_cpus", 0, "ray.num_cpus", "greater than or equal to 1"),
    ("name", "my sweep", "name", "letters"),
])
def test_bad_values_name_the_field(path, value, field, words):
    msg = error_of(with_(path, value))
    assert msg.startswith(f"s.yaml: {field}: "), msg
    assert words in msg


def test_unknown_key_lists_the_allowed_ones():
    msg = error_of(with_("stages.evaluate.seed", [0]))
    assert "allowed: enabled, protocol, envs, controllers, penetrations, controller_penetrations, seeds" in msg


def test_missing_required_key():
    data = copy.deepcopy(BASE)
    del data["stages"]["evaluate"]["controllers"]
    assert error_of(data) == "s.yaml: stages.evaluate.controllers: required key is missing"


def test_learned_controller_needs_a_policy():
    msg = error_of(with_("stages.evaluate.controllers", ["fs", "endurl_safety"]))
    assert msg.startswith("s.yaml: stages.evaluate.controllers[1]: endurl_safety needs a trained policy")
    # with the train stage producing it, or an explicit policy, the sweep is valid
    ok = with_("stages.evaluate.controllers", ["fs", "endurl_safety"])
    ok["stages"]["train"] = {"policies": ["endurl_safety"]}
    parse_sweep(ok)
    ok["stages"]["train"]["enabled"] = False
    assert "needs a trained policy" in error_of(ok)
    ok = with_("stages.evaluate.controllers", ["fs", "endurl_safety"])
    ok["stages"]["evaluate"]["policies"] = {"endurl_safety": "/some/checkpoint"}
    parse_sweep(ok)
    ok["stages"]["evaluate"]["policies"] = {"rl_global": "x"}
    assert "stages.evaluate.policies.rl_global: rl_global is not one of" in error_of(ok)


def test_rl_baselines_drive_their_own_network():
    data = with_("stages.evaluate.controllers", ["rl_global"])
    data["stages"]["evaluate"]["policies"] = {"rl_global": "x"}
    assert "rl_global runs only on the bottleneck" in error_of(data)
    assert "does not drive the ring" in error_of(with_("stages.stability", {"controllers": ["rl_global"]}))


def test_yaml_problems_are_one_line(tmp_path):
    cases = {
        "dup.yaml": "name: a\nname: b\nstages: {}\n",
        "syntax.yaml": "name: [a\nstages: {}\n",
        "code.yaml": "name: !!python/object/apply:os.system ['echo hi']\nstages: {}\n",
        "list.yaml": "- a\n- b\n",
    }
    expect = {"dup.yaml": "duplicate key 'name'", "syntax.yaml": "invalid YAML",
              "code.yaml": "invalid YAML", "list.yaml": "must be a mapping"}
    for name, text in cases.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(SweepError) as e:
            load_sweep(tmp_path / name)
        assert "\n" not in str(e.value) and expect[name] in str(e.value), str(e.value)


def test_quick_and_paper_validate_and_quick_has_every_stage():
    quick = load_sweep(ROOT / "tune_configs" / "quick.yaml")
    raw = yaml.safe_load((ROOT / "tune_configs" / "quick.yaml").read_text())
    assert set(raw["stages"]) == {"csc", "train", "evaluate", "stability", "report"}
    plan = {sp.name: sp for sp in build_plan(quick, check_available=False)}
    assert all(plan[s].status in ("run", "disabled") for s in plan)
    # 2 envs × 5 classic controllers × 2 rates × 2 seeds, and the learned ring leader at 5 % × 2 seeds
    assert len(plan["evaluate"].trials) == 2 * 5 * 2 * 2 + 2
    assert len(plan["train"].trials) == 1
    load_sweep(ROOT / "tune_configs" / "paper.yaml")


def test_paper_grid_has_the_papers_cells():
    """docs/method.md §7: 2 envs × 7 controllers × 4 rates × 5 seeds, plus IDM, plus Table I; the
    ring also has the shielded EnduRL leader as a row of its own."""
    paper = load_sweep(ROOT / "tune_configs" / "paper.yaml")
    plan = {sp.name: sp for sp in build_plan(paper, check_available=False)}
    ev = plan["evaluate"].trials
    cells = {(t.params["env"], t.params["controller"], t.params["penetration"]) for t in ev}
    seeds = {t.params["seed"] for t in ev}
    assert seeds == {0, 1, 2, 3, 4}
    assert {p for _, _, p in cells} == {0.05, 0.2, 0.4, 0.6}
    for env, rl in (("ring", "rl_local"), ("bottleneck", "rl_global")):
        ctrl = {c for e, c, _ in cells if e == env}
        shielded = {"endurl_safety_shielded"} if env == "ring" else set()
        assert ctrl - {"idm"} == {"fs", "piws", "bcm", "lacc", rl, "endurl_safety", "endurl_efficiency", *shielded}
        assert "idm" in ctrl
    assert len(ev) == 2 * 7 * 4 * 5 + 2 * 4 * 5 + 4 * 5
    assert len({t.key for t in ev}) == len(ev)
    st = plan["stability"].trials
    assert {t.params["density"] for t in st} == {81.0}
    assert {"idm", "fs", "piws", "bcm", "lacc"} <= {t.params["controller"] for t in st}


def test_trial_keys_are_readable_stable_and_change_with_any_parameter():
    s = parse_sweep(BASE)
    keys = [t.key for t in build_plan(s, check_available=False)[2].trials]
    assert keys[0].startswith("ring-d85-idm-p5-s0-")
    assert keys == [t.key for t in build_plan(parse_sweep(BASE), check_available=False)[2].trials]
    scaled = [t.key for t in build_plan(parse_sweep(with_("stages.evaluate.steps_scale", 0.5)),
                                        check_available=False)[2].trials]
    assert not set(keys) & set(scaled)
    assert trial_key("x", {"a": 1, "b": 2}) == trial_key("x", {"b": 2, "a": 1})


def test_stage_not_implemented_is_refused_before_anything_starts(tmp_path, monkeypatch):
    """An enabled stage whose code has not landed stops the sweep before any directory, store or Ray."""
    from endurl.experiments.sweeps import plan as stages
    from endurl.experiments.sweeps.driver import run_sweep

    data = with_("stages.train", {"policies": ["endurl_safety"], "envs": ["ring"]})
    data["results_dir"] = str(tmp_path / "results")
    data["tracking"] = {"store": str(tmp_path / "mlruns")}
    monkeypatch.setattr(stages.STAGES["train"], "available", lambda sweep: "not implemented yet (endurl.rl has no x)")
    with pytest.raises(SweepError) as e:
        run_sweep(parse_sweep(data), "s.yaml")
    assert str(e.value) == ("s.yaml: stages.train: not implemented yet (endurl.rl has no x); "
                            "set stages.train.enabled: false to skip it")
    assert not (tmp_path / "results").exists() and not (tmp_path / "mlruns").exists()
    data["stages"]["train"]["enabled"] = False  # ... and skipped cleanly when disabled
    data["stages"]["evaluate"]["controllers"] = ["fs"]
    plan = {sp.name: sp for sp in build_plan(parse_sweep(data))}
    assert plan["train"].status == "disabled"


@pytest.mark.parametrize("edit, field", [
    ("stages.evaluate.unknown_key", "stages.evaluate.unknown_key: unknown key"),
    ("density", "stages.evaluate.envs.ring.densities[0]: density 250 veh/km"),
    ("penetration", "stages.evaluate.penetrations[0]: penetration must be in (0, 1)"),
])
def test_launcher_rejects_bad_sweeps_fast_with_one_line(tmp_path, edit, field):
    """A bad sweep is rejected under 5 s with one line naming the field, nothing produced."""
    data = copy.deepcopy(BASE)
    if edit == "density":
        data["stages"]["evaluate"]["envs"]["ring"]["densities"] = [250]
    elif edit == "penetration":
        data["stages"]["evaluate"]["penetrations"] = [1.5]
    else:
        data["stages"]["evaluate"]["unknown_key"] = 1
    data["results_dir"] = str(tmp_path / "results")
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    t0 = time.perf_counter()
    r = run_job("jobs/launch.py", str(path), timeout=30)
    wall = time.perf_counter() - t0
    assert r.returncode == 2 and r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and field in lines[0], r.stderr
    assert wall < 5.0
    assert not (tmp_path / "results").exists()


def test_paper_counts_1500_plus_simulation_runs_and_paper_small_has_the_same_grids():
    """docs/method.md §7: CSC collection + evaluation + stabilisation (+ PPO training episodes, each a
    full SUMO run, counted once per distinct policy) ≥ 1500."""
    from endurl.experiments.sweeps.describe import simulation_runs, training_env_steps

    paper = load_sweep(ROOT / "tune_configs" / "paper.yaml")
    runs = simulation_runs(build_plan(paper, check_available=False))
    assert runs["csc_collection"] == 8 * 3 + 4 * 4 and runs["evaluation"] == 340
    assert runs["stabilisation_min"] == 30 and runs["stabilisation_max"] == 5 * 13 * 5 + 5  # IDM runs once
    # ring: 2 leaders + RL+L of 1300 iterations and 2 followers of 300, 9000/4500 episodes each;
    # bottleneck: 2 kinds × 4 rates of 435 iterations, 10400/1300 (the fleet runner's batch), and
    # 4 RL+G of 1740 iterations, 2600/1300
    assert runs["training_episodes"] == (3 * 1300 + 2 * 300) * 2 + 8 * 435 * 8 + 4 * 1740 * 2
    steps = training_env_steps(build_plan(paper, check_available=False))
    assert steps == {"leader": 2 * 1300 * 9000, "follower": 2 * 300 * 9000, "local": 1300 * 9000,
                     "dispersed": 8 * 435 * 10400, "global": 4 * 1740 * 2600}
    total = runs["csc_collection"] + runs["evaluation"] + runs["stabilisation_min"] + runs["training_episodes"]
    assert total >= 1500

    small = load_sweep(ROOT / "tune_configs" / "paper-small.yaml")
    plans = {sp.name: sp for sp in build_plan(small, check_available=False)}
    def grid(sp):
        return {(t.params["env"], t.params["controller"], t.params["penetration"]) for t in sp.trials}

    assert grid(plans["evaluate"]) == grid({sp.name: sp for sp in build_plan(paper, check_available=False)}["evaluate"])
    assert {t.params["seed"] for t in plans["evaluate"].trials} == {0, 1}
    train = plans["train"].trials
    assert [t.params["penetration"] for t in train] == sorted(t.params["penetration"] for t in train)  # leaders first


def test_paper_small_trains_the_policies_of_ring_rl_and_bottleneck_rl():
    """Same recipes, same trial keys: paper-small reuses every policy they train (seed 0), and
    trains the headline policies under seeds 1 and 2 as well."""
    def train_trials(name):
        plan = build_plan(load_sweep(ROOT / "tune_configs" / name), check_available=False)
        return [t for sp in plan if sp.name == "train" for t in sp.trials]

    small = train_trials("paper-small.yaml")
    shared = {t.key for name in ("ring-rl.yaml", "bottleneck-rl.yaml") for t in train_trials(name)}
    assert small and {t.key for t in small if t.params["seed"] == 0} - shared == set()
    again = {(t.params["env"], t.params["policy"], t.params["penetration"]) for t in small if t.params["seed"] == 1}
    assert again == {(env, policy, p) for policy in ("endurl_safety", "endurl_efficiency")
                     for env, p in (("ring", 0.05), ("ring", 0.2), ("bottleneck", 0.2))}
    assert {t.params["seed"] for t in small if t.params["seed"]} == {1, 2}
    assert load_sweep(ROOT / "tune_configs" / "paper-small.yaml").stages.csc.preset == \
        load_sweep(ROOT / "tune_configs" / "ring-rl.yaml").stages.csc.preset


def test_validation_seeds_must_not_be_the_evaluation_seeds():
    data = with_("stages.evaluate.controllers", ["idm", "endurl_safety"])
    data["stages"]["train"] = {"policies": ["endurl_safety"], "envs": ["ring"], "select_seeds": [1000, 1]}
    msg = error_of(data)
    assert msg.startswith("s.yaml: stages.train.select_seeds[1]: seed 1 is also one of stages.evaluate.seeds")
    data["stages"]["train"]["select_seeds"] = [1000, 1001]
    data["stages"]["train"]["forming_penalty"] = "accelerating"
    data["stages"]["train"]["checkpoint_every"] = 20
    plan = {sp.name: sp for sp in build_plan(parse_sweep(data), check_available=False)}
    train = plan["train"].trials
    assert train and all(t.params["select_seeds"] == [1000, 1001] for t in train)
    assert all(t.params["forming_penalty"] == "accelerating" and t.params["checkpoint_every"] == 20 for t in train)
    assert "forming_penalty" in error_of(with_("stages.train", {"policies": ["endurl_safety"],
                                                                "forming_penalty": "never"}))
    data["stages"]["train"].update(ttc_penalty=True, ttc_penalty_below_s=3)
    train = {sp.name: sp for sp in build_plan(parse_sweep(data), check_available=False)}["train"].trials
    assert all(t.params["ttc_penalty"] is True and t.params["ttc_penalty_below_s"] == 3.0 for t in train)
    assert "safe_approach" in error_of(with_("stages.train", {"policies": ["endurl_safety"], "safe_approach": "deployed"}))
    msg = error_of(with_("stages.train", {"policies": ["endurl_safety"], "ttc_penalty_below_s": 3}))
    assert "stages.train.ttc_penalty_below_s" in msg and "turn on ttc_penalty" in msg
    # a recipe's options are checked with the stage's: its partner may be on the stage, or missing
    on_stage = {"policies": ["endurl_safety"], "ttc_penalty": True, "follower_reward": "headway",
                "recipes": {"endurl_safety": {"ttc_penalty_weight": 5.0, "follower_time_headway_s": 1.0}}}
    recipe = parse_sweep(with_("stages.train", on_stage)).stages.train.recipe("endurl_safety", "ring")
    assert recipe.overrides()[0] == {"ttc_penalty_weight": 5.0, "follower_time_headway_s": 1.0}
    msg = error_of(with_("stages.train", {"policies": ["endurl_safety"],
                                          "recipes": {"endurl_safety": {"ttc_penalty_weight": 5.0}}}))
    assert "stages.train.recipes.endurl_safety" in msg and "turn on ttc_penalty" in msg


def test_a_controller_can_have_its_own_penetrations_and_a_learned_one_runs_where_it_is_trained():
    data = copy.deepcopy(BASE)
    data["stages"]["evaluate"].update(envs={"ring": {"densities": [85]}, "bottleneck": {"inflows": [3600]}},
                                      controllers=["fs", "endurl_safety", "endurl_safety_shielded"],
                                      controller_penetrations={"endurl_safety": [0.05],
                                                               "endurl_safety_shielded": [0.05]})
    data["stages"]["train"] = {"policies": ["endurl_safety"], "envs": ["ring"], "penetrations": [0.05]}
    plan = {sp.name: sp for sp in build_plan(parse_sweep(data), check_available=False)}
    cells = {(t.params["env"], t.params["controller"], t.params["penetration"]) for t in plan["evaluate"].trials}
    assert {c for c in cells if c[1] != "fs"} == {("ring", "endurl_safety", 0.05), ("ring", "endurl_safety_shielded", 0.05)}
    assert ("bottleneck", "fs", 0.2) in cells  # the others keep the stage's penetrations and envs
    # the shielded controller drives the safety policy the train stage makes
    shielded = next(t for t in plan["evaluate"].trials if t.params["controller"] == "endurl_safety_shielded")
    assert shielded.params["policy"] == "train:endurl_safety"
    msg = error_of(with_("stages.evaluate.controller_penetrations", {"lacc": [0.05]}))
    assert "stages.evaluate.controller_penetrations.lacc" in msg and "not one of this stage's controllers" in msg
    assert "endurl_safety_shielded" in error_of(with_("stages.train", {"policies": ["endurl_safety_shielded"]}))


def test_each_policy_can_have_its_own_recipe():
    data = copy.deepcopy(BASE)
    data["stages"]["train"] = {
        "policies": ["endurl_safety", "endurl_efficiency", "rl_local"], "envs": ["ring"], "penetrations": [0.05, 0.2],
        "iterations": 50, "reward_accel": "larger", "ppo": {"initial_action_std": 0.3},
        "recipes": {"endurl_efficiency": {"iterations": 150, "ppo": {"entropy_coeff": [0.01, 0.001]},
                                          "penetrations": [0.05]},
                    "endurl_safety": {"follower_reward": "headway", "select_seeds": [1000, 1001],
                                      "follower_iterations": 30},
                    "rl_local": {"perturb": True, "ppo": {"train_batch_size": 4500}}}}
    plan = {sp.name: sp for sp in build_plan(parse_sweep(data), check_available=False)}
    trials = {(t.params["policy"], t.params["penetration"]): t.params for t in plan["train"].trials}
    eff = trials[("endurl_efficiency", 0.05)]
    assert eff["iterations"] == 150 and eff["entropy_coeff"] == [0.01, 0.001] and eff["initial_action_std"] == 0.3
    assert "follower_reward" not in eff and "select_seeds" not in eff  # endurl_safety's own
    assert ("endurl_efficiency", 0.2) not in trials  # its recipe trains the leader only
    assert trials[("endurl_safety", 0.05)]["iterations"] == 50
    assert trials[("endurl_safety", 0.05)]["select_seeds"] == [1000, 1001]
    assert "follower_reward" not in trials[("endurl_safety", 0.05)]  # a follower's option, not its leader's
    assert trials[("endurl_safety", 0.2)]["follower_reward"] == "headway"
    assert (trials[("endurl_safety", 0.2)]["iterations"], trials[("endurl_safety", 0.2)]["leader_iterations"]) == (30, 50)
    local = trials[("rl_local", 0.05)]
    assert local["perturb"] is True and local["train_batch_size"] == 4500
    assert local["reward_accel"] == "larger"  # RL+L charges its acceleration as the leader does
    msg = error_of(with_("stages.train", {"policies": ["endurl_safety"], "recipes": {"rl_local": {"iterations": 5}}}))
    assert "stages.train.recipes.rl_local" in msg and "not one of this stage's policies" in msg
    assert "stages.train.recipes.endurl_safety.iterations" in error_of(
        with_("stages.train", {"policies": ["endurl_safety"], "recipes": {"endurl_safety": {"iterations": 0}}}))
    # a follower's platoon sizes are checked before any work starts: 5 % puts one RV on the ring
    msg = error_of(with_("stages.train", {"policies": ["endurl_safety"], "select_seeds": [1000],
                                          "recipes": {"endurl_safety": {"select_penetrations": [0.05, 0.4]}}}))
    assert "stages.train.recipes.endurl_safety.select_penetrations" in msg and "[0.05] put one RV" in msg


def test_training_budgets_are_iterations_never_wall_time():
    msg = error_of(with_("stages.train", {"policies": ["endurl_safety"], "time_budget_s": 600}))
    assert "stages.train.time_budget_s" in msg


def test_a_policy_trained_in_both_networks_can_have_a_bottleneck_recipe():
    data = copy.deepcopy(BASE)
    data["stages"]["train"] = {
        "policies": ["endurl_safety", "rl_global"], "envs": ["ring", "bottleneck"], "penetrations": [0.05],
        "bottleneck_penetrations": [0.2], "iterations": 50,
        "recipes": {"endurl_safety": {"select_seeds": [1000, 1001, 1002, 1003], "ppo": {"initial_action_std": 0.3,
                                                                                     "lr": 1e-4, "critic_lr": 1e-3}},
                    "rl_global": {"global_action": "centred"}},
        "bottleneck_recipes": {"endurl_safety": {"select_seeds": [1000], "iterations": 40,
                                                 "ppo": {"lr": 2e-4, "critic_lr": None}}}}
    plan = {sp.name: sp for sp in build_plan(parse_sweep(data), check_available=False)}
    trials = {(t.params["policy"], t.params["env"]): t.params for t in plan["train"].trials}
    ring, bn = trials[("endurl_safety", "ring")], trials[("endurl_safety", "bottleneck")]
    assert (ring["select_seeds"], ring["iterations"], ring["lr"]) == ([1000, 1001, 1002, 1003], 50, 1e-4)
    assert (bn["select_seeds"], bn["iterations"], bn["lr"]) == ([1000], 40, 2e-4)
    assert bn["initial_action_std"] == 0.3  # the recipe's, where the bottleneck recipe is silent
    assert ring["critic_lr"] == 1e-3 and "critic_lr" not in bn  # a null there gives the default back
    assert trials[("rl_global", "bottleneck")]["global_action"] == "centred"
    msg = error_of(with_("stages.train", {"policies": ["endurl_safety"], "bottleneck_recipes": {"rl_global": {}}}))
    assert "stages.train.bottleneck_recipes.rl_global" in msg and "not one of this stage's policies" in msg


def test_a_network_may_run_fewer_controllers_than_the_stage():
    grid = {"ring": {"densities": [85]}, "bottleneck": {"inflows": [3600], "controllers": ["idm"]}}
    sweep = parse_sweep(with_("stages.evaluate.envs", grid), "s.yaml")
    trials = [t for sp in build_plan(sweep) if sp.name == "evaluate" for t in sp.trials]
    ran = {(t.params["env"], t.params["controller"]) for t in trials}
    assert ran == {("ring", "idm"), ("ring", "fs"), ("bottleneck", "idm")}
    assert len(trials) == (2 + 1) * 2 * 2  # (ring: idm, fs; bottleneck: idm) x 2 penetrations x 2 seeds
    grid["bottleneck"]["controllers"] = ["bcm"]
    msg = error_of(with_("stages.evaluate.envs", grid))
    assert "stages.evaluate.envs.bottleneck.controllers" in msg and "bcm is not one of this stage's controllers" in msg

"""The training envs and the deployed controllers observe and command alike: both go through the
role adapters of endurl.envs.adapters (docs/method.md §3, §5). The integration tests drive each
training env on real SUMO (short episodes, one simulation per child process) and feed every
state it reaches to the deployed controller, with small randomly initialised policies."""

import numpy as np
import pytest
from conftest import run_result_script

from endurl.envs.adapters import (
    ADAPTERS,
    DesiredSpeedCells,
    DispersedAdapter,
    FollowerAdapter,
    LeaderAdapter,
    LocalAdapter,
    agent_actions,
)
from endurl.sim.networks import BottleneckNetwork


def test_acceleration_from_policy_is_rllibs_unsquash_up_to_float32_rounding():
    from ray.rllib.utils.spaces.space_utils import unsquash_action

    adapter = LocalAdapter()
    mean = np.random.default_rng(0).normal(0.0, 0.8, size=(20000, 1)).astype(np.float32)
    mean[:4, 0] = [-1.5, -1.0, 1.0, 2.5]  # outside the normalised box: clipped to ±3 m/s²
    ours = adapter.from_policy(mean)
    rllib = unsquash_action(mean, adapter.action_space)[:, 0]
    assert ours.dtype == rllib.dtype == np.float32
    assert np.array_equal(ours[:4], [-3.0, -3.0, 3.0, 3.0])
    assert np.abs(ours.astype(np.float64) - rllib).max() <= 5e-7


def test_commands_are_one_bounded_acceleration_per_rv():
    a = LeaderAdapter.command(np.array([[0.5], [-4.0], [3.5]], np.float32))
    assert a.dtype == np.float64 and a.tolist() == [0.5, -3.0, 3.0]
    assert LeaderAdapter.command(np.array([1.25], np.float32)).tolist() == [1.25]
    assert agent_actions({"b": np.array([2.0]), "a": np.array([1.0])}, ["a", "b", "c"]).tolist() == [1.0, 2.0, 0.0]
    assert FollowerAdapter(260.0).accelerations(np.array([[0.5], [2.0]], np.float32)).tolist() == [1.5, 3.0]


def test_desired_speed_changes_from_policy_are_rllibs_unsquash_onto_flows_bounds():
    cells = DesiredSpeedCells(BottleneckNetwork())
    mean = np.linspace(-2, 2, cells.n_actions).astype(np.float32)
    d = cells.from_policy(mean)
    lo, hi = cells.ACTION_LOW, cells.ACTION_HIGH
    assert d.shape == (cells.n_actions,) and d.min() == lo and d.max() == hi
    assert np.allclose(d, np.clip(lo + (mean + 1) * (hi - lo) / 2, lo, hi))


def test_centred_desired_speed_changes_leave_the_speeds_alone_at_the_policys_zero():
    flow, centred = DesiredSpeedCells(BottleneckNetwork()), DesiredSpeedCells(BottleneckNetwork(), "centred")
    zero = np.zeros(flow.n_actions, np.float32)
    assert np.allclose(flow.speed_changes(flow.from_policy(zero)), -0.25)  # FLOW's box: an untrained policy brakes
    assert np.all(centred.speed_changes(centred.from_policy(zero)) == 0.0)
    u = np.linspace(-2, 2, centred.n_actions).astype(np.float32)
    d = centred.speed_changes(centred.from_policy(u))
    assert d.min() == pytest.approx(flow.ACTION_LOW) and d.max() == pytest.approx(flow.ACTION_HIGH)  # FLOW's bounds
    assert np.all(np.diff(d) >= 0) and np.allclose(d[u < 0], 1.5 * np.clip(u[u < 0], -1, 1))
    centred.apply(np.full(centred.n_actions, -1.0))
    assert np.allclose(centred.desired, 17.0 - 1.5)
    with pytest.raises(ValueError, match="global_action"):
        DesiredSpeedCells(BottleneckNetwork(), "symmetric")


def test_speed_form_sets_the_desired_speeds_so_a_biased_output_does_not_add_up():
    speed, centred = DesiredSpeedCells(BottleneckNetwork(), "speed"), DesiredSpeedCells(BottleneckNetwork(), "centred")
    n = speed.n_actions
    speed.apply(speed.from_policy(np.zeros(n, np.float32)))
    assert np.all(speed.desired == 17.0)  # the policy's 0 keeps the speed limit
    bias = np.full(n, -0.1, np.float32)  # a small negative mean, held for 100 steps
    for _ in range(100):
        speed.apply(speed.from_policy(bias))
        centred.apply(centred.from_policy(bias))
    assert np.allclose(speed.desired, 0.9 * 17.0)  # 10 % slower, not 100 × 0.15 m/s
    assert np.allclose(centred.desired, 2.0, atol=1e-4)  # the centred form drifts: 17 − 100 · 0.15
    u = np.linspace(-1.5, 1.5, n).astype(np.float32)
    speed.apply(speed.from_policy(u))
    assert np.all(np.diff(speed.desired) >= 0) and speed.desired.min() == 0.0 and speed.desired.max() == 17.0
    with pytest.raises(ValueError, match="desired-speed changes"):
        speed.apply(np.zeros(n - 1))


def test_every_learned_role_has_an_adapter():
    assert set(ADAPTERS) == {"leader", "dispersed", "follower", "local", "global"}
    assert DispersedAdapter(None).observation_space.shape == LeaderAdapter(None, 260.0).observation_space.shape == (9,)
    assert LeaderAdapter(None, 260.0).csc_source == "ground_truth_label"


SCRIPT = r'''
import json, sys
from pathlib import Path
import numpy as np
import torch
from ray.rllib.algorithms.ppo import PPOConfig
from ray.rllib.utils.spaces.space_utils import unsquash_action
from endurl.csc.model import CongestionStageClassifier, CSCNet
from endurl.drivers.base import bound_rv_accel
from endurl.rl.config import MODULE_ID, model_config
from endurl.rl.controller import GlobalSpeedController, LearnedRVController
from endurl.rl.policy import load_policy

case, tmp = sys.argv[1], Path(sys.argv[2])
torch.manual_seed(0)


def random_policy(role, controller, obs_space, act_space, spec_options=None):
    """A policy directory holding an untrained PPO RLModule, its means spread past ±1 (clipping)."""
    spec = PPOConfig().get_default_rl_module_spec()
    spec.observation_space, spec.action_space, spec.model_config = obs_space, act_space, model_config(role)
    module = spec.build()
    with torch.no_grad():
        for p in module.pi.parameters():
            p.mul_(40.0)
    d = tmp / role
    module.save_to_path(str(d / "checkpoint" / "learner_group" / "learner" / "rl_module" / MODULE_ID[role]))
    (d / "policy.json").write_text(json.dumps({"controller": controller, "role": role, "module_id": MODULE_ID[role],
                                               "obs_size": int(obs_space.shape[0]), "spec": spec_options or {}}))
    return d


def rv_commands(scenario, before):
    """The accelerations the last step commanded to the RVs (bounded), in rv_inputs order."""
    return scenario.last_accel[before.kind == 1].copy()


def deployed_commands(ctrl, rv):
    """What the scenario commands for the controller's accelerations (bounded to ±3 by the caller)."""
    return bound_rv_accel(ctrl.accelerations(rv)) if rv.n else np.zeros(0)


net = CSCNet()  # untrained, its weights spread so that its stage changes with the zone
with torch.no_grad():
    for p in net.parameters():
        p.mul_(8.0)
csc = CongestionStageClassifier(net)
out = {"steps": 0, "obs_equal": True, "accel_equal": True, "rllib_gap": 0.0, "rvs": 0, "stages": set(),
       "clipped": 0}

def snapshot(env):
    """The scenario, its state before this step and the RVs' inputs the deployed controller gets."""
    sc = env.run.scenario
    return sc, sc.state, sc.rv_inputs()


def tally(sc, before, rv, deployed):
    """After the env's step: the RVs were commanded what the deployed controller commands."""
    out["accel_equal"] &= bool(np.array_equal(rv_commands(sc, before), deployed))
    out["steps"] += 1
    out["rvs"] = max(out["rvs"], rv.n)


if case in ("leader", "local"):
    from endurl.envs.ring import RingLeaderEnv, RingLocalEnv
    env = (RingLeaderEnv(reward="safety", csc=csc, warmup_steps=300, horizon_steps=300, perturb=True)
           if case == "leader" else RingLocalEnv(warmup_steps=300, horizon_steps=300, perturb=True))
    pdir = random_policy(case, "endurl_safety" if case == "leader" else "rl_local", env.observation_space,
                         env.action_space)
    policy = load_policy(pdir)
    ctrl = LearnedRVController("endurl_safety" if case == "leader" else "rl_local", {case: pdir}, 260.0, csc=csc)
    obs, _ = env.reset(seed=4)
    done = False
    while not done:
        sc, before, rv = snapshot(env)
        seen = ctrl.observe(rv)[case][1]
        out["obs_equal"] &= bool(np.array_equal(seen, obs[None, :]))
        if case == "leader":
            out["stages"].add(int(env._stage[0]))
        output = policy.normalized_actions(obs[None, :])
        action = env.adapter.from_policy(output)  # what the env runner sends (RLlib's unsquash)
        out["rllib_gap"] = max(out["rllib_gap"], float(np.abs(unsquash_action(output, env.action_space)[:, 0] - action).max()))
        out["clipped"] += int(np.abs(output).max() > 1)
        deployed = deployed_commands(ctrl, rv)
        obs, r, term, done, info = env.step(action)
        tally(sc, before, rv, deployed)
elif case == "platoon":
    from endurl.envs.adapters import LeaderAdapter
    from endurl.envs.ring_platoon import RingPlatoonEnv
    leader_dir = random_policy("leader", "endurl_safety", LeaderAdapter(None, 260.0).observation_space,
                               LeaderAdapter(None, 260.0).action_space)
    leader = load_policy(leader_dir)
    env = RingPlatoonEnv(leader_policy=leader.normalized_actions, penetration=0.2, csc=csc, warmup_steps=300,
                         horizon_steps=300, perturb=True, follower_reward="headway")
    agent = env.possible_agents[0]
    fdir = random_policy("follower", "endurl_safety", env.observation_spaces[agent], env.action_spaces[agent])
    follower = load_policy(fdir)
    ctrl = LearnedRVController("endurl_safety", {"leader": leader_dir, "follower": fdir}, 260.0, csc=csc)
    obs, _ = env.reset(seed=4)
    done = False
    while not done:
        sc, before, rv = snapshot(env)
        seen = ctrl.observe(rv)
        stacked = np.stack([obs[a] for a in env.possible_agents])
        out["obs_equal"] &= bool(np.array_equal(seen["follower"][1], stacked))
        out["obs_equal"] &= bool(np.array_equal(seen["leader"][1],
                                                env.leader.observe(before, env.members[:1],
                                                                   env.leader.stages(before, env.members[:1]))))
        out["stages"].add(int(env.leader.stages(before, env.members[:1])[0]))
        output = follower.normalized_actions(stacked)
        actions = env.adapter.from_policy(output)
        out["rllib_gap"] = max(out["rllib_gap"], float(np.abs(unsquash_action(output, env.adapter.action_space)[:, 0]
                                                              - actions).max()))
        out["clipped"] += int(np.abs(output).max() > 1)
        deployed = deployed_commands(ctrl, rv)
        obs, r, term, trunc, info = env.step({a: actions[k:k + 1] for k, a in enumerate(env.possible_agents)})
        done = trunc["__all__"]
        tally(sc, before, rv, deployed)
elif case == "dispersed":
    from endurl.envs.bottleneck_agents import BottleneckRVEnv
    env = BottleneckRVEnv(reward="safety", csc=csc, penetration=0.2, horizon_steps=120)
    pdir = random_policy("dispersed", "endurl_safety", env.shared_observation_space(), env.shared_action_space())
    policy = load_policy(pdir)
    ctrl = LearnedRVController("endurl_safety", {"dispersed": pdir}, None, csc=csc, env_name="bottleneck")
    obs, _ = env.reset(seed=4)
    done = False
    while not done:
        sc, before, rv = snapshot(env)
        if rv.n:
            seen = ctrl.observe(rv)["leader"][1]
            out["obs_equal"] &= sorted(obs) == sorted(rv.ids)
            out["obs_equal"] &= bool(np.array_equal(seen, np.stack([obs[v] for v in rv.ids])))
            out["stages"].update(int(s) for s in np.argmax(seen[:, 3:], axis=1))
            output = policy.normalized_actions(seen)
            actions = env.adapter.from_policy(output)
            out["clipped"] += int(np.abs(output).max() > 1)
        deployed = deployed_commands(ctrl, rv)
        obs, r, term, trunc, info = env.step({v: actions[k:k + 1] for k, v in enumerate(rv.ids)} if rv.n else {})
        obs = {v: o for v, o in obs.items() if not term.get(v)}
        done = trunc["__all__"]
        tally(sc, before, rv, deployed)
else:  # global
    from endurl.envs.bottleneck import BottleneckGlobalEnv
    # the centred action: the deployed controller must take it from the policy's spec
    env = BottleneckGlobalEnv(penetration=0.2, horizon_steps=120, global_action="centred")
    pdir = random_policy("global", "rl_global", env.observation_space, env.action_space, {"global_action": "centred"})
    policy = load_policy(pdir)
    ctrl = GlobalSpeedController(pdir, env.run.network)
    obs, _ = env.reset(seed=4)
    ctrl.reset()
    done = False
    exits = 0
    while not done:
        sc, before, rv = snapshot(env)
        deployed = deployed_commands(ctrl, rv)
        out["obs_equal"] &= bool(np.array_equal(ctrl.cells.observe(before), obs))
        output = policy.normalized_actions(obs[None, :])[0]
        out["clipped"] += int(np.abs(output).max() > 1)
        obs, r, term, done, info = env.step(env.cells.from_policy(output))
        exits += int(r)
        out["accel_equal"] &= bool(np.array_equal(ctrl.cells.desired, env.cells.desired))
        tally(sc, before, rv, deployed)
    out["exits"] = exits
env.close()
out["stages"] = sorted(out["stages"])
print("RESULT" + json.dumps(out))
'''


@pytest.mark.integration
@pytest.mark.parametrize("case", ["leader", "platoon", "local", "dispersed", "global"])
def test_training_env_and_deployed_controller_observe_and_command_alike(case, tmp_path):
    out = run_result_script(SCRIPT, case, str(tmp_path), file=tmp_path / "run.py")
    assert out["steps"] == (300 if case in ("leader", "platoon", "local") else 120)
    assert out["rvs"] >= (4 if case == "platoon" else 1)
    assert out["obs_equal"], "the deployed controller must see exactly what the training env observes"
    assert out["accel_equal"], "the deployed controller must command exactly what the training env commands"
    assert out["clipped"] > 0  # the policies' means leave the normalised box: the clipping is exercised
    if case in ("leader", "platoon", "local"):
        assert out["rllib_gap"] <= 5e-7  # RLlib's own unsquash, up to float32 rounding
    if case in ("leader", "platoon", "dispersed"):
        assert len(out["stages"]) >= 2  # the CSC's output changes along the run
    if case == "global":
        assert out["exits"] > 0  # the outflow in the observation is exercised

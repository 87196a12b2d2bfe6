"""The ring envs of the learned RVs against the gymnasium and RLlib API checkers, on real SUMO
(short warm-up and horizon; one process for all SUMO work, libsumo allows one simulation per
process and the envs run one after the other)."""

import pytest
from conftest import run_result_script

from endurl.envs.ring import RingLeaderEnv, RingLocalEnv, RingRun

CHECKS = r'''
import json, warnings
import numpy as np
import gymnasium as gym
from gymnasium.utils.env_checker import check_env
from ray.rllib.utils.pre_checks.env import check_multiagent_environments
import endurl.envs.registration  # noqa: F401
from endurl.envs.ring_platoon import RingPlatoonEnv

out = {}
warnings.simplefilter("ignore")
for reward in ("safety", "efficiency"):
    env = gym.make("endurl/RingLeader-v0", reward=reward, warmup_steps=30, horizon_steps=40).unwrapped
    check_env(env, skip_render_check=True)
    o1, i1 = env.reset(seed=7)
    traj1 = [env.step(np.array([0.3], np.float32)) for _ in range(40)]
    o2, _ = env.reset(seed=7)
    traj2, matches = [], []
    from endurl.envs.rewards import ring_leader_reward
    for _ in range(40):
        stage = int(env._stage[0])
        traj2.append(env.step(np.array([0.3], np.float32)))
        # the leader is rewarded on its commanded acceleration and the stage it acted upon
        matches.append(abs(traj2[-1][1] - float(ring_leader_reward(reward, env.run.state.speed_mps, float(np.float32(0.3)), stage))) < 1e-9)
    out[reward] = {"same": bool(np.array_equal(o1, o2) and all(np.array_equal(a[0], b[0]) and a[1] == b[1]
                                                                    for a, b in zip(traj1, traj2))),
                   "truncated": [t[3] for t in traj1], "last_info": traj1[-1][4], "csc_source": i1["csc_source"],
                   "rewards": [t[1] for t in traj1[:3]], "reward_matches": all(matches)}
    env.close()
env = gym.make("endurl/RingLocal-v0", warmup_steps=30, horizon_steps=40).unwrapped
check_env(env, skip_render_check=True)
obs, _ = env.reset(seed=1)
out["local_obs"] = obs.tolist()
env.close()
calls = []
def leader(obs):
    calls.append(obs.shape)
    return np.zeros(len(obs))
env = RingPlatoonEnv(leader_policy=leader, penetration=0.2, warmup_steps=30, horizon_steps=20)
check_multiagent_environments(env)
obs, infos = env.reset(seed=3)
rew_sum, steps, done = 0.0, 0, False
while not done:
    obs, rew, term, trunc, info = env.step({a: np.array([0.0], np.float32) for a in env.possible_agents})
    rew_sum += sum(rew.values()); steps += 1; done = trunc["__all__"]
out["platoon"] = {"agents": env.possible_agents, "obs_keys": sorted(obs), "steps": steps,
                  "leader_obs_shape": list(calls[-1]), "members": env.members.tolist(), "kinds": [int(env.run.state.kind[i]) for i in env.members]}
env.close()
from endurl.envs.ring import RingLeaderEnv
def episode(perturb, seed):
    env = RingLeaderEnv(warmup_steps=30, horizon_steps=1200, perturb=perturb)
    env.reset(seed=seed)
    speeds = [env.step(np.array([0.0], np.float32)) and env.run.state.speed_mps.copy() for _ in range(1200)]
    applied = list(env.run.perturber.applied) if perturb else []
    env.close()
    return np.array(speeds), applied
env = RingLeaderEnv(warmup_steps=30, horizon_steps=40, reward_accel="realised")
env.reset(seed=2)
realised = []
for _ in range(40):
    stage = int(env._stage[0])
    _, r, *_ = env.step(np.array([-3.0], np.float32))  # brakes to a standstill: realised 0 while -3 is commanded
    a = float(env.run.state.accel_mps2[env.run.rv_indices[0]])
    realised.append({"a": a, "ok": abs(r - float(ring_leader_reward("safety", env.run.state.speed_mps, a, stage))) < 1e-9})
env.close()
out["realised"] = realised
from endurl.envs.ring import RingLocalEnv
from endurl.envs.rewards import rl_local_reward
env = RingLocalEnv(warmup_steps=30, horizon_steps=60, reward_accel="realised")
env.reset(seed=2)
local = []
for _ in range(60):
    _, r, *_ = env.step(np.array([-3.0], np.float32))
    a = float(env.run.state.accel_mps2[env.run.rv_indices[0]])
    local.append({"a": a, "ok": abs(r - rl_local_reward(env.run.state.speed_mps, [a])) < 1e-9})
env.close()
out["local_realised"] = local
env = RingLeaderEnv(warmup_steps=30, horizon_steps=200, override_penalty=2.0)
env.reset(seed=2)
charged = []
for k in range(200):
    stage = int(env._stage[0])
    a = -1.0 if k < 100 else 3.0  # brakes to a stop, then drives into its leader: SUMO's safe speed caps it
    _, r, *_ = env.step(np.array([a], np.float32))
    rv = env.run.rv_indices[0]
    charged.append({"overridden": bool(env.run.state.overridden[rv]),
                    "extra": r - float(ring_leader_reward("safety", env.run.state.speed_mps, a, stage))})
env.close()
out["override_penalty"] = charged
def platoon_steps(penalty):
    env = RingPlatoonEnv(leader_policy=leader, penetration=0.2, warmup_steps=30, horizon_steps=200,
                         follower_override_penalty=penalty)
    env.reset(seed=3)
    steps = []
    for k in range(200):
        a = -1.0 if k < 100 else 1.0  # the followers brake to a stop, then drive into the RV ahead
        _, rew, *_ = env.step({f: np.array([a], np.float32) for f in env.possible_agents})
        steps.append({"rew": [rew[f] for f in env.possible_agents],
                      "overridden": [bool(env.run.state.overridden[i]) for i in env.members[1:]]})
    env.close()
    return steps
plain, paying = platoon_steps(0.0), platoon_steps(10.0)
out["follower_override_penalty"] = [{"overridden": p["overridden"], "same_run": p["overridden"] == q["overridden"],
                                     "extra": [a - b for a, b in zip(p["rew"], q["rew"])]} for p, q in zip(paying, plain)]
env = RingPlatoonEnv(leader_policy=leader, penetration=0.2, warmup_steps=30, horizon_steps=5,
                     platoon_penetrations=(0.2, 0.4))
drawn = []
for ep in range(6):
    obs, infos = env.reset(seed=10 + ep) if ep == 0 else env.reset()
    for _ in range(5):
        obs, rew, term, trunc, info = env.step({a: np.array([0.0], np.float32) for a in env.agents})
    drawn.append({"n_rv": infos["follower_1"]["n_rv"], "reset_agents": sorted(infos), "last_obs": sorted(obs),
                  "rewarded": sorted(rew), "members_rv": [int(env.run.state.kind[i]) for i in env.members],
                  "done": trunc["__all__"]})
env.close()
out["drawn_sizes"] = drawn
s1, a1 = episode(True, 5)
s2, a2 = episode(True, 5)
s0, _ = episode(False, 5)
out["perturbed"] = {"applied": a1, "same": bool(np.array_equal(s1, s2)) and a1 == a2,
                    "differs_from_unperturbed": not np.array_equal(s1, s0)}
print("RESULT" + json.dumps(out, default=float))
'''


@pytest.fixture(scope="module")
def checked():
    return run_result_script(CHECKS, timeout=600)


@pytest.mark.integration
def test_leader_env_passes_the_gymnasium_checker_and_is_reproducible(checked):
    for reward in ("safety", "efficiency"):
        r = checked[reward]
        assert r["same"], f"{reward}: the same seed must give the same episode"
        assert r["truncated"] == [False] * 39 + [True]  # truncated exactly at the horizon
        assert set(r["last_info"]) == {"collisions", "overrides"}
        assert r["csc_source"] == "ground_truth_label"  # no trained CSC given: the flagged fallback
        assert r["reward_matches"]
    assert checked["safety"]["rewards"] != checked["efficiency"]["rewards"]


@pytest.mark.integration
def test_rl_local_env_passes_the_gymnasium_checker(checked):
    assert len(checked["local_obs"]) == 3


@pytest.mark.integration
def test_platoon_env_passes_rllib_multi_agent_checks(checked):
    p = checked["platoon"]
    assert p["agents"] == ["follower_1", "follower_2", "follower_3"]  # 20 % → 4 RVs: leader + 3
    assert p["obs_keys"] == p["agents"]
    assert p["steps"] == 20
    assert p["leader_obs_shape"] == [1, 9]  # the frozen leader acts on its 9-number observation
    assert p["kinds"] == [1, 1, 1, 1]  # the members are the RVs, leader first


@pytest.mark.integration
def test_platoon_env_can_draw_each_episodes_platoon_size(checked):
    drawn = checked["drawn_sizes"]
    assert {d["n_rv"] for d in drawn} == {4, 9}  # 20 % and 40 % of the 22 vehicles, both drawn in 6 episodes
    for d in drawn:
        agents = [f"follower_{j}" for j in range(1, d["n_rv"])]
        assert sorted(agents) == d["reset_agents"] == d["last_obs"] == d["rewarded"]
        assert d["members_rv"] == [1] * d["n_rv"] and d["done"]  # one platoon of RVs (kind 1), episode ended


@pytest.mark.integration
def test_training_episodes_can_be_perturbed_by_real_world_events(checked):
    p = checked["perturbed"]
    # 2 minutes: a third of 10-30 events per 6 minutes (docs/method.md §2.2), each on one HV of the ring
    assert 3 <= len(p["applied"]) <= 10
    assert all(e["vehicle_id"].startswith("hv_") and -3 <= e["accel"] <= 3 and e["steps"] >= 1 for e in p["applied"])
    assert all(30 <= e["start_step"] < 30 + 1200 for e in p["applied"])  # steps from the reset: after the warm-up
    assert p["same"], "the same episode seed must give the same events and speeds"
    assert p["differs_from_unperturbed"]


@pytest.mark.integration
def test_leader_reward_can_charge_the_realised_acceleration(checked):
    steps = checked["realised"]
    assert all(s["ok"] for s in steps)  # the paper's reward with SUMO's realised a_n
    assert steps[-1]["a"] == pytest.approx(0.0, abs=1e-6)  # standing: -3 commanded, nothing realised
    assert min(s["a"] for s in steps) < -1.0  # while it still moved it braked


@pytest.mark.integration
def test_leader_reward_can_charge_each_step_sumo_corrects_it(checked):
    steps = checked["override_penalty"]
    assert any(s["overridden"] for s in steps) and not all(s["overridden"] for s in steps)
    assert all(s["extra"] == pytest.approx(-2.0 if s["overridden"] else 0.0, abs=1e-9) for s in steps)


@pytest.mark.integration
def test_follower_reward_can_charge_each_step_sumo_corrects_a_follower(checked):
    steps = checked["follower_override_penalty"]
    flags = [o for s in steps for o in s["overridden"]]
    assert any(flags) and not all(flags)
    assert all(s["same_run"] for s in steps)  # the charge changes the reward, not the run
    assert all(e == pytest.approx(-10.0 if o else 0.0, abs=1e-9)
               for s in steps for e, o in zip(s["extra"], s["overridden"]))


@pytest.mark.integration
def test_rl_local_reward_can_charge_the_realised_acceleration(checked):
    steps = checked["local_realised"]
    assert all(s["ok"] for s in steps)
    assert steps[-1]["a"] == pytest.approx(0.0, abs=1e-6)  # standing: -3 commanded, nothing realised or charged


def test_bad_configuration_is_a_clear_error_before_sumo_starts():
    with pytest.raises(ValueError, match="reward"):
        RingLeaderEnv(reward="speed")
    with pytest.raises(ValueError, match="warmup_steps"):
        RingLocalEnv(warmup_steps=-1)
    with pytest.raises(ValueError, match="horizon_steps"):
        RingLeaderEnv(horizon_steps=0)
    with pytest.raises(ValueError, match="n_rv"):
        RingRun(n_rv=22)
    with pytest.raises(ValueError, match="perturb"):
        RingRun(perturb="sometimes")
    with pytest.raises(ValueError, match="reward_accel"):
        RingLeaderEnv(reward_accel="sumo")
    with pytest.raises(ValueError, match="reward_accel"):
        RingLocalEnv(reward_accel="sumo")
    with pytest.raises(ValueError, match="local_accel_weight"):
        RingLocalEnv(local_accel_weight=-1.0)
    with pytest.raises(ValueError, match="forming_penalty"):
        RingLeaderEnv(forming_penalty="never")
    with pytest.raises(ValueError, match="ttc_penalty"):
        RingLeaderEnv(ttc_penalty="yes")
    with pytest.raises(ValueError, match="override_penalty"):
        RingLeaderEnv(override_penalty=-1.0)
    with pytest.raises(ValueError, match="density"):
        RingLeaderEnv(ring_length_m=100.0)  # 220 veh/km: at or above the jam density


def test_platoon_env_needs_a_leader_and_followers():
    from endurl.envs.ring_platoon import RingPlatoonEnv

    with pytest.raises(ValueError, match="leader_policy"):
        RingPlatoonEnv(leader_policy=None)
    with pytest.raises(ValueError, match="penetration"):
        RingPlatoonEnv(leader_policy=lambda o: o[:, 0], penetration=0.05)
    with pytest.raises(ValueError, match="follower_override_penalty"):
        RingPlatoonEnv(leader_policy=lambda o: o[:, 0], follower_override_penalty=-1.0)
    with pytest.raises(ValueError, match=r"platoon_penetrations: 0.05 gives 1 RV"):
        RingPlatoonEnv(leader_policy=lambda o: o[:, 0], platoon_penetrations=(0.2, 0.05))

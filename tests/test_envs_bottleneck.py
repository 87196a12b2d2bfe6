"""The bottleneck envs of the learned RVs (docs/method.md §1.2, §3, §5): RL+G's cells on hand-made states
(pure), and the multi-agent RV env and RL+G env on real SUMO against RLlib's and gymnasium's
checkers (one subprocess: libsumo allows one simulation per process)."""

import numpy as np
import pytest
from conftest import run_result_script

from endurl.drivers.idm import IDMParams, idm_acceleration
from endurl.envs.adapters import DesiredSpeedCells
from endurl.envs.bottleneck import BottleneckGlobalEnv, BottleneckRun
from endurl.envs.rewards import efficiency_reward, safety_stability_bottleneck_reward
from endurl.sim.networks import BottleneckNetwork
from endurl.sim.session import HV, RV, VehicleState

NET = BottleneckNetwork()


def road_state(x, lane, v, kind, gap=None):
    x, v = np.asarray(x, float), np.asarray(v, float)
    n = len(x)
    gap = np.full(n, np.inf) if gap is None else np.asarray(gap, float)
    ids = [f"{'rv' if k == RV else 'hv'}.{i}" for i, k in enumerate(kind)]
    return VehicleState(time_s=0.0, ids=ids, kind=np.asarray(kind, np.int8), x_m=x, lane=np.asarray(lane, np.int64),
                        speed_mps=v, accel_mps2=np.zeros(n), leader=np.full(n, -1, np.int64), gap_m=gap,
                        follower=np.full(n, -1, np.int64), follower_gap_m=np.full(n, np.inf),
                        fuel_mg_per_s=np.full(n, np.nan), index={s: i for i, s in enumerate(ids)})


def test_cells_cover_the_road_by_segment_and_lane():
    c = DesiredSpeedCells(NET)
    # 7 segments (1 + 2 + 1 + 2 + 1) over 8, 8, 8, 8, 8, 4, 4, 2 lanes... : 8 + 16 + 8 + 8 + 2 = 42 cells
    assert c.n_cells == 42 and c.obs_size == 4 * 42 + 1
    assert c.n_actions == 16 + 8 + 8  # approach (2 × 8), pre-merge (8), middle (2 × 4)
    # x = 50 m lane 3: start edge → cell 3; x = 300 m (second half of the approach) lane 0 → 8 + 8 = 16
    # x = 900 m (narrow, 2 lanes) lane 1 → the last cell; x = 984 m lane 5 is clipped to the narrow's lane 1
    s = road_state([50.0, 300.0, 900.0, 984.0], [3, 0, 1, 5], [5, 5, 5, 5], [HV, HV, HV, HV])
    assert c.cells(s).tolist() == [3, 16, 41, 41]


def test_observation_counts_and_mean_speeds_all_and_rvs():
    c = DesiredSpeedCells(NET)
    s = road_state([10.0, 20.0, 30.0], [0, 0, 1], [4.0, 8.0, 17.0], [HV, RV, RV])
    obs = c.observe(s)
    n = c.n_cells
    assert obs[0] == pytest.approx(2 / 10) and obs[1] == pytest.approx(1 / 10)  # counts / 10
    assert obs[n + 0] == pytest.approx(6.0 / 17) and obs[n + 1] == pytest.approx(1.0)  # mean speed / 17
    assert obs[2 * n + 0] == pytest.approx(1 / 10) and obs[3 * n + 0] == pytest.approx(8.0 / 17)  # RVs only
    assert obs[2:n].sum() == 0 and obs[-1] == 0.0
    for exits in (1, 0, 1, 0):  # 2 vehicles in 4 steps of 0.5 s = 3600 veh/h = the inflow
        c.record_outflow(exits)
    assert c.observe(s)[-1] == pytest.approx(1.0)


def test_desired_speed_changes_are_bounded_and_drive_the_idm():
    c = DesiredSpeedCells(NET)
    assert np.all(c.desired == 17.0)
    c.apply(np.full(c.n_actions, 5.0))  # clipped to +1 and to the speed limit
    assert np.all(c.desired == 17.0)
    for _ in range(4):
        c.apply(np.full(c.n_actions, -1.5))
    assert np.allclose(c.desired, 11.0)
    with pytest.raises(ValueError, match="action"):
        c.apply(np.zeros(3))
    # an RV on the approach drives the IDM with v0 = 11 m/s, one on the start edge with 17 m/s
    s = road_state([200.0, 50.0], [0, 0], [10.0, 10.0], [RV, RV], gap=[30.0, 30.0])
    a = c.rv_accelerations(s, np.array([0, 1]))
    lead = np.array([10.0, 10.0])
    expected = [idm_acceleration(np.array([10.0]), np.array([30.0]), lead[:1], IDMParams(v0=v0))[0] for v0 in (11.0, 17.0)]
    assert a == pytest.approx(expected)
    assert a[0] < a[1]


def test_bottleneck_rv_rewards_use_the_rvs_own_speed():
    from endurl.csc.labels import CongestionStage as C
    from endurl.envs.rewards import bottleneck_rv_reward

    v, a = np.array([10.0, 10.0]), np.array([1.0, 1.0])
    stage = np.array([C.FREE_FLOW, C.CONGESTED])
    assert bottleneck_rv_reward("efficiency", v, a, stage) == pytest.approx(efficiency_reward(v, a, stage))
    # safety+stability: 0.5·10 − 4 = 1; congested: + λ4·v = −40, and a ≥ 0: + min(−2, −20) = −20
    assert bottleneck_rv_reward("safety", v, a, stage) == pytest.approx([1.0, 1.0 - 40.0 - 20.0])
    assert bottleneck_rv_reward("safety", v, a, stage) == pytest.approx(
        safety_stability_bottleneck_reward(v, v, a, stage))


def test_bad_configuration_is_a_clear_error_before_sumo_starts():
    with pytest.raises(ValueError, match="penetration"):
        BottleneckRun(penetration=0.0)
    with pytest.raises(ValueError, match="horizon_steps"):
        BottleneckGlobalEnv(horizon_steps=0)
    with pytest.raises(ValueError, match="inflow"):
        BottleneckRun(inflow_veh_per_h=-5)


CHECKS = r'''
import json, warnings
import numpy as np
import gymnasium as gym
from gymnasium.utils.env_checker import check_env
from ray.rllib.utils.pre_checks.env import check_multiagent_environments
import endurl.envs.registration  # noqa: F401

warnings.simplefilter("ignore")
out = {}
env = gym.make("endurl/BottleneckRV-v0", reward="efficiency", penetration=0.2, warmup_steps=60,
               horizon_steps=340).unwrapped
check_multiagent_environments(env)
obs, infos = env.reset(seed=2)
out["reset_agents"] = sorted(obs)
out["obs_ok"] = all(env.get_observation_space(a).contains(o) for a, o in obs.items())
left, later, steps, done, entered = [], [], 0, False, set(obs)
while not done:
    obs, rew, term, trunc, info = env.step({a: np.array([0.5], np.float32) for a in obs if a not in left})
    steps += 1
    entered |= set(obs)
    for a, t in term.items():
        if a != "__all__" and t:
            left.append(a)
            assert a in obs and a in rew  # a leaving RV gets its last observation and reward
    later += [a for a in obs if a in left and not term.get(a)]
    done = trunc["__all__"]
out.update(steps=steps, left=len(left), reappeared=later, entered=len(entered), last_info=list(info.values())[0],
           agents_after=env.agents, rv_ids_known=all(a in env.possible_agents for a in entered))
env.close()
g = gym.make("endurl/BottleneckGlobal-v0", penetration=0.2, warmup_steps=60, horizon_steps=80).unwrapped
check_env(g, skip_render_check=True)
o, _ = g.reset(seed=0)
total = 0.0
for _ in range(80):
    o, r, te, tr, info = g.step(np.zeros(g.action_space.shape, np.float32))
    total += r
out["global"] = {"obs": len(o), "actions": g.action_space.shape[0], "reward_sum": total,
                 "outflow": info["outflow_veh"], "truncated": tr}
g.close()
from endurl.csc.labels import CongestionStage as C
from endurl.envs.bottleneck_agents import BottleneckFleet
fleet_rewards = {}
for risky_speed in ("own", "closing"):  # the same seed and zero actions: the same traffic
    f = BottleneckFleet(reward="safety", penetration=0.2, warmup_steps=60, horizon_steps=200, risky_speed=risky_speed)
    ids, _, _ = f.reset(seed=1)
    rows = []
    for _ in range(200):
        stage = f._stage.copy()
        step = f.step(np.zeros(len(ids)))
        risky = np.isin(stage, [C.FORMING, C.CONGESTED, C.UNDEFINED])
        rows += [[float(r), bool(k)] for r, k in zip(step.rewards, risky)]
        ids = step.ids
    f.close()
    fleet_rewards[risky_speed] = rows
out["fleet_rewards"] = fleet_rewards
print("RESULT" + json.dumps(out, default=str))
'''


@pytest.fixture(scope="module")
def checked():
    return run_result_script(CHECKS, timeout=600)


@pytest.mark.integration
def test_rv_agents_enter_and_leave_the_road(checked):
    assert checked["reset_agents"] and all(a.startswith("rv.") for a in checked["reset_agents"])
    assert checked["obs_ok"]
    assert checked["steps"] == 340
    assert checked["entered"] > len(checked["reset_agents"])  # agents appear at the inflow
    assert checked["left"] > 0 and checked["reappeared"] == []  # and leave at the end of the road, for good
    assert checked["rv_ids_known"] and checked["agents_after"] == []
    assert {"collisions", "overrides", "outflow_veh"} <= set(checked["last_info"])


@pytest.mark.integration
def test_rl_global_env_rewards_the_outflow(checked):
    g = checked["global"]
    assert (g["obs"], g["actions"]) == (169, 32)
    assert g["truncated"] and g["reward_sum"] > 0
    assert g["reward_sum"] <= g["outflow"]  # vehicles that left during the horizon, out of all that left


@pytest.mark.integration
def test_closing_speed_reward_charges_less_than_the_own_speed_and_only_in_the_risky_stages(checked):
    own, closing = (np.array(checked["fleet_rewards"][k]) for k in ("own", "closing"))
    assert own.shape == closing.shape and own[:, 1].tolist() == closing[:, 1].tolist()  # the same traffic
    risky = own[:, 1].astype(bool)
    assert risky.any() and (~risky).any()
    assert np.array_equal(own[~risky, 0], closing[~risky, 0])  # outside the risky stages: the paper's reward
    # there the closing speed (≤ the own speed) is charged instead, the not-braking term only while closing
    assert (closing[risky, 0] >= own[risky, 0]).all() and (closing[risky, 0] > own[risky, 0]).any()

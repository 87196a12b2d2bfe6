"""Rewards of docs/method.md §5 / §3 on hand-made numbers with worked answers (pure, no SUMO)."""
import numpy as np
import pytest

from endurl.csc.labels import CongestionStage as C
from endurl.envs import rewards as R


def test_ring_target_speed_is_four_thirds_of_the_mean():
    # (4 / (3·3)) · (3 + 3 + 6) = 48/9
    assert R.ring_target_speed([3.0, 3.0, 6.0]) == pytest.approx(48 / 9)
    with pytest.raises(ValueError, match="speeds_mps"):
        R.ring_target_speed([])


@pytest.mark.parametrize("accel, stage, expected", [
    (0.5, C.FORMING, 0.15 * 4 - 4 * 0.5 - 2.5),   # 0.6 − 2 + min(−1, −5·0.5) = −3.9
    (0.1, C.FORMING, 0.6 - 0.4 - 1.0),            # the −1 floor: min(−1, −0.5) = −1 → −0.8
    (-0.5, C.FORMING, 0.6 - 2.0 - 2.5),           # braking is penalised too while Forming
    (0.5, C.CONGESTED, 0.6 - 2.0),                # no shaping outside Forming: −1.4
    (0.0, C.FREE_FLOW, 0.6),
])
def test_safety_stability_ring(accel, stage, expected):
    assert R.safety_stability_ring_reward(4.0, accel, stage) == pytest.approx(expected)


@pytest.mark.parametrize("accel, stage, expected", [
    (0.5, C.CONGESTED, 3.0 - 1.0 - 5.0),    # 0.75·4 − 2·0.5 + min(−1, −10·0.5) = −3
    (0.05, C.CONGESTED, 3.0 - 0.1 - 1.0),   # −1 floor: 1.9
    (-0.5, C.CONGESTED, 3.0 - 1.0),         # braking in congestion is fine: 2
    (-0.5, C.LEAVING, 3.0 - 1.0 - 5.0),     # braking while the jam leaves: + λ2·|a| = −5 → −3
    (0.5, C.LEAVING, 2.0),
    (0.5, C.FORMING, 2.0),
])
def test_efficiency(accel, stage, expected):
    assert R.efficiency_reward(4.0, accel, stage) == pytest.approx(expected)


@pytest.mark.parametrize("accel, stage, expected", [
    (0.5, C.FORMING, 2.5 - 2.0 - 20.0 - 10.0),   # 0.5·5 − 4·0.5 + λ4·5 + min(−2, −20·0.5) = −29.5
    (-1.0, C.FORMING, 2.5 - 4.0 - 20.0),         # braking: no λ5 term: −21.5
    (0.0, C.UNDEFINED, 2.5 - 20.0 - 2.0),        # a = 0 counts as "not braking": −2 floor → −19.5
    (0.5, C.CONGESTED, -29.5),
    (0.5, C.FREE_FLOW, 0.5),
    (0.5, C.LEAVING, 0.5),
])
def test_safety_stability_bottleneck(accel, stage, expected):
    assert R.safety_stability_bottleneck_reward(5.0, 5.0, accel, stage) == pytest.approx(expected)


@pytest.mark.parametrize("accel, stage, closing, expected", [
    (0.5, C.FORMING, 2.0, 2.5 - 2.0 - 8.0 - 10.0),  # closing at 2 m/s: λ4·2 and the not-braking term
    (0.5, C.FORMING, 0.0, 2.5 - 2.0),               # not closing in: the road's own speed is not charged
    (-1.0, C.CONGESTED, 1.0, 2.5 - 4.0 - 4.0),      # braking while closing: λ4·1 only
    (0.5, C.FREE_FLOW, 3.0, 0.5),                   # outside the risky stages: as the paper's
])
def test_safety_stability_bottleneck_closing_speed(accel, stage, closing, expected):
    got = R.safety_stability_bottleneck_reward(5.0, 5.0, accel, stage, risky_speed="closing", closing=closing)
    assert got == pytest.approx(expected)
    with pytest.raises(ValueError, match="risky_speed: must be one of own, closing"):
        R.safety_stability_bottleneck_reward(5.0, 5.0, accel, stage, risky_speed="close", closing=closing)
    with pytest.raises(ValueError, match="closing"):
        R.safety_stability_bottleneck_reward(5.0, 5.0, accel, stage, risky_speed="closing")


def test_follower_reward_best_for_a_tight_matched_platoon():
    # −2·2 − 4·|0.5| − 4·0.25 + 10 = 3
    assert R.platoon_follower_reward(2.0, 0.5, 0.25) == pytest.approx(3.0)
    assert R.platoon_follower_reward(2.0, -0.5, -0.25) == pytest.approx(3.0)  # mismatch either way
    best = R.platoon_follower_reward(0.0, 0.0, 0.0)
    assert best == pytest.approx(10.0)
    assert best > R.platoon_follower_reward(1.0, 0.0, 0.0) > R.platoon_follower_reward(1.0, 1.0, 0.0)


def test_rl_local_reward():
    # 0.2·mean(4, 6) − 4·mean|0.5| = 1 − 2
    assert R.rl_local_reward([4.0, 6.0], [0.5]) == pytest.approx(-1.0)
    assert R.rl_local_reward([4.0, 6.0], [0.5, -1.5]) == pytest.approx(1.0 - 4.0)
    # 0.2 · 5 − 0.25 · 0.5: a lighter acceleration charge
    assert R.rl_local_reward([4.0, 6.0], [0.5], accel_weight=0.25) == pytest.approx(1.0 - 0.125)


def test_vectorised_over_rvs_equals_one_by_one():
    accel = np.array([0.5, 0.1, -0.5, 0.5, 0.0])
    stage = np.array([C.FORMING, C.FORMING, C.LEAVING, C.CONGESTED, C.UNDEFINED])
    for fn in (R.safety_stability_ring_reward, R.efficiency_reward):
        vec = fn(4.0, accel, stage)
        assert vec.shape == (5,)
        assert np.allclose(vec, [fn(4.0, a, c) for a, c in zip(accel, stage)])
    vec = R.safety_stability_bottleneck_reward(np.full(5, 5.0), np.full(5, 5.0), accel, stage)
    assert np.allclose(vec, [R.safety_stability_bottleneck_reward(5.0, 5.0, a, c) for a, c in zip(accel, stage)])


def test_ring_leader_reward_dispatches_on_kind():
    speeds = [3.0, 3.0, 6.0]  # v* = 48/9
    assert R.ring_leader_reward("safety", speeds, 0.5, C.FORMING) == pytest.approx(0.15 * 48 / 9 - 2.0 - 2.5)
    assert R.ring_leader_reward("efficiency", speeds, 0.5, C.CONGESTED) == pytest.approx(0.75 * 48 / 9 - 1.0 - 5.0)
    with pytest.raises(ValueError, match="reward"):
        R.ring_leader_reward("speed", speeds, 0.0, C.FORMING)


def test_charged_accel_commanded_realised_or_the_larger():
    from endurl.envs.rewards import charged_accel

    cmd, real = np.array([0.0, -3.0, 0.5]), np.array([-2.0, 0.0, 0.5])  # SUMO brakes; standing still; followed
    assert np.array_equal(charged_accel("commanded", cmd, real), cmd)
    assert np.array_equal(charged_accel("realised", cmd, real), real)
    assert np.array_equal(charged_accel("larger", cmd, real), [-2.0, -3.0, 0.5])
    with pytest.raises(ValueError, match="reward_accel"):
        charged_accel("sumo", cmd, real)


def test_forming_penalty_always_or_only_when_not_braking():
    v_star = 4.0
    braking, holding = -0.4, 0.0
    always = R.safety_stability_ring_reward(v_star, braking, C.FORMING)
    assert always == pytest.approx(0.6 - 1.6 - 2.0)  # docs/method.md §5: min(−1, −5·0.4) = −2
    accelerating = R.safety_stability_ring_reward(v_star, braking, C.FORMING, "accelerating")
    assert accelerating == pytest.approx(0.6 - 1.6)  # braking while Forming: no Forming penalty
    assert R.safety_stability_ring_reward(v_star, holding, C.FORMING, "accelerating") == pytest.approx(0.6 - 1.0)
    assert R.ring_leader_reward("safety", [3.0, 3.0, 6.0], -0.4, C.FORMING, "accelerating") == \
        pytest.approx(0.15 * 48 / 9 - 1.6)
    with pytest.raises(ValueError, match="forming_penalty"):
        R.safety_stability_ring_reward(v_star, braking, C.FORMING, "never")


def test_beyond_zone_also_charges_the_forming_term_when_no_vehicle_is_within_the_zone():
    v_star, a = 4.0, 0.1
    free_ride = R.safety_stability_ring_reward(v_star, a, C.NO_VEHICLE)
    assert free_ride == pytest.approx(0.6 - 0.4)  # the paper's form: hanging back beyond 50 m costs nothing
    charged = R.safety_stability_ring_reward(v_star, a, C.NO_VEHICLE, "beyond_zone")
    assert charged == pytest.approx(0.6 - 0.4 - 1.0)  # as Forming: min(−1, −5·0.1)
    assert R.safety_stability_ring_reward(v_star, a, C.FORMING, "beyond_zone") == pytest.approx(charged)
    assert R.safety_stability_ring_reward(v_star, a, C.FREE_FLOW, "beyond_zone") == pytest.approx(free_ride)
    stages = np.array([C.NO_VEHICLE, C.FREE_FLOW, C.FORMING])
    assert R.safety_stability_ring_reward(v_star, np.full(3, a), stages, "beyond_zone") == \
        pytest.approx([charged, free_ride, charged])


def test_ttc_penalty_charges_each_second_below_the_critical_four():
    # gap 10 m closing at 5 m/s: TTC 2 s → −2; at 2 m/s: TTC 5 s → 0; opening or no leader → 0
    out = R.ttc_penalty([10.0, 10.0, 10.0, np.inf], [6.0, 6.0, 4.0, 6.0], [1.0, 4.0, 5.0, np.nan])
    assert np.allclose(out, [-2.0, 0.0, 0.0, 0.0])
    # with a 3 s threshold: TTC 2 s → −1; TTC 2.5 s (10 m at 4 m/s) → −0.5; TTC 5 s → 0
    out = R.ttc_penalty([10.0, 10.0, 10.0], [6.0, 5.0, 4.0], [1.0, 1.0, 2.0], below_s=3.0)
    assert np.allclose(out, [-1.0, -0.5, 0.0])
    with pytest.raises(ValueError, match="ttc_penalty_below_s"):
        R.check_ttc_penalty_below(0)
    # weight 5: TTC 2 s under the 4 s threshold costs 5·2
    assert R.ttc_penalty(10.0, 6.0, 1.0, weight=5.0) == pytest.approx(-10.0)
    with pytest.raises(ValueError, match="ttc_penalty_weight"):
        R.ttc_penalty(10.0, 6.0, 1.0, weight=-1.0)


def test_long_gap_penalty_charges_one_per_g_metres_beyond_g():
    # G = 25 m: a 20 m gap is free, 50 m costs 1, 75 m costs 2
    assert np.allclose(R.long_gap_penalty([20.0, 25.0, 50.0, 75.0], 25.0), [0.0, 0.0, -1.0, -2.0])
    with pytest.raises(ValueError, match="long_gap_penalty_m"):
        R.long_gap_penalty(30.0, 0.0)


def test_headway_follower_reward_peaks_at_the_target_gap():
    # at 5 m/s the target gap is 2 + 1.2·5 = 8 m; 3 m off it costs 2·3 = 6
    assert R.follower_target_gap(5.0) == pytest.approx(8.0)
    assert R.headway_follower_reward(8.0, 5.0, 0.0, 0.0) == pytest.approx(10.0)
    assert R.headway_follower_reward(5.0, 5.0, 0.0, 0.0) == pytest.approx(4.0)
    assert R.headway_follower_reward(11.0, 5.0, 0.5, -0.25) == pytest.approx(10 - 6 - 2 - 1)
    # the paper's form prefers the bumper; the headway form does not
    assert R.platoon_follower_reward(0.5, 0.0, 0.0) > R.platoon_follower_reward(8.0, 0.0, 0.0)
    assert R.headway_follower_reward(0.5, 5.0, 0.0, 0.0) < R.headway_follower_reward(8.0, 5.0, 0.0, 0.0)
    # T = 1 s: the target gap at 5 m/s is 7 m, where the reward peaks
    assert R.follower_target_gap(5.0, headway_s=1.0) == pytest.approx(7.0)
    assert R.headway_follower_reward(7.0, 5.0, 0.0, 0.0, headway_s=1.0) == pytest.approx(10.0)
    with pytest.raises(ValueError, match="follower_time_headway_s"):
        R.follower_target_gap(5.0, headway_s=0.0)


def test_follower_reward_form_is_checked():
    assert R.check_follower_reward("headway") == "headway"
    with pytest.raises(ValueError, match="follower_reward"):
        R.check_follower_reward("bumper")


def test_speed_weight_replaces_the_papers_0_15_weight_of_v_star():
    v_star, a = 4.0, 0.1
    assert R.safety_stability_ring_reward(v_star, a, C.FREE_FLOW) == pytest.approx(0.15 * 4.0 - 0.4)
    assert R.safety_stability_ring_reward(v_star, a, C.FREE_FLOW, speed_weight=0.5) == pytest.approx(2.0 - 0.4)
    # the Forming term is unchanged by the weight
    assert R.safety_stability_ring_reward(v_star, a, C.FORMING, speed_weight=0.5) == pytest.approx(2.0 - 0.4 - 1.0)
    assert R.ring_leader_reward("safety", [3.0, 3.0, 6.0], 0.0, C.FREE_FLOW, speed_weight=0.3) == \
        pytest.approx(0.3 * 48 / 9)
    with pytest.raises(ValueError, match="speed_weight"):
        R.safety_stability_ring_reward(v_star, a, C.FREE_FLOW, speed_weight=-1.0)


def test_square_accel_charge_makes_a_gentle_early_stop_cheaper_than_a_hard_late_one():
    # the same 3 m/s of braking at 0.5 m/s² (60 steps of 0.1 s) or at 3 m/s² (10 steps)
    def stop_cost(decel, steps, charge):
        return -steps * float(R.safety_stability_ring_reward(0.0, -decel, C.FREE_FLOW, accel_charge=charge))
    assert stop_cost(0.5, 60, "abs") == pytest.approx(stop_cost(3.0, 10, "abs")) == pytest.approx(120.0)
    assert stop_cost(0.5, 60, "square") == pytest.approx(60.0) and stop_cost(3.0, 10, "square") == pytest.approx(360.0)
    # the Forming term charges a² too: −5·a² below −1 only from |a| = 1/√5 on
    assert R.safety_stability_ring_reward(0.0, 0.4, C.FORMING, accel_charge="square") == pytest.approx(-0.64 - 1.0)
    assert R.safety_stability_ring_reward(0.0, 2.0, C.FORMING, accel_charge="square") == pytest.approx(-16.0 - 20.0)
    # equal to the paper's at 1 m/s², and the leader's reward passes it on
    assert R.ring_leader_reward("safety", [3.0, 3.0], -1.0, C.FORMING, "always", 0.15, "square") == \
        pytest.approx(R.ring_leader_reward("safety", [3.0, 3.0], -1.0, C.FORMING))
    with pytest.raises(ValueError, match="accel_charge: must be one of abs, square"):
        R.safety_stability_ring_reward(0.0, 1.0, C.FREE_FLOW, accel_charge="cube")

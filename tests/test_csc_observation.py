"""The 20-number zone observation (docs/method.md §4) on hand-built vehicle states (pure, no SUMO)."""
import numpy as np
import pytest

from endurl.csc.labels import CongestionStage as S
from endurl.csc.labels import label_zone
from endurl.csc.observation import observation_labels, zone_labels, zone_members, zone_observations
from endurl.sim.session import VehicleState


def make_state(x, speed, leader):
    x = np.asarray(x, float)
    n = len(x)
    ids = [f"v{i}" for i in range(n)]
    leader = np.asarray(leader, np.int64)
    return VehicleState(
        time_s=0.0, ids=ids, kind=np.zeros(n, np.int8), x_m=x, lane=np.zeros(n, np.int64),
        speed_mps=np.asarray(speed, float), accel_mps2=np.zeros(n), leader=leader, gap_m=np.full(n, 10.0),
        follower=np.full(n, -1, np.int64), follower_gap_m=np.full(n, np.inf), fuel_mg_per_s=np.zeros(n),
        index={v: i for i, v in enumerate(ids)},
    )


def test_ring_zone_wraps_and_stops_at_50_m():
    # 100 m ring; RV 0 at 90 m; ahead: 97 (7 m), 5 (15 m), 20 (30 m), 45 (55 m: outside)
    s = make_state([90, 97, 5, 20, 45, 60], [1, 2, 3, 4, 5, 6], [1, 2, 3, 4, 5, 0])
    obs = zone_observations(s, [0], ring_length_m=100.0)
    expected = np.full(20, -1.0)
    expected[:8] = [0.0, 0.1, 7 / 50, 0.2, 15 / 50, 0.3, 30 / 50, 0.4]
    assert obs.shape == (1, 20) and obs.dtype == np.float32
    np.testing.assert_allclose(obs[0], expected, atol=1e-6)


def test_open_road_chain_ends_without_a_leader():
    # bottleneck-like: 3 ahead of RV 0 then no leader; positions along the road, no wrap
    s = make_state([500.0, 510.0, 518.0, 530.0], [5, 4, 3, 2], [1, 2, 3, -1])
    obs = zone_observations(s, [0, 2, 3], ring_length_m=None)
    np.testing.assert_allclose(obs[0, :8], [0, 0.5, 0.2, 0.4, 0.36, 0.3, 0.6, 0.2], atol=1e-6)
    assert (obs[0, 8:] == -1).all()
    np.testing.assert_allclose(obs[1, :4], [0, 0.3, 12 / 50, 0.2], atol=1e-6)
    np.testing.assert_allclose(obs[2], [0, 0.2] + [-1] * 18, atol=1e-6)  # nobody ahead
    assert observation_labels(obs, "bottleneck")[2] == S.NO_VEHICLE


def test_at_most_ten_rows():
    n = 30  # 4 m front-to-front spacing: 12 cars within 50 m, only 9 fit beside the RV
    s = make_state(np.arange(n) * 4.0, np.ones(n), list(range(1, n)) + [-1])
    idx, rel = zone_members(s, [0], None)
    assert idx[0].tolist() == list(range(10))
    np.testing.assert_allclose(rel[0], np.arange(10) * 4.0)


def test_vectorised_over_rvs_equals_one_at_a_time():
    rng = np.random.default_rng(1)
    n, L = 22, 260.0
    x = np.sort(rng.uniform(0, L, n))
    s = make_state(x, rng.uniform(0, 8, n), (np.arange(n) + 1) % n)
    all_obs = zone_observations(s, np.arange(n), L)
    for i in range(n):
        np.testing.assert_array_equal(all_obs[i], zone_observations(s, [i], L)[0])


def test_zone_label_is_label_of_the_positions():
    rng = np.random.default_rng(2)
    n, L = 22, 200.0
    x = np.sort(rng.uniform(0, L, n))
    s = make_state(x, np.ones(n), (np.arange(n) + 1) % n)
    labels = zone_labels(s, np.arange(n), L, "ring")
    _, rel = zone_members(s, np.arange(n), L)
    for i in range(n):
        assert labels[i] == label_zone(rel[i][~np.isnan(rel[i])], "ring")


def test_bad_indices_and_shapes():
    s = make_state([0.0, 10.0], [1, 1], [1, -1])
    with pytest.raises(ValueError, match="rv_indices"):
        zone_observations(s, [2], None)
    with pytest.raises(ValueError, match="obs"):
        observation_labels(np.zeros((3, 19)), "ring")
    assert zone_observations(s, [], None).shape == (0, 20)

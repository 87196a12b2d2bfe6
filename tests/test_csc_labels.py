"""The labels of docs/method.md §4, class by class and rule by rule, on hand-built spacings (pure, no SUMO).

Ring thresholds with g = 6.8 m: Free flow all d ≥ 9.86 m, Congested all d ≤ 8.16 m;
bottleneck: Free flow ≥ 9.52 m, Congested ≤ 8.5 m. Leaving: each spacing > 1.05 × the one
before it; Forming: some spacing > 1.10 × the one after it.
"""
import numpy as np
import pytest

from endurl.csc.labels import CongestionStage as S
from endurl.csc.labels import label_zone, label_zones


def zone(*spacings_m, start=100.0):
    """Positions of the RV (first) and the vehicles ahead from consecutive spacings."""
    return np.concatenate([[start], start + np.cumsum(spacings_m)])


@pytest.mark.parametrize("spacings,expected", [
    ((), S.NO_VEHICLE),                      # only the RV in the zone
    ((8.5, 9.0, 9.5), S.LEAVING),            # 8.925 < 9.0, 9.45 < 9.5; none free or congested
    ((9.5, 8.5, 9.0), S.FORMING),            # 9.5 > 1.1 × 8.5 = 9.35
    ((12.0, 12.0, 12.0), S.FREE_FLOW),       # uniform, all ≥ 9.86
    ((7.0, 7.0, 7.0), S.CONGESTED),          # uniform, all ≤ 8.16
    ((9.0, 9.0, 9.0), S.UNDEFINED),          # uniform between the two thresholds
    ((9.0, 12.0, 9.0), S.FORMING),           # grows then shrinks: 12.0 > 1.1 × 9.0 = 9.9
    ((9.0, 9.4, 9.8), S.UNDEFINED),          # grows by < 5 % (9.45 > 9.4): not Leaving
])
def test_each_class_alone_ring(spacings, expected):
    assert label_zone(zone(*spacings), "ring") is expected


def test_free_flow_wins_over_leaving():
    s = (10.0, 11.0, 12.5)  # grows by > 5 % each time, and all ≥ 9.86
    assert label_zone(zone(*s), "ring") is S.FREE_FLOW
    # the same growth below the free-flow threshold is Leaving
    assert label_zone(zone(*(x * 0.85 for x in s)), "ring") is S.LEAVING  # 8.5, 9.35, 10.6


def test_free_flow_wins_over_forming():
    s = (12.5, 10.5)  # 12.5 > 1.1 × 10.5 = 11.55, and all ≥ 9.86
    assert label_zone(zone(*s), "ring") is S.FREE_FLOW
    assert label_zone(zone(9.5, 8.5), "ring") is S.FORMING  # same shrink, not all free


def test_congested_wins_over_forming():
    s = (8.0, 7.0)  # 8.0 > 1.1 × 7.0 = 7.7, and all ≤ 8.16
    assert label_zone(zone(*s), "ring") is S.CONGESTED


def test_leaving_wins_over_congested_first_match():
    s = (7.0, 7.5, 8.0)  # all ≤ 8.16 and growing (7.35 < 7.5, 7.875 < 8.0)
    assert label_zone(zone(*s), "ring") is S.LEAVING


def test_one_vehicle_ahead_is_never_leaving_or_forming():
    assert label_zone(zone(9.0), "ring") is S.UNDEFINED
    assert label_zone(zone(12.0), "ring") is S.FREE_FLOW
    assert label_zone(zone(7.5), "ring") is S.CONGESTED


@pytest.mark.parametrize("spacing,ring,bottleneck", [
    (9.6, S.UNDEFINED, S.FREE_FLOW),   # 9.52 ≤ 9.6 < 9.86
    (8.3, S.UNDEFINED, S.CONGESTED),   # 8.16 < 8.3 ≤ 8.5
    (10.0, S.FREE_FLOW, S.FREE_FLOW),
    (8.0, S.CONGESTED, S.CONGESTED),
])
def test_ring_and_bottleneck_thresholds(spacing, ring, bottleneck):
    p = zone(spacing, spacing, spacing)
    assert label_zone(p, "ring") is ring
    assert label_zone(p, "bottleneck") is bottleneck


def test_only_spacings_matter():
    assert label_zone(zone(9.5, 8.5, 9.0, start=0.0), "ring") is label_zone(zone(9.5, 8.5, 9.0, start=731.2), "ring")


def test_vectorised_labels_match_one_by_one():
    rng = np.random.default_rng(0)
    rows, expected = [], []
    for _ in range(300):
        k = rng.integers(0, 7)
        p = zone(*rng.uniform(6.0, 14.0, k), start=0.0)
        expected.append(label_zone(p, "bottleneck"))
        rows.append(np.pad(p, (0, 10 - len(p)), constant_values=np.nan))
    out = label_zones(np.array(rows), "bottleneck")
    assert out.tolist() == [int(e) for e in expected]
    assert len(set(out.tolist())) == 6  # the random zones cover every class


@pytest.mark.parametrize("positions,env,field", [
    ([0.0, 10.0, 5.0], "ring", "positions_m"),
    ([], "ring", "positions_m"),
    ([0.0, np.nan], "ring", "positions_m"),
    ([0.0, 10.0], "highway", "env"),
])
def test_bad_input_names_the_field(positions, env, field):
    with pytest.raises(ValueError, match=field):
        label_zone(positions, env)


def test_stage_order_is_the_documented_one_hot_order():
    assert [s.name for s in sorted(S)] == ["LEAVING", "FORMING", "FREE_FLOW", "CONGESTED", "UNDEFINED", "NO_VEHICLE"]

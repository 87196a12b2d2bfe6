"""I-24 MOTION pipeline (docs/method.md §2.3): reader, lanes, leaders, the filter rules, events, the fit.

Fixtures are generated from known events (endurl.realworld.synthetic), so the fit can be checked
against what was put in; malformed input must fail naming file, trajectory and field. The fixture
here has noise-free positions, read with a short smoothing window (``NOISE_FREE``) that resolves
every event exactly; the default 1-s window, meant for noisy positions, is tested on a noisy
fixture in tests/test_realworld_noise.py. No SUMO here except the one integration test at the end.
"""
import gzip
import json
import re

import numpy as np
import pandas as pd
import pytest
from conftest import run_job

from endurl.drivers.perturbation import PerturbationProfile
from endurl.realworld import (
    AccelHistogram,
    FilterConfig,
    TrajectoryFormatError,
    car_following_data,
    fit_profile,
    iter_documents,
    read_trajectories,
    share_within,
)
from endurl.realworld.carfollowing import (
    car_following_mask,
    has_leader,
    headway_short,
    match_leaders,
    not_slow,
    same_lane_long_enough,
    time_with_leader_s,
)
from endurl.realworld.events import segment_events
from endurl.realworld.i24 import FEET_M
from endurl.realworld.kinematics import lane_index, smoothed_speed_accel
from endurl.realworld.synthetic import events_table, synthetic_i24, write_i24_json

TRUTH = PerturbationProfile(a_lo=-2.6, a_hi=2.2, exclusion_band=0.5, T_min=0.3, T_max=2.0)
# exact positions: a 0.2-s window resolves TRUTH's 0.3-s events (whose width at half the peak can be
# 7 samples, 0.28 s, hence the shorter minimum duration)
NOISE_FREE = FilterConfig(smoothing_s=0.2, min_event_s=0.1)


def _doc(i=0, n=200, **over):
    t = 1_669_000_000 + np.arange(n) / 25
    d = {"_id": {"$oid": f"traj{i}"}, "timestamp": t.tolist(), "x_position": (t - t[0]).tolist(),
         "y_position": [6.0] * n, "direction": 1, "length": 15.0, "coarse_vehicle_class": 1}
    d.update(over)
    return {k: v for k, v in d.items() if v is not None}


@pytest.fixture(scope="module")
def fixture_file(tmp_path_factory):
    docs, events = synthetic_i24(TRUTH, seed=0)
    path = write_i24_json(docs, tmp_path_factory.mktemp("i24") / "trajectories.json")
    return path, docs, events_table(events)


@pytest.fixture(scope="module")
def fixture_data(fixture_file):
    return car_following_data(fixture_file[0], NOISE_FREE)


# -- reader ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("layout", ["array", "lines", "gz"])
@pytest.mark.parametrize("chunk", [5, 333, 1 << 20])
def test_reader_streams_arrays_and_lines_in_any_chunking(tmp_path, layout, chunk):
    docs = [_doc(i, n=30 + i) for i in range(12)]
    path = tmp_path / "t.json"
    if layout == "gz":
        path = tmp_path / "t.json.gz"
        with gzip.open(path, "wt") as f:
            json.dump(docs, f, indent=1)
    else:
        write_i24_json(docs, path, layout)
    assert list(iter_documents(path, chunk_chars=chunk)) == docs
    trajs = list(read_trajectories(path, chunk_chars=chunk))
    assert [t.id for t in trajs] == [f"traj{i}" for i in range(12)]
    assert trajs[3].x_m[1] == pytest.approx(0.04 * FEET_M) and trajs[3].y_m[0] == pytest.approx(6 * FEET_M)
    assert trajs[3].length_m == pytest.approx(15 * FEET_M) and trajs[3].vehicle_class == 1


def test_reader_is_lazy(tmp_path):
    """The first document comes out before the (broken) rest of the file is read."""
    path = tmp_path / "big.json"
    path.write_text("[" + json.dumps(_doc()) + ", " + "x" * 3_000_000)
    docs = iter_documents(path, chunk_chars=4096)
    assert next(docs)["_id"] == {"$oid": "traj0"}
    with pytest.raises(TrajectoryFormatError, match="not valid JSON at line 1"):
        next(docs)


def test_reader_names_documents_without_id_by_position(tmp_path):
    path = write_i24_json([_doc(0, _id=None), _doc(1, _id="plain")], tmp_path / "t.json", "lines")
    assert [t.id for t in read_trajectories(path)] == ["#0", "plain"]


def test_direction_minus_one_drives_towards_smaller_x(tmp_path):
    path = write_i24_json([_doc(x_position=(-np.arange(200) * 0.8).tolist(), direction=-1)], tmp_path / "w.json")
    (traj,) = read_trajectories(path)
    assert (np.diff(traj.s_m) > 0).all()


@pytest.mark.parametrize("text,where", [
    ("this is not json", "line 1, column 1"),
    ('[{"timestamp": [1, 2]}, ', "the array is not closed"),
    ('[{"timestamp": [1, 2]} {"a": 1}]', "expected ',' or ']'"),
    ('{"a": 1}\n{"a": 2,\n  "b": nope}\n', "line 3, column 8"),
    ('[{"a": 1}] trailing', "after the end of the array"),
])
def test_not_json_names_the_file_and_position(tmp_path, text, where):
    path = tmp_path / "bad.json"
    path.write_text(text)
    with pytest.raises(TrajectoryFormatError) as err:
        list(iter_documents(path, chunk_chars=7))
    assert str(err.value).startswith(f"{path}: not valid JSON") and where in str(err.value)


@pytest.mark.parametrize("over,field,detail", [
    ({"timestamp": None}, "timestamp", "missing"),
    ({"x_position": None}, "x_position", "missing"),
    ({"y_position": None}, "y_position", "missing"),
    ({"direction": None}, "direction", "missing"),
    ({"x_position": list(range(199))}, "x_position", "has 199 samples but timestamp has 200"),
    ({"y_position": [6.0] * 201}, "y_position", "has 201 samples but timestamp has 200"),
    ({"timestamp": [1.0, 2.0, 2.0] + list(range(3, 200))}, "timestamp", "not strictly increasing at sample 2"),
    ({"x_position": ["a"] * 200}, "x_position", "must be an array of numbers"),
    ({"y_position": 6.0}, "y_position", "must be an array of numbers"),
    ({"direction": 0}, "direction", "must be 1 or -1"),
    ({"length": -3}, "length", "must be a positive number"),
])
def test_malformed_trajectories_name_file_trajectory_and_field(tmp_path, over, field, detail):
    path = write_i24_json([_doc(0), _doc(1, **over)], tmp_path / "t.json")
    with pytest.raises(TrajectoryFormatError) as err:
        list(read_trajectories(path))
    msg = str(err.value)
    assert msg.startswith(f"{path}: trajectory 'traj1' (document 1): {field}: "), msg
    assert detail in msg


def test_a_document_that_is_not_an_object(tmp_path):
    path = tmp_path / "t.json"
    path.write_text("[1, 2]")
    with pytest.raises(TrajectoryFormatError, match="document 0: must be a JSON object"):
        list(read_trajectories(path))


def test_missing_file_is_a_clear_error(tmp_path):
    with pytest.raises(TrajectoryFormatError, match="cannot read the file"):
        list(read_trajectories(tmp_path / "nope.json"))


def test_file_without_car_following_samples(tmp_path):
    # two cars in different lanes: neither has a leader
    path = write_i24_json([_doc(0), _doc(1, y_position=[20.0] * 200)], tmp_path / "lonely.json")
    with pytest.raises(TrajectoryFormatError) as err:
        car_following_data(path)
    assert str(err.value).startswith(f"{path}: no car-following samples")
    assert "has_leader 400" in str(err.value)


# -- kinematics and lanes: worked answers --------------------------------------------------------------
def test_savgol_speeds_and_accelerations_are_exact_on_constant_acceleration():
    t = np.arange(100) / 25
    speed, accel = smoothed_speed_accel(10 * t + 0.5 * 1.5 * t**2, 25.0, 0.2)
    assert np.allclose(speed, 10 + 1.5 * t) and np.allclose(accel, 1.5)


def test_lanes_are_bands_of_y():
    w = 12 * FEET_M
    assert lane_index(np.array([0.1, 11.9, 12.1, 30.0, -0.5]) * FEET_M, w).tolist() == [0, 0, 1, 2, -1]


# -- leaders ----------------------------------------------------------------------------------------
def test_match_leaders_nearest_ahead_same_instant_direction_and_lane():
    #            a    b    c    d    e    f (f: same place as c, one step later)
    k = np.array([0, 0, 0, 0, 0, 1])
    direction = np.array([1, 1, 1, 1, -1, 1])
    lane = np.array([0, 0, 0, 1, 0, 0])
    s = np.array([10.0, 50.0, 30.0, 40.0, 35.0, 30.0])
    veh = np.array([0, 1, 2, 3, 4, 5])
    leader, headway = match_leaders(k, direction, lane, s, veh)
    assert leader.tolist() == [2, -1, 1, -1, -1, -1]
    assert headway[0] == 20.0 and headway[2] == 20.0 and np.isinf(headway[[1, 3, 4, 5]]).all()


def test_time_with_leader_restarts_on_a_new_leader_a_lane_change_or_a_gap():
    veh = np.array([0, 0, 0, 0, 0, 0, 0, 1, 1])
    k = np.array([0, 1, 2, 3, 4, 6, 7, 7, 8])
    leader = np.array([5, 5, 5, 6, 6, 6, 6, 5, 5])
    lane = np.array([0, 0, 0, 0, 1, 1, 1, 0, 0])
    t = time_with_leader_s(veh, k, leader, lane, sample_hz=10.0)
    assert t.tolist() == pytest.approx([0.0, 0.1, 0.2, 0.0, 0.0, 0.0, 0.1, 0.0, 0.1])


# -- the four rules, each on its own ----------------------------------------------------------------------
def test_rule_has_leader():
    assert has_leader(np.array([3, -1, 0])).tolist() == [True, False, True]


def test_rule_same_lane_for_five_seconds():
    assert same_lane_long_enough(np.array([0.0, 4.96, 5.0, 12.0])).tolist() == [False, False, True, True]
    assert same_lane_long_enough(np.array([2.0]), min_s=1.0).tolist() == [True]


def test_rule_not_slow_is_ten_percent_of_the_limit():
    assert not_slow(np.array([0.0, 3.0, 3.1, 3.2, 25.0])).tolist() == [False, False, False, True, True]
    assert not_slow(np.array([1.5]), speed_limit_mps=10.0).tolist() == [True]


def test_rule_headway_below_124_m():
    assert headway_short(np.array([5.0, 123.9, 124.0, np.inf])).tolist() == [True, True, False, False]
    assert FilterConfig().max_headway_m == pytest.approx(124.0)


def test_filter_keeps_only_samples_passing_all_rules():
    frame = pd.DataFrame({"leader": [1, -1, 1, 1, 1], "time_with_leader_s": [6.0, 6.0, 1.0, 6.0, 6.0],
                          "speed": [20.0, 20.0, 20.0, 2.0, 20.0], "headway_m": [30.0, np.inf, 30.0, 30.0, 200.0]})
    keep, rules = car_following_mask(frame, FilterConfig())
    assert keep.tolist() == [True, False, False, False, False]
    assert {r: m.tolist() for r, m in rules.items()} == {
        "has_leader": [True, False, True, True, True], "same_lane_long_enough": [True, True, False, True, True],
        "not_slow": [True, True, True, False, True], "headway_short": [True, False, True, True, False]}


def test_filter_config_rejects_impossible_values():
    with pytest.raises(ValueError, match="block_s"):
        FilterConfig(block_s=2.0)
    with pytest.raises(ValueError, match="speed_limit_mps"):
        FilterConfig(speed_limit_mps=0)


# -- events -----------------------------------------------------------------------------------------
def test_segment_events_worked_example():
    #   stretch 1 (vehicle 0, k 0..11)                                      | vehicle 1, k 0..5
    a = [0.0, 1.0, 1.2, 0.9, 0.2, -0.8, -1.6, 0.0, 0.7, 0.0, 2.0, 2.0] + [0.0, -3.0, -2.0, 0.0, 1.0, 1.0]
    veh = [0] * 12 + [1] * 6
    k = list(range(12)) + list(range(6))
    ev = segment_events(np.array(veh), np.array(k), np.array(a), 0.5, sample_hz=10.0)
    # the last run of vehicle 0 (k 10-11) and of vehicle 1 (k 4-5) touch the stretch's end: censored
    assert ev["vehicle"].tolist() == [0, 0, 0, 1]
    assert ev["start_k"].tolist() == [1, 5, 8, 1]
    assert ev["samples"].tolist() == [3, 2, 1, 2]
    assert ev["duration_s"].tolist() == pytest.approx([0.3, 0.2, 0.1, 0.2])
    assert ev["intensity_mps2"].tolist() == pytest.approx([1.2, -1.6, 0.7, -3.0])  # the peak
    assert ev["mean_mps2"].tolist() == pytest.approx([31 / 30, -1.2, 0.7, -2.5])


def test_a_gap_in_time_splits_a_run():
    ev = segment_events(np.zeros(8, int), np.array([0, 1, 2, 3, 5, 6, 7, 8]),
                        np.array([0, 1.0, 1, 1, 1, 1, 1, 0]), 0.5, 10.0)
    assert len(ev) == 0  # both halves touch the gap


# -- histogram --------------------------------------------------------------------------------------
def test_histogram_streams_and_counts_shares_exactly():
    a = np.array([-3.0, -0.5, -0.2, 0.0, 0.4999, 0.5, 0.51, 2.5, 9.0])
    h = AccelHistogram()
    h.add(a[:4])
    h.add(a[4:])
    assert h.n == 9 and h.share_within == pytest.approx(5 / 9) == share_within(a)
    assert h.share_beyond_2 == pytest.approx(3 / 9) and (h.lo, h.hi) == (-3.0, 9.0)
    assert h.counts.sum() == 9 and np.array_equal(h.counts, AccelHistogram.of(a).counts)
    assert np.sum(h.density() * np.diff(h.edges)) == pytest.approx(1.0)


# -- the fit recovers what was put in ------------------------------------------------------
def test_filter_drops_every_non_following_vehicle(fixture_data):
    kept = fixture_data.kept_by_vehicle()
    for vid in ["alone", "slow", "slow_leader", "far", "far_leader", "L0V0", "L1V0"]:
        assert kept[vid] == 0, vid
    # followers: everything but their first 5 s (7500 samples in 300 s at 25 Hz)
    assert all(7350 <= kept[f"L{lane}V{i}"] <= 7376 for lane in (0, 1) for i in range(1, 6))
    # the lane changer: only from 5 s after it crossed into the platoon's lane at 150 s
    assert 3600 <= kept["lane_changer"] <= 3626


def test_every_inserted_event_is_found_once(fixture_file, fixture_data):
    truth = fixture_file[2]
    truth = truth[truth.following]
    found = fixture_data.events.assign(vehicle_id=lambda d: [fixture_data.vehicle_ids[c] for c in d.vehicle])
    assert found.groupby("vehicle_id").size().to_dict() == truth.groupby("vehicle_id").size().to_dict()
    found = found.assign(start_s=found.start_k / 25).sort_values("start_s")
    m = pd.merge_asof(found, truth.assign(t0=truth.start_s).sort_values("start_s"), on="start_s", by="vehicle_id",
                      direction="nearest", suffixes=("", "_true"))
    assert (m.start_s - m.t0).abs().max() < 0.2
    assert (m.intensity_mps2 - m.accel_mps2).abs().max() < 0.05
    assert (m.duration_s - m.duration_s_true).abs().median() < 0.1


def test_fit_recovers_the_profile(fixture_file, fixture_data):
    fitted = fit_profile(fixture_data)
    assert abs(fitted.T_min - TRUTH.T_min) <= 0.2 and abs(fitted.T_max - TRUTH.T_max) <= 0.2
    assert abs(fitted.a_lo - TRUTH.a_lo) <= 0.3 and abs(fitted.a_hi - TRUTH.a_hi) <= 0.3
    assert fitted.exclusion_band == 0.5
    assert (fitted.network_scale, fitted.vehicles_per_event) == (1, 1)
    # frequency: the true rate per 6 minutes of one vehicle's car-following time (10 followers
    # for 295 s each, the lane changer for 145 s without events)
    truth = fixture_file[2]
    rate = truth.following.sum() / ((10 * 295 + 145) / 360)
    assert fitted.frequency_lo <= rate <= fitted.frequency_hi
    assert fit_profile(fixture_data, network="bottleneck").network_scale == 3


def test_fit_recovers_another_profile_from_a_file_per_line(tmp_path):
    truth = PerturbationProfile(a_lo=-1.8, a_hi=2.9, exclusion_band=0.5, T_min=0.6, T_max=2.4)
    docs, _ = synthetic_i24(truth, n_lanes=1, vehicles_per_lane=5, duration_s=240, direction=-1, seed=3)
    fitted = fit_profile(car_following_data(write_i24_json(docs, tmp_path / "t.jsonl", "lines")))
    assert abs(fitted.T_min - 0.6) <= 0.2 and abs(fitted.T_max - 2.4) <= 0.2
    assert abs(fitted.a_lo + 1.8) <= 0.3 and abs(fitted.a_hi - 2.9) <= 0.3


def test_blocks_and_spills_do_not_change_the_result(fixture_file, fixture_data):
    small = car_following_data(fixture_file[0], NOISE_FREE.model_copy(update={"block_s": 20.0}), flush_rows=30_000)
    assert small.n_kept == fixture_data.n_kept
    assert small.dropped_by_rule == fixture_data.dropped_by_rule
    assert np.array_equal(small.accel.counts, fixture_data.accel.counts)
    cols = ["vehicle", "start_k", "samples", "intensity_mps2"]
    a = small.events.sort_values(["vehicle", "start_k"])[cols].reset_index(drop=True)
    b = fixture_data.events.sort_values(["vehicle", "start_k"])[cols].reset_index(drop=True)
    pd.testing.assert_frame_equal(a, b)


def test_too_few_events_to_fit(tmp_path):
    # two cars following at constant speed: car-following samples, but no event
    x = np.arange(400) * 0.04 * 60.0  # 60 ft/s
    path = write_i24_json([_doc(0, n=400, x_position=x.tolist()), _doc(1, n=400, x_position=(x + 100).tolist())],
                          tmp_path / "calm.json")
    data = car_following_data(path)
    assert data.n_kept > 0
    with pytest.raises(TrajectoryFormatError, match="only 0 perturbation events"):
        fit_profile(data)


# -- the job ------------------------------------------------------------------------------------------
@pytest.fixture
def idm_table(tmp_path):
    rng = np.random.default_rng(0)
    n = 5000
    df = pd.DataFrame({"step": np.repeat(np.arange(250), 20), "kind": np.tile(["hv"] * 19 + ["rv"], 250),
                       "accel_mps2": rng.normal(0, 0.6, n)})
    path = tmp_path / "trajectory.parquet"
    df.to_parquet(path)
    return path, df


def test_fit_profile_job(tmp_path, fixture_file, idm_table):
    path, df = idm_table
    out, fig = tmp_path / "p" / "profile.yaml", tmp_path / "p" / "accel.png"
    res = run_job("jobs/fit_profile.py", str(fixture_file[0]), "--out", str(out), "--figure", str(fig),
                  "--idm-trajectory", str(path), "--idm-window-steps", "200", "--smoothing", "0.2")
    assert res.returncode == 0, res.stderr
    profile = PerturbationProfile.from_yaml(out)
    assert abs(profile.T_min - TRUTH.T_min) <= 0.2 and abs(profile.a_hi - TRUTH.a_hi) <= 0.3
    assert out.read_text().startswith("# perturbation profile fitted from trajectories.json")
    assert fig.stat().st_size > 20_000
    idm = df[(df.step >= 50) & (df.kind == "hv")].accel_mps2
    m = re.search(r"share inside ±0.5 m/s²: real ([\d.]+)% \(n = ([\d,]+)\), IDM ([\d.]+)% \(n = ([\d,]+)\)", res.stdout)
    assert m, res.stdout
    assert float(m.group(3)) == pytest.approx(100 * share_within(idm), abs=0.05)
    assert int(m.group(4).replace(",", "")) == len(idm) == 200 * 19
    assert 60 < float(m.group(1)) < 90  # the fixture cruises between its events


@pytest.mark.parametrize("make,field", [
    (lambda d: d / "missing.json", "trajectories: no such file"),
    (lambda d: (d / "bad.json").write_text("nope") and d / "bad.json", "not valid JSON"),
    (lambda d: write_i24_json([_doc(0, timestamp=None)], d / "nots.json"), "timestamp: missing"),
])
def test_fit_profile_job_bad_input_is_one_line(tmp_path, idm_table, make, field):
    src = make(tmp_path)
    res = run_job("jobs/fit_profile.py", str(src), "--out", str(tmp_path / "p.yaml"), "--figure", str(tmp_path / "a.png"),
                  "--idm-trajectory", str(idm_table[0]))
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and field in lines[0], res.stderr
    assert not (tmp_path / "p.yaml").exists()


@pytest.mark.integration
def test_fit_profile_job_simulates_the_idm_ring_without_a_table(tmp_path, fixture_file):
    out, fig = tmp_path / "profile.yaml", tmp_path / "accel.png"
    res = run_job("jobs/fit_profile.py", str(fixture_file[0]), "--out", str(out), "--figure", str(fig),
                  "--smoothing", "0.2")
    assert res.returncode == 0, res.stderr
    m = re.search(r"IDM ([\d.]+)% \(n = 79,200\)", res.stdout)  # 22 HVs × 3600 steps
    assert m, res.stdout
    assert 30 < float(m.group(1)) < 70  # stop-and-go waves: much lower than smooth car-following (docs/method.md §2.2)

"""Windowing, balancing and synthetic No-vehicle samples of docs/method.md §4 (pure, no SUMO)."""
import numpy as np
import pandas as pd
import pytest

from endurl.csc.dataset import (
    OBS_COLUMNS,
    add_future_labels,
    balance_samples,
    read_samples,
    samples_frame,
    synthetic_no_vehicle,
    write_samples,
)
from endurl.csc.labels import CongestionStage as S
from endurl.csc.observation import observation_labels


def frame(run_id, steps, vehicles, label):
    rows = [{"run_id": run_id, "vehicle_id": v, "step": k, "label": label(k, v)} for k in steps for v in vehicles]
    return pd.DataFrame(rows)


def test_window_never_crosses_a_run_boundary():
    # run A: steps 0..19, run B continues the step count (20..39) with the same vehicle ids;
    # A's step 15 must not be paired with B's step 25.
    a = frame("A", range(20), ["v1", "v2"], lambda k, v: 1)
    b = frame("B", range(20, 40), ["v1", "v2"], lambda k, v: 2)
    out = add_future_labels(pd.concat([a, b], ignore_index=True), horizon=10)
    got_a = out[out.run_id == "A"]
    assert sorted(got_a.step.unique()) == list(range(10))  # steps 10..19 have no future in A
    assert (got_a.label_future == 1).all()
    got_b = out[out.run_id == "B"]
    assert sorted(got_b.step.unique()) == list(range(20, 30)) and (got_b.label_future == 2).all()


def test_window_pairs_the_same_vehicle_exactly_ten_steps_later():
    # labels encode (step, vehicle) so the pairing can be read back; v2 leaves after step 12
    df = frame("A", range(30), ["v1", "v2"], lambda k, v: (k % 5) + (0 if v == "v1" else 10))
    df = df[~((df.vehicle_id == "v2") & (df.step > 12))]
    out = add_future_labels(df, horizon=10).set_index(["vehicle_id", "step"])
    assert out.loc[("v1", 3), "label_future"] == (13 % 5)
    assert out.loc[("v2", 2), "label_future"] == 10 + (12 % 5)
    assert ("v2", 3) not in out.index  # its t+10 is after it left: no sample
    assert len(out.loc["v1"]) == 20


def test_samples_frame_labels_observations_and_windows():
    # one observer, zones from positions: steps 0..14 congested (7 m), 15.. free flow (12 m)
    def obs_for(sp):
        o = np.full(20, -1.0, np.float32)
        o[0:2] = [0.0, 0.5]
        for j in range(1, 4):
            o[2 * j:2 * j + 2] = [j * sp / 50, 0.5]
        return o
    chunks = [(k, np.array([0]), obs_for(7.0 if k < 15 else 12.0)[None, :]) for k in range(25)]
    df = samples_frame(chunks, ["hv_00"], "ring", 100.0, 3, "ring-100-s3", horizon=10)
    assert len(df) == 15 and df.step.tolist() == list(range(15))
    assert (df.label[df.step < 15] == S.CONGESTED).all()
    assert (df.label_future[df.step < 5] == S.CONGESTED).all()
    assert (df.label_future[df.step >= 5] == S.FREE_FLOW).all()
    assert set(df.run_id) == {"ring-100-s3"} and set(df.seed) == {3}


def _groups_frame(counts, rng):
    """Samples with given (label, label_future) counts and distinguishable observations."""
    rows = []
    for (lab, fut), n in counts.items():
        for _ in range(n):
            rows.append({"label": lab, "label_future": fut})
    df = pd.DataFrame(rows)
    obs = rng.uniform(0, 1, (len(df), 20)).astype(np.float32)
    return pd.concat([df, pd.DataFrame(obs, columns=OBS_COLUMNS)], axis=1)


def test_balancing_halves_transitions_and_equalises_classes():
    rng = np.random.default_rng(0)
    counts = {(c, c): 500 + 100 * c for c in range(5)}              # steady samples of the 5 real stages
    counts.update({((c + 1) % 5, c): 40 + 10 * c for c in range(5)})  # transitions into each stage
    counts[(S.NO_VEHICLE, S.FREE_FLOW)] = 30                          # empty zone → vehicle: dropped
    counts[(S.NO_VEHICLE, S.NO_VEHICLE)] = 20
    b = balance_samples(_groups_frame(counts, rng), "ring", rng)
    assert b.info["dropped_from_no_vehicle"] == 30
    assert b.info["per_group"] == 20  # the smallest group: steady No vehicle
    for c in range(5):
        assert ((b.y == c) & b.transition).sum() == 20
        assert ((b.y == c) & ~b.transition).sum() == 20
    nv = b.y == S.NO_VEHICLE
    assert nv.sum() == 40 and b.synthetic.sum() == 20 and not b.synthetic[~nv].any()  # 20 real + 20 synthetic
    assert b.info["synthetic_no_vehicle"] == 20
    assert b.class_counts() == {k: 40 for k in ("leaving", "forming", "free_flow", "congested", "undefined", "no_vehicle")}


def test_balancing_cap_and_ring_without_empty_zones():
    rng = np.random.default_rng(1)
    counts = {(c, c): 300 for c in range(5)}
    counts.update({((c + 2) % 5, c): 200 for c in range(5)})
    b = balance_samples(_groups_frame(counts, rng), "ring", rng, max_per_group=50)
    assert b.info["per_group"] == 50
    assert (b.y == S.NO_VEHICLE).sum() == 100 and b.synthetic.sum() == 100  # all synthetic on the ring
    # picked real rows are distinct samples (no duplicates from sampling with replacement)
    real = b.X[~b.synthetic]
    assert len(np.unique(real, axis=0)) == len(real)


def test_synthetic_no_vehicle_rows():
    rng = np.random.default_rng(2)
    s = synthetic_no_vehicle(200, rng, speed_limit_mps=17.0)
    assert s.shape == (200, 20) and (s[:, 2:] == -1).all()
    assert (0 <= s[:, 0]).all() and (s[:, 0] < 1).all() and (0 <= s[:, 1]).all() and (s[:, 1] <= 1.7).all()
    assert (observation_labels(s, "bottleneck") == S.NO_VEHICLE).all()


def test_parquet_round_trip(tmp_path):
    chunks = [(k, np.array([0, 1]), np.full((2, 20), -1, np.float32)) for k in range(15)]
    df = samples_frame(chunks, ["a", "b"], "bottleneck", 3600.0, 0, "bottleneck-3600-s0")
    path = write_samples(df, tmp_path / "x" / "run.parquet")
    pd.testing.assert_frame_equal(read_samples([path]), df)
    assert [p.name for p in (tmp_path / "x").iterdir()] == ["run.parquet"]  # no temporary left over


def test_bad_input():
    with pytest.raises(ValueError, match="horizon"):
        add_future_labels(frame("A", range(3), ["v"], lambda k, v: 0), horizon=0)
    with pytest.raises(ValueError, match="env"):
        balance_samples(pd.DataFrame({"label": [0], "label_future": [0]}), "highway", np.random.default_rng(0))

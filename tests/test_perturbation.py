"""Perturbation profile, sampler and perturber (docs/method.md §2.2): pure logic, no SUMO.

The sampler tests are goodness-of-fit tests over many seeded draws: a broken
range, a wrong mode or a wrong rounding makes the p-value collapse far below the 1e-3 bar.
"""
from types import SimpleNamespace

import numpy as np
import pytest
from scipy import stats

from endurl.drivers.perturbation import (
    FREQUENCY_WINDOW_S,
    PerturbationProfile,
    Perturber,
    StepOverride,
    duration_mode_s,
    duration_steps,
    sample_durations_s,
    sample_events,
    sample_intensities,
)
from endurl.sim.session import HV, RV, VehicleState

P_MIN = 1e-3


# -- profile ---------------------------------------------------------------------------------------
def test_defaults_are_the_spec_numbers():
    p = PerturbationProfile()
    assert (p.a_lo, p.a_hi, p.exclusion_band, p.T_min, p.T_max) == (-3.0, 3.0, 0.0, 0.1, 2.5)
    assert (p.frequency_lo, p.frequency_hi) == (10, 30)
    assert p.abs_intensity_range == (0.0, 3.0)  # the paper's A_lo = 0, A_hi = 3


@pytest.mark.parametrize("network,scale,per_event", [("ring", 1, 1), ("bottleneck", 3, 4)])
def test_for_network(network, scale, per_event):
    p = PerturbationProfile.for_network(network)
    assert (p.network_scale, p.vehicles_per_event) == (scale, per_event)
    assert (p.T_min, p.T_max, p.a_lo, p.a_hi) == (0.1, 2.5, -3.0, 3.0)


def test_for_network_rejects_unknown_network():
    with pytest.raises(ValueError, match="^network: unknown network 'highway'"):
        PerturbationProfile.for_network("highway")


def test_yaml_round_trip(tmp_path):
    p = PerturbationProfile(a_lo=-2.0, a_hi=2.5, exclusion_band=0.5, T_min=0.3, T_max=1.9,
                            frequency_lo=5, frequency_hi=12, network_scale=3, vehicles_per_event=4)
    path = p.to_yaml(tmp_path / "sub" / "p.yaml", comment="fitted from x.json\n42 events")
    text = path.read_text()
    assert text.startswith("# fitted from x.json\n# 42 events\n")
    assert PerturbationProfile.from_yaml(path) == p


@pytest.mark.parametrize("content,field", [
    ("T_min: 3.0\nT_max: 2.0\n", "T_min"),
    ("a_lo: 1.0\na_hi: 1.0\n", "a_lo"),
    ("a_lo: 2.0\na_hi: -2.0\n", "a_lo"),
    ("a_lo: -1.0\na_hi: 1.0\nexclusion_band: 1.0\n", "exclusion_band"),
    ("frequency_lo: 31\n", "frequency_lo"),
    ("T_min: -0.1\n", "T_min"),
    ("network_scale: 0\n", "network_scale"),
    ("vehicles_per_event: 0\n", "vehicles_per_event"),
    ("T_max: .nan\n", "T_max"),
    ("T_mni: 0.2\n", "T_mni"),
    ("T_min: fast\n", "T_min"),
])
def test_impossible_profile_files_are_rejected_naming_the_field(tmp_path, content, field):
    path = tmp_path / "bad.yaml"
    path.write_text(content)
    with pytest.raises(ValueError) as err:
        PerturbationProfile.from_yaml(path)
    assert str(err.value).startswith(f"profile {path}: {field}:"), str(err.value)


def test_profile_file_must_be_a_yaml_mapping(tmp_path):
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(ValueError, match="must be a mapping"):
        PerturbationProfile.from_yaml(tmp_path / "list.yaml")
    (tmp_path / "broken.yaml").write_text("a_lo: [1, 2\n")
    with pytest.raises(ValueError, match="not valid YAML"):
        PerturbationProfile.from_yaml(tmp_path / "broken.yaml")
    with pytest.raises(ValueError, match="cannot read"):
        PerturbationProfile.from_yaml(tmp_path / "missing.yaml")


def test_yaml_is_loaded_safely(tmp_path):
    (tmp_path / "evil.yaml").write_text("T_min: !!python/object/apply:os.system ['true']\n")
    with pytest.raises(ValueError, match="not valid YAML"):
        PerturbationProfile.from_yaml(tmp_path / "evil.yaml")


# -- the mode and the rounding: worked answers ----------------------------------------------------
def test_duration_mode_is_linear_in_abs_intensity():
    p = PerturbationProfile()
    # T̂ = 0.1 + |A|/3 · 2.4
    assert duration_mode_s(p, 0.0) == pytest.approx(0.1)
    assert duration_mode_s(p, 1.5) == pytest.approx(1.3)
    assert duration_mode_s(p, -1.5) == pytest.approx(1.3)
    assert duration_mode_s(p, -3.0) == pytest.approx(2.5)
    q = PerturbationProfile(a_lo=-2.0, a_hi=4.0, exclusion_band=1.0, T_min=0.5, T_max=2.0)
    # |A| mapped from [1, 4]: |A| = 2 → 0.5 + 1/3 · 1.5 = 1.0
    assert duration_mode_s(q, -2.0) == pytest.approx(1.0)


def test_duration_steps_round_and_keep_at_least_one():
    assert duration_steps(np.array([0.01, 0.14, 0.15000001, 2.5]), 0.1).tolist() == [1, 1, 2, 25]
    assert duration_steps(np.array([0.1, 0.74, 0.76]), 0.5).tolist() == [1, 1, 2]


# -- sampler statistics over many draws ----------------------------------------------
def _windows(profile, n, window_steps, dt, seed=0):
    rng = np.random.default_rng(seed)
    return [sample_events(profile, window_steps, dt, rng) for _ in range(n)]


@pytest.fixture(scope="module")
def ring_windows():
    return _windows(PerturbationProfile.for_network("ring"), 3000, 3600, 0.1)


def test_event_counts_are_uniform_on_10_to_30(ring_windows):
    counts = np.array([len(w) for w in ring_windows])
    assert counts.min() >= 10 and counts.max() <= 30
    observed = np.bincount(counts - 10, minlength=21)
    assert stats.chisquare(observed).pvalue > P_MIN


def test_bottleneck_counts_are_scaled_by_3():
    windows = _windows(PerturbationProfile.for_network("bottleneck"), 1500, 720, 0.5, seed=1)
    counts = np.array([len(w) for w in windows])
    assert (counts % 3 == 0).all() and counts.min() >= 30 and counts.max() <= 90
    assert stats.chisquare(np.bincount(counts // 3 - 10, minlength=21)).pvalue > P_MIN


def test_longer_windows_draw_per_six_minutes_and_scale_a_partial_part():
    p = PerturbationProfile(frequency_lo=20, frequency_hi=20)
    rng = np.random.default_rng(0)
    assert len(sample_events(p, 7200, 0.1, rng)) == 40
    assert len(sample_events(p, 5400, 0.1, rng)) == 30  # 20 + round(20 · 1800/3600)
    assert len(sample_events(p, 0, 0.1, rng)) == 0


def test_event_starts_are_spread_uniformly_over_the_window(ring_windows):
    starts = np.concatenate([[e.start_step for e in w] for w in ring_windows])
    assert starts.min() >= 0 and starts.max() < 3600
    assert stats.kstest(starts + 0.5, "uniform", args=(0, 3600)).pvalue > P_MIN


def test_intensities_are_uniform_on_the_range(ring_windows):
    a = np.concatenate([[e.accel_mps2 for e in w] for w in ring_windows])
    assert a.min() >= -3 and a.max() <= 3
    assert stats.kstest(a, "uniform", args=(-3, 6)).pvalue > P_MIN


def test_intensities_skip_the_exclusion_band():
    p = PerturbationProfile(a_lo=-2.0, a_hi=3.0, exclusion_band=0.5)
    a = sample_intensities(p, np.random.default_rng(3), 40_000)
    assert not ((a > -0.5) & (a < 0.5)).any() and a.min() >= -2 and a.max() <= 3

    def cdf(x):  # uniform on [-2, -0.5] ∪ [0.5, 3], total length 4
        x = np.asarray(x)
        return np.where(x < -0.5, (x + 2) / 4, np.where(x < 0.5, 1.5 / 4, (1.5 + x - 0.5) / 4)).clip(0, 1)

    assert stats.kstest(a, cdf).pvalue > P_MIN


def _triangle(profile, abs_a):
    c = (duration_mode_s(profile, abs_a) - profile.T_min) / (profile.T_max - profile.T_min)
    return stats.triang(c, loc=profile.T_min, scale=profile.T_max - profile.T_min)


def test_durations_given_intensity_are_the_triangle_with_the_stated_mode(ring_windows):
    p = PerturbationProfile()
    ev = [e for w in ring_windows for e in w]
    a = np.array([e.accel_mps2 for e in ev])
    d = np.array([e.duration_s for e in ev])
    steps = np.array([e.steps for e in ev])
    assert (d >= p.T_min).all() and (d <= p.T_max).all()
    assert (steps * 0.1 >= p.T_min - 1e-9).all() and (steps * 0.1 <= p.T_max + 1e-9).all()
    assert (steps == np.maximum(1, np.rint(d / 0.1))).all()
    # probability integral transform: F(d | |A|) is U(0, 1) when d | |A| ~ triangle(T_min, T̂, T_max)
    u = _triangle(p, np.abs(a)).cdf(d)
    assert stats.kstest(u, "uniform").pvalue > P_MIN
    # and the rounded steps, given |A| in three bands, follow the binned triangle (chi-square)
    for lo, hi in [(0.0, 0.6), (1.2, 1.8), (2.4, 3.0)]:
        sel = (np.abs(a) >= lo) & (np.abs(a) < hi)
        tri = _triangle(p, np.abs(a[sel])[:, None])
        k = np.arange(1, 26)
        expected = (tri.cdf((k + 0.5) * 0.1) - tri.cdf((k - 0.5) * 0.1)).sum(axis=0)
        observed = np.bincount(steps[sel], minlength=27)[1:26]
        keep = expected >= 5
        obs, exp = observed[keep], expected[keep] * observed[keep].sum() / expected[keep].sum()
        assert stats.chisquare(obs, exp).pvalue > P_MIN, (lo, hi)


def test_a_wrong_mode_would_be_caught():
    """The PIT test has power: durations drawn with the mode at T_max fail it."""
    p = PerturbationProfile()
    rng = np.random.default_rng(0)
    a = sample_intensities(p, rng, 5000)
    wrong = rng.triangular(p.T_min, p.T_max, p.T_max, a.size)
    assert stats.kstest(_triangle(p, np.abs(a)).cdf(wrong), "uniform").pvalue < 1e-6
    right = sample_durations_s(p, a, rng)
    assert stats.kstest(_triangle(p, np.abs(a)).cdf(right), "uniform").pvalue > P_MIN


def test_equal_t_min_and_t_max_gives_a_constant_duration():
    p = PerturbationProfile(T_min=1.0, T_max=1.0)
    ev = sample_events(p, 3600, 0.1, np.random.default_rng(0))
    assert {e.steps for e in ev} == {10}


def test_sampler_is_seeded():
    p = PerturbationProfile()
    one = sample_events(p, 3600, 0.1, np.random.default_rng(7))
    assert one == sample_events(p, 3600, 0.1, np.random.default_rng(7))
    assert one != sample_events(p, 3600, 0.1, np.random.default_rng(8))


@pytest.mark.parametrize("kwargs,field", [({"window_steps": -1}, "window_steps"), ({"dt": 0.0}, "dt")])
def test_sampler_rejects_bad_windows(kwargs, field):
    args = {"window_steps": 100, "dt": 0.1, **kwargs}
    with pytest.raises(ValueError, match=f"^{field}:"):
        sample_events(PerturbationProfile(), rng=np.random.default_rng(0), **args)


def test_frequency_window_is_six_minutes():
    assert FREQUENCY_WINDOW_S == 360.0


# -- the perturber ---------------------------------------------------------------------------------
def _state(kind, speed, leader, ids=None):
    n = len(kind)
    ids = ids or [f"v{i}" for i in range(n)]
    leader = np.asarray(leader, dtype=np.int64)
    return VehicleState(
        time_s=0.0, ids=ids, kind=np.asarray(kind, dtype=np.int8), x_m=np.arange(n, dtype=float),
        lane=np.zeros(n, dtype=np.int64), speed_mps=np.asarray(speed, dtype=float), accel_mps2=np.zeros(n),
        leader=leader, gap_m=np.where(leader >= 0, 10.0, np.inf), follower=np.full(n, -1),
        follower_gap_m=np.full(n, np.inf), fuel_mg_per_s=np.zeros(n), index={v: i for i, v in enumerate(ids)},
    )


def _run(perturber, scenario, steps):
    return [perturber(k, scenario) for k in range(steps)]


def _ring(n=22, n_rv=0):
    kind = [RV] * n_rv + [HV] * (n - n_rv)
    return SimpleNamespace(state=_state(kind, [4.0] * n, [(i + 1) % n for i in range(n)]), is_ring=True)


def test_perturber_applies_each_event_for_its_steps_inside_the_window():
    scen = _ring()
    pert = Perturber(PerturbationProfile.for_network("ring"), window_start_step=500, window_steps=3600, dt=0.1, seed=4)
    out = _run(pert, scen, 4500)
    assert all(o is None for o in out[:500]) and all(o is None for o in out[4100:])
    assert len(pert.applied) == len(pert.events) and 10 <= len(pert.events) <= 30 and not pert.skipped
    expected = {}
    for rec in pert.applied:
        ev = pert.events[rec["event"]]
        assert rec["start_step"] == 500 + ev.start_step and rec["accel"] == ev.accel_mps2
        assert rec["steps"] == min(ev.steps, 4100 - rec["start_step"])
        for k in range(rec["start_step"], rec["start_step"] + rec["steps"]):
            assert (rec["vehicle_id"], k) not in expected  # one event at a time per vehicle
            expected[(rec["vehicle_id"], k)] = rec["accel"]
    got = {}
    for k, o in enumerate(out):
        if o is not None:
            assert isinstance(o, StepOverride)
            got.update({(v, k): a for v, a in zip(o.vehicle_ids, o.accel_mps2.tolist())})
    assert got == expected


def test_perturber_is_seeded():
    runs = []
    for seed in (1, 1, 2):
        pert = Perturber(PerturbationProfile(), 0, 3600, 0.1, seed)
        _run(pert, _ring(), 3600)
        runs.append(pert.applied)
    assert runs[0] == runs[1] and runs[0] != runs[2]


def test_ring_events_never_touch_rvs():
    pert = Perturber(PerturbationProfile(frequency_lo=30, frequency_hi=30), 0, 36_000, 0.1, 0)
    _run(pert, _ring(n_rv=9), 36_000)
    chosen = {r["vehicle_id"] for r in pert.applied}
    assert chosen and chosen <= {f"v{i}" for i in range(9, 22)}
    assert len(chosen) == 13  # every HV gets its turn over 300 events


def test_bottleneck_events_pick_four_fast_hvs_with_a_leader():
    # v0: RV; v1: no leader; v2, v3: slow (≤ 3 m/s); v4..v9: eligible
    kind = [RV, HV, HV, HV, HV, HV, HV, HV, HV, HV]
    speed = [8.0, 8.0, 2.0, 3.0, 8.0, 8.0, 8.0, 8.0, 8.0, 8.0]
    leader = [1, -1, 1, 2, 3, 4, 5, 6, 7, 8]
    scen = SimpleNamespace(state=_state(kind, speed, leader), is_ring=False)
    pert = Perturber(PerturbationProfile.for_network("bottleneck", T_min=0.5, T_max=0.5), 0, 720, 0.5, 0)
    _run(pert, scen, 720)
    by_event = {}
    for r in pert.applied:
        by_event.setdefault(r["event"], []).append(r["vehicle_id"])
    assert set().union(*by_event.values()) == {f"v{i}" for i in range(4, 10)}
    starts = {r["event"]: (r["start_step"], r["steps"]) for r in pert.applied}
    for e, vehicles in by_event.items():  # four at once, fewer only when others are still busy
        s0 = starts[e][0]
        busy = sum(len(by_event[o]) for o, (s, n) in starts.items() if o < e and s <= s0 < s + n)
        assert len(set(vehicles)) == len(vehicles) == min(4, 6 - busy)
    assert sum(len(v) == 4 for v in by_event.values()) > len(by_event) / 2
    assert len(by_event) + len(pert.skipped) == len(pert.events)
    # slow vehicles are eligible in the ring
    ring = SimpleNamespace(state=_state(kind, speed, leader), is_ring=True)
    pert = Perturber(PerturbationProfile.for_network("bottleneck", T_min=0.5, T_max=0.5), 0, 720, 0.5, 0)
    _run(pert, ring, 720)
    assert {"v2", "v3"} <= {r["vehicle_id"] for r in pert.applied}


def test_events_without_an_eligible_hv_are_skipped():
    scen = SimpleNamespace(state=_state([RV, RV], [5.0, 5.0], [1, 0]), is_ring=True)
    pert = Perturber(PerturbationProfile(), 0, 3600, 0.1, 0)
    assert all(o is None for o in _run(pert, scen, 3600))
    assert pert.applied == [] and len(pert.skipped) == len(pert.events) > 0


def test_perturber_rejects_negative_window_start():
    with pytest.raises(ValueError, match="^window_start_step:"):
        Perturber(PerturbationProfile(), -1, 10, 0.1, 0)


# -- the 260-m ring, IDM only against default perturbations (real SUMO) ---------------------
@pytest.mark.integration
def test_ring_with_perturbations_against_idm_only(tmp_path):
    import json

    import pandas as pd
    from conftest import run_job

    steps, window = 4100, 3600  # the window is the last 3600 steps: 500 … 4099
    runs = {}
    for name, extra in (("idm", []), ("perturbed", ["--perturb"])):
        out = tmp_path / name
        res = run_job("jobs/simulate.py", "--env", "ring", "--length", "260", "--seed", "0",
                      "--steps", str(steps), "--out", str(out), *extra)
        assert res.returncode == 0, res.stderr
        runs[name] = (pd.read_parquet(out / "trajectory.parquet"), json.loads((out / "summary.json").read_text()))
    (idm, s_idm), (pert, s_pert) = runs["idm"], runs["perturbed"]
    start = steps - window
    assert s_idm["collisions"] == 0 and s_pert["collisions"] == 0
    # same seed: identical until the window opens, so any difference is the perturbations'
    pd.testing.assert_frame_equal(idm[idm.step < start].reset_index(drop=True),
                                  pert[pert.step < start].reset_index(drop=True))
    applied = json.loads((tmp_path / "perturbed" / "perturbations.json").read_text())["applied"]
    assert 10 <= len(applied) == s_pert["perturbation_events"] <= 30
    assert all(start <= r["start_step"] < steps and -3 <= r["accel"] <= 3 for r in applied)

    def hv_accel(t):
        return t[(t.step >= start) & (t.kind == "hv")]["accel_mps2"].to_numpy()

    a_idm, a_pert = hv_accel(idm), hv_accel(pert)
    assert np.mean(np.abs(a_pert) > 2) > np.mean(np.abs(a_idm) > 2)
    assert np.abs(a_idm).max() < 2.5 <= np.abs(a_pert).max()
    assert a_pert.min() <= -2.5 and a_pert.max() >= 2.0 > a_idm.max()
    # while an event lasts the HV drives at A (+ noise): braking events at speed, where neither the
    # speed floor nor SUMO's safe-speed check intervenes
    p = pert.set_index(["vehicle_id", "step"])
    errors = []
    for r in applied:
        rows = p.loc[[(r["vehicle_id"], k) for k in range(r["start_step"], r["start_step"] + r["steps"])]]
        if r["accel"] < -0.5 and rows["speed_mps"].min() > 0.5:
            errors.extend(np.abs(rows["accel_mps2"].to_numpy() - r["accel"]))
    assert len(errors) >= 10 and np.quantile(errors, 0.9) < 0.3


@pytest.mark.parametrize("content,extra,field", [
    ("T_min: 3.0\nT_max: 1.0\n", ["--perturb"], "T_min"),
    ("a_lo: 2.0\na_hi: 2.0\n", ["--perturb"], "a_lo"),
    ("T_min: 0.2\n", [], "profile"),  # --profile without --perturb
])
def test_simulate_rejects_a_bad_profile_before_sumo_starts(tmp_path, content, extra, field):
    from conftest import run_job

    profile = tmp_path / "p.yaml"
    profile.write_text(content)
    res = run_job("jobs/simulate.py", "--env", "ring", "--steps", "10", "--profile", str(profile), *extra,
                  "--out", str(tmp_path / "o"))
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and f"{field}:" in lines[0], res.stderr
    assert not (tmp_path / "o").exists()

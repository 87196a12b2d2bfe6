"""The evaluation protocol of docs/method.md §7 and the stabilisation study of docs/method.md §6.

Validation, the platoon's neighbours and the RV-count search are checked without SUMO; a few
small real runs (each in its own process) check the protocol end to end.
"""
import dataclasses
import json
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
from conftest import run_job

from endurl.experiments.protocol import measures, phases, run, stabilization
from endurl.experiments.protocol.phases import platoon_neighbours
from endurl.experiments.protocol.request import EvaluationRequest
from endurl.experiments.protocol.run import EvalResult, evaluate
from endurl.experiments.protocol.stabilization import min_stabilizing_rvs
from endurl.sim.session import HV, RV, VehicleState, _followers

METRIC_KEYS = ["ttc_worst_s", "drac_worst", "fuel_mpg", "throughput_veh_per_h", "cav", "war", "stable",
               "time_to_stabilize_s", "stable_mean_speed", "mean_speed", "collisions", "overrides"]


# -- validation, before SUMO starts -------------------------------------------------------------
@pytest.fixture
def no_sumo(monkeypatch):
    def refuse(*a, **k):
        raise AssertionError("SUMO was started before the inputs were validated")
    monkeypatch.setattr(run, "Scenario", refuse)


@pytest.mark.parametrize("kwargs,field", [
    ({"env": "highway"}, "env"),
    ({"controller": "teleport"}, "controller"),
    ({"protocol": "sometimes"}, "protocol"),
    ({"penetration": 1.0}, "penetration"),
    ({"penetration": -0.1}, "penetration"),
    ({"penetration": "half"}, "penetration"),
    ({"controller": "fs", "penetration": 0.0}, "penetration"),
    ({"seed": -1}, "seed"),
    ({"seed": 1.5}, "seed"),
    ({"density": 200.0}, "density"),
    ({"density": 0.0}, "density"),
    ({"inflow": 3600.0}, "inflow"),
    ({"n_rv": 22}, "n_rv"),
    ({"env": "bottleneck", "n_rv": 3}, "n_rv"),
    ({"env": "bottleneck", "density": 85.0}, "density"),
    ({"env": "bottleneck", "inflow": 0.0}, "inflow"),
    ({"window_s": 0.0}, "window_s"),
    ({"stabilization_horizon_s": float("nan")}, "stabilization_horizon_s"),
    ({"profile": 3}, "profile"),
    ({"protocol": "stability", "profile": "p.yaml"}, "profile"),
    ({"checkpoint": "/tmp/policy"}, "checkpoint"),  # a classic controller takes no options
])
def test_bad_input_names_the_field_before_sumo_starts(no_sumo, kwargs, field):
    call = {"env": "ring", "controller": "fs", "penetration": 0.05, "seed": 0, **kwargs}
    with pytest.raises(ValueError, match=f"^{field}"):
        evaluate(**call)


def test_profile_file_errors_come_from_the_profile(no_sumo, tmp_path):
    bad = tmp_path / "p.yaml"
    bad.write_text("T_min: 3.0\nT_max: 1.0\n")
    with pytest.raises(ValueError, match="T_min"):
        evaluate("ring", "fs", 0.05, 0, profile=bad)


# -- the platoon's neighbours (the vehicles WAR is measured on) -----------------------------------
def ring_state(kinds):
    """A ring of len(kinds) vehicles in id order along the road, 10 m apart, 5 m long."""
    n = len(kinds)
    ids = [f"{'rv' if k == RV else 'hv'}_{i:02d}" for i, k in enumerate(kinds)]
    leader = (np.arange(n) + 1) % n
    gap = np.full(n, 5.0)
    follower, follower_gap = _followers(leader, gap)
    return VehicleState(time_s=0.0, ids=ids, kind=np.array(kinds, np.int8), x_m=np.arange(n) * 10.0,
                        lane=np.zeros(n, np.int64), speed_mps=np.full(n, 5.0), accel_mps2=np.zeros(n),
                        leader=leader, gap_m=gap, follower=follower, follower_gap_m=follower_gap,
                        fuel_mg_per_s=np.zeros(n), index={v: i for i, v in enumerate(ids)})


def test_platoon_neighbours_in_a_ring():
    s = ring_state([RV, RV, RV, HV, HV, HV])  # rv_00 (rear) … rv_02 (front), then hv_03 ahead
    front, lead, follow = platoon_neighbours(s, s.kind == RV)
    assert (s.ids[front], s.ids[lead], s.ids[follow]) == ("rv_02", "hv_03", "hv_05")
    w = phases.ring_wave_vehicles(s)
    assert [s.ids[i] for i in w["rvs"]] == ["rv_02", "rv_01", "rv_00"]  # front first
    assert [s.ids[i] for i in w["behind"]] == ["hv_05", "hv_04", "hv_03"]


def test_spread_rvs_measure_war_around_one_rv():
    # RL+L's RVs spread round the ring: WAR is measured on the first RV and the HVs around it
    s = ring_state([RV, HV, HV, RV, HV, HV])
    w = phases.ring_wave_vehicles(s)
    assert [s.ids[i] for i in w["rvs"]] == ["rv_00"]
    assert (s.ids[w["lead"]], s.ids[w["follow"]]) == ("hv_01", "hv_05")
    assert [s.ids[i] for i in w["behind"]] == ["hv_05", "hv_04", "rv_03"]


def test_ring_rv_slots_platoon_and_spread():
    from endurl.envs.scenario import ring_rv_slots

    assert ring_rv_slots(4) == [0, 1, 2, 3]
    assert ring_rv_slots(4, layout="spread") == [0, 5, 11, 16]
    assert ring_rv_slots(9, layout="spread") == [0, 2, 4, 7, 9, 12, 14, 17, 19]
    assert ring_rv_slots(1, layout="spread") == [0]
    with pytest.raises(ValueError, match="rv_layout"):
        ring_rv_slots(2, layout="random")


def test_platoon_without_a_follower_has_no_follow_hv():
    s = ring_state([HV, RV, HV])
    s.follower[1] = -1  # e.g. the last vehicle of a bottleneck lane: nobody behind the RV
    assert platoon_neighbours(s, s.kind == RV) == (1, 2, None)
    none = ring_state([HV, HV])
    assert phases.ring_wave_vehicles(none)["lead"] == 1  # no RV: the slot is hv_00


def test_bottleneck_war_vehicle_is_an_rv_behind_a_fast_hv_before_the_merge():
    # lanes of one file: 0 hv(x 290) ← 1 rv(300) ← ... ids in road order; leaders point downstream
    s = ring_state([HV, RV, HV, HV, RV, HV, RV, HV])
    s.x_m[:] = [290.0, 300.0, 310.0, 590.0, 600.0, 610.0, 100.0, 110.0]
    s.speed_mps[:] = [5.0, 5.0, 6.0, 6.0, 6.0, 6.0, 5.0, 2.0]
    s.leader[:] = [1, 2, -1, 4, 5, -1, 7, -1]  # three lanes; nobody ahead of the lanes' heads
    s.follower[:], s.follower_gap_m[:] = _followers(s.leader, s.gap_m)
    # rv_01 (x 300): HV ahead at 6 m/s, HV behind → chosen; rv_04 is past the merge (x 600);
    # rv_06's leader drives 2 m/s (not faster than the forced 3 m/s)
    w = phases.bottleneck_wave_vehicles(s, any_rv=True)
    assert (w["lead"], w["rvs"], w["follow"]) == (2, [1], 0)
    s.speed_mps[2] = 3.0
    assert phases.bottleneck_wave_vehicles(s, any_rv=True)["lead"] is None


def window_metrics(**values) -> measures.WindowMetrics:
    names = [f.name for f in dataclasses.fields(measures.WindowMetrics)]
    return measures.WindowMetrics(**{n: 1.0 for n in names if n not in values}, **values)


def run_metrics(**values) -> measures.RunMetrics:
    facts = {"stable": False, "time_to_stabilize_s": None, "stable_mean_speed": None, "war": None, "collisions": 0,
             "collision_vehicles": 0, "sumo_collisions": 0, "overrides": 0, "perturbation_events": 0, "n_rv": 1,
             "steps": 10, "wall_s": 0.0}
    return measures.RunMetrics(window=window_metrics(), **{**facts, **values})


def test_summary_is_json_safe():
    metrics = measures.RunMetrics(**{**dataclasses.asdict(run_metrics(collisions=np.int64(0))),
                                     "window": window_metrics(ttc_worst_s=float("inf")),
                                     "flags": {"ttc_worst_s": "inf: no RV closed in"}})
    segments = phases.Segments(phases.WarmUp(0, 5), phases.Settling(5, 10, False, None), None,
                               phases.Window(10, 20))
    r = EvalResult(request=EvaluationRequest.of("ring", "fs", 0.05, 0), metrics=metrics, segments=segments,
                   trajectory=pd.DataFrame())
    s = json.loads(json.dumps(r.summary(), allow_nan=False))
    assert s["ttc_worst_s"] is None and s["flags"]["ttc_worst_s"].startswith("inf") and s["collisions"] == 0
    assert s["window_start_step"] == s["phases"]["window_start_step"] == 10 and s["standard_perturbation_step"] is None
    assert list(s)[:9] == ["env", "controller", "penetration", "seed", "protocol", "density_veh_per_km",
                           "ring_length_m", "inflow_veh_per_h", "ttc_worst_s"]


def test_run_metrics_row_is_flat_window_first():
    row = run_metrics(war=0.5).as_dict()
    names = [f.name for f in dataclasses.fields(measures.WindowMetrics)]
    assert list(row)[:len(names)] == names and row["war"] == 0.5 and "flags" not in row and "window" not in row
    assert list(row)[len(names):] == ["stable", "time_to_stabilize_s", "stable_mean_speed", "war", "collisions",
                                      "collision_vehicles", "sumo_collisions", "overrides", "perturbation_events",
                                      "n_rv", "steps", "wall_s"]


def test_window_flags_say_why_a_metric_is_not_a_number():
    flags = window_metrics(ttc_worst_s=float("inf"), cav=float("nan"), min_gap_rv_behind_rv_m=float("nan")).flags()
    assert flags["ttc_worst_s"].startswith("inf") and flags["cav"].startswith("nan: no rows")
    assert flags["min_gap_rv_behind_rv_m"].startswith("nan: no RV followed") and "fuel_mpg" not in flags


# -- the stabilisation study's search ------------------------------------------------------------
def test_min_stabilizing_rvs_searches_upwards(monkeypatch):
    calls = []

    def fake(env, controller, penetration, seed, density=None, protocol=None, n_rv=None, **options):
        calls.append(n_rv)
        stable = n_rv >= 3
        return SimpleNamespace(metrics=run_metrics(
            stable=stable, time_to_stabilize_s=100.0 / n_rv if stable else None,
            stable_mean_speed=5.0 if stable else None, war=0.5 if stable else None))

    monkeypatch.setattr(stabilization, "evaluate", fake)
    study = min_stabilizing_rvs("bcm", density=81.0, max_rvs=13)
    assert calls == [1, 2, 3] and study.min_rvs == 3 and study.time_to_stabilize_s == pytest.approx(100 / 3)
    calls.clear()
    assert min_stabilizing_rvs("lacc", max_rvs=2).min_rvs is None and calls == [1, 2]
    calls.clear()
    assert min_stabilizing_rvs("idm").min_rvs is None and calls == [1]  # IDM's RV count changes nothing
    with pytest.raises(ValueError, match="^min_rvs"):
        min_stabilizing_rvs("fs", min_rvs=5, max_rvs=3)


# -- real runs --------------------------------------------------------------------------------------
def run_eval(code: str) -> dict:
    res = run_job("-c", "import json\nfrom endurl.experiments.protocol import evaluate\n" + code)
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout.strip().splitlines()[-1])


@pytest.mark.integration
def test_ring_stability_fs_stabilises_with_one_rv(tmp_path):
    out = run_eval(
        f"r = evaluate('ring', 'fs', 0.05, 0, density=81, protocol='stability', stabilization_horizon_s=200,"
        f" out_dir={str(tmp_path)!r})\n"
        "import dataclasses\n"
        "print(json.dumps({**r.summary(), 'wave': dataclasses.asdict(r.segments.standard_perturbation.vehicles)}))\n")
    assert out["stable"] is True and out["collisions"] == 0
    assert 0 < out["time_to_stabilize_s"] < 200
    ph = out["phases"]  # the online rule and the metric agree on when traffic became stable
    assert ph["stable_step"] == ph["takeover_step"] + round(out["time_to_stabilize_s"] / 0.1)
    assert out["stable_mean_speed"] == pytest.approx(5.02, abs=0.3)  # FS cruises at U = 0.94·v_eq(271.6 m)
    assert 0.5 < out["war"] <= 1.0
    assert out["wave"]["rvs"] == ["rv_00"] and out["wave"]["lead"] == "hv_01" and out["wave"]["follow"] == "hv_21"
    assert (tmp_path / "wave_attenuation.png").stat().st_size > 10_000


@pytest.mark.integration
def test_ring_idm_never_stabilises():
    out = run_eval("r = evaluate('ring', 'idm', 0.05, 0, density=81, protocol='stability', "
                   "stabilization_horizon_s=100)\nprint(json.dumps(r.summary()))\n")
    assert out["stable"] is False and out["war"] is None and out["time_to_stabilize_s"] is None
    assert out["flags"]["war"].startswith("Unstable")
    assert out["steps"] == 2500 + 1000  # warm-up + horizon, nothing after


@pytest.mark.integration
def test_simulate_perturbed_protocol_is_complete_and_reproducible(tmp_path):
    outs = []
    for i in range(2):
        out = tmp_path / f"r{i}"
        res = run_job("jobs/simulate.py", "--env", "ring", "--controller", "piws", "--penetration", "0.05",
                      "--protocol", "perturbed", "--horizon-s", "200", "--window-s", "60", "--seed", "1",
                      "--out", str(out))
        assert res.returncode == 0, res.stderr
        outs.append(json.loads((out / "summary.json").read_text()))
    s = outs[0]
    assert set(METRIC_KEYS) <= set(s)
    assert s["perturbation_events"] > 0 and s["collisions"] == 0 and s["stable"] is True
    assert all(isinstance(s[k], float) for k in ["ttc_worst_s", "drac_worst", "fuel_mpg", "cav", "war"])
    assert s["phases"]["window_end_step"] - s["phases"]["window_start_step"] == 600
    for name in ("trajectory.parquet", "perturbations.json", "wave_attenuation.png", "time_space.png"):
        assert (tmp_path / "r0" / name).exists()
    strip = lambda d: {k: v for k, v in d.items() if k not in ("wall_s", "figures")}
    assert strip(outs[0]) == strip(outs[1])


@pytest.mark.integration
def test_simulate_bottleneck_perturbed(tmp_path):
    res = run_job("jobs/simulate.py", "--env", "bottleneck", "--controller", "fs", "--penetration", "0.2",
                  "--protocol", "perturbed", "--window-s", "60", "--seed", "0", "--out", str(tmp_path))
    assert res.returncode == 0, res.stderr
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["stable"] is None and "ring study" in s["flags"]["stable"]
    assert s["collisions"] == 0 and s["throughput_veh_per_h"] > 0 and s["perturbation_events"] > 0
    assert s["war"] is not None and s["war"] <= 1.0
    assert s["phases"]["standard_perturbation_step"] == 440 and s["phases"]["window_start_step"] == 500


@pytest.mark.integration
@pytest.mark.parametrize("args,field", [
    (["--protocol", "sometimes"], "protocol"),
    (["--protocol", "perturbed", "--steps", "100"], "steps"),
    (["--protocol", "perturbed", "--perturb"], "perturb"),
    (["--protocol", "stability", "--controller", "fs"], "penetration"),
    (["--protocol", "stability", "--env", "bottleneck", "--n-rv", "3", "--penetration", "0.1"], "n_rv"),
    (["--n-rv", "3"], "n_rv"),
    (["--protocol", "perturbed", "--controller", "endurl_safety", "--penetration", "0.05", "--policy", "/no/such"],
     "policy"),
])
def test_simulate_protocol_bad_input_is_one_clear_line(tmp_path, args, field):
    cmd = ["--env", "ring", *args] if "--env" not in args else args
    res = run_job("jobs/simulate.py", *cmd, "--seed", "0", "--out", str(tmp_path / "o"))
    assert res.returncode != 0
    lines = [line for line in res.stderr.strip().splitlines() if line]
    assert len(lines) == 1 and lines[0].startswith(f"error: {field}"), res.stderr
    assert not (tmp_path / "o").exists()

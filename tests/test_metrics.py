"""Metrics of docs/method.md §6 on small hand-made trajectory tables with worked answers.

The one SUMO test (in its own process) reads the emission class SUMO reports for every vType.
"""
import json
import math

import numpy as np
import pandas as pd
import pytest
from conftest import run_job

from endurl.metrics.fuel import fleet_fuel_economy_mpg, fuel_economy_mpg, fuel_economy_per_vehicle, mg_to_gallons
from endurl.metrics.safety import (
    all_vehicles,
    collision_counts,
    collision_episodes,
    drac,
    min_gap_m,
    paper_basis,
    rv_behind_rv,
    time_exposed_s_per_veh_h,
    time_to_collision,
    worst_drac,
    worst_ttc,
)
from endurl.metrics.stability import (
    cav_vehicle,
    controller_acceleration_variation,
    first_stable_index,
    stabilization,
    wave_attenuation_ratio,
)
from endurl.metrics.traffic import exit_throughput_veh_per_h, ring_throughput_veh_per_h

INF, NAN = math.inf, math.nan


def table(rows):
    """rows: dicts with step, vehicle_id, kind and any of the trajectory columns."""
    df = pd.DataFrame(rows)
    defaults = {"time_s": None, "x_m": 0.0, "lane": 0, "speed_mps": 0.0, "accel_mps2": 0.0, "leader_id": None,
                "gap_m": INF, "leader_speed_mps": NAN, "fuel_mg": 0.0}
    for col, value in defaults.items():
        if col not in df:
            df[col] = value
    if df["time_s"].isna().all():
        df["time_s"] = df["step"] * 0.1
    return df


# -- TTC / DRAC ------------------------------------------------------------------------------------
def test_ttc_and_drac_worked_over_the_rvs_behind_hvs():
    t = table([
        # RV closing in on its HV leader: gap 10, 8 vs 6 m/s → TTC 10/2 = 5 s, DRAC 2²/10 = 0.4
        {"step": 0, "vehicle_id": "rv_a", "kind": "rv", "speed_mps": 8.0, "leader_speed_mps": 6.0, "gap_m": 10.0,
         "leader_id": "hv_c"},
        # closing in harder: gap 4, 7 vs 5 → TTC 2 s, DRAC 4/4 = 1
        {"step": 1, "vehicle_id": "rv_a", "kind": "rv", "speed_mps": 7.0, "leader_speed_mps": 5.0, "gap_m": 4.0,
         "leader_id": "hv_c"},
        # a platoon follower behind an RV: not the paper's basis, but the platoon-internal one
        {"step": 0, "vehicle_id": "rv_b", "kind": "rv", "speed_mps": 6.0, "leader_speed_mps": 5.0, "gap_m": 0.5,
         "leader_id": "rv_a"},
        # an HV about to crash does not count for a controller: the metrics are about its RVs
        {"step": 0, "vehicle_id": "hv_c", "kind": "hv", "speed_mps": 10.0, "leader_speed_mps": 0.0, "gap_m": 1.0,
         "leader_id": "hv_d"},
        {"step": 0, "vehicle_id": "hv_d", "kind": "hv", "speed_mps": 0.0},
    ])
    assert time_to_collision(t).tolist() == [5.0, 2.0, 0.5, 0.1, INF]
    assert drac(t) == pytest.approx([0.4, 1.0, 2.0, 100.0, 0.0])
    scored = paper_basis(t)
    assert sorted(scored.index) == [0, 1]
    assert worst_ttc(scored) == 2.0 and worst_drac(scored) == 1.0
    platoon = rv_behind_rv(t)
    assert worst_ttc(platoon) == 0.5 and min_gap_m(platoon) == 0.5
    # the IDM baseline and the network-wide basis: every vehicle with a leader
    assert worst_ttc(paper_basis(t, every_vehicle=True)) == pytest.approx(0.1)
    assert worst_drac(all_vehicles(t)) == pytest.approx(100.0)


def test_an_overlap_is_a_collision_never_a_ttc_or_drac_value():
    t = table([
        {"step": 0, "vehicle_id": "rv", "kind": "rv", "speed_mps": 3.0, "leader_speed_mps": 2.0, "gap_m": 6.0,
         "leader_id": "hv"},
        # overlapping its leader by 0.3 m: with the 1 mm floor this row would score DRAC 1²/0.001 = 1000
        {"step": 1, "vehicle_id": "rv", "kind": "rv", "speed_mps": 3.0, "leader_speed_mps": 2.0, "gap_m": -0.3,
         "leader_id": "hv"},
        {"step": 0, "vehicle_id": "hv", "kind": "hv", "speed_mps": 2.0},
        {"step": 1, "vehicle_id": "hv", "kind": "hv", "speed_mps": 2.0},
    ])
    scored = paper_basis(t)
    assert worst_ttc(scored) == 6.0 and worst_drac(scored) == pytest.approx(1 / 6)
    assert worst_drac(all_vehicles(t)) == pytest.approx(1 / 6)
    assert collision_counts(t) == {"collisions": 1, "collision_vehicles": 2}


def test_collisions_are_counted_as_episodes_of_a_pair():
    rows = []
    # rv_1 overlaps hv_0 at steps 1–2, separates at 3, overlaps again at 5: two episodes
    for k, gap in enumerate([1.0, -0.1, -0.4, 0.2, 0.5, -0.2, 1.0]):
        rows.append({"step": k, "vehicle_id": "rv_1", "kind": "rv", "gap_m": gap, "leader_id": "hv_0"})
    # hv_2 touches rv_1 (gap exactly 0) at step 4: a third episode, one more vehicle
    rows.append({"step": 4, "vehicle_id": "hv_2", "kind": "hv", "gap_m": 0.0, "leader_id": "rv_1"})
    ep = collision_episodes(table(rows))
    assert ep[["vehicle_id", "start_step", "end_step"]].values.tolist() == [
        ["hv_2", 4, 4], ["rv_1", 1, 2], ["rv_1", 5, 5]]
    assert ep["max_overlap_m"].tolist() == pytest.approx([0.0, 0.4, 0.2])
    assert collision_counts(table(rows)) == {"collisions": 3, "collision_vehicles": 3}
    assert collision_counts(table(rows[:1])) == {"collisions": 0, "collision_vehicles": 0}


def test_no_closing_approach_gives_infinite_ttc_and_zero_drac():
    t = table([
        {"step": 0, "vehicle_id": "rv", "kind": "rv", "speed_mps": 5.0, "leader_speed_mps": 5.0, "gap_m": 6.0},  # equal speeds
        {"step": 1, "vehicle_id": "rv", "kind": "rv", "speed_mps": 5.0, "leader_speed_mps": 7.0, "gap_m": 6.0},  # opening
        {"step": 2, "vehicle_id": "rv", "kind": "rv", "speed_mps": 9.0},  # no leader: gap ∞, leader speed nan
    ])
    assert worst_ttc(t) == INF and worst_drac(t) == 0.0
    assert math.isnan(worst_ttc(t.iloc[:0]))  # no row to score


def test_time_exposed_to_a_critical_ttc_per_vehicle_hour():
    # 4 rows; TTCs 10/2 = 5 s, 6/2 = 3 s, 2/1 = 2 s, ∞: half the rows below 4 s → 1800 s per vehicle-hour
    t = table([{"step": k, "vehicle_id": "rv", "kind": "rv", "speed_mps": v, "leader_speed_mps": vl, "gap_m": g}
               for k, (v, vl, g) in enumerate([(4, 2, 10), (4, 2, 6), (3, 2, 2), (2, 3, 2)])])
    assert time_exposed_s_per_veh_h(t) == pytest.approx(1800.0)
    assert time_exposed_s_per_veh_h(t, threshold_s=2.5) == pytest.approx(900.0)


# -- fuel economy -----------------------------------------------------------------------------------
def test_fuel_economy_worked_and_a_vehicle_leaving_and_reentering():
    dt = 0.5
    rows = []
    for k in range(4):  # A: 10 m/s for 4 steps = 20 m, 250 mg per step = 1000 mg
        rows.append({"step": k, "vehicle_id": "A", "kind": "hv", "speed_mps": 10.0, "fuel_mg": 250.0})
    for k in (0, 1, 6, 7):  # B leaves after step 1 and re-enters at 6: 4 rows × 8 m/s × 0.5 s = 16 m, 400 mg
        rows.append({"step": k, "vehicle_id": "B", "kind": "rv", "speed_mps": 8.0, "fuel_mg": 100.0})
    rows.append({"step": 0, "vehicle_id": "C", "kind": "hv", "speed_mps": 3.0, "fuel_mg": 0.0})  # fuel cut-off: no mpg
    per = fuel_economy_per_vehicle(table(rows), dt)
    gallons = lambda mg: mg * 1e-6 / 0.737 / 3.785411784
    mpg_a = (20 / 1609.344) / gallons(1000)
    mpg_b = (16 / 1609.344) / gallons(400)
    assert per.loc["A", "miles"] == pytest.approx(20 / 1609.344)
    assert per.loc["B", "gallons"] == pytest.approx(gallons(400))
    assert mg_to_gallons(1000) == pytest.approx(gallons(1000))
    assert np.isnan(per.loc["C", "mpg"])
    assert fuel_economy_mpg(table(rows), dt) == pytest.approx((mpg_a + mpg_b) / 2)
    # the fleet's figure weighs each vehicle by its distance: (20 + 16 + 1.5) m over 1400 mg
    assert fleet_fuel_economy_mpg(table(rows), dt) == pytest.approx((37.5 / 1609.344) / gallons(1400))
    # by hand: 20 m = 0.0124274 mi; 1 g = 1/737 L = 3.5846e-4 gal → 34.67 mpg
    assert mpg_a == pytest.approx(34.67, abs=0.01)


# -- throughput -------------------------------------------------------------------------------------
def test_ring_throughput_counts_passes_of_the_fixed_point():
    L, dt = 100.0, 0.1
    rows = [{"step": k, "vehicle_id": "a", "kind": "hv", "x_m": (90.0 + 5 * k) % L} for k in range(10)]  # passes 0 once
    # b leaves the table over the point (steps 3..5 missing) and re-enters behind it: no pass is seen
    rows += [{"step": k, "vehicle_id": "b", "kind": "hv", "x_m": (95.0 + 2 * k) % L} for k in (0, 1, 2, 6, 7, 8, 9)]
    # 1 pass in 10 steps of 0.1 s = 1 s → 3600 veh/h
    assert ring_throughput_veh_per_h(table(rows), L, dt) == pytest.approx(3600.0)


def test_exit_throughput_counts_vehicles_that_leave_once():
    dt = 0.5
    rows = [{"step": k, "vehicle_id": "a", "kind": "hv"} for k in range(4)]  # leaves after step 3
    rows += [{"step": k, "vehicle_id": "b", "kind": "hv"} for k in (0, 1, 6, 7, 8, 9)]  # gap, still there at the end
    rows += [{"step": k, "vehicle_id": "c", "kind": "rv"} for k in range(10)]  # still on the road
    # 1 vehicle left in 10 steps × 0.5 s = 5 s → 720 veh/h
    assert exit_throughput_veh_per_h(table(rows), dt) == pytest.approx(720.0)


# -- stabilisation ----------------------------------------------------------------------------------
def test_first_stable_index_needs_the_full_run():
    assert first_stable_index([0.3] * 5 + [0.1] * 100) == 5
    assert first_stable_index([0.1] * 99 + [0.3] + [0.2] * 100) == 100  # 0.2 counts (≤), 99 do not
    assert first_stable_index([0.1] * 99) is None
    assert first_stable_index([0.5, 0.1, 0.1], run_steps=2) == 1


def test_stabilization_worked_on_a_table():
    # 3 vehicles; speeds spread widely until step 4, equal from step 5 on (std 0); take-over at 2
    rows = []
    for k in range(10):
        speeds = [4.0, 5.0, 6.0] if k < 5 else [5.0 + 0.1 * k] * 3
        rows += [{"step": k, "vehicle_id": f"v{i}", "kind": "hv", "speed_mps": s} for i, s in enumerate(speeds)]
    t = table(rows)
    st = stabilization(t, takeover_step=2, dt=0.1, run_steps=3)
    assert st.stable and st.stable_step == 5
    assert st.time_to_stabilize_s == pytest.approx(0.3)  # (5 − 2) · 0.1 s
    assert st.mean_speed_once_stable == pytest.approx(np.mean([5.0 + 0.1 * k for k in range(5, 10)]))
    assert stabilization(t, 2, 0.1, run_steps=3, until_step=7).mean_speed_once_stable == pytest.approx(5.55)
    never = stabilization(t, 2, 0.1, horizon_steps=3, run_steps=3)  # the horizon ends at step 4
    assert not never.stable and never.time_to_stabilize_s is None and never.mean_speed_once_stable is None


# -- CAV and WAR ------------------------------------------------------------------------------------
def test_cav_is_the_worst_rv_acceleration_spread():
    rows = [{"step": k, "vehicle_id": "rv_a", "kind": "rv", "accel_mps2": a} for k, a in enumerate([1, -1, 1, -1])]
    rows += [{"step": k, "vehicle_id": "rv_b", "kind": "rv", "accel_mps2": 0.5} for k in range(4)]
    rows += [{"step": k, "vehicle_id": "hv", "kind": "hv", "accel_mps2": a} for k, a in enumerate([3, -3, 3, -3])]
    # rv_a: mean 0, Σ(a−0)² = 4, ddof 1 → √(4/3) = 1.1547; rv_b: 0; the HV does not count
    assert controller_acceleration_variation(table(rows)) == pytest.approx(math.sqrt(4 / 3))
    # the IDM baseline's CAV is one vehicle's: √(4·3²/3) = 3.4641 for the HV
    assert controller_acceleration_variation(table(rows), "hv") == pytest.approx(math.sqrt(12))


def test_the_idm_baselines_cav_vehicle_is_drawn_by_the_seed_among_long_stayers():
    rows = [{"step": k, "vehicle_id": f"v{i}", "kind": "hv"} for i in range(6) for k in range(10)]
    rows += [{"step": 9, "vehicle_id": "brief", "kind": "hv"}]  # seen for 1 of 10 steps: never drawn
    t = table(rows)
    drawn = [cav_vehicle(t, seed) for seed in range(40)]
    assert drawn[:5] == [cav_vehicle(t, seed) for seed in range(5)]  # the same seed, the same vehicle
    assert set(drawn) == {f"v{i}" for i in range(6)}


def test_without_rvs_every_vehicle_is_scored():
    t = table([{"step": 0, "vehicle_id": "hv_0", "kind": "hv", "speed_mps": 6.0, "leader_speed_mps": 4.0,
                "gap_m": 8.0, "leader_id": "hv_1"}, {"step": 0, "vehicle_id": "hv_1", "kind": "hv"}])
    assert worst_ttc(paper_basis(t)) == 4.0 and worst_drac(paper_basis(t)) == pytest.approx(0.5)


def test_war_worked_and_its_edge_cases():
    rows = [{"step": k, "vehicle_id": "lead", "kind": "hv", "speed_mps": v} for k, v in enumerate([9, 5, 3, 4, 5])]
    rows += [{"step": k, "vehicle_id": "rv", "kind": "rv", "speed_mps": 5.0} for k in range(5)]
    rows += [{"step": k, "vehicle_id": "follow", "kind": "hv", "speed_mps": v} for k, v in enumerate([1, 5, 4.5, 5, 5])]
    t = table(rows)
    # window steps 1..4: lead drops 5 → 3 (Δ 2), follow 5 → 4.5 (Δ 0.5): WAR = 1 − 0.5/2 = 0.75
    assert wave_attenuation_ratio(t, "lead", "follow", 1, 5) == pytest.approx(0.75)
    assert wave_attenuation_ratio(t, "lead", None, 1, 5) is None  # an RV without a follower
    assert wave_attenuation_ratio(t, "rv", "follow", 1, 5) is None  # the "lead" did not slow down
    assert wave_attenuation_ratio(t, "lead", "gone", 1, 5) is None  # not in the table
    assert wave_attenuation_ratio(t, "lead", "lead", 1, 5) == 0.0  # no attenuation


# -- SUMO: the emission class is HBEFA3 PC_G_EU4 -----------------------------------------------------
@pytest.mark.integration
def test_sumo_reports_the_hbefa3_class_and_fuel():
    code = (
        "import json, libsumo\n"
        "from endurl.envs.scenario import Scenario\n"
        "from endurl.envs.rollout import rollout\n"
        "from endurl.metrics.fuel import fuel_economy_mpg\n"
        "from endurl.sim.networks import RingNetwork\n"
        "with Scenario(RingNetwork(), 0.2, seed=0) as sc:\n"
        "    r = rollout(sc, 600, record_from=300)\n"
        "    classes = {v: libsumo.vehicle.getEmissionClass(v) for v in libsumo.vehicle.getIDList()}\n"
        "    kinds = {v: libsumo.vehicle.getTypeID(v) for v in classes}\n"
        "print(json.dumps({'classes': classes, 'kinds': kinds, 'mpg': fuel_economy_mpg(r.trajectory, 0.1),\n"
        "                  'fuel_min': float(r.trajectory.fuel_mg.min())}))\n"
    )
    res = run_job("-c", code)
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert set(out["kinds"].values()) == {"hv", "rv"}
    assert set(out["classes"].values()) == {"HBEFA3/PC_G_EU4"}
    assert out["fuel_min"] >= 0 and 5 < out["mpg"] < 60  # a plausible passenger-car figure


def test_ttc_s_is_the_tables_ttc_elementwise():
    from endurl.metrics.safety import ttc_s

    out = ttc_s([8.0, 8.0, 0.0, np.inf], [5.0, 3.0, 2.0, 5.0], [3.0, 4.0, 1.0, np.nan])
    assert out[0] == 4.0 and np.isinf(out[1]) and np.isinf(out[3])
    assert out[2] == pytest.approx(1e-3)  # the gap is floored at 1 mm, as in the IDM

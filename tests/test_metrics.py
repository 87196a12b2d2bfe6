"""Metrics of SPEC §6 on small hand-made trajectory tables with worked answers.

The one SUMO test (in its own process) reads the emission class SUMO reports for every vType.
"""
import json
import math

import numpy as np
import pandas as pd
import pytest
from conftest import run_job

from endurl.metrics.fuel import fuel_economy_mpg, fuel_economy_per_vehicle, mg_to_gallons
from endurl.metrics.safety import drac, time_to_collision, worst_drac, worst_ttc
from endurl.metrics.stability import (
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
def test_ttc_and_drac_worked_over_the_rvs():
    t = table([
        # RV closing in: gap 10, 8 vs 6 m/s → TTC 10/2 = 5 s, DRAC 2²/10 = 0.4
        {"step": 0, "vehicle_id": "rv_a", "kind": "rv", "speed_mps": 8.0, "leader_speed_mps": 6.0, "gap_m": 10.0},
        # RV closing in harder: gap 4, 7 vs 5 → TTC 2 s, DRAC 4/4 = 1
        {"step": 1, "vehicle_id": "rv_a", "kind": "rv", "speed_mps": 7.0, "leader_speed_mps": 5.0, "gap_m": 4.0},
        # RV opening the gap: TTC ∞, DRAC 0
        {"step": 0, "vehicle_id": "rv_b", "kind": "rv", "speed_mps": 5.0, "leader_speed_mps": 6.0, "gap_m": 3.0},
        # an HV about to crash does not count: the metrics are about the RVs
        {"step": 0, "vehicle_id": "hv_c", "kind": "hv", "speed_mps": 10.0, "leader_speed_mps": 0.0, "gap_m": 1.0},
    ])
    assert time_to_collision(t).tolist() == [5.0, 2.0, INF, 0.1]
    assert drac(t) == pytest.approx([0.4, 1.0, 0.0, 100.0])
    assert worst_ttc(t) == 2.0 and worst_drac(t) == 1.0


def test_no_closing_approach_gives_infinite_ttc_and_zero_drac():
    t = table([
        {"step": 0, "vehicle_id": "rv", "kind": "rv", "speed_mps": 5.0, "leader_speed_mps": 5.0, "gap_m": 6.0},  # equal speeds
        {"step": 1, "vehicle_id": "rv", "kind": "rv", "speed_mps": 5.0, "leader_speed_mps": 7.0, "gap_m": 6.0},  # opening
        {"step": 2, "vehicle_id": "rv", "kind": "rv", "speed_mps": 9.0},  # no leader: gap ∞, leader speed nan
    ])
    assert worst_ttc(t) == INF and worst_drac(t) == 0.0


def test_without_rvs_every_vehicle_is_measured():
    t = table([{"step": 0, "vehicle_id": "hv_0", "kind": "hv", "speed_mps": 6.0, "leader_speed_mps": 4.0, "gap_m": 8.0}])
    assert worst_ttc(t) == 4.0 and worst_drac(t) == pytest.approx(0.5)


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

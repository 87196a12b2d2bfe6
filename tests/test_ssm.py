"""SUMO's SSM device as a cross-check of the platform's TTC and DRAC (docs/method.md §6)."""
from __future__ import annotations

import json
import math

import pandas as pd
import pytest
from conftest import run_job

from endurl.metrics.ssm import cross_check, match_rows
from endurl.sim.ssm import read_ssm

SNIPPET = """<?xml version="1.0" encoding="UTF-8"?>
<SSMLog>
    <conflict begin="0.00" end="0.20" ego="f" foe="l">
        <timeSpan values="0.000000 0.100000 0.200000"/>
        <typeSpan values="2 2 2"/>
        <TTCSpan values="NA 4.000000 2.500000"/>
        <minTTC time="0.200000" position="1.0,2.0" type="2" value="2.500000" speed="5.0"/>
        <DRACSpan values="NA 0.250000 0.400000"/>
        <maxDRAC time="0.200000" position="1.0,2.0" type="2" value="0.400000" speed="5.0"/>
    </conflict>
    <conflict begin="0.00" end="0.10" ego="l" foe="f">
        <timeSpan values="0.000000 0.100000"/>
        <typeSpan values="3 3"/>
        <TTCSpan values="NA 4.000000"/>
        <DRACSpan values="NA 0.250000"/>
    </conflict>
</SSMLog>
"""


def test_read_ssm_parses_per_step_values_and_skips_na(tmp_path):
    path = tmp_path / "ssm.xml"
    path.write_text(SNIPPET)
    ssm = read_ssm(path)
    assert list(ssm.columns) == ["ego", "foe", "time_s", "type", "ttc_s", "drac_mps2"]
    assert ssm[["ego", "foe"]].values.tolist() == [["f", "l"], ["f", "l"], ["l", "f"]]  # the NA steps are dropped
    assert ssm["time_s"].tolist() == pytest.approx([0.1, 0.2, 0.1])
    assert ssm["type"].tolist() == [2, 2, 3]
    assert ssm["ttc_s"].tolist() == pytest.approx([4.0, 2.5, 4.0])
    assert ssm["drac_mps2"].tolist() == pytest.approx([0.25, 0.4, 0.25])


def test_cross_check_matches_ego_follower_foe_leader_one_step_later(tmp_path):
    path = tmp_path / "ssm.xml"
    path.write_text(SNIPPET)
    # the platform's rows: SSM's time 0.1 is the row of time_s 0.2 (TraCI time after the step)
    rows = pd.DataFrame({"step": [0, 1, 2], "time_s": [0.1, 0.2, 0.3], "vehicle_id": "f", "leader_id": "l",
                         "speed_mps": [6.0, 6.0, 6.0], "leader_speed_mps": [5.0, 4.0, 4.0],
                         "gap_m": [10.0, 8.0, 5.0]})
    m = match_rows(read_ssm(path), rows, dt=0.1)
    assert math.isnan(m["ttc_s"][0]) and m["ttc_s"][1:].tolist() == pytest.approx([4.0, 2.5])
    c = cross_check(read_ssm(path), rows, dt=0.1)
    assert c["platform_ttc_worst_s"] == pytest.approx(2.5) and c["ssm_ttc_worst_s"] == pytest.approx(2.5)
    assert c["platform_drac_worst"] == pytest.approx(0.8) and c["ssm_drac_worst"] == pytest.approx(0.4)
    assert c["ssm_drac_ratio"] == pytest.approx(2.0)
    assert c["ssm_closing_rows"] == 3 and c["ssm_unmatched_closing_rows"] == 1


@pytest.mark.integration
def test_ring_idm_worst_ttc_equals_ssm_and_drac_is_twice_ssm(tmp_path):
    out = tmp_path / "ring"
    res = run_job("jobs/simulate.py", "--env", "ring", "--controller", "idm", "--protocol", "perturbed",
                  "--seed", "0", "--warmup-steps", "300", "--horizon-s", "30", "--window-s", "30", "--ssm",
                  "--out", str(out), timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert (out / "ssm.xml.gz").exists()
    assert s["platform_ttc_worst_s"] == s["ttc_worst_s"] and s["platform_drac_worst"] == s["drac_worst"]
    # SSM writes 6 decimals (--precision 6)
    assert s["ssm_ttc_worst_s"] == pytest.approx(s["ttc_worst_s"], abs=1e-6)
    assert s["ssm_drac_worst"] == pytest.approx(s["drac_worst"] / 2, abs=1e-6)
    assert s["ssm_drac_ratio"] == pytest.approx(2.0, rel=1e-3)
    assert 0 < s["ssm_unmatched_closing_rows"] < s["ssm_closing_rows"]  # leaders on the next ring edge

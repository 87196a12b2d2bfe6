"""Safety metrics on real SUMO runs (docs/method.md §1.1, §6.1): overlaps counted as collision
episodes, the same count as SUMO's own collision check, and the paper's TTC basis recomputed
from the written trajectory."""
import json
import math

import numpy as np
import pandas as pd
import pytest
from conftest import run_job, run_result_script

from endurl.metrics.safety import drac, leader_kind, time_to_collision

pytestmark = pytest.mark.integration

BCM_RING = """
import json
from endurl.envs.rollout import rollout
from endurl.envs.scenario import Scenario
from endurl.experiments.protocol.controllers import make_controller
from endurl.metrics.safety import collision_counts
from endurl.sim.networks import RingNetwork

out = {}
for min_gap in (0.0, RingNetwork.rv_min_gap_m):
    net = RingNetwork(rv_min_gap_m=min_gap)
    with Scenario(net, 0.05, seed=0) as sc:
        types = sc.session.vehicle_types()
        r = rollout(sc, 4500, make_controller("bcm", "ring", net), takeover_step=2500, record_from=2500)
        out[str(min_gap)] = {**collision_counts(r.trajectory), "sumo": r.collisions,
                             "sumo_vehicles": len(sc.session.collision_vehicles), "types": types}
print("RESULT" + json.dumps(out))
"""


def test_bcm_rv_overlaps_at_min_gap_zero_are_episodes_and_the_default_min_gap_has_none():
    out = run_result_script(BCM_RING)
    creeping, default = out["0.0"], out["0.2"]
    # at minGap 0 the RV creeps into its stopped leader again and again: one episode per spell
    assert creeping["collisions"] >= 2
    assert creeping["collisions"] == creeping["sumo"]  # the trajectory's count is SUMO's own
    assert creeping["collision_vehicles"] == creeping["sumo_vehicles"] == 2
    assert default["collisions"] == default["sumo"] == 0
    assert default["types"]["rv"] == {"min_gap_m": 0.2, "car_follow_model": "IDM"}
    assert default["types"]["hv"]["min_gap_m"] == 0.0


def test_ring_platoon_ttc_is_the_platoon_leaders_and_recomputes_from_the_trajectory(tmp_path):
    res = run_job("jobs/simulate.py", "--env", "ring", "--controller", "fs", "--penetration", "0.4",
                  "--protocol", "perturbed", "--seed", "0", "--window-s", "120", "--out", str(tmp_path))
    assert res.returncode == 0, res.stderr
    s = json.loads((tmp_path / "summary.json").read_text())
    t = pd.read_parquet(tmp_path / "trajectory.parquet")
    window = t[(t["step"] >= s["window_start_step"]) & (t["step"] < s["window_end_step"])]
    assert window["step"].nunique() == 1200
    rv_behind_hv = window[(window["kind"] == "rv") & (leader_kind(window) == "hv").to_numpy()
                          & (window["gap_m"] > 0)]
    assert rv_behind_hv["vehicle_id"].nunique() == 1  # the platoon leader alone
    assert s["ttc_worst_s"] == pytest.approx(float(time_to_collision(rv_behind_hv).min()), rel=1e-12)
    assert s["drac_worst"] == pytest.approx(float(drac(rv_behind_hv).max()), rel=1e-12)
    # the platoon-internal measures are there beside it, over the 8 followers
    followers = window[(window["kind"] == "rv") & (leader_kind(window) == "rv").to_numpy()]
    assert followers["vehicle_id"].nunique() == 8
    assert s["ttc_worst_rv_behind_rv_s"] is not None or math.isinf(time_to_collision(followers).min())
    assert s["min_gap_rv_behind_rv_m"] == pytest.approx(float(followers["gap_m"].min()))
    assert s["collisions"] == 0 and s["vehicle_types"]["rv"]["min_gap_m"] == 0.2
    assert 0 <= s["override_share_rv"] <= 1
    assert s["override_share_rv"] == pytest.approx(float(np.mean(window.loc[window["kind"] == "rv", "overridden"])))

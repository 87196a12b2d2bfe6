"""Real SUMO through libsumo, small (docs/method.md §1, §2.1). Each simulation runs in its own process."""
import json

import numpy as np
import pandas as pd
import pytest
from conftest import run_job

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def ring_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("ring")
    res = run_job("jobs/simulate.py", "--env", "ring", "--controller", "idm", "--length", "260",
                  "--seed", "0", "--steps", "6100", "--out", str(out))
    assert res.returncode == 0, res.stderr
    return out


def test_ring_develops_stop_and_go_waves(ring_run):
    s = json.loads((ring_run / "summary.json").read_text())
    assert 3.0 <= s["mean_speed"] <= 4.2
    assert s["speed_std_across_vehicles"] > 1.0
    assert s["collisions"] == 0
    assert s["steps"] == 6100
    assert (ring_run / "time_space.png").stat().st_size > 10_000


def test_ring_trajectory_columns_and_geometry(ring_run):
    t = pd.read_parquet(ring_run / "trajectory.parquet")
    for col in ["step", "time_s", "vehicle_id", "kind", "x_m", "lane", "speed_mps", "accel_mps2",
                "leader_id", "gap_m", "leader_speed_mps", "fuel_mg"]:
        assert col in t.columns
    assert t["vehicle_id"].nunique() == 22
    assert t.groupby("step").size().eq(22).all()
    assert t["x_m"].between(0, 260).all()
    # the gap to the leader is bumper-to-bumper: positions differ by gap + 5 m (mod L)
    last = t[t.step == t.step.max()].set_index("vehicle_id")
    lead_x = last.loc[last["leader_id"], "x_m"].to_numpy()
    assert np.allclose((lead_x - last["x_m"].to_numpy()) % 260 - 5.0, last["gap_m"], atol=1e-6)
    assert (t["fuel_mg"] >= 0).all() and t["fuel_mg"].mean() > 0  # 0 only under fuel cut-off


def test_same_seed_same_trajectory_different_seed_differs(tmp_path):
    outs = []
    for i, seed in enumerate(["3", "3", "4"]):
        out = tmp_path / f"r{i}"
        res = run_job("jobs/simulate.py", "--env", "ring", "--seed", seed, "--steps", "800", "--out", str(out))
        assert res.returncode == 0, res.stderr
        outs.append(pd.read_parquet(out / "trajectory.parquet"))
    pd.testing.assert_frame_equal(outs[0], outs[1])
    assert not outs[0]["speed_mps"].equals(outs[2]["speed_mps"])


def test_bottleneck_fills_merges_and_drops_capacity(tmp_path):
    res = run_job("jobs/simulate.py", "--env", "bottleneck", "--controller", "idm", "--inflow", "3600",
                  "--seed", "0", "--steps", "1300", "--out", str(tmp_path))
    assert res.returncode == 0, res.stderr
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["collisions"] == 0
    assert 0 < s["throughput_veh_per_h"] < 3600
    t = pd.read_parquet(tmp_path / "trajectory.parquet")
    assert t.groupby("step").size().max() > 250  # the road fills
    last_x = t.groupby("vehicle_id")["x_m"].max()
    assert (last_x > 830).sum() > 100  # many passed both zipper merges
    # positions are continuous along the road: per vehicle, steps advance by 0 … v·dt
    t = t.sort_values(["vehicle_id", "step"])
    dx = t.groupby("vehicle_id")["x_m"].diff().dropna()
    assert dx.min() >= -1e-6 and dx.max() <= 17.0 * 0.5 + 1.0
    assert set(t["lane"].unique()) == set(range(8))


@pytest.mark.parametrize("args,field", [
    (["--env", "ring", "--density", "200"], "density"),
    (["--env", "ring", "--density", "0"], "density"),
    (["--env", "ring", "--length", "-5"], "length"),
    (["--env", "bottleneck", "--inflow", "0"], "inflow"),
    (["--env", "ring", "--penetration", "1.0"], "penetration"),
    (["--env", "ring", "--penetration", "-0.2"], "penetration"),
    (["--env", "highway"], "env"),
    (["--env", "ring", "--controller", "teleport"], "controller"),
])
def test_bad_input_is_one_clear_line(tmp_path, args, field):
    res = run_job("jobs/simulate.py", *args, "--seed", "0", "--steps", "10", "--out", str(tmp_path / "o"))
    assert res.returncode != 0
    lines = [line for line in res.stderr.strip().splitlines() if line]
    assert len(lines) == 1 and lines[0].startswith(f"error: {field}"), res.stderr
    assert not (tmp_path / "o").exists()  # nothing was started or written


def test_second_session_in_one_process_is_an_error():
    code = (
        "from endurl.envs.scenario import Scenario\n"
        "from endurl.sim.networks import RingNetwork\n"
        "a = Scenario(RingNetwork(), seed=0); a.reset()\n"
        "b = Scenario(RingNetwork(), seed=1)\n"
        "try:\n    b.reset()\nexcept RuntimeError as e:\n    print('refused:', e)\n"
        "a.step(); a.close(); b.reset(); b.step(); b.close(); print('ok')\n"
    )
    res = run_job("-c", code)
    assert res.returncode == 0, res.stderr
    assert "refused: a SUMO session is already open" in res.stdout and res.stdout.strip().endswith("ok")


TRACI_SAME = r'''
import json, sys
import numpy as np
from endurl.envs.scenario import Scenario
from endurl.sim.networks import BottleneckNetwork, RingNetwork
net = RingNetwork(length_m=260.0) if sys.argv[1] == "ring" else BottleneckNetwork(inflow_veh_per_h=3600.0)
sc = Scenario(net, 0.0, seed=3, backend=sys.argv[2])
sc.reset()
for _ in range(150):
    sc.step()
s = sc.state
print(json.dumps({"ids": s.ids, "speed": s.speed_mps.tolist(), "x": s.x_m.tolist(), "leader": s.leader.tolist(),
                  "overrides": sc.overrides}))
sc.close()
'''


@pytest.mark.parametrize("env", ["ring", "bottleneck"])
def test_traci_baseline_reads_the_same_state_as_libsumo(env):
    """jobs/bench.py's (c) runs the same control through TraCI with FLOW's subscriptions: it must
    drive the very same simulation, or its timing compares different work."""
    import subprocess
    import sys

    out = {}
    for backend in ("libsumo", "traci"):
        res = subprocess.run([sys.executable, "-c", TRACI_SAME, env, backend], check=False, capture_output=True,
                             text=True, timeout=300)
        assert res.returncode == 0, res.stderr[-3000:]
        out[backend] = json.loads(res.stdout.strip().splitlines()[-1])
    a, b = out["libsumo"], out["traci"]
    assert a["ids"] == b["ids"] and a["leader"] == b["leader"] and a["overrides"] == b["overrides"]
    assert np.allclose(a["speed"], b["speed"], atol=1e-9) and np.allclose(a["x"], b["x"], atol=1e-6)


def test_spread_rvs_start_evenly_round_the_ring():
    from endurl.envs.scenario import Scenario
    from endurl.sim.networks import RingNetwork
    from endurl.sim.session import RV

    with Scenario(RingNetwork(), 4 / 22, seed=0, rv_layout="spread") as scenario:
        s = scenario.state
        rvs = np.flatnonzero(s.kind == RV)
        assert sorted(s.ids[i] for i in rvs) == ["rv_00", "rv_05", "rv_11", "rv_16"]
        assert not (s.kind[s.leader[rvs]] == RV).any()  # every RV drives behind an HV
    with pytest.raises(ValueError, match="rv_layout"):
        Scenario(RingNetwork(), 0.2, rv_layout="ring")

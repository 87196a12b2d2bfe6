"""The evaluation request (docs/method.md §7) and the protocol's phases and their segments,
without SUMO: the phases run over a stand-in scenario whose speeds the test sets."""
import numpy as np
import pytest

from endurl.experiments.protocol import phases as protocol
from endurl.experiments.protocol.request import EvaluationRequest
from endurl.experiments.sweeps.loading import parse_sweep
from endurl.sim.session import HV, RV, VehicleState, _followers


# -- the request --------------------------------------------------------------------------------
def request(**fields) -> EvaluationRequest:
    return EvaluationRequest.of(**{"env": "ring", "controller": "fs", "penetration": 0.05, "seed": 0, **fields})


@pytest.mark.parametrize("fields,field", [
    ({"env": "highway"}, "env"),
    ({"protocol": "sometimes"}, "protocol"),
    ({"penetration": 1.0}, "penetration"),
    ({"penetration": True}, "penetration"),
    ({"penetration": float("nan")}, "penetration"),
    ({"controller": "bcm", "penetration": 0.0}, "penetration"),
    ({"seed": -1}, "seed"),
    ({"seed": "0"}, "seed"),
    ({"density": 250.0}, "density"),
    ({"density": 85.0, "ring_length_m": 260.0}, "ring_length_m"),
    ({"ring_length_m": -1.0}, "ring_length_m"),
    ({"inflow": 3600.0}, "inflow"),
    ({"n_rv": 22}, "n_rv"),
    ({"n_rv": -1}, "n_rv"),
    ({"env": "bottleneck", "ring_length_m": 260.0}, "ring_length_m"),
    ({"env": "bottleneck", "inflow": -5.0}, "inflow"),
    ({"warmup_steps": 1.5}, "warmup_steps"),
    ({"window_s": -1.0}, "window_s"),
    ({"stabilization_horizon_s": float("inf")}, "stabilization_horizon_s"),
    ({"response_s": 1.0}, "response_s"),  # shorter than the standard perturbation's 2 s
    ({"hold_s": -1.0}, "hold_s"),
    ({"record_from_step": -1}, "record_from_step"),
    ({"env": "bottleneck", "warmup_steps": 100, "fill_steps": 150}, "fill_steps"),
    ({"profile": {"T_min": 1.0}}, "profile"),
    ({"protocol": "stability", "profile": "p.yaml"}, "profile"),
])
def test_a_bad_request_names_the_field(fields, field):
    with pytest.raises(ValueError, match=f"^{field}: "):
        request(**fields)


def test_options_are_the_protocols_or_the_controllers():
    r = request(controller="endurl_safety", policy="models:/p@champion", window_s=60.0, n_rv=3)
    assert r.controller_options == {"policy": "models:/p@champion"}
    assert (r.window_s, r.window_steps, r.rv_count, r.scenario_penetration) == (60.0, 600, 3, 3 / 22)


def test_defaults_and_step_budgets():
    ring, bn = request(), request(env="bottleneck", penetration=0.2)
    assert (ring.takeover_step, ring.record_from, ring.horizon_steps, ring.response_steps, ring.hold_steps,
            ring.window_steps, ring.standard_perturbation_steps) == (2500, 2500, 12000, 300, 100, 3600, 20)
    assert (bn.takeover_step, bn.fill_steps, bn.response_steps, bn.window_steps, bn.rv_count) == (100, 500, 60, 720, 0)
    assert request(stabilization_horizon_s=1.0).horizon_steps == 100  # at least one stable run long
    assert request(hold_s=0.0, record_from_step=0).hold_steps == 0
    assert bn.network.inflow_veh_per_h == 3600.0 and bn.perturbation_profile.vehicles_per_event == 4
    assert request(protocol="stability").perturbation_profile is None


def test_numpy_numbers_are_numbers():
    r = request(seed=np.int64(3), penetration=np.float64(0.2), n_rv=np.int64(4))
    assert (r.seed, r.n_rv) == (3, 4) and type(r.seed) is int


def test_record_keeps_the_given_density():
    assert request(density=85.0).record()["density_veh_per_km"] == 85.0
    assert request().record()["density_veh_per_km"] == pytest.approx(22000 / 260)
    assert request(env="bottleneck", inflow=3000.0).record()["inflow_veh_per_h"] == 3000.0


def test_the_sweeps_evaluate_stage_gives_one_request_per_cell():
    sweep = parse_sweep({"name": "t", "stages": {"evaluate": {
        "envs": {"ring": {"densities": [85]}, "bottleneck": {}}, "controllers": ["idm", "rl_local"],
        "penetrations": [0.05, 0.2], "seeds": [0, 1], "protocol": "stability", "policies": {"rl_local": "x"}}}})
    cells = sweep.stages.evaluate.requests()
    assert all(isinstance(r, EvaluationRequest) and r.protocol == "stability" for r in cells)
    assert len(cells) == 2 * 2 * 2 + 1 * 2 * 2  # RL+L drives the ring only
    assert {(r.env, r.density, r.inflow) for r in cells} == {("ring", 85.0, None), ("bottleneck", None, 3600.0)}


# -- the phases over a stand-in scenario ------------------------------------------------------------
class StandIn:
    """A scenario of ``kinds`` in road order (each vehicle's leader the next), 50 m apart."""

    is_ring = True

    def __init__(self, kinds, speeds):
        n = len(kinds)
        ids = [f"{'rv' if k == RV else 'hv'}_{i:02d}" for i, k in enumerate(kinds)]
        leader = (np.arange(n) + 1) % n
        gap = np.full(n, 45.0)
        follower, follower_gap = _followers(leader, gap)
        self.speeds = speeds  # step → speeds after it
        self.state = VehicleState(
            time_s=0.0, ids=ids, kind=np.array(kinds, np.int8), x_m=100.0 + np.arange(n) * 50.0,
            lane=np.zeros(n, np.int64), speed_mps=np.full(n, 5.0), accel_mps2=np.zeros(n), leader=leader, gap_m=gap,
            follower=follower, follower_gap_m=follower_gap, fuel_mg_per_s=np.zeros(n),
            index={v: i for i, v in enumerate(ids)})


def drive(r: EvaluationRequest, scenario: StandIn):
    """The phases as rollout runs them: ``(segments, overrides by step, steps)``."""
    phases = protocol.Phases(r, scenario)
    driver = protocol.PhaseDriver(phases)
    overrides = {}
    for k in range(phases.max_steps):
        o = driver.override(k, scenario)
        if o is not None:
            overrides[k] = o
        scenario.state.speed_mps[:] = scenario.speeds(k)
        if driver.stop(k, scenario):
            return driver.segments, overrides, k + 1
    raise AssertionError("the phases did not end within max_steps")


RING = [RV, HV, HV, HV, HV, HV]
SHORT = {"warmup_steps": 20, "stabilization_horizon_s": 20.0, "hold_s": 1.0, "response_s": 3.0}


def test_a_stable_ring_is_perturbed_once_stable_and_held():
    segments, overrides, steps = drive(request(protocol="stability", **SHORT), StandIn(RING, lambda k: 5.0))
    assert segments.warm_up == protocol.WarmUp(0, 20)
    # the spread is 0 from the take-over on: stable there, found once 100 steps are seen, then the 10-step hold
    assert segments.settling == protocol.Settling(20, 130, True, 20)
    std = segments.standard_perturbation
    assert (std.start_step, std.end_step) == (130, 160)
    assert std.vehicles == protocol.WaveVehicles("hv_01", ("rv_00",), "hv_05", ("hv_05", "hv_04", "hv_03"))
    assert segments.window == protocol.Window(20, 160)  # stability: measured from the take-over
    assert sorted(overrides) == list(range(130, 150))  # the forced HV's 2 s
    assert overrides[130].vehicle_ids == ["hv_01"] and overrides[130].accel_mps2[0] == -3.0
    assert steps == 160
    assert segments.steps() == {"takeover_step": 20, "stable_step": 20, "standard_perturbation_step": 130,
                                "response_end_step": 160, "window_start_step": 20, "window_end_step": 160}


def test_an_unstable_ring_has_no_standard_perturbation():
    wavy = lambda k: np.array([5.0, 6.0, 5.0, 6.0, 5.0, 6.0])  # speed spread 0.55 m/s
    segments, overrides, steps = drive(request(protocol="stability", **SHORT), StandIn(RING, wavy))
    assert segments.settling == protocol.Settling(20, 220, False, None)  # the whole 200-step horizon
    assert segments.standard_perturbation is None and segments.window == protocol.Window(20, 220)
    assert overrides == {} and steps == 220


def test_a_perturbed_ring_measures_after_the_response():
    segments, _, steps = drive(request(window_s=5.0, **SHORT), StandIn(RING, lambda k: 5.0))
    assert segments.window.start_step == segments.standard_perturbation.end_step == 160
    assert segments.window.end_step == steps == 210


def test_the_bottleneck_fills_then_perturbs_so_that_the_response_ends_at_the_window():
    r = request(env="bottleneck", penetration=0.2, protocol="stability", warmup_steps=10, fill_steps=80,
                response_s=5.0, window_s=5.0)
    segments, overrides, steps = drive(r, StandIn([HV, RV, HV, HV], lambda k: 5.0))
    assert segments.warm_up == protocol.WarmUp(0, 10)
    assert segments.settling == protocol.Settling(10, 70, None, None)
    std = segments.standard_perturbation
    assert (std.start_step, std.end_step, std.vehicles.lead, std.vehicles.rvs) == (70, 80, "hv_02", ("rv_01",))
    assert sorted(overrides) == [70, 71, 72, 73]  # 2 s at dt 0.5
    assert segments.window == protocol.Window(80, 90) and steps == 90

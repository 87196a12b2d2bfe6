"""Classic RV controllers (docs/method.md §3) on hand-made inputs with worked answers; no SUMO."""
import numpy as np
import pytest

from endurl.drivers.base import RVInputs
from endurl.drivers.controllers import (
    BilateralControl,
    FollowerStopper,
    LinearACC,
    PIWithSaturation,
    VehicleMemory,
    ring_desired_speed,
)
from endurl.experiments.protocol.controllers import controller_names, desired_speed, make_controller
from endurl.sim.networks import BottleneckNetwork, RingNetwork

INF, NAN = np.inf, np.nan


def rv(speed, leader_speed, gap, follower_speed=None, follower_gap=None, dt=1.0, ids=None):
    speed = np.atleast_1d(np.asarray(speed, float))
    n = len(speed)
    full = lambda x, fill: np.full(n, fill) if x is None else np.atleast_1d(np.asarray(x, float))
    return RVInputs(ids=ids or [f"rv_{i:02d}" for i in range(n)], speed=speed,
                    leader_speed=full(leader_speed, NAN), gap=full(gap, INF),
                    follower_speed=full(follower_speed, NAN), follower_gap=full(follower_gap, INF), dt=dt)


# -- FollowerStopper ------------------------------------------------------------------------------
def test_follower_stopper_bands_worked():
    # U = 5, v = 4, v_l = 3: Δv₋ = −1, so Δx1 = 4.5 + 1/3 = 4.8333, Δx2 = 5.25 + 1/2 = 5.75,
    # Δx3 = 6 + 1/1 = 7; the band speed is min(max(v_l, 0), U) = 3. dt = 1: a = v_cmd − v.
    fs = FollowerStopper(desired_speed=5.0)
    inputs = rv([4.0] * 4, [3.0] * 4, [4.0, 5.0, 6.5, 10.0])
    band2 = 3.0 * (5.0 - 4.8333333) / (5.75 - 4.8333333)  # 0.54545
    band3 = 3.0 + (5.0 - 3.0) * (6.5 - 5.75) / (7.0 - 5.75)  # 4.2
    assert fs.command_speed(inputs) == pytest.approx([0.0, band2, band3, 5.0], abs=1e-6)
    # a = v_cmd − v, bounded to ±3: −4 → −3, −3.45 → −3, 0.2, 1
    assert fs.accelerations(inputs) == pytest.approx([-3.0, -3.0, band3 - 4.0, 1.0], abs=1e-6)


def test_follower_stopper_opening_gap_has_plain_thresholds_and_no_leader_means_U():
    # v_l ≥ v: Δv₋ = 0, thresholds 4.5/5.25/6: gap 5.0 is in band 2 with v = min(v_l, U) = 5
    fs = FollowerStopper(desired_speed=5.0)
    a = fs.accelerations(rv([4.0, 4.0], [6.0, NAN], [5.0, INF]))
    assert a == pytest.approx([5.0 * (5.0 - 4.5) / 0.75 - 4.0, 1.0])


# -- PI with saturation ---------------------------------------------------------------------------
def test_piws_first_and_second_step_worked():
    pi = PIWithSaturation()
    # fresh: history [5] → U = 5; v_target = 5 + 1·clip((18.5−7)/23) = 5.5; Δx_s = max(2·1, 4) = 4,
    # α = clip((18.5−4)/2) = 1, β = 0.5; v_cmd = 0.5·5.5 + 0.5·5 (previous command = own speed) = 5.25
    a1 = pi.accelerations(rv(5.0, 6.0, 18.5))
    assert a1[0] == pytest.approx(0.25)
    # history [5, 5.25] → U = 5.125; v_target = 5.125 + 12/23; v_cmd = 0.5·v_target + 0.5·5.25
    a2 = pi.accelerations(rv(5.25, 6.0, 19.0))
    v_cmd = 0.5 * (5.125 + 12 / 23) + 0.5 * 5.25
    assert a2[0] == pytest.approx(v_cmd - 5.25)


def test_piws_close_gap_blends_in_the_leader_speed():
    # v = 5, v_l = 4, gap 5: Δx_s = max(−2, 4) = 4, α = 0.5, β = 0.75, v_target = U = 5:
    # v_cmd = 0.75·(0.5·5 + 0.5·4) + 0.25·5 = 4.625
    a = PIWithSaturation().accelerations(rv(5.0, 4.0, 5.0))
    assert a[0] == pytest.approx(4.625 - 5.0)


def test_piws_speed_history_is_the_last_38_seconds():
    # free road (α = 1, β = 0.5): v_cmd_t = 0.5·(U_t + 1) + 0.5·v_cmd_{t−1}, U_t = mean of the last 38 speeds
    pi = PIWithSaturation()
    speeds = np.arange(45, dtype=float) * 0.1
    v_cmd = speeds[0]
    for t, v in enumerate(speeds):
        a = pi.accelerations(rv(v, NAN, INF))
        U = speeds[max(0, t - 37): t + 1].mean()
        v_cmd = 0.5 * (U + 1.0) + 0.5 * v_cmd
        assert a[0] == pytest.approx(np.clip(v_cmd - v, -3, 3))


def test_piws_memory_follows_the_vehicle_id():
    alone, mixed = PIWithSaturation(), PIWithSaturation()
    for v in (5.0, 5.5, 6.0):
        ref = alone.accelerations(rv(v, 6.0, 12.0, ids=["a"]))
        # "a" shares the controller with others that come and go and change order
        got = mixed.accelerations(rv([4.0, v], [4.0, 6.0], [9.0, 12.0], ids=[f"x{v}", "a"]))
        assert got[1] == pytest.approx(ref[0])
    mixed.reset()
    assert mixed.accelerations(rv(5.0, 6.0, 18.5, ids=["a"]))[0] == pytest.approx(0.25)  # fresh again


# -- Bilateral control ----------------------------------------------------------------------------
def test_bcm_worked_with_and_without_follower():
    # s = 10, h_f = 8, v_l = 6, v = 5, v_f = 4, v_des = 5.5: a = 2 + (1 − 1) + 0.5 = 2.5
    bcm = BilateralControl(desired_speed=5.5)
    a = bcm.accelerations(rv([5.0, 5.0, 5.0], [6.0, 6.0, NAN], [10.0, 10.0, INF], [4.0, NAN, 4.0], [8.0, INF, 8.0]))
    # no follower: spacing and follower terms vanish: (6 − 5) + 0.5 = 1.5
    # no leader: spacing and leader terms vanish: −(5 − 4) + 0.5 = −0.5
    assert a == pytest.approx([2.5, 1.5, -0.5])
    assert bcm.accelerations(rv(5.0, 6.0, 20.0, 5.0, 5.0))[0] == 3.0  # bounded


# -- Linear ACC -----------------------------------------------------------------------------------
def test_lacc_ring_gains_and_first_order_lag():
    # s = 10, v = 5, v_l = 6: e_x = 10 − 1.4·5 = 3, a_cmd = 0.4·3 + 0.7·1 = 1.9; ring dt = τ → a = a_cmd
    assert LinearACC().accelerations(rv(5.0, 6.0, 10.0, dt=0.1))[0] == pytest.approx(1.9)
    lag = LinearACC(tau_s=0.2)  # r = dt/τ = 0.5: a = 0.5·0 + 0.5·1.9, then 0.5·0.95 + 0.5·1.9
    assert lag.accelerations(rv(5.0, 6.0, 10.0, dt=0.1))[0] == pytest.approx(0.95)
    assert lag.accelerations(rv(5.0, 6.0, 10.0, dt=0.1))[0] == pytest.approx(1.425)


def test_lacc_lag_is_capped_in_the_bottleneck_and_no_leader_is_free_road():
    # bottleneck gains, dt = 0.5 > τ: r = 1, no divergence: e_x = 12 − 1·6 = 6, a = 0.3·6 + 0.4·(−1) = 1.4
    lacc = LinearACC(k1=0.3, k2=0.4, headway_s=1.0)
    for _ in range(3):
        a = lacc.accelerations(rv([6.0, 6.0], [5.0, NAN], [12.0, INF], dt=0.5))
        assert a == pytest.approx([1.4, 3.0])


# -- memory, calibration, registry ----------------------------------------------------------------
def test_vehicle_memory_keeps_rows_by_id():
    m = VehicleMemory(x=())
    assert m.align(["a", "b"]).tolist() == [True, True]
    m["x"] = np.array([1.0, 2.0])
    assert m.align(["b", "c", "a"]).tolist() == [False, True, False]
    assert m["x"].tolist() == [2.0, 0.0, 1.0]
    m.align(["c"])  # a and b left: their rows are gone
    assert m.align(["a", "c"]).tolist() == [True, False]


def test_desired_speed_is_94_percent_of_the_idm_equilibrium():
    # docs/method.md §3: ≈ 0.94 × 4.82 m/s at L = 260 m; the equilibrium speed grows with the ring
    assert ring_desired_speed(260.0) == pytest.approx(0.94 * 4.82, abs=0.01)
    assert ring_desired_speed(22000 / 81) > ring_desired_speed(260.0)
    assert desired_speed("bottleneck", BottleneckNetwork()) == 5.0
    with pytest.raises(ValueError, match="^length"):
        ring_desired_speed(100.0)


def test_registry_builds_each_classic_controller():
    ring, bn = RingNetwork(), BottleneckNetwork(penetration=0.2)
    assert {"idm", "fs", "piws", "bcm", "lacc"} <= set(controller_names())
    assert make_controller("idm", "ring", ring) is None
    assert make_controller("fs", "ring", ring).desired_speed == pytest.approx(ring_desired_speed(260.0))
    assert make_controller("bcm", "bottleneck", bn).desired_speed == 5.0
    assert (make_controller("lacc", "ring", ring).k1, make_controller("lacc", "bottleneck", bn).k1) == (0.4, 0.3)
    for name in ("fs", "piws", "bcm", "lacc"):
        c = make_controller(name, "ring", ring)
        c.reset()
        a = c.accelerations(rv([4.0, 4.0], [4.0, 4.0], [7.0, 7.0], [4.0, 4.0], [7.0, 7.0], dt=0.1))
        assert a.shape == (2,) and np.all(np.abs(a) <= 3.0)


@pytest.mark.parametrize("args,field", [(("teleport", "ring"), "controller"), (("fs", "highway"), "env")])
def test_registry_rejects_unknown_names(args, field):
    with pytest.raises(ValueError, match=f"^{field}"):
        make_controller(*args, RingNetwork())


def test_classic_controllers_reject_options():
    with pytest.raises(ValueError, match="^checkpoint: unknown option"):
        make_controller("fs", "ring", RingNetwork(), checkpoint="/tmp/x")


# -- the safe-approach bound of a learned leader (drivers/base.py) -----------------------------------
def test_safe_approach_brakes_at_the_needed_rate_once_it_reaches_the_onset():
    from endurl.drivers.base import safe_approach

    # 4 m/s on a stopped leader 15 m ahead: (4 − 0)²/(2·(15 − 2)) = 0.615 m/s² ≥ 0.3 → at most −0.615;
    # closing at 0.1 m/s: need 0.0004 → the command is kept; no leader, or opening: kept; a braking
    # command harder than the need is kept; gap at the margin: the need is huge (the caller bounds to −3)
    a = safe_approach([1.0, 1.0, 0.5, 0.2, -2.0, 0.0], [4, 4, 4, 4, 4, 4], [15, 15, INF, 5, 15, 2.0],
                      [0, 3.9, NAN, 4.5, 0, 0])
    assert a[:5] == pytest.approx([-16 / 26, 1.0, 0.5, 0.2, -2.0]) and a[5] < -1000


def test_safe_approach_to_a_stopped_leader_keeps_ttc_above_the_sqrt_2_margin_over_onset():
    from endurl.drivers.base import SAFE_APPROACH_MARGIN_M, SAFE_APPROACH_ONSET_MPS2, safe_approach
    from endurl.drivers.idm import idm_acceleration

    def approach(law):  # 3.8 m/s onto a stopped leader 30 m ahead, dt 0.1 s: (worst TTC, v, gap at the end)
        v, gap, dt, worst = 3.8, 30.0, 0.1, np.inf
        for _ in range(400):
            v = max(0.0, v + max(float(law(v, gap)), -3.0) * dt)
            gap -= v * dt
            if v > 0:
                worst = min(worst, gap / v)
        return worst, v, gap

    worst, v, gap = approach(lambda v, gap: safe_approach(0.0, v, gap, 0.0))  # a policy that coasts
    floor = np.sqrt(2 * SAFE_APPROACH_MARGIN_M / SAFE_APPROACH_ONSET_MPS2)  # 3.65 s
    assert v == 0.0 and gap > SAFE_APPROACH_MARGIN_M - 0.1  # stopped at the margin, no collision
    assert worst == pytest.approx(floor, rel=0.05)
    idm_worst, _, _ = approach(lambda v, gap: idm_acceleration(np.array([v]), np.array([gap]), np.array([0.0]))[0])
    assert idm_worst < floor - 1.0  # the IDM brakes later and harder

"""Rewards of the EnduRL robot vehicles (docs/method.md §5) and of the RL+L baseline (docs/method.md §3).

Pure numpy, vectorised over RVs: ``accel`` and ``stage`` may be scalars or arrays of the same
shape (one entry per RV), ``stage`` holds :class:`endurl.csc.labels.CongestionStage` values.

Choices where the paper is silent (written down once, here):

- ``a_n`` is the acceleration the RV commanded this step (the policy's action bounded to
  ±3 m/s²): the agent is rewarded for what it chose. (Tried and measured: SUMO's *realised*
  acceleration, as the reference's ``get_realized_accel``, made the safety+stability leader learn
  to stop the ring — mean speed 0.002 m/s after 1.3 M steps: with every wave-induced braking
  charged, standing still is the best it finds.)
- ``c`` is the CSC output in the observation the action was chosen from (the stage the agent
  acted upon).
- Ring ``v*`` uses the speeds after the step (the outcome of the action).
- Platoon followers (``λ6..λ9``): ``r_p`` is the follower's bumper-to-bumper gap (m) to the
  vehicle ahead of it in the platoon and ``r_v = −|Δv|`` (m/s) its speed mismatch with that
  vehicle, as in the reference code; with ``λ6 = −2``, ``λ7 = 4`` the best platoon is tight and
  speed-matched: ``r = −2·gap − 4·|Δv| − 4·|a| + 10``.
"""
from __future__ import annotations

import numpy as np

from endurl.csc.labels import CongestionStage
from endurl.metrics.safety import CRITICAL_TTC_S, ttc_s

# docs/method.md §5
LAMBDA_1 = -10.0  # efficiency: accelerating while Congested
LAMBDA_2 = -10.0  # efficiency: decelerating while Leaving
LAMBDA_3 = -5.0  # safety+stability (ring): any acceleration while Forming
LAMBDA_4 = -4.0  # safety+stability (bottleneck): speed while Forming/Congested/Undefined
LAMBDA_5 = -20.0  # safety+stability (bottleneck): not braking while Forming/Congested/Undefined
LAMBDA_6 = -2.0  # follower: gap to the platoon
LAMBDA_7 = 4.0  # follower: (negative) speed mismatch with the platoon
LAMBDA_8 = -4.0  # follower: |acceleration|
LAMBDA_9 = 10.0  # follower: constant offset
SAFETY_SPEED_WEIGHT = 0.15  # safety+stability (ring): the weight of v*
# docs/method.md §3 (Wu et al.)
RL_LOCAL_SPEED_WEIGHT = 0.2
RL_LOCAL_ACCEL_WEIGHT = 4.0

# Platoon followers, "headway" form (docs/method.md §5, §8): the gap term charges the distance to a
# target gap s0 + T·v instead of the gap itself. SUMO's safe-speed check (RV tau 1 s, decel
# 7.5 m/s²) lets a car follow at equal speed only with gap ≥ tau·v, so the paper's −2·gap drives
# followers to the gap floor where SUMO brakes them on most steps; T = 1.2 s keeps the platoon
# tight but above that floor.
FOLLOWER_STANDSTILL_GAP_M = 2.0
FOLLOWER_TIME_HEADWAY_S = 1.2
FOLLOWER_REWARDS = ("paper", "headway")

REWARD_KINDS = ("safety", "efficiency")
REWARD_ACCELS = ("commanded", "realised", "larger")
# ring safety+stability: when the Forming penalty applies (docs/method.md §5: always; the reference code:
# only while the RV does not brake, ``a_n ≥ 0``, "if congestion is forming, penalize acceleration";
# "beyond_zone": always, and also in No vehicle, docs/method.md §8)
FORMING_PENALTIES = ("always", "accelerating", "beyond_zone")
# ring safety+stability: how its two acceleration terms grow with |a| (docs/method.md §5: "abs", |a|;
# "square": a² in (m/s²)², equal at 1 m/s², so that braking gently and early costs less than
# braking hard and late; docs/method.md §8)
ACCEL_CHARGES = ("abs", "square")


def check_reward_kind(kind: str) -> str:
    if kind not in REWARD_KINDS:
        raise ValueError(f"reward: unknown reward kind {kind!r} (choose from {', '.join(REWARD_KINDS)})")
    return kind


def check_reward_accel(which: str) -> str:
    if which not in REWARD_ACCELS:
        raise ValueError(f"reward_accel: must be one of {', '.join(REWARD_ACCELS)}, got {which!r}")
    return which


def check_forming_penalty(which: str) -> str:
    if which not in FORMING_PENALTIES:
        raise ValueError(f"forming_penalty: must be one of {', '.join(FORMING_PENALTIES)}, got {which!r}")
    return which


def check_accel_charge(which: str) -> str:
    if which not in ACCEL_CHARGES:
        raise ValueError(f"accel_charge: must be one of {', '.join(ACCEL_CHARGES)}, got {which!r}")
    return which


def accel_magnitude(accel, which: str = "abs"):
    """What the ring safety+stability reward's ``|a|`` terms charge: ``|a|`` (the paper) or ``a²``
    ("square", per (m/s²)²). Under ``|a|`` a stop from speed v costs ``4·v/dt`` whatever the braking
    profile, so braking late costs no more than braking early; under ``a²`` braking at b for the
    ``v/b`` seconds it takes costs ``4·b·v/dt``, so the gentler, earlier stop is the cheaper one."""
    a = np.asarray(accel, dtype=float)
    return np.abs(a) if check_accel_charge(which) == "abs" else a * a


def charged_accel(which: str, commanded, realised):
    """The ``a_n`` a ring leader's reward charges: the ``commanded`` acceleration, the ``realised``
    one (SUMO's safe-speed braking included), or the ``larger`` in magnitude of the two (SUMO's
    braking for the RV is charged, and so is a command it could not follow, e.g. braking at a
    standstill)."""
    if check_reward_accel(which) == "commanded":
        return commanded
    if which == "realised":
        return realised
    return np.where(np.abs(realised) > np.abs(commanded), realised, commanded)


def ttc_penalty(gap_m, speed_mps, leader_speed_mps, below_s: float = CRITICAL_TTC_S, weight: float = 1.0):
    """``−weight·max(0, below_s − TTC)``: ``weight`` per second of time to collision below ``below_s`` (default
    the critical 4 s of docs/method.md §6.1; an option of the ring leader's reward, not in the paper's
    method, docs/method.md §5). The paper's reward charges ``|a|`` whatever the braking profile, so
    braking late for a slowing leader (or letting SUMO brake) costs no more than braking early; this
    term is what makes early braking pay."""
    return -check_weight(weight, "ttc_penalty_weight") * np.maximum(0.0, below_s - ttc_s(gap_m, speed_mps, leader_speed_mps))


def long_gap_penalty(gap_m, above_m: float):
    """``−max(0, gap − G)/G`` with G = ``above_m``: 1 per G metres of gap beyond G (an option of
    the ring leader's reward, not in the paper, docs/method.md §5.1). On the ring every metre the
    leader keeps in front of it is taken from the others' gaps, which sets the speed the ring
    can flow at (docs/method.md §8, the crawling ring)."""
    g = check_long_gap_above(above_m)
    return -np.maximum(0.0, np.asarray(gap_m, dtype=float) - g) / g


def check_long_gap_above(above_m) -> float:
    if isinstance(above_m, bool) or not isinstance(above_m, (int, float)) or not 0 < above_m < float("inf"):
        raise ValueError(f"long_gap_penalty_m: must be a gap in metres > 0, got {above_m!r}")
    return float(above_m)


def check_weight(weight, name: str) -> float:
    """A reward option's weight or charge ``name`` (a finite number ≥ 0; 0: the term is off)."""
    if isinstance(weight, bool) or not isinstance(weight, (int, float)) or not 0 <= weight < float("inf"):
        raise ValueError(f"{name}: must be a number ≥ 0, got {weight!r}")
    return float(weight)


def check_ttc_penalty_below(below_s) -> float:
    if isinstance(below_s, bool) or not isinstance(below_s, (int, float)) or not 0 < below_s <= 60:
        raise ValueError(f"ttc_penalty_below_s: must be a number of seconds in (0, 60], got {below_s!r}")
    return float(below_s)


def ring_target_speed(speeds_mps) -> float:
    """``v* = (4/(3n))·Σ v_i`` over all n vehicles of the ring (docs/method.md §5)."""
    v = np.asarray(speeds_mps, dtype=float)
    if v.size == 0:
        raise ValueError("speeds_mps: the ring needs at least one vehicle")
    return float(4.0 / (3.0 * v.size) * v.sum())


def efficiency_reward(v_star, accel, stage):
    """``0.75·v* − 2|a|``; Congested and ``a > 0``: ``+ min(−1, λ1|a|)``; Leaving and ``a < 0``:
    ``+ λ2|a|`` (docs/method.md §5, ring and bottleneck)."""
    a, c = np.asarray(accel, dtype=float), np.asarray(stage)
    mag = np.abs(a)
    r = 0.75 * np.asarray(v_star, dtype=float) - 2.0 * mag
    r = r + ((c == CongestionStage.CONGESTED) & (a > 0)) * np.minimum(-1.0, LAMBDA_1 * mag)
    return r + ((c == CongestionStage.LEAVING) & (a < 0)) * (LAMBDA_2 * mag)


def safety_stability_ring_reward(v_star, accel, stage, forming_penalty: str = "always",
                                 speed_weight: float = SAFETY_SPEED_WEIGHT, accel_charge: str = "abs"):
    """``0.15·v* − 4|a|``; Forming: ``+ min(−1, λ3|a|)`` (docs/method.md §5, ring). ``forming_penalty``
    "accelerating" applies that term only when ``a ≥ 0`` (the reference code's rule); "beyond_zone"
    also in No vehicle, a leader beyond the 50 m sensing zone (docs/method.md §8). ``speed_weight``
    replaces the 0.15 (docs/method.md §8: at 0.15 a ring at half IDM's speed is as good as a moving one);
    ``accel_charge`` "square" charges ``a²`` where the paper charges ``|a|`` (:func:`accel_magnitude`)."""
    a = np.asarray(accel, dtype=float)
    mag = accel_magnitude(a, accel_charge)
    r = check_weight(speed_weight, "speed_weight") * np.asarray(v_star, dtype=float) - 4.0 * mag
    c = np.asarray(stage)
    forming = c == CongestionStage.FORMING
    which = check_forming_penalty(forming_penalty)
    if which == "accelerating":
        forming = forming & (a >= 0)
    elif which == "beyond_zone":
        forming = forming | (c == CongestionStage.NO_VEHICLE)
    return r + forming * np.minimum(-1.0, LAMBDA_3 * mag)


# bottleneck safety+stability: what its Forming/Congested/Undefined speed term charges (docs/method.md §5:
# "own", the RV's speed; "closing": only its closing speed on the leader, docs/method.md §8)
RISKY_SPEEDS = ("own", "closing")


def check_risky_speed(which: str) -> str:
    if which not in RISKY_SPEEDS:
        raise ValueError(f"risky_speed: must be one of {', '.join(RISKY_SPEEDS)}, got {which!r}")
    return which


def safety_stability_bottleneck_reward(v_star, speed, accel, stage, risky_speed: str = "own", closing=None):
    """``0.5·v* − 4|a|``; Forming/Congested/Undefined: ``+ λ4·v_n``, and if also ``a ≥ 0``
    ``+ min(−2, λ5|a|)`` (docs/method.md §5, bottleneck, where ``v* = v_n``). ``risky_speed``
    "closing" charges ``λ4·closing`` (``max(0, v − v_leader)``) there instead of ``λ4·v_n``, and the
    not-braking term only while closing."""
    a, c = np.asarray(accel, dtype=float), np.asarray(stage)
    mag = np.abs(a)
    r = 0.5 * np.asarray(v_star, dtype=float) - 4.0 * mag
    risky = (c == CongestionStage.FORMING) | (c == CongestionStage.CONGESTED) | (c == CongestionStage.UNDEFINED)
    if check_risky_speed(risky_speed) == "closing":
        if closing is None:
            raise ValueError("closing: risky_speed 'closing' needs each RV's closing speed on its leader (m/s)")
        closing = np.maximum(0.0, np.asarray(closing, dtype=float))
        r = r + risky * (LAMBDA_4 * closing)
        return r + (risky & (a >= 0) & (closing > 0)) * np.minimum(-2.0, LAMBDA_5 * mag)
    r = r + risky * (LAMBDA_4 * np.asarray(speed, dtype=float))
    return r + (risky & (a >= 0)) * np.minimum(-2.0, LAMBDA_5 * mag)


def ring_leader_reward(kind: str, speeds_mps, accel, stage, forming_penalty: str = "always",
                       speed_weight: float = SAFETY_SPEED_WEIGHT, accel_charge: str = "abs"):
    """The ring leader's reward of ``kind`` ("safety": safety+stability, "efficiency")."""
    v_star = ring_target_speed(speeds_mps)
    if check_reward_kind(kind) == "safety":
        return safety_stability_ring_reward(v_star, accel, stage, forming_penalty, speed_weight, accel_charge)
    return efficiency_reward(v_star, accel, stage)


def bottleneck_rv_reward(kind: str, speed, accel, stage, risky_speed: str = "own", closing=None):
    """The rewards of docs/method.md §5 in the bottleneck (``v* = v_n``): efficiency or safety+stability, per RV."""
    if check_reward_kind(kind) == "safety":
        return safety_stability_bottleneck_reward(speed, speed, accel, stage, risky_speed, closing)
    return efficiency_reward(speed, accel, stage)


def check_follower_reward(which: str) -> str:
    if which not in FOLLOWER_REWARDS:
        raise ValueError(f"follower_reward: must be one of {', '.join(FOLLOWER_REWARDS)}, got {which!r}")
    return which


def check_time_headway(headway_s) -> float:
    if isinstance(headway_s, bool) or not isinstance(headway_s, (int, float)) or not 0 < headway_s <= 5:
        raise ValueError(f"follower_time_headway_s: must be a number of seconds in (0, 5], got {headway_s!r}")
    return float(headway_s)


def follower_target_gap(speed_mps, headway_s: float = FOLLOWER_TIME_HEADWAY_S):
    """``s0 + T·v``: the gap a "headway" follower is rewarded for holding (FOLLOWER_* above; T the
    ``headway_s``)."""
    return FOLLOWER_STANDSTILL_GAP_M + check_time_headway(headway_s) * np.asarray(speed_mps, dtype=float)


def headway_follower_reward(gap_m, speed_mps, speed_mismatch_mps, accel,
                            headway_s: float = FOLLOWER_TIME_HEADWAY_S):
    """``λ6·|gap − (s0 + T·v)| + λ7·r_v + λ8·|a| + λ9``: the follower reward with the gap term
    measured from the target gap (docs/method.md §8). ``accel`` should be the larger in magnitude
    of the commanded and the realised acceleration, so SUMO's braking for the follower is charged."""
    r_p = np.abs(np.asarray(gap_m, dtype=float) - follower_target_gap(speed_mps, headway_s))
    r_v = -np.abs(np.asarray(speed_mismatch_mps, dtype=float))
    return LAMBDA_6 * r_p + LAMBDA_7 * r_v + LAMBDA_8 * np.abs(np.asarray(accel, dtype=float)) + LAMBDA_9


def platoon_follower_reward(gap_m, speed_mismatch_mps, accel):
    """``λ6·r_p + λ7·r_v + λ8·|a| + λ9`` with ``r_p`` the gap (m) to the vehicle ahead in the
    platoon and ``r_v = −|Δv|`` (docs/method.md §5; signs: a tight, speed-matched platoon is best)."""
    r_p = np.asarray(gap_m, dtype=float)
    r_v = -np.abs(np.asarray(speed_mismatch_mps, dtype=float))
    return LAMBDA_6 * r_p + LAMBDA_7 * r_v + LAMBDA_8 * np.abs(np.asarray(accel, dtype=float)) + LAMBDA_9


def rl_local_reward(speeds_mps, rv_accel, accel_weight: float = RL_LOCAL_ACCEL_WEIGHT) -> float:
    """RL+L (Wu et al., docs/method.md §3): ``0.2·mean(v_all) − 4·mean|a_RV|``; ``accel_weight``
    replaces the 4 (docs/method.md §8: FLOW's code carries 0.25 beside it)."""
    v = np.asarray(speeds_mps, dtype=float)
    a = np.abs(np.asarray(rv_accel, dtype=float))
    if v.size == 0 or a.size == 0:
        raise ValueError("speeds_mps/rv_accel: need at least one vehicle and one RV")
    return float(RL_LOCAL_SPEED_WEIGHT * v.mean() - accel_weight * a.mean())

"""The classic robot-vehicle controllers of docs/method.md §3: FollowerStopper, PI with saturation,
Bilateral Control Module and Linear ACC.

Every controller implements :class:`endurl.drivers.base.RVController`: it is vectorised over
the RVs of a step and keeps its memory (PIwS's speed history and command, LACC's lagged
acceleration) in rows keyed by vehicle id (:class:`VehicleMemory`), because RVs enter and
leave the bottleneck. A vehicle seen for the first time starts from a fresh row.

Missing neighbours (gap ``inf``, speed ``nan`` in :class:`RVInputs`) are handled per law and
written down in each class; the paper is silent on them.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from endurl.drivers.base import RV_ACCEL_BOUND_MPS2, RVInputs, bound_rv_accel
from endurl.drivers.idm import IDMParams, idm_equilibrium_speed
from endurl.sim.networks import RING_VEHICLES, VEHICLE_LENGTH_M

DESIRED_SPEED_FRACTION = 0.94  # docs/method.md §3: FS/BCM desired speed = 0.94 · IDM equilibrium speed (ring)
BOTTLENECK_DESIRED_SPEED_MPS = 5.0  # docs/method.md §3: FS/BCM desired speed in the bottleneck


def ring_desired_speed(length_m: float, n_vehicles: int = RING_VEHICLES, vehicle_length_m: float = VEHICLE_LENGTH_M,
                       idm: IDMParams = IDMParams()) -> float:
    """FS's U and BCM's v_des in the ring: ``0.94 · v_eq(L)`` (docs/method.md §3; 4.53 m/s at 260 m).

    ``v_eq`` is the IDM equilibrium speed at the uniform bumper-to-bumper gap
    ``L/n − vehicle length`` (HV minGap 0 in the ring, docs/method.md §1.1).
    """
    gap = length_m / n_vehicles - vehicle_length_m
    if gap <= 0:
        raise ValueError(f"length: a {length_m} m ring cannot hold {n_vehicles} vehicles of {vehicle_length_m} m")
    return DESIRED_SPEED_FRACTION * idm_equilibrium_speed(gap, idm)


class VehicleMemory:
    """Per-vehicle state rows (numpy arrays) aligned with the RV ids of the latest call.

    ``align(ids)`` reorders the rows to ``ids``: rows of vehicles that are gone are dropped,
    new vehicles get zero rows and are flagged ``fresh`` so the controller can initialise them.
    """

    def __init__(self, **shapes: tuple[int, ...]) -> None:
        self.shapes = shapes
        self.reset()

    def reset(self) -> None:
        self.ids: list[str] = []
        self.arrays: dict[str, np.ndarray] = {k: np.zeros((0, *s)) for k, s in self.shapes.items()}

    def align(self, ids: list[str]) -> np.ndarray:
        if ids == self.ids:
            return np.zeros(len(ids), dtype=bool)
        position = {v: i for i, v in enumerate(self.ids)}
        src = np.fromiter((position.get(v, -1) for v in ids), np.int64, len(ids))
        fresh = src < 0
        for name, old in self.arrays.items():
            new = np.zeros((len(ids), *self.shapes[name]))
            new[~fresh] = old[src[~fresh]]
            self.arrays[name] = new
        self.ids = list(ids)
        return fresh

    def __getitem__(self, name: str) -> np.ndarray:
        return self.arrays[name]

    def __setitem__(self, name: str, value: np.ndarray) -> None:
        self.arrays[name] = value


def _leader_view(rv: RVInputs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(has_leader, gap, leader_speed)`` with the leader's speed set to the own speed where
    there is no leader (so relative-speed terms vanish instead of turning into nan)."""
    has = np.isfinite(rv.gap) & np.isfinite(rv.leader_speed)
    return has, rv.gap, np.where(has, rv.leader_speed, rv.speed)


@dataclass
class FollowerStopper:
    """FollowerStopper (Stern et al. 2018), docs/method.md §3.

    Command speed ``0 / v·(Δx−Δx1)/(Δx2−Δx1) / v + (U−v)·(Δx−Δx2)/(Δx3−Δx2) / U`` over the
    bands of the gap Δx, ``v = min(max(v_l, 0), U)``, ``Δx_k = Δx_k⁰ + Δv₋²/(2 d_k)``;
    acceleration ``(v_cmd − v)/dt``. Without a leader the command is U.
    """

    desired_speed: float
    dx0: tuple[float, float, float] = (4.5, 5.25, 6.0)
    decel: tuple[float, float, float] = (1.5, 1.0, 0.5)
    name: str = "fs"

    def reset(self) -> None:
        pass

    def command_speed(self, rv: RVInputs) -> np.ndarray:
        has, gap, v_l = _leader_view(rv)
        U = self.desired_speed
        dv_minus = np.minimum(v_l - rv.speed, 0.0)
        dx1, dx2, dx3 = (x0 + dv_minus ** 2 / (2.0 * d) for x0, d in zip(self.dx0, self.decel))
        v = np.minimum(np.maximum(v_l, 0.0), U)
        with np.errstate(invalid="ignore"):
            cmd = np.select(
                [gap <= dx1, gap <= dx2, gap <= dx3],
                [np.zeros_like(v), v * (gap - dx1) / (dx2 - dx1), v + (U - v) * (gap - dx2) / (dx3 - dx2)],
                default=U,
            )
        return np.where(has, cmd, U)

    def accelerations(self, rv: RVInputs) -> np.ndarray:
        return bound_rv_accel((self.command_speed(rv) - rv.speed) / rv.dt)


@dataclass
class PIWithSaturation:
    """PI with saturation (Stern et al. 2018), docs/method.md §3.

    ``U`` = mean own speed over the last 38 s (the history starts when the controller takes
    over, as FLOW's controller does at its creation); ``v_target = U + v_catch·clip((Δx−g_l)/(g_u−g_l), 0, 1)``;
    ``v_cmd ← β(α·v_target + (1−α)·v_l) + (1−β)·v_cmd`` with ``α = clip((Δx − max(2Δv, 4))/γ, 0, 1)``,
    ``β = 1 − α/2``. A fresh vehicle's previous command is its own speed (FLOW starts from 0,
    which brakes hard at take-over). Without a leader α = 1 (free road).
    """

    history_s: float = 38.0
    gamma: float = 2.0
    g_l: float = 7.0
    g_u: float = 30.0
    v_catch: float = 1.0
    name: str = "piws"

    def __post_init__(self) -> None:
        self._memory: VehicleMemory | None = None
        self._dt: float | None = None

    def reset(self) -> None:
        self._memory = None

    def _mem(self, dt: float) -> VehicleMemory:
        if self._memory is None or self._dt != dt:
            window = max(1, int(round(self.history_s / dt)))
            self._memory = VehicleMemory(history=(window,), count=(), slot=(), v_cmd=())
            self._dt = dt
        return self._memory

    def accelerations(self, rv: RVInputs) -> np.ndarray:
        mem = self._mem(rv.dt)
        fresh = mem.align(rv.ids)
        mem["v_cmd"][fresh] = rv.speed[fresh]
        hist, window = mem["history"], mem["history"].shape[1]
        rows = np.arange(rv.n)
        hist[rows, mem["slot"].astype(np.int64)] = rv.speed  # ring buffer: overwrite the oldest
        mem["slot"] = (mem["slot"] + 1) % window
        mem["count"] = np.minimum(mem["count"] + 1, window)
        U = hist.sum(axis=1) / mem["count"]

        has, gap, v_l = _leader_view(rv)
        dx = np.where(has, gap, np.inf)
        v_target = U + self.v_catch * np.clip((dx - self.g_l) / (self.g_u - self.g_l), 0.0, 1.0)
        dx_s = np.maximum(2.0 * (v_l - rv.speed), 4.0)
        alpha = np.clip((dx - dx_s) / self.gamma, 0.0, 1.0)
        beta = 1.0 - 0.5 * alpha
        v_cmd = beta * (alpha * v_target + (1.0 - alpha) * v_l) + (1.0 - beta) * mem["v_cmd"]
        mem["v_cmd"] = v_cmd
        return bound_rv_accel((v_cmd - rv.speed) / rv.dt)


@dataclass
class BilateralControl:
    """Bilateral Control Module (Horn & Wang 2013), docs/method.md §3.

    ``a = k_d·(s − h_f) + k_v·((v_l − v) − (v − v_f)) + k_c·(v_des − v)``. A missing
    neighbour drops the terms that need it: without a follower (or leader) the spacing term and
    that side's relative speed vanish, leaving the other side and the speed term.
    """

    desired_speed: float
    k_d: float = 1.0
    k_v: float = 1.0
    k_c: float = 1.0
    name: str = "bcm"

    def reset(self) -> None:
        pass

    def accelerations(self, rv: RVInputs) -> np.ndarray:
        has_l, _, v_l = _leader_view(rv)
        has_f = np.isfinite(rv.follower_gap) & np.isfinite(rv.follower_speed)
        v_f = np.where(has_f, rv.follower_speed, rv.speed)
        spacing = np.where(has_l & has_f, rv.gap - np.where(has_f, rv.follower_gap, 0.0), 0.0)
        a = (self.k_d * spacing + self.k_v * ((v_l - rv.speed) - (rv.speed - v_f))
             + self.k_c * (self.desired_speed - rv.speed))
        return bound_rv_accel(a)


@dataclass
class LinearACC:
    """Linear ACC with constant time headway (Rajamani), docs/method.md §3.

    ``a_t = (1 − r)·a_{t−1} + r·a_cmd`` with ``a_cmd = k1·(s − h·v) + k2·(v_l − v)`` and the lag
    ratio ``r = min(dt/τ, 1)``: the paper's forward-Euler lag ``r = dt/τ`` is 1 in the ring
    (dt = τ = 0.1 s) and is capped at 1 in the bottleneck (dt = 0.5 s), where ``dt/τ = 5``
    would make the lag diverge. A fresh vehicle's previous acceleration is 0. Without a leader
    the command is the acceleration bound (free road, as FLOW's controller does).
    """

    k1: float = 0.4
    k2: float = 0.7
    headway_s: float = 1.4
    tau_s: float = 0.1
    name: str = "lacc"

    def __post_init__(self) -> None:
        self._memory = VehicleMemory(accel=())

    def reset(self) -> None:
        self._memory.reset()

    def accelerations(self, rv: RVInputs) -> np.ndarray:
        mem = self._memory
        mem.align(rv.ids)
        has, gap, v_l = _leader_view(rv)
        e_x = np.where(has, gap, 0.0) - self.headway_s * rv.speed
        a_cmd = np.where(has, self.k1 * e_x + self.k2 * (v_l - rv.speed), RV_ACCEL_BOUND_MPS2)
        r = min(rv.dt / self.tau_s, 1.0)
        a = (1.0 - r) * mem["accel"] + r * a_cmd
        mem["accel"] = a
        return bound_rv_accel(a)


LACC_RING_GAINS = {"k1": 0.4, "k2": 0.7, "headway_s": 1.4}  # docs/method.md §3, §8 (reference code's ring values)
LACC_BOTTLENECK_GAINS = {"k1": 0.3, "k2": 0.4, "headway_s": 1.0}  # docs/method.md §3 (paper appendix)

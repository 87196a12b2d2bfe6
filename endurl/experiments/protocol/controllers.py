"""Controller factories: each controller of ``endurl.drivers.registry`` →
``(env_name, network, **options) -> RVController | None``.

``None`` means no RV controller: the RV slots drive by IDM all run long ("idm", docs/method.md §3).
Classic controllers take no options; learned ones (``LEARNED_CONTROLLERS``, among them
"endurl_safety_shielded": the safety policy under the safe-approach bound) receive theirs, e.g. a
policy directory, through :func:`make_controller`'s ``**options`` (and so through
``endurl.experiments.protocol.run.evaluate(..., **options)``); a policy or CSC named in an
MLflow store (``models:/…``, a run id) is fetched to local files here
(:mod:`endurl.experiments.tracking.fetch`) before ``endurl.rl.controller`` builds the
controller from them. A factory must reject options it does not know with a ``ValueError``
naming the option, before any simulation starts.
"""
from __future__ import annotations

from collections.abc import Callable

from endurl.drivers.base import RVController
from endurl.drivers.controllers import (
    BOTTLENECK_DESIRED_SPEED_MPS,
    LACC_BOTTLENECK_GAINS,
    LACC_RING_GAINS,
    BilateralControl,
    FollowerStopper,
    LinearACC,
    PIWithSaturation,
    ring_desired_speed,
)
from endurl.drivers.registry import CONTROLLER_NAMES, CONTROLLERS, LEARNED_CONTROLLERS
from endurl.sim.networks import RING, VEHICLE_LENGTH_M, BottleneckNetwork, RingNetwork, check_network

Network = RingNetwork | BottleneckNetwork
ControllerFactory = Callable[..., "RVController | None"]


def controller_names() -> tuple[str, ...]:
    return CONTROLLER_NAMES


def check_controller(name: str) -> str:
    if name not in CONTROLLERS:
        raise ValueError(f"controller: unknown controller {name!r} (choose from {', '.join(CONTROLLER_NAMES)})")
    return name


def make_controller(name: str, env_name: str, network: Network, **options) -> RVController | None:
    """Build controller ``name`` for ``network`` of ``env_name`` ("ring" or "bottleneck")."""
    check_controller(name)
    check_network(env_name)
    return FACTORIES[name](env_name, network, **options)


def ring_rv_layout(name: str) -> str:
    """"platoon" or "spread": how controller ``name``'s RVs are placed on the ring."""
    return CONTROLLERS[check_controller(name)].ring_rv_layout


def _no_options(name: str, options: dict) -> None:
    if options:
        raise ValueError(f"{next(iter(options))}: unknown option for controller {name!r} (it takes none)")


def desired_speed(env_name: str, network: Network) -> float:
    """FS's U / BCM's v_des: 0.94·v_eq(L) in the ring, 5 m/s in the bottleneck (docs/method.md §3)."""
    if env_name == RING:
        return ring_desired_speed(network.length_m, network.n_vehicles, VEHICLE_LENGTH_M)
    return BOTTLENECK_DESIRED_SPEED_MPS


def _idm(env_name: str, network: Network, **options) -> None:
    _no_options("idm", options)


def _fs(env_name: str, network: Network, **options) -> FollowerStopper:
    _no_options("fs", options)
    return FollowerStopper(desired_speed(env_name, network))


def _piws(env_name: str, network: Network, **options) -> PIWithSaturation:
    _no_options("piws", options)
    return PIWithSaturation()


def _bcm(env_name: str, network: Network, **options) -> BilateralControl:
    _no_options("bcm", options)
    return BilateralControl(desired_speed(env_name, network))


def _lacc(env_name: str, network: Network, **options) -> LinearACC:
    _no_options("lacc", options)
    return LinearACC(**(LACC_RING_GAINS if env_name == RING else LACC_BOTTLENECK_GAINS))


# Learned controllers: options policy (a policy dir, an MLflow run id, a registered version
# models:/NAME@ALIAS or models:/NAME/VERSION, or "train:<name>" with trials_dir), csc (also a
# models:/ or runs:/ reference), tracking_uri (the store those are read from); see endurl.rl.controller.
def _learned(name: str) -> ControllerFactory:
    def factory(env_name: str, network: Network, **options):
        from endurl.experiments.tracking.fetch import local_references
        from endurl.rl.controller import check_learned_options, make_learned_controller

        check_learned_options(name, env_name, options)  # before any store is read
        return make_learned_controller(name, env_name, network, **local_references(options))

    return factory


FACTORIES: dict[str, ControllerFactory] = {"idm": _idm, "fs": _fs, "piws": _piws, "bcm": _bcm, "lacc": _lacc,
                                           **{name: _learned(name) for name in LEARNED_CONTROLLERS}}
if set(FACTORIES) != set(CONTROLLERS):
    raise RuntimeError(f"controller factories {sorted(FACTORIES)} do not match endurl.drivers.registry's "
                      f"controllers {sorted(CONTROLLERS)}")

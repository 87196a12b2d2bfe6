"""The stabilisation study of docs/method.md §6 (paper Table I): the fewest RVs that stabilise
the ring, :func:`min_stabilizing_rvs`, one :func:`endurl.experiments.protocol.run.evaluate`
under ``protocol="stability"`` per RV count tried."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

from endurl.experiments.protocol.run import _rv_controller, check_inputs, evaluate, write_figures
from endurl.sim.networks import RING_VEHICLES


@dataclass
class StabilizationStudy:
    """Minimum number of RVs that stabilises the ring, with the runs tried (fewest RVs first)."""

    controller: str
    density_veh_per_km: float | None
    seed: int
    min_rvs: int | None
    time_to_stabilize_s: float | None
    stable_mean_speed: float | None
    war: float | None
    tried: list[dict] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)


def min_stabilizing_rvs(controller: str, density: float | None = 81.0, seed: int = 0, max_rvs: int = 13,
                        min_rvs: int = 1, out_dir: Path | None = None, **options) -> StabilizationStudy:
    """Search the ring's RV count upwards from ``min_rvs`` to ``max_rvs`` for the fewest RVs
    that stabilise traffic within the horizon (``protocol="stability"``, docs/method.md §6 Table I).

    A controller without RVs of its own ("idm") is run once: its RV count changes nothing.
    ``options`` go to :func:`evaluate` (e.g. ``stabilization_horizon_s``, a policy checkpoint).
    With ``out_dir``, the figures of the last run tried (the stabilising one, when found) are
    written there.
    """
    for name, n in (("max_rvs", max_rvs), ("min_rvs", min_rvs)):
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"{name}: must be an integer ≥ 1, got {n!r}")
    if min_rvs > max_rvs:
        raise ValueError(f"min_rvs: must not exceed max_rvs ({min_rvs} > {max_rvs})")
    if "n_rv" in options or "profile" in options:
        raise ValueError(f"{'n_rv' if 'n_rv' in options else 'profile'}: set by the study itself")
    first = check_inputs("ring", controller, min_rvs / RING_VEHICLES, seed, density=density, protocol="stability",
                         n_rv=min_rvs, **options)
    no_rv_law = _rv_controller(first, first.network) is None
    counts = [min_rvs] if no_rv_law else range(min_rvs, max_rvs + 1)
    study = StabilizationStudy(controller, density, seed, None, None, None, None)
    r = None
    for n in counts:
        r = evaluate("ring", controller, n / RING_VEHICLES, seed, density=density, protocol="stability", n_rv=n,
                     **options)
        m = r.metrics
        study.tried.append({"n_rv": n, "stable": m.stable, "time_to_stabilize_s": m.time_to_stabilize_s,
                            "stable_mean_speed": m.stable_mean_speed, "war": m.war,
                            "collisions": m.collisions, "wall_s": m.wall_s})
        if m.stable:
            study.min_rvs = n
            study.time_to_stabilize_s = m.time_to_stabilize_s
            study.stable_mean_speed = m.stable_mean_speed
            study.war = m.war
            break
    if out_dir is not None and r is not None:
        write_figures(r, Path(out_dir))
    return study

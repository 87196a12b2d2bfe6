"""A perturbation profile fitted from car-following data (docs/method.md §2.3 → the profile of §2.2).

- intensity range ``[a_lo, a_hi]``: the ``tail``- and ``1 − tail``-quantiles of the event
  intensities (``tail`` = 0.5 % by default, so a few tracking glitches do not set the range);
- exclusion band: the event threshold (no event can be weaker than it);
- ``T_min``/``T_max``: the same quantiles of the event durations;
- frequency: events per 6 minutes of one vehicle's car-following, computed per 6-minute window
  of the data (windows with less than one vehicle-minute of car-following are ignored); the
  range is the floor of the lowest to the ceiling of the highest window rate. The sampler applies
  it to a whole network times the network's scale, as the paper does;
- network scale and vehicles per event: those of ``network`` (ring 1/1, bottleneck 3/4).
"""
from __future__ import annotations

import math

import numpy as np

from endurl.drivers.perturbation import FREQUENCY_WINDOW_S, NETWORK_SCALE, VEHICLES_PER_EVENT, PerturbationProfile
from endurl.realworld.carfollowing import CarFollowingData
from endurl.realworld.i24 import TrajectoryFormatError

DEFAULT_TAIL = 0.005
MIN_EVENTS = 10
MIN_WINDOW_CAR_FOLLOWING_S = 60.0


def window_rates(data: CarFollowingData, min_car_following_s: float = MIN_WINDOW_CAR_FOLLOWING_S) -> dict[int, float]:
    """Events per 6 minutes of one vehicle's car-following, per 6-minute window of the data."""
    events = data.events_by_window()
    return {w: events[w] / (t / FREQUENCY_WINDOW_S) for w, t in data.car_following_s_by_window.items()
            if t >= min_car_following_s}


def fit_profile(data: CarFollowingData, network: str = "ring", tail: float = DEFAULT_TAIL) -> PerturbationProfile:
    """The profile of docs/method.md §2.2 that the events of ``data`` describe (see the module docstring)."""
    if network not in NETWORK_SCALE:
        raise ValueError(f"network: unknown network {network!r} (ring or bottleneck)")
    if not 0 <= tail < 0.5:
        raise ValueError(f"tail: must be in [0, 0.5), got {tail}")
    ev = data.events
    where = ", ".join(data.paths)
    if len(ev) < MIN_EVENTS:
        raise TrajectoryFormatError(
            f"{where}: only {len(ev)} perturbation events beyond ±{data.config.event_threshold_mps2:g} m/s² "
            f"in the car-following samples; at least {MIN_EVENTS} are needed to fit a profile")
    a = ev["intensity_mps2"].to_numpy(dtype=float)
    d = ev["duration_s"].to_numpy(dtype=float)
    a_lo, a_hi = np.quantile(a, [tail, 1 - tail])
    t_min, t_max = np.quantile(d, [tail, 1 - tail])
    rates = window_rates(data) or window_rates(data, 0.0)
    f_lo = int(math.floor(min(rates.values()))) if rates else 0
    f_hi = int(math.ceil(max(rates.values()))) if rates else 0
    return PerturbationProfile.from_dict({
        "a_lo": round(float(a_lo), 3), "a_hi": round(float(a_hi), 3),
        "exclusion_band": data.config.event_threshold_mps2,
        "T_min": round(float(t_min), 3), "T_max": round(float(t_max), 3),
        "frequency_lo": f_lo, "frequency_hi": f_hi,
        "network_scale": NETWORK_SCALE[network], "vehicles_per_event": VEHICLES_PER_EVENT[network],
    }, source=f"profile fitted from {where}")

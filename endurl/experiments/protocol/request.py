"""One evaluation run of docs/method.md §7 as data: :class:`EvaluationRequest`.

The request names the cell (environment and its level, controller, penetration, seed,
protocol), the protocol's budgets and the controller's own options, and validates them before
SUMO starts. :func:`endurl.experiments.protocol.run.evaluate` runs one (or builds one from its
arguments), and the sweep's evaluate stage
(:meth:`endurl.experiments.sweeps.schema.EvaluateStage.requests`) builds one per grid cell,
with the stage's budgets (:func:`budget_options`), once: its trial carries it to the worker.
Errors are ``ValueError`` s naming the field (:meth:`EvaluationRequest.of`).
"""
from __future__ import annotations

from typing import Annotated, Any, Literal

import numpy as np
from pydantic import ConfigDict, Field, ValidationError, ValidationInfo, field_validator, model_validator

from endurl.drivers.perturbation import PerturbationProfile
from endurl.envs.scenario import BOTTLENECK_WARMUP_STEPS, RING_WARMUP_STEPS, ring_rv_count
from endurl.experiments.protocol.fields import (
    Density,
    EnvName,
    FieldError,
    Inflow,
    Seed,
    Share,
    Strict,
    validation_errors,
)
from endurl.metrics.stability import STABLE_RUN_STEPS
from endurl.sim.networks import (
    BOTTLENECK_INFLOW_VEH_PER_H,
    RING_LENGTH_M,
    RING_VEHICLES,
    BottleneckNetwork,
    RingNetwork,
)

PROTOCOLS = ("perturbed", "stability")
BOTTLENECK_FILL_STEPS = 500  # docs/method.md §7: the measured window starts here
WINDOW_S = 360.0  # docs/method.md §7: 6 minutes of perturbations
STABILIZATION_HORIZON_S = 1200.0  # docs/method.md §6
STANDARD_PERTURBATION_S = 2.0  # docs/method.md §6 (WAR): the forced HV's 2 s
RESPONSE_S = 30.0
STABLE_HOLD_S = 10.0

Steps = Annotated[int, Field(ge=0)]
Positive = Annotated[float, Field(gt=0)]


class EvaluationRequest(Strict):
    """One run of the evaluation protocol (docs/method.md §7).

    ``density`` (ring, veh/km) or ``ring_length_m`` (default 260 m); ``inflow`` (bottleneck, veh/h,
    default 3600). ``n_rv``: the ring's RV count instead of ``round(22·p)``. ``profile``: the
    real-world perturbations (a ``PerturbationProfile`` or a YAML path; default the paper's
    profile of ``env``). Budgets: ``warmup_steps`` (default ring 2500, bottleneck 100),
    ``fill_steps`` (bottleneck), ``window_s``, ``stabilization_horizon_s``, ``response_s``,
    ``hold_s``; ``record_from_step`` (default: the take-over). ``controller_options`` go to the
    controller's factory, which rejects those it does not know.
    """

    model_config = ConfigDict(allow_inf_nan=False)

    env: EnvName
    controller: str
    penetration: Share
    seed: Seed
    protocol: Literal["perturbed", "stability"] = "perturbed"
    density: Density | None = None
    inflow: Inflow | None = None
    ring_length_m: Positive | None = None
    n_rv: Steps | None = None
    profile: PerturbationProfile | None = None
    warmup_steps: Steps | None = None
    fill_steps: Steps = BOTTLENECK_FILL_STEPS
    window_s: Positive = WINDOW_S
    stabilization_horizon_s: Positive = STABILIZATION_HORIZON_S
    response_s: Annotated[float, Field(ge=STANDARD_PERTURBATION_S)] = RESPONSE_S
    hold_s: Annotated[float, Field(ge=0)] = STABLE_HOLD_S
    record_from_step: Steps | None = None
    controller_options: dict[str, Any] = Field(default_factory=dict)

    @classmethod
    def of(cls, env: str, controller: str, penetration: float, seed: int, density: float | None = None,
           inflow: float | None = None, protocol: str = "perturbed", **options) -> EvaluationRequest:
        """``evaluate``'s arguments as a request: the options named like a field are the
        protocol's, the others the controller's. Raises ``ValueError`` naming the field."""
        own = {k: options.pop(k) for k in PROTOCOL_OPTIONS if k in options}
        try:
            return cls(env=env, controller=controller, penetration=penetration, seed=seed, density=density,
                       inflow=inflow, protocol=protocol, **own, controller_options=options)
        except ValidationError as e:
            raise ValueError("; ".join(validation_errors(e, cls))) from None

    # -- validation ----------------------------------------------------------------------------
    @model_validator(mode="before")
    @classmethod
    def _python_numbers(cls, data: Any) -> Any:
        """numpy scalars count as the numbers they hold."""
        if isinstance(data, dict):
            return {k: v.item() if isinstance(v, (np.integer, np.floating)) else v for k, v in data.items()}
        return data

    @field_validator("profile", mode="before")
    @classmethod
    def _load_profile(cls, value: Any, info: ValidationInfo) -> Any:
        if value is None:
            return None
        if info.data.get("protocol") == "stability":
            raise ValueError("the stability protocol has no random perturbations")
        if isinstance(value, PerturbationProfile):
            return value
        if isinstance(value, str) or hasattr(value, "__fspath__"):
            try:
                return PerturbationProfile.from_yaml(value)
            except ValueError as e:  # its message names the profile already
                raise ValueError(str(e).removeprefix("profile: ")) from None
        raise ValueError(f"a PerturbationProfile or a YAML path, got {type(value).__name__}")

    @model_validator(mode="after")
    def _consistent(self) -> EvaluationRequest:
        if self.env == "ring":
            if self.inflow is not None:
                raise FieldError(("inflow",), "only the bottleneck takes an inflow (the ring takes a density)")
            if self.density is not None and self.ring_length_m is not None:
                raise FieldError(("ring_length_m",), "give the ring a density or a length, not both")
            if self.n_rv is not None and self.n_rv >= RING_VEHICLES:
                raise FieldError(("n_rv",), f"must be below the {RING_VEHICLES} vehicles of the ring, got {self.n_rv}")
        else:
            for name in ("n_rv", "ring_length_m"):
                if getattr(self, name) is not None:
                    raise FieldError((name,), f"only the ring takes {name} (the bottleneck's RVs are a flow share)")
            if self.density is not None:
                raise FieldError(("density",), "the bottleneck takes an inflow, not a density")
            if self.fill_steps < self.takeover_step + self.response_steps:
                raise FieldError(("fill_steps",), f"must leave the response window ({self.response_steps} steps) "
                                                   f"after the warm-up ({self.takeover_step} steps), got {self.fill_steps}")
        if self.controller != "idm" and self.scenario_penetration == 0:
            raise FieldError(("penetration",), f"controller {self.controller!r} needs RVs (penetration > 0)")
        return self

    # -- what the protocol runs ------------------------------------------------------------------
    @property
    def network(self) -> RingNetwork | BottleneckNetwork:
        if self.env == "ring":
            if self.density is not None:
                return RingNetwork.from_density(self.density)
            return RingNetwork(length_m=RING_LENGTH_M if self.ring_length_m is None else self.ring_length_m)
        inflow = BOTTLENECK_INFLOW_VEH_PER_H if self.inflow is None else self.inflow
        return BottleneckNetwork(inflow_veh_per_h=inflow, penetration=self.penetration)

    @property
    def scenario_penetration(self) -> float:
        """The RV share the scenario is built with (``n_rv``/22 when the ring's count is given)."""
        if self.env == "ring" and self.n_rv is not None:
            return self.n_rv / RING_VEHICLES  # ring_rv_count(n/22) == n
        return self.penetration

    @property
    def rv_count(self) -> int:
        """The ring's RVs (0 in the bottleneck, whose RVs are a share of the inflow)."""
        if self.env != "ring":
            return 0
        return self.n_rv if self.n_rv is not None else ring_rv_count(self.penetration, RING_VEHICLES)

    @property
    def perturbation_profile(self) -> PerturbationProfile | None:
        """The real-world perturbations of the measured window (none under ``stability``)."""
        if self.protocol != "perturbed":
            return None
        return self.profile if self.profile is not None else PerturbationProfile.for_network(self.env)

    @property
    def dt(self) -> float:
        return RingNetwork.step_length_s if self.env == "ring" else BottleneckNetwork.step_length_s

    def _steps(self, seconds: float, minimum: int = 0) -> int:
        return max(minimum, round(seconds / self.dt))

    @property
    def takeover_step(self) -> int:
        if self.warmup_steps is not None:
            return self.warmup_steps
        return RING_WARMUP_STEPS if self.env == "ring" else BOTTLENECK_WARMUP_STEPS

    @property
    def record_from(self) -> int:
        return self.takeover_step if self.record_from_step is None else self.record_from_step

    @property
    def window_steps(self) -> int:
        return self._steps(self.window_s, 1)

    @property
    def horizon_steps(self) -> int:
        return self._steps(self.stabilization_horizon_s, STABLE_RUN_STEPS)

    @property
    def response_steps(self) -> int:
        return self._steps(self.response_s, 1)

    @property
    def hold_steps(self) -> int:
        return self._steps(self.hold_s)

    @property
    def standard_perturbation_steps(self) -> int:
        return self._steps(STANDARD_PERTURBATION_S, 1)

    def record(self) -> dict[str, Any]:
        """The run's configuration as summary.json records it."""
        ring = self.env == "ring"
        network = self.network
        return {"env": self.env, "controller": self.controller, "penetration": self.scenario_penetration,
                "seed": self.seed, "protocol": self.protocol,
                "density_veh_per_km": (self.density if self.density is not None else network.density_veh_per_km)
                if ring else None,
                "ring_length_m": network.length_m if ring else None,
                "inflow_veh_per_h": network.inflow_veh_per_h if not ring else None}


# the options of ``evaluate`` that are the protocol's (the others go to the controller)
PROTOCOL_OPTIONS = tuple(n for n in EvaluationRequest.model_fields
                         if n not in ("env", "controller", "penetration", "seed", "protocol", "density", "inflow",
                                      "controller_options"))


def budget_options(env: str, steps_scale: float, horizon_s: float) -> dict:
    """The budget fields of a sweep stage's requests: its horizon, and every step budget of the
    protocol of docs/method.md §7 (warm-up, bottleneck fill, window, horizon) times ``steps_scale``.

    The bottleneck's fill is kept long enough for the WAR response window after the warm-up.
    ``steps_scale`` < 1 is for smoke runs and tests; it changes the physics of the protocol.
    """
    opts: dict = {"stabilization_horizon_s": horizon_s * steps_scale}
    if steps_scale == 1.0:
        return opts
    if env == "ring":
        opts["warmup_steps"] = max(1, round(RING_WARMUP_STEPS * steps_scale))
    else:
        warmup = max(1, round(BOTTLENECK_WARMUP_STEPS * steps_scale))
        response_steps = round(RESPONSE_S / BottleneckNetwork.step_length_s)
        opts["warmup_steps"] = warmup
        opts["fill_steps"] = max(round(BOTTLENECK_FILL_STEPS * steps_scale), warmup + response_steps)
    opts["window_s"] = WINDOW_S * steps_scale
    return opts

"""The sweep file: one YAML document that describes a whole study (docs/sweeps.md).

A sweep names the study, where it is tracked, the Ray resources, and the stages to run
(``csc``, ``train``, ``evaluate``, ``stability``, ``report``) with their grids and budgets.
It is data: it is read with ``yaml.safe_load`` semantics (plus a duplicate-key check) and
validated by the pydantic models below before anything starts. Every model forbids unknown
keys, types are strict (no "0.5" for 0.5, no ``true`` for 1), and impossible values (density at
or above the jam density, docs/method.md §1.1; a penetration outside (0, 1); a learned controller without
a policy) are errors. :func:`endurl.experiments.sweeps.loading.load_sweep` turns every problem
into one line naming the field. The value types are those of the evaluation request
(:mod:`endurl.experiments.protocol.fields`): the evaluate stage builds each cell's request here.

This module imports only pydantic, PyYAML, the network constants, the controller registry
(``endurl.drivers.registry``), the training options (``endurl.rl.options``) and the request, so
validating a sweep takes well under a second (Ray and MLflow are imported later, by the runner).
"""
from __future__ import annotations

import re
from copy import copy
from typing import Annotated, Literal

from pydantic import AfterValidator, BaseModel, Field, create_model, field_validator, model_validator

from endurl.drivers.registry import (
    CLASSIC_CONTROLLERS,
    CONTROLLER_NAMES,
    LEARNED_CONTROLLERS,
    PLATOON_CONTROLLERS,
    TRAINABLE_CONTROLLERS,
    controller_envs,
    policy_of,
)
from endurl.experiments.protocol.fields import (
    STRICT,
    Density,
    EnvName,
    FieldError,
    Inflow,
    Penetration,
    Seed,
    Seeds,
    _unique,
)
from endurl.experiments.protocol.request import EvaluationRequest, budget_options
from endurl.rl.options import TrainOptions
from endurl.sim.networks import NETWORKS, RING, RING_VEHICLES

StepsScale = Annotated[float, Field(gt=0, le=1)]
ControllerName = Literal[CONTROLLER_NAMES]
# what the train stage trains; a filter such as endurl_safety_shielded drives a trained policy
TrainableName = Literal[TRAINABLE_CONTROLLERS]
LearnedControllerName = Literal[LEARNED_CONTROLLERS]


class Strict(BaseModel):
    """The base of the sweep file's models: the evaluation request's rules (unknown keys refused,
    strict types, frozen: :data:`endurl.experiments.protocol.fields.STRICT`)."""

    model_config = STRICT


class SweepError(ValueError):
    """A sweep file that cannot run; ``str()`` is one line naming the file and the field."""


# -- common parts ------------------------------------------------------------------------------
class Tracking(Strict):
    """MLflow store: ``<store>/mlflow.db`` (sqlite) and ``<store>/artifacts``; one experiment per sweep."""

    store: str = "mlruns"
    experiment: str | None = None  # default: the sweep name


class RayResources(Strict):
    """Where trials run. ``address`` (or ``--address`` / ``RAY_ADDRESS``) joins an existing cluster."""

    address: str | None = None
    num_cpus: Annotated[int, Field(ge=1)] | None = None  # local Ray only; default: every CPU
    cpus_per_trial: Annotated[float, Field(gt=0)] = 1.0
    max_concurrent_trials: Annotated[int, Field(ge=1)] | None = None  # default: CPUs / cpus_per_trial


# the controllers one network runs, where not all of the stage's (e.g. learned policies of the ring only)
NetworkControllers = Annotated[list[ControllerName], Field(min_length=1), AfterValidator(_unique)] | None


class RingLevels(Strict):
    densities: Annotated[list[Density], Field(min_length=1), AfterValidator(_unique)] = [85.0]
    controllers: NetworkControllers = None


class BottleneckLevels(Strict):
    inflows: Annotated[list[Inflow], Field(min_length=1), AfterValidator(_unique)] = [3600.0]
    controllers: NetworkControllers = None


class EnvGrid(Strict):
    """The environments of a stage and their levels: ring densities (veh/km), bottleneck inflows (veh/h)."""

    ring: RingLevels | None = None
    bottleneck: BottleneckLevels | None = None

    @model_validator(mode="after")
    def _some_env(self) -> EnvGrid:
        if self.ring is None and self.bottleneck is None:
            raise ValueError("give at least one environment (ring and/or bottleneck)")
        return self

    def levels(self) -> list[tuple[str, str, float]]:
        """``(env, level name, value)`` for every environment level, ring first."""
        out: list[tuple[str, str, float]] = []
        if self.ring is not None:
            out += [("ring", "density", d) for d in self.ring.densities]
        if self.bottleneck is not None:
            out += [("bottleneck", "inflow", q) for q in self.bottleneck.inflows]
        return out

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(e for e in NETWORKS if getattr(self, e) is not None)


class Stage(Strict):
    enabled: bool = True


# -- stages ------------------------------------------------------------------------------------
class CSCStage(Stage):
    """Congestion Stage Classifier (docs/method.md §4), one per environment: collection runs as trials,
    then one training trial per environment. ``preset`` (``endurl.csc`` presets: ``paper`` the
    paper's data grid and budgets of docs/csc.md, ``quick`` minutes) gives everything not set here."""

    preset: Literal["quick", "paper"] = "paper"
    envs: Annotated[list[EnvName], Field(min_length=1), AfterValidator(_unique)] = list(NETWORKS)
    densities: Annotated[list[Density], Field(min_length=1), AfterValidator(_unique)] | None = None  # ring data
    inflows: Annotated[list[Inflow], Field(min_length=1), AfterValidator(_unique)] | None = None  # bottleneck data
    seeds: Seeds | None = None
    epochs: Annotated[int, Field(ge=1)] | None = None
    reuse: bool = True  # reuse a CSC trained earlier with the same configuration (any sweep)


# The train stage's options are endurl.rl.options.TrainOptions' fields as it declares them (type,
# range, default, meaning): the PPO ones under ``ppo``, the others on the stage. A train trial gets
# those that differ from the stage's defaults and that its policy's role uses
# (endurl.rl.options.ROLE_OPTIONS). The PPO options and checkpoint_every default to none here
# (absent: TrainSpec's default), so a value written, even TrainSpec's default, reaches the trials.
PPO_OPTIONS = ("lr", "critic_lr", "entropy_coeff", "initial_action_std", "reward_scale")
STAGE_OPTIONS = tuple(n for n in TrainOptions.model_fields if n not in PPO_OPTIONS)
NONE_BY_DEFAULT = (*PPO_OPTIONS, "checkpoint_every")


def _option_fields(names: tuple[str, ...], none_by_default: tuple[str, ...] = NONE_BY_DEFAULT) -> dict:
    out = {}
    for name in names:
        f = copy(TrainOptions.model_fields[name])
        if name in none_by_default:
            f.default = None
        out[name] = (f.annotation | None if name in none_by_default else f.annotation, f)
    return out


class _PPOOverrides(Strict):
    """Overrides of the PPO configuration of docs/method.md §5 (``endurl.rl.config.TrainSpec``;
    absent keys keep its defaults)."""

    train_batch_size: Annotated[int, Field(ge=1)] | None = None
    minibatch_size: Annotated[int, Field(ge=1)] | None = None
    num_envs_per_env_runner: Annotated[int, Field(ge=1)] | None = None


PPOOptions = create_model("PPOOptions", __base__=_PPOOverrides, __module__=__name__, __doc__=_PPOOverrides.__doc__,
                          **_option_fields(PPO_OPTIONS))


class _TrainRecipe(Strict):
    """One policy's own settings where they differ from the train stage's (each key optional):
    its budget and any training option, e.g. ``endurl_efficiency: {iterations: 150}``."""

    iterations: Annotated[int, Field(ge=1)] | None = None
    # the penetrations this policy trains at (default: the stage's)
    penetrations: Annotated[list[Penetration], Field(min_length=1), AfterValidator(_unique)] | None = None
    # its platoon followers' budget (default: iterations); their leader keeps ``iterations``
    follower_iterations: Annotated[int, Field(ge=1)] | None = None
    # its training seeds (default: the stage's), and the penetrations trained under all of them (default: all)
    train_seeds: Seeds | None = None
    train_seeds_at: Annotated[list[Penetration], Field(min_length=1), AfterValidator(_unique)] | None = None
    ppo: PPOOptions | None = None

    def overrides(self) -> tuple[dict, dict]:
        """``(options, ppo batch settings)`` written in this recipe, as JSON values."""
        own = self.model_dump(mode="json", include=set(STAGE_OPTIONS), exclude_none=True)
        ppo = self.ppo.model_dump(mode="json", exclude_none=True) if self.ppo else {}
        return {**own, **{k: v for k, v in ppo.items() if k in PPO_OPTIONS}}, \
            {k: v for k, v in ppo.items() if k not in PPO_OPTIONS}


TrainRecipe = create_model("TrainRecipe", __base__=_TrainRecipe, __module__=__name__, __doc__=_TrainRecipe.__doc__,
                           **_option_fields(STAGE_OPTIONS, STAGE_OPTIONS))


class _TrainStage(Stage):
    """PPO policies (docs/method.md §5) for the learned controllers, per environment and
    penetration, with the training options of endurl.rl.options.TrainOptions."""

    policies: Annotated[list[TrainableName], Field(min_length=1), AfterValidator(_unique)]
    envs: Annotated[list[EnvName], Field(min_length=1), AfterValidator(_unique)] = list(NETWORKS)
    penetrations: Annotated[list[Penetration], Field(min_length=1), AfterValidator(_unique)] = [0.05]
    # the bottleneck's policies train at these (default: penetrations); evaluation takes the nearest
    bottleneck_penetrations: Annotated[list[Penetration], Field(min_length=1), AfterValidator(_unique)] | None = None
    iterations: Annotated[int, Field(ge=1)] = 100  # PPO training iterations per policy
    # remote env runners per policy, Ray actors in the trial's placement group on any node with
    # room (0: sample in the trial's process, the fastest on one small machine)
    num_env_runners: Annotated[int, Field(ge=0)] = 0
    cpus_per_env_runner: Annotated[float, Field(gt=0)] = 1.0
    seed: Seed = 0
    # one independent training of every policy per seed (default: [seed]; docs/sweeps.md, "Training seeds")
    train_seeds: Seeds | None = None
    reuse: bool = True  # reuse a policy trained earlier with the same configuration
    ppo: PPOOptions | None = None
    # per policy: what its recipe sets differently from the stage (budget, options)
    recipes: dict[TrainableName, TrainRecipe] = {}
    # per policy, in the bottleneck only: what differs there from its recipe (a policy trained in
    # both networks, e.g. endurl_safety, needs other validation seeds or budgets in each)
    bottleneck_recipes: dict[TrainableName, TrainRecipe] = {}

    @model_validator(mode="after")
    def _recipes_of_trained_policies(self) -> _TrainStage:
        for field in ("recipes", "bottleneck_recipes"):
            for name in getattr(self, field):
                if name not in self.policies:
                    raise FieldError(("stages", "train", field, name), f"{name} is not one of this stage's policies")
        # a recipe's options checked together with the stage's (e.g. ttc_penalty_below_s in a
        # recipe needs ttc_penalty on the stage or in the recipe)
        options = self.options()
        for field, env in (("recipes", RING), ("bottleneck_recipes", "bottleneck")):
            for policy in getattr(self, field):
                try:
                    # the recipe's values over the stage's; an error is one line naming the option
                    TrainOptions(**{**options, **self.recipe(policy, env).overrides()[0]})
                except ValueError as exc:
                    raise FieldError(("stages", "train", field, policy), str(exc)) from None
        return self

    def seeds_of(self, policy: str, env: str, penetration: float) -> list[int]:
        """The training seeds of ``policy`` at ``penetration`` in ``env``: its recipe's
        ``train_seeds``, else the stage's, else ``[seed]``; only the first where the recipe's
        ``train_seeds_at`` leaves this penetration out."""
        recipe = self.recipe(policy, env)
        seeds = (recipe.train_seeds if recipe is not None else None) or self.train_seeds or [self.seed]
        at = recipe.train_seeds_at if recipe is not None else None
        return list(seeds) if at is None or penetration in at else list(seeds[:1])

    def recipe(self, policy: str, env: str) -> TrainRecipe | None:
        """``policy``'s recipe in ``env``: its ``recipes`` entry, overridden key by key in the
        bottleneck by its ``bottleneck_recipes`` entry (a value written there, null included:
        ``ppo: {critic_lr: null}`` gives the bottleneck policy the default back)."""
        base, own = self.recipes.get(policy), self.bottleneck_recipes.get(policy) if env == "bottleneck" else None
        if own is None or base is None:
            return own or base
        ppo = {**(base.ppo.model_dump(exclude_none=True) if base.ppo else {}),
               **(own.ppo.model_dump(exclude_unset=True) if own.ppo else {})}
        merged = {**base.model_dump(exclude_none=True, exclude={"ppo"}),
                  **own.model_dump(exclude_unset=True, exclude={"ppo"})}
        return type(base)(**merged, **({"ppo": ppo} if ppo else {}))

    def options(self) -> dict:
        """The training options not at their defaults (``ppo``'s included), as JSON values."""
        own = self.model_dump(mode="json", include=set(STAGE_OPTIONS), exclude_defaults=True)
        ppo = self.ppo.model_dump(mode="json", include=set(PPO_OPTIONS), exclude_defaults=True) if self.ppo else {}
        return {**own, **ppo}


TrainStage = create_model("TrainStage", __base__=_TrainStage, __module__=__name__, __doc__=_TrainStage.__doc__,
                          **_option_fields(STAGE_OPTIONS))


class EvaluateStage(Stage):
    """The main table (docs/method.md §7): envs × controllers × penetrations × seeds, one trial each."""

    protocol: Literal["perturbed", "stability"] = "perturbed"
    envs: EnvGrid = EnvGrid(ring=RingLevels(), bottleneck=BottleneckLevels())
    controllers: Annotated[list[ControllerName], Field(min_length=1), AfterValidator(_unique)]
    penetrations: Annotated[list[Penetration], Field(min_length=1), AfterValidator(_unique)] = [0.05, 0.2, 0.4, 0.6]
    # a controller evaluated at other penetrations than ``penetrations`` (e.g. a learned leader
    # trained for 5 % only, beside classic controllers at 5 and 20 %)
    controller_penetrations: dict[ControllerName, Annotated[list[Penetration], Field(min_length=1),
                                                           AfterValidator(_unique)]] = {}
    seeds: Seeds = [0, 1, 2, 3, 4]
    steps_scale: StepsScale = 1.0  # shrinks every step budget of the protocol (smoke runs, tests)
    horizon_s: Annotated[float, Field(gt=0)] = 1200.0  # ring: time the RVs get to stabilise before the window
    # explicit policies for learned controllers: an MLflow run id, a checkpoint directory or a
    # registered version models:/NAME@ALIAS | models:/NAME/VERSION (checked in the store before
    # the sweep starts: endurl.experiments.tracking.registry.resolve_references)
    # (a mapping network → policy where one controller drives other policies on the ring and the
    # bottleneck, e.g. {ring: policies/ring/safety-follower, bottleneck: policies/bottleneck/safety})
    policies: dict[LearnedControllerName, str | dict[Literal["ring", "bottleneck"], str]] = {}
    # the runs that draw their own figures: the lowest seed's (those the report copies), all, none
    run_figures: Literal["lowest_seed", "all", "none"] = "lowest_seed"
    # the learned controllers' forward pass (endurl.rl.policy.LoadedPolicy; docs/sweeps.md)
    policy_forward: Literal["torch", "numpy"] = "torch"

    @model_validator(mode="after")
    def _penetrations_of_known_controllers(self) -> EvaluateStage:
        for name in self.controller_penetrations:
            if name not in self.controllers:
                raise FieldError(("stages", "evaluate", "controller_penetrations", name),
                                  f"{name} is not one of this stage's controllers")
        for env in self.envs.names:
            for name in getattr(self.envs, env).controllers or []:
                if name not in self.controllers:
                    raise FieldError(("stages", "evaluate", "envs", env, "controllers"),
                                      f"{name} is not one of this stage's controllers")
            for name, ref in self.policies.items():  # a policy per network: one for every network it runs on
                if isinstance(ref, dict) and env not in ref and name in self.controllers_of(env) \
                        and env in controller_envs(name):
                    raise FieldError(("stages", "evaluate", "policies", name),
                                      f"{name} runs on the {env} but has no policy for it (given for: {', '.join(ref)})")
        return self

    def controllers_of(self, env: str) -> list[str]:
        """The stage's controllers that run on ``env`` (its own list, if it has one)."""
        own = getattr(self.envs, env).controllers
        return [c for c in self.controllers if own is None or c in own]

    def requests(self) -> list[EvaluationRequest]:
        """The :class:`endurl.experiments.protocol.request.EvaluationRequest` of each cell of the
        grid (env level × controller × penetration × seed; a controller only on the envs it
        drives) with the stage's budgets (:func:`endurl.experiments.protocol.request.budget_options`),
        each validated here, once; the policy a learned controller drives is added where it runs
        (the trial knows the run's directories)."""
        return [EvaluationRequest(env=env, controller=controller, penetration=p, seed=seed, protocol=self.protocol,
                                  **{level: value}, **budget_options(env, self.steps_scale, self.horizon_s))
                for env, level, value in self.envs.levels()
                for controller in self.controllers_of(env) if env in controller_envs(controller)
                for p in self.controller_penetrations.get(controller, self.penetrations)
                for seed in self.seeds]


class StabilityStage(Stage):
    """Paper Table I (docs/method.md §6): per controller and seed, the fewest RVs (searched upwards from
    ``min_rvs`` to ``max_rvs``) that stabilise the ring at ``density`` within ``horizon_s``."""

    density: Density = 81.0
    controllers: Annotated[list[ControllerName], Field(min_length=1),
                           AfterValidator(_unique)] = list(CLASSIC_CONTROLLERS)
    min_rvs: Annotated[int, Field(ge=1, le=RING_VEHICLES - 1)] = 1
    max_rvs: Annotated[int, Field(ge=1, le=RING_VEHICLES - 1)] = 13
    seeds: Seeds = [0]
    horizon_s: Annotated[float, Field(gt=0)] = 1200.0  # time the RVs get to stabilise the ring
    steps_scale: StepsScale = 1.0
    policies: dict[LearnedControllerName, str] = {}
    # EnduRL's platoon rows of Table I: each listed EnduRL controller also runs the ring with the
    # platoon of round(22·p) RVs (its leader and followers) at each p, e.g. [0.2, 0.4]
    platoons: Annotated[list[Penetration], AfterValidator(_unique)] = []

    @field_validator("controllers")
    @classmethod
    def _ring_only(cls, v: list[str]) -> list[str]:
        bad = [c for c in v if RING not in controller_envs(c)]
        if bad:
            raise ValueError(f"{', '.join(bad)} does not drive the ring")
        return v

    @model_validator(mode="after")
    def _range(self) -> StabilityStage:
        if self.min_rvs > self.max_rvs:
            raise FieldError(("stages", "stability", "min_rvs"),
                              f"must not exceed max_rvs ({self.min_rvs} > {self.max_rvs})")
        for i, p in enumerate(self.platoons):
            if round(RING_VEHICLES * p) < 2:
                raise FieldError(("stages", "stability", "platoons", i),
                                  f"{p:g} gives {max(1, round(RING_VEHICLES * p))} RV; a platoon needs at least 2")
        if self.platoons and not set(self.controllers) & set(PLATOON_CONTROLLERS):
            raise FieldError(("stages", "stability", "platoons"),
                              f"platoon rows are run by {', '.join(PLATOON_CONTROLLERS)}; none is in controllers")
        return self


class ReportStage(Stage):
    """``results/<name>/``: runs.csv, table.md/csv, stabilization.md, figures; logged as a ``report`` run."""

    figures: bool = True


class Stages(Strict):
    csc: CSCStage | None = None
    train: TrainStage | None = None
    evaluate: EvaluateStage | None = None
    stability: StabilityStage | None = None
    report: ReportStage | None = None


STAGE_ORDER = ("csc", "train", "evaluate", "stability", "report")


class Sweep(Strict):
    """A whole study."""

    name: str  # results/<name>/ and the MLflow experiment
    description: str = ""
    tracking: Tracking = Tracking()
    results_dir: str = "results"
    ray: RayResources = RayResources()
    stages: Stages

    @field_validator("name")
    @classmethod
    def _file_name(cls, v: str) -> str:
        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}", v):
            raise ValueError(f"use 1-64 letters, digits, '_', '.' or '-' (it names results/<name>/), got {v!r}")
        return v

    @model_validator(mode="after")
    def _policies_exist(self) -> Sweep:
        """A learned controller needs its policy: from an enabled ``train`` stage or given explicitly."""
        train = self.stages.train
        trained = set(train.policies) if train is not None and train.enabled else set()
        for stage_name in ("evaluate", "stability"):
            stage = getattr(self.stages, stage_name)
            if stage is None or not stage.enabled:
                continue
            for name in stage.policies:
                if name not in stage.controllers:
                    raise FieldError(("stages", stage_name, "policies", name),
                                      f"{name} is not one of this stage's controllers")
            for i, c in enumerate(stage.controllers):
                base = policy_of(c)  # a shielded controller drives its policy's
                if c in LEARNED_CONTROLLERS and base not in trained and c not in stage.policies:
                    raise FieldError(("stages", stage_name, "controllers", i),
                                      f"{c} needs a trained policy{'' if base == c else f' ({base})'}: enable "
                                      f"stages.train with {base} in its policies, or give "
                                      f"stages.{stage_name}.policies.{c}")
            if train is not None and train.enabled and train.select_seeds:
                for i, seed in enumerate(train.select_seeds):
                    if seed in stage.seeds:
                        raise FieldError(("stages", "train", "select_seeds", i),
                                          f"seed {seed} is also one of stages.{stage_name}.seeds: validation seeds "
                                          "must not be the evaluation's (selecting on them would report the selection)")
            if stage_name == "evaluate":
                for i, c in enumerate(stage.controllers):
                    allowed = controller_envs(c)
                    if not set(allowed) & set(stage.envs.names):
                        raise FieldError(("stages", "evaluate", "controllers", i),
                                          f"{c} runs only on the {allowed[0]}, which is not in stages.evaluate.envs")
        return self

    @property
    def experiment(self) -> str:
        return self.tracking.experiment or self.name

"""The training options that change what a policy learns, declared once (docs/method.md §5).

:class:`TrainOptions` holds each option's type, range, default and meaning (the text under it);
:data:`ROLE_OPTIONS` says which roles may set it and whose env takes it as a keyword argument.
:class:`endurl.rl.config.TrainSpec` is a ``TrainOptions`` plus the structure and budget of one
policy; the sweep file's train stage (:mod:`endurl.experiments.sweeps.schema`) and
``jobs/train_policy.py`` build their option fields from ``TrainOptions.model_fields``. Light to
import (pydantic, no Ray, no SUMO): the sweep schema imports it.

Roles (:func:`role_of`): ``leader`` (the ring RV at 5 %, and a platoon's leader above 5 %),
``follower`` (a ring platoon's followers above 5 %, behind the frozen 5 % leader), ``local``
(RL+L), ``dispersed`` (EnduRL's RVs in the bottleneck), ``global`` (RL+G).

The policy key (``TrainSpec.key``) holds an option only when it differs from its default, so
that a new option leaves the keys of the policies trained before it alone; a :class:`KeyRule`
in a field's annotation says otherwise.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError, ValidationInfo

from endurl.drivers.base import RV_ACCEL_BOUND_MPS2

ROLES = ("leader", "follower", "local", "dispersed", "global")
RING_ROLES = ("leader", "follower", "local")
# a follower takes the ring leader's options for its frozen 5 % leader (TrainSpec.leader_spec)
RING_LEADER_ROLES = ("leader", "follower")

# the envs' enumerations (endurl/envs/rewards.py, which imports pandas: too slow for the sweep
# schema), written again here; tests/test_train_options.py checks that they agree
RewardAccel = Literal["commanded", "realised", "larger"]  # endurl/envs/rewards.py REWARD_ACCELS
FormingPenalty = Literal["always", "accelerating", "beyond_zone"]  # endurl/envs/rewards.py FORMING_PENALTIES
AccelCharge = Literal["abs", "square"]  # endurl/envs/rewards.py ACCEL_CHARGES
RiskySpeed = Literal["own", "closing"]  # endurl/envs/rewards.py RISKY_SPEEDS
FollowerReward = Literal["paper", "headway"]  # endurl/envs/rewards.py FOLLOWER_REWARDS
GlobalAction = Literal["flow", "centred", "speed"]  # endurl/envs/adapters.py GLOBAL_ACTIONS
Sampler = Literal["fleet", "multi_agent"]  # how the bottleneck's dispersed RVs are sampled (endurl/rl/config.py)
Seed = Annotated[int, Field(ge=0, lt=2**31)]
Penetration = Annotated[float, Field(gt=0, le=1)]
NonNegative = Annotated[float, Field(ge=0)]

LEARNING_RATE = 5e-5  # docs/method.md §5
ENTROPY_START, ENTROPY_END = 0.1, 0.01  # docs/method.md §5, linear over the budget
RL_LOCAL_ACCEL_WEIGHT = 4.0  # docs/method.md §3 (endurl.envs.rewards.RL_LOCAL_ACCEL_WEIGHT)
FOLLOWER_TIME_HEADWAY_S = 1.2  # the headway follower's T (endurl.envs.rewards.FOLLOWER_TIME_HEADWAY_S)
SAFETY_SPEED_WEIGHT = 0.15  # docs/method.md §5 (endurl.envs.rewards.SAFETY_SPEED_WEIGHT)
TTC_PENALTY_WEIGHT = 1.0  # per second below the threshold (endurl.envs.rewards.ttc_penalty)
TTC_PENALTY_BELOW_S = 4.0  # the critical TTC of docs/method.md §6.1 (endurl.metrics.safety.CRITICAL_TTC_S)
CHECKPOINT_EVERY = 10


@dataclass(frozen=True)
class KeyRule:
    """How an option enters the policy key, where not by the default rule (only when it differs
    from its default)."""

    at_default: bool = False  # at its default too: the options the first key format had
    only_with: str | None = None  # only when this other option is not at its default (it matters only then)


def _unique(values: tuple) -> tuple:
    repeated = sorted({v for v in values if values.count(v) > 1})
    if repeated:
        raise ValueError(f"repeated entries {repeated}")
    return values


def _increasing(values: tuple | None) -> tuple | None:
    if values is not None and not values[0] < values[1]:
        raise ValueError(f"must be [shortest, longest] with shortest < longest, got {list(values)}")
    return values


# The checks across fields below pass a partner that is None: a sweep's per-policy recipe leaves
# unwritten options None, the stage's value applies, and the merged options are checked again.
def _needs_ttc_penalty(what: str, default: float):
    def check(value: float, info: ValidationInfo) -> float:
        if value != default and info.data.get("ttc_penalty", False) is False:
            raise ValueError(f"sets the TTC penalty's {what}: turn on ttc_penalty with it")
        return value
    return check


def _needs_headway_reward(value: float, info: ValidationInfo) -> float:
    if value != FOLLOWER_TIME_HEADWAY_S and info.data.get("follower_reward", "paper") not in ("headway", None):
        raise ValueError('sets the headway reward\'s time headway: use it with follower_reward "headway"')
    return value


def _platoons(values: tuple) -> tuple:
    if values:
        from endurl.envs.scenario import ring_rv_count  # only when set: the sweep schema imports this module

        alone = [p for p in values if ring_rv_count(p) < 2]
        if alone:
            raise ValueError(f"{alone} put one RV on the ring, no follower; a platoon has 2 RVs or more (p ≥ 0.07)")
    return values


def _needs_select_seeds(values: tuple, info: ValidationInfo) -> tuple:
    if values and info.data.get("select_seeds", ()) == ():
        raise ValueError("validates checkpoints at these rates: give select_seeds with it")
    return values


class TrainOptions(BaseModel):
    """What a policy learns beyond its structure and budget. Types are strict (no ``"0.5"`` for
    0.5, no ``True`` for 1); a list is taken for a tuple. Invalid values raise ``ValueError``
    with one line naming the field (:func:`one_line`)."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, use_attribute_docstrings=True)

    lr: Annotated[float, Field(gt=0, lt=1), KeyRule(at_default=True)] = LEARNING_RATE
    """PPO learning rate (docs/method.md §5)"""
    critic_lr: Annotated[float, Field(gt=0, lt=1)] | None = None
    """the value network's own Adam learning rate (none: one Adam at lr for both networks, RLlib's);
    the policy keeps lr (endurl/rl/learner.py, docs/method.md §8)"""
    entropy_coeff: Annotated[tuple[NonNegative, ...], Field(min_length=2, max_length=2, strict=False),
                             KeyRule(at_default=True)] = (ENTROPY_START, ENTROPY_END)
    """entropy coefficient (start, end), annealed linearly over the budget (docs/method.md §5)"""
    initial_action_std: Annotated[float, Field(gt=0, le=RV_ACCEL_BOUND_MPS2)] | None = None
    """the Gaussian policy's action std (m/s²) before training; none: RLlib's, 3 m/s² on the ±3 m/s² box"""
    reward_scale: Annotated[float, Field(gt=0, allow_inf_nan=False)] | None = None
    """rewards × this in training (none: the role's, endurl/rl/config.py REWARD_SCALE); the critic's
    targets scale with it"""
    perturb: bool = False
    """ring: train under the real-world perturbations of the HVs (docs/method.md §2.2)"""
    reward_accel: RewardAccel = "commanded"
    """ring leader and RL+L: the a_n its reward charges: the commanded acceleration, the realised one
    (SUMO's safe-speed braking included) or the larger of the two (endurl/envs/rewards.py)"""
    forming_penalty: FormingPenalty = "always"
    """ring safety+stability leader: the Forming penalty always (docs/method.md §5), only when
    a_n ≥ 0 (the reference code's rule), or always and also while no vehicle is within the 50 m
    sensing zone ("beyond_zone": hanging back out of the zone escapes the penalty, docs/method.md §8)"""
    speed_weight: Annotated[float, Field(ge=0, allow_inf_nan=False)] = SAFETY_SPEED_WEIGHT
    """ring safety+stability leader: the weight of v* in its reward w·v* − 4|a| (docs/method.md §5's
    0.15; at 0.15 hanging back and slowing the ring to half IDM's speed pays as well as damping a
    moving ring, docs/method.md §8)"""
    accel_charge: AccelCharge = "abs"
    """ring safety+stability leader: its reward's acceleration terms charge |a| (docs/method.md §5)
    or a² ("square": braking hard and late costs more than braking gently and early, which under
    |a| cost the same; docs/method.md §8)"""
    risky_speed: RiskySpeed = "own"
    """bottleneck safety+stability RVs: in Forming/Congested/Undefined their reward charges the RV's
    own speed (docs/method.md §5) or only its closing speed on the leader ("closing"; tried against
    the stopped road and the WAR miss, not the default: docs/method.md §8)"""
    ttc_penalty: bool = False
    """ring leader: add −ttc_penalty_weight·max(0, ttc_penalty_below_s − TTC) to its reward (not in the
    paper; docs/method.md §5.1)"""
    ttc_penalty_below_s: Annotated[float, Field(gt=0, le=60),
                                   AfterValidator(_needs_ttc_penalty("threshold", TTC_PENALTY_BELOW_S))
                                   ] = TTC_PENALTY_BELOW_S
    """the TTC penalty's threshold in seconds (the default is the critical TTC of docs/method.md §6.1)"""
    ttc_penalty_weight: Annotated[float, Field(ge=0, allow_inf_nan=False),
                                  AfterValidator(_needs_ttc_penalty("weight", TTC_PENALTY_WEIGHT))
                                  ] = TTC_PENALTY_WEIGHT
    """the TTC penalty's charge per second of TTC below the threshold"""
    long_gap_penalty_m: Annotated[float, Field(gt=0, allow_inf_nan=False)] | None = None
    """ring leader: add −max(0, gap − G)/G to its reward, G this gap in metres (none: no such term;
    not in the paper, docs/method.md §5.1): the gap it keeps is taken from the ring's other gaps"""
    override_penalty: Annotated[float, Field(ge=0, allow_inf_nan=False)] = 0.0
    """ring leader: subtract this from its reward on every step SUMO's safe-speed check corrects
    the RV (not in the paper; docs/method.md §5.1): charging the acceleration does not stop a policy
    from commanding more than is safe and letting SUMO cap it"""
    ring_length_range_m: Annotated[tuple[Annotated[float, Field(gt=0, allow_inf_nan=False)], ...],
                                   Field(min_length=2, max_length=2, strict=False),
                                   AfterValidator(_increasing)] | None = None
    """ring: draw each episode's ring length uniformly from [shortest, longest] m (the reference
    code's 220-270 m: densities 81-100 veh/km) instead of training on ring_length_m alone"""
    local_accel_weight: Annotated[float, Field(ge=0, allow_inf_nan=False)] = RL_LOCAL_ACCEL_WEIGHT
    """RL+L: the weight of mean|a_RV| in its reward 0.2·mean(v) − w·mean|a_RV| (docs/method.md §3;
    the paper's 4 makes crawling the optimum here, docs/method.md §8)"""
    follower_reward: FollowerReward = "paper"
    """platoon followers: the reward of docs/method.md §5 ("paper") or its "headway" form (§8)"""
    follower_time_headway_s: Annotated[float, Field(gt=0, le=5), AfterValidator(_needs_headway_reward)
                                       ] = FOLLOWER_TIME_HEADWAY_S
    """platoon followers, "headway" reward: T in its target gap 2 m + T·v (seconds)"""
    follower_override_penalty: Annotated[float, Field(ge=0, allow_inf_nan=False)] = 0.0
    """platoon followers: subtract this from a follower's reward on every step SUMO's safe-speed
    check corrects it (the leader's override_penalty, for the followers; docs/method.md §5.1)"""
    platoon_penetrations: Annotated[tuple[Penetration, ...], Field(strict=False), AfterValidator(_unique),
                                    AfterValidator(_platoons)] = ()
    """platoon followers: each training episode draws its platoon size from these penetration
    rates (endurl/envs/ring_platoon.py), so that the one follower policy learns every size it
    drives; empty: the rate it trains at"""
    global_action: GlobalAction = "flow"
    """RL+G: its action, FLOW's desired-speed change in [−1.5, 1] m/s ("flow") or the same bounds
    centred on the policy's 0, so that an untrained policy leaves the desired speeds alone
    ("centred"), or the desired speed itself, the speed limit at the policy's 0 and above ("speed";
    endurl/envs/adapters.py DesiredSpeedCells, docs/method.md §8)"""
    sampler: Sampler = "fleet"
    """the bottleneck's dispersed RVs: sampled by the batched fleet runner, one forward pass of the
    shared policy for every RV each step ("fleet", endurl/rl/fleet_runner.py), or by RLlib's
    multi-agent runner, one agent per RV ("multi_agent"); each RV is its own trajectory either way"""
    select_seeds: Annotated[tuple[Seed, ...], Field(strict=False), AfterValidator(_unique)] = ()
    """validation seeds (never the evaluation's) on which every checkpoint is evaluated under the
    perturbed protocol; the policy keeps the best one (endurl/experiments/selection.py). Empty:
    the last iteration"""
    checkpoint_every: Annotated[int, Field(ge=1), KeyRule(at_default=True, only_with="select_seeds")] = \
        CHECKPOINT_EVERY
    """iterations between checkpoints; with select_seeds each one is validated"""
    select_penetrations: Annotated[tuple[Penetration, ...], Field(strict=False), AfterValidator(_unique),
                                   AfterValidator(_platoons), AfterValidator(_needs_select_seeds),
                                   KeyRule(only_with="select_seeds")] = ()
    """platoon followers: the platoon sizes (penetration rates) at which each checkpoint is
    validated, so that the kept one is judged at every size it will drive (one policy drives the
    20, 40 and 60 % platoons); empty: the rate it trains at"""

    def __init__(self, **data: Any) -> None:
        try:
            super().__init__(**data)
        except ValidationError as e:
            raise ValueError(one_line(e)) from None

    def is_set(self, name: str) -> bool:
        """The option ``name`` differs from its default."""
        return getattr(self, name) != TrainOptions.model_fields[name].default

    def options(self) -> dict:
        """The options' values (the fields of :class:`TrainOptions` only)."""
        return {name: getattr(self, name) for name in TrainOptions.model_fields}


@dataclass(frozen=True)
class OptionUse:
    """Who uses an option: the ``roles`` that may set it (as ``who`` says in an error), only for
    these ``controllers`` (empty: any), and the roles whose env takes it as a keyword argument of
    the same name (``env``, when not at its default; the others act in the trainer)."""

    who: str = "every role"
    roles: tuple[str, ...] = ROLES
    env: tuple[str, ...] = ()
    controllers: tuple[str, ...] = ()

    def allows(self, role: str, controller: str) -> bool:
        return role in self.roles and (not self.controllers or controller in self.controllers)


_RING_LEADER = "the ring leader (and a platoon's leader)"
# which role may use which option (docs/method.md §5: the ring leader's reward, the followers'
# reward, the bottleneck's); every field of TrainOptions has its row
ROLE_OPTIONS: dict[str, OptionUse] = {
    "lr": OptionUse(),
    "critic_lr": OptionUse(),
    "entropy_coeff": OptionUse(),
    "initial_action_std": OptionUse(),
    "reward_scale": OptionUse(),  # the env always gets the scale in force (TrainSpec.effective_reward_scale)
    "perturb": OptionUse("a ring role (leader, follower, local)", RING_ROLES, env=RING_ROLES),
    "reward_accel": OptionUse("the ring leader (and a platoon's leader) or RL+L", (*RING_LEADER_ROLES, "local"),
                              env=("leader", "local")),
    "forming_penalty": OptionUse("the ring safety+stability leader (and a platoon's leader)", RING_LEADER_ROLES,
                                 env=("leader",), controllers=("endurl_safety",)),
    "speed_weight": OptionUse("the ring safety+stability leader (and a platoon's leader)", RING_LEADER_ROLES,
                              env=("leader",), controllers=("endurl_safety",)),
    "accel_charge": OptionUse("the ring safety+stability leader (and a platoon's leader)", RING_LEADER_ROLES,
                              env=("leader",), controllers=("endurl_safety",)),
    "risky_speed": OptionUse("the bottleneck's safety+stability RVs", ("dispersed",), env=("dispersed",),
                             controllers=("endurl_safety",)),
    "ttc_penalty": OptionUse(_RING_LEADER, RING_LEADER_ROLES, env=("leader",)),
    "ttc_penalty_below_s": OptionUse(_RING_LEADER, RING_LEADER_ROLES, env=("leader",)),
    "ttc_penalty_weight": OptionUse(_RING_LEADER, RING_LEADER_ROLES, env=("leader",)),
    "long_gap_penalty_m": OptionUse(_RING_LEADER, RING_LEADER_ROLES, env=("leader",)),
    "override_penalty": OptionUse(_RING_LEADER, RING_LEADER_ROLES, env=("leader",)),
    "ring_length_range_m": OptionUse("a ring role (leader, follower, local)", RING_ROLES, env=RING_ROLES),
    "local_accel_weight": OptionUse("RL+L", ("local",), env=("local",)),
    "follower_reward": OptionUse("a platoon follower", ("follower",), env=("follower",)),
    "follower_time_headway_s": OptionUse("a platoon follower", ("follower",), env=("follower",)),
    "follower_override_penalty": OptionUse("a platoon follower", ("follower",), env=("follower",)),
    "platoon_penetrations": OptionUse("a platoon follower", ("follower",), env=("follower",)),
    "global_action": OptionUse("RL+G", ("global",), env=("global",)),
    "sampler": OptionUse("the bottleneck's dispersed RVs", ("dispersed",)),
    "select_seeds": OptionUse(),
    "checkpoint_every": OptionUse(),
    "select_penetrations": OptionUse("a platoon follower", ("follower",)),
}


def role_of(controller: str, env: str, penetration: float) -> str:
    """The role a policy of ``controller`` trained for ``env`` at ``penetration`` plays."""
    if controller == "rl_local":
        return "local"
    if controller == "rl_global":
        return "global"
    if env == "bottleneck":
        return "dispersed"
    from endurl.envs.scenario import ring_rv_count

    return "leader" if ring_rv_count(penetration) == 1 else "follower"


def role_problems(options: TrainOptions, role: str, controller: str) -> list[str]:
    """One message per option set that ``role`` (of ``controller``) does not use."""
    out = []
    for name, use in ROLE_OPTIONS.items():
        if options.is_set(name) and not use.allows(role, controller):
            whose = f"{controller} (role {role!r})" if role in use.roles else f"role {role!r}"
            out.append(f"{name}: only {use.who} uses it, not {whose}")
    return out


def for_role(values: Mapping[str, Any], role: str, controller: str) -> dict:
    """The entries of ``values`` (option name → value) that ``role`` of ``controller`` uses."""
    return {k: v for k, v in values.items() if ROLE_OPTIONS[k].allows(role, controller)}


def env_options(options: TrainOptions, role: str) -> dict:
    """The options that ``role``'s env takes as keyword arguments, those not at their defaults."""
    return {name: getattr(options, name) for name, use in ROLE_OPTIONS.items()
            if role in use.env and options.is_set(name)}


def key_options(options: TrainOptions) -> dict:
    """The options as they enter the policy key: those not at their defaults, and as their
    :class:`KeyRule` says."""
    out = {}
    for name, field in TrainOptions.model_fields.items():
        rule = next((m for m in field.metadata if isinstance(m, KeyRule)), KeyRule())
        if rule.only_with is not None and not options.is_set(rule.only_with):
            continue
        if rule.at_default or options.is_set(name):
            out[name] = getattr(options, name)
    return out


def field_path(loc: tuple) -> str:
    """``('select_seeds', 1)`` → ``select_seeds[1]``."""
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else ("." if out else "") + str(part)
    return out


def one_line(exc: ValidationError) -> str:
    """``field: problem`` for every problem of ``exc``, on one line."""
    lines = []
    for err in exc.errors():
        msg = err["msg"].removeprefix("Value error, ")
        if err["type"] != "value_error":
            msg = f"{msg} (got {err.get('input')!r})"
        where = field_path(tuple(err["loc"]))
        lines.append(f"{where}: {msg}" if where else msg)
    return "; ".join(dict.fromkeys(lines))


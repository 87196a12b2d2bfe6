"""The plan of a sweep: its stages and their trials (docs/sweeps.md; docs/method.md §4–§7).

Each stage is registered by name in :data:`STAGES` as a :class:`StageSpec`:

- ``plan(sweep)`` expands the stage's grid into :class:`Phase` objects (pure, no SUMO/Ray),
  each a list of :class:`Trial` run by one registered trial function; a stage with several
  phases runs them in order (the CSC collects data, then trains on it);
- ``available(sweep)`` says why the stage cannot run, or ``None`` (the default).

Each trial names the trial function that runs it (:mod:`endurl.experiments.sweeps.trials`),
inside a Tune trial (its own process); an evaluation trial also carries its cell's
:class:`endurl.experiments.protocol.request.EvaluationRequest`, built and validated here once.

Trial keys are readable (``ring-d85-fs-p20-s0``) plus a short hash of every parameter, so a
changed budget or grid is a new trial, and an unchanged one is found again on resume.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass, field

from endurl.drivers.registry import PLATOON_CONTROLLERS, controller_envs, policy_of
from endurl.envs.scenario import ring_rv_count as ring_platoon_size
from endurl.experiments.protocol.request import EvaluationRequest
from endurl.experiments.sweeps.schema import PPO_OPTIONS, STAGE_ORDER, Sweep, SweepError
from endurl.rl.options import for_role, role_of


@dataclass(frozen=True)
class Trial:
    """One grid point: ``params`` is everything its trial function needs (JSON data; the key is
    their digest); an evaluation trial's ``request`` is its cell, validated (not in the key:
    it follows from ``params``)."""

    stage: str
    phase: str
    function: str
    key: str
    params: dict
    tags: dict[str, str]
    request: EvaluationRequest | None = field(default=None, compare=False)
    figures: bool = field(default=True, compare=False)  # whether the run draws its own figures (not in the key)


@dataclass
class Phase:
    """Trials run together; ``self_tracked`` trials log their own MLflow run (tagged with their
    ``trial_key``) and return its id, so the driver does not open one for them."""

    stage: str
    name: str
    trials: list[Trial]
    self_tracked: bool = False
    # simulation-only trials run in warm workers: one Ray actor runs trial after trial (docs/sweeps.md,
    # "What happens when it runs"); training trials keep a fresh process each
    warm_workers: bool = False


@dataclass
class StageSpec:
    name: str
    plan: Callable[[Sweep], list[Phase]]
    available: Callable[[Sweep], str | None] = lambda sweep: None
    heavy_plan: bool = False  # planning imports the stage's code: not done for a disabled stage
    # trials that need not run (e.g. the model they feed is already trained): key → reason
    reused: Callable[[Sweep, str], dict[str, str]] = lambda sweep, tracking_uri: {}


@dataclass
class StagePlan:
    """What a stage will do in this sweep: ``status`` is run / disabled / absent / unavailable."""

    name: str
    status: str
    note: str = ""
    phases: list[Phase] = field(default_factory=list)

    @property
    def trials(self) -> list[Trial]:
        return [t for p in self.phases for t in p.trials]


# -- keys --------------------------------------------------------------------------------------
def _num(x: float) -> str:
    return f"{x:g}"


def trial_key(readable: str, params: dict) -> str:
    digest = hashlib.sha1(json.dumps(params, sort_keys=True).encode()).hexdigest()[:8]
    return f"{readable}-{digest}"


def _level_tags(env: str, level: str, value: float) -> dict[str, str]:
    return {"env": env, level: _num(value)}


def _level_code(level: str, value: float) -> str:
    return ("d" if level == "density" else "q") + _num(value)


def penetration_code(p: float) -> str:
    return "p" + _num(round(p * 100, 6))


# -- evaluate ----------------------------------------------------------------------------------
def _policy_param(sweep: Sweep, stage_cfg, controller: str, env: str) -> str | None:
    """The policy a learned controller drives on ``env``: given in the stage (for every network,
    or for this one), or this sweep's trained one (a shielded controller drives the policy of its
    base controller, ``policy_of``)."""
    given = stage_cfg.policies.get(controller)
    if isinstance(given, dict):
        given = given.get(env)
    if given is not None:
        return given
    base = policy_of(controller)
    if sweep.stages.train is not None and sweep.stages.train.enabled and base in sweep.stages.train.policies:
        return f"train:{base}"
    return None


def _train_digests(sweep: Sweep) -> dict[str, str]:
    """Per learned controller, a digest of the keys of this sweep's train trials that make its
    policies (planned once per stage)."""
    if sweep.stages.train is None or not sweep.stages.train.enabled:
        return {}
    keys: dict[str, list[str]] = {}
    for ph in plan_train(sweep):
        for t in ph.trials:
            keys.setdefault(t.params["policy"], []).append(t.key)
    return {c: hashlib.sha1(json.dumps(sorted(k)).encode()).hexdigest()[:10] for c, k in keys.items()}


def _learned_params(sweep: Sweep, stage_cfg, controller: str, env: str, train_digests: dict[str, str]) -> dict:
    """``policy`` (and, for a policy of this sweep's train stage, ``trained_by``: the digest of the
    train trials that make it, so that retraining with another configuration re-runs the
    evaluation instead of reusing results of the old policy)."""
    policy = _policy_param(sweep, stage_cfg, controller, env)
    out = {"policy": policy}
    if policy is not None and policy.startswith("train:"):
        out["trained_by"] = train_digests.get(policy_of(controller), "")
    if policy is not None and getattr(stage_cfg, "policy_forward", "torch") != "torch":  # the default keeps old keys
        out["policy_forward"] = stage_cfg.policy_forward
    return out


def _trained_for(sweep: Sweep, stage_cfg, controller: str, env: str) -> bool:
    """False when ``controller``'s policy comes from this sweep's train stage but that stage does
    not train it for ``env``."""
    policy = _policy_param(sweep, stage_cfg, controller, env)
    return not (policy or "").startswith("train:") or env in sweep.stages.train.envs


def _training_seeds(sweep: Sweep, controller: str, env: str, penetration: float) -> list[int]:
    """The training seeds of the policies a ``train:`` cell drives, when this sweep trains them
    under more than one (else ``[]``): those of the trained penetrations the cell uses
    (``endurl.rl.controller.resolve_policies``: the ring's 5 % leader and, for a platoon, the
    follower of the lowest penetration above it; RL+L's one; the bottleneck's nearest), in common."""
    from endurl.rl.config import LEADER_PENETRATION

    cfg, base = sweep.stages.train, policy_of(controller)
    if cfg is None or not cfg.enabled or base not in cfg.policies:
        return []
    trained = {p: set(cfg.seeds_of(base, env, p)) for p in _train_penetrations(cfg, base, env)}
    if not trained:
        return []
    if env != "ring":
        used = [min(trained, key=lambda q: (abs(q - penetration), q))]
    elif base == "rl_local" or penetration <= LEADER_PENETRATION:
        used = [min(trained)]
    else:
        used = [min(trained)] + [q for q in [min((q for q in trained if q > LEADER_PENETRATION), default=None)]
                                 if q is not None]
    seeds = sorted(set.intersection(*(trained[q] for q in used)))
    return seeds if len(seeds) > 1 else []


def _train_penetrations(cfg, policy: str, env: str) -> list[float]:
    """The penetrations the train stage trains ``policy`` at in ``env`` (as :func:`plan_train`)."""
    if env not in cfg.envs or env not in controller_envs(policy):
        return []
    recipe = cfg.recipe(policy, env)
    rates = cfg.bottleneck_penetrations if env == "bottleneck" and cfg.bottleneck_penetrations else cfg.penetrations
    return list(recipe.penetrations if recipe is not None and recipe.penetrations else rates)


def plan_evaluate(sweep: Sweep) -> list[Phase]:
    cfg = sweep.stages.evaluate
    trials: list[Trial] = []
    digests = _train_digests(sweep)
    for r in cfg.requests():  # RL+L drives the ring only, RL+G the bottleneck (docs/method.md §3)
        if not _trained_for(sweep, cfg, r.controller, r.env):
            continue  # this sweep trains the controller's policy for other environments only
        level, value = ("density", r.density) if r.env == "ring" else ("inflow", r.inflow)
        learned = _learned_params(sweep, cfg, r.controller, r.env, digests)
        train_seeds = _training_seeds(sweep, r.controller, r.env, r.penetration) \
            if str(learned.get("policy") or "").startswith("train:") else []
        for train_seed in train_seeds or [None]:  # one run per training seed, each its own trial
            params = {"env": r.env, level: value, "controller": r.controller, "penetration": r.penetration,
                      "seed": r.seed, "protocol": r.protocol, "horizon_s": cfg.horizon_s,
                      "steps_scale": cfg.steps_scale, **learned}
            tags = {"stage": "evaluate", **_level_tags(r.env, level, value), "controller": r.controller,
                    "penetration": _num(r.penetration), "seed": str(r.seed), "protocol": r.protocol}
            readable = f"{r.env}-{_level_code(level, value)}-{r.controller}-{penetration_code(r.penetration)}-s{r.seed}"
            if train_seed is not None:
                params["train_seed"], tags["train_seed"] = train_seed, str(train_seed)
                readable += f"-t{train_seed}"
            figures = cfg.run_figures == "all" or (cfg.run_figures == "lowest_seed" and r.seed == min(cfg.seeds)
                                                   and train_seed in (None, *train_seeds[:1]))
            trials.append(Trial("evaluate", "evaluate", "evaluate", trial_key(readable, params), params, tags, r,
                                figures=figures))
    return [Phase("evaluate", "evaluate", trials, warm_workers=True)]


def plan_stability(sweep: Sweep) -> list[Phase]:
    """Controller × seed on the ring at the study density (paper Table I); each trial searches
    the RV count upwards with ``endurl.experiments.protocol.stabilization.min_stabilizing_rvs``."""
    cfg = sweep.stages.stability
    trials: list[Trial] = []
    digests = _train_digests(sweep)
    for controller in cfg.controllers:
        # the RV-count search, then (EnduRL) each platoon of round(22·p) RVs on its own
        searches = [(None, cfg.min_rvs, cfg.max_rvs)]
        if controller in PLATOON_CONTROLLERS:
            searches += [(p, ring_platoon_size(p), ring_platoon_size(p)) for p in cfg.platoons]
        for platoon, rvs_from, rvs_to in searches:
            for seed in cfg.seeds:
                params = {"env": "ring", "density": cfg.density, "controller": controller, "seed": seed,
                          "protocol": "stability", "rvs_from": rvs_from, "rvs_to": rvs_to,
                          "horizon_s": cfg.horizon_s,
                          "steps_scale": cfg.steps_scale, **_learned_params(sweep, cfg, controller, "ring", digests)}
                tags = {"stage": "stability", "env": "ring", "density": _num(cfg.density), "controller": controller,
                        "seed": str(seed), "protocol": "stability"}
                name = controller
                if platoon is not None:  # absent otherwise: the keys of the search trials stay as they were
                    params["platoon"] = platoon
                    tags["platoon"] = _num(platoon)
                    name = f"{controller}-{penetration_code(platoon)}"
                readable = f"stability-{_level_code('density', cfg.density)}-{name}-s{seed}"
                trials.append(Trial("stability", "stability", "stability", trial_key(readable, params), params, tags))
    return [Phase("stability", "stability", trials, warm_workers=True)]


# -- csc ---------------------------------------------------------------------------------------
def csc_configs(sweep: Sweep) -> dict:
    """The ``endurl.csc`` configuration (``CSCConfig``) of each environment of the csc stage."""
    from endurl.csc.train import CSCConfig

    cfg = sweep.stages.csc
    out = {}
    for env in cfg.envs:
        over: dict = {}
        levels = cfg.densities if env == "ring" else cfg.inflows
        if levels:
            over["conditions"] = tuple(levels)
        if cfg.seeds:
            over["seeds"] = tuple(cfg.seeds)
        if cfg.epochs:
            over["epochs"] = cfg.epochs
        try:
            out[env] = CSCConfig.preset(env, cfg.preset, **over)
        except ValueError as e:
            raise SweepError(f"stages.csc ({env}, preset {cfg.preset}): {e}") from None
    return out


def plan_csc(sweep: Sweep) -> list[Phase]:
    """Collection runs (condition × seed of each CSC) as trials, then one training trial per
    environment that trains on its runs' files and logs the CSC's MLflow run itself.

    The trials' own runs carry ``csc_config_key``, never ``config_key``: that tag (with
    ``stage=csc``) is how ``endurl.csc`` finds a trained CSC to reuse."""
    collect: list[Trial] = []
    fit: list[Trial] = []
    for env, config in csc_configs(sweep).items():
        level = "density" if env == "ring" else "inflow"
        conf = config.to_dict()
        runs = []
        for condition, seed in config.runs():
            params = {"env": env, level: condition, "seed": seed, "config": conf}
            tags = {"stage": "csc", "phase": "collect", **_level_tags(env, level, condition), "seed": str(seed),
                    "csc_config_key": config.key()}
            readable = f"csc-{env}-{_level_code(level, condition)}-s{seed}"
            t = Trial("csc", "collect", "csc_collect", trial_key(readable, params), params, tags)
            collect.append(t)
            runs.append(t.key)
        params = {"env": env, "config": conf, "collection_trials": runs, "reuse": sweep.stages.csc.reuse}
        tags = {"stage": "csc", "phase": "train", "env": env, "csc_config_key": config.key()}
        fit.append(Trial("csc", "train", "csc_train", trial_key(f"csc-{env}-train", params), params, tags))
    return [Phase("csc", "collect", collect, warm_workers=True), Phase("csc", "train", fit, self_tracked=True)]


def csc_reused(sweep: Sweep, tracking_uri: str) -> dict[str, str]:
    """Collection trials not needed because their CSC is already in the store (``reuse``):
    trial key → the CSC's model URI."""
    if not sweep.stages.csc.reuse:
        return {}
    from endurl.experiments.tracking.csc import find_existing_csc

    out: dict[str, str] = {}
    configs = csc_configs(sweep)
    for phase in plan_csc(sweep):
        for t in phase.trials:
            if phase.name == "collect":
                uri = find_existing_csc(tracking_uri, t.params["env"], configs[t.params["env"]].key())
                if uri is not None:
                    out[t.key] = uri
    return out


def plan_train(sweep: Sweep) -> list[Phase]:
    cfg = sweep.stages.train
    options = cfg.options()
    trials: list[Trial] = []
    for policy in cfg.policies:
        for env in cfg.envs:
            if env not in controller_envs(policy):
                continue
            recipe = cfg.recipe(policy, env)
            own_options, own_batch = recipe.overrides() if recipe is not None else ({}, {})
            iterations = recipe.iterations if recipe is not None and recipe.iterations else cfg.iterations
            rates = _train_penetrations(cfg, policy, env)
            for p, seed in [(q, s) for q in rates for s in cfg.seeds_of(policy, env, q)]:
                params = {"policy": policy, "env": env, "penetration": p, "iterations": iterations,
                          "num_env_runners": cfg.num_env_runners, "seed": seed, "reuse": cfg.reuse}
                if cfg.num_env_runners:  # only then: other sweeps keep their trial keys
                    params["cpus_per_env_runner"] = cfg.cpus_per_env_runner
                if recipe is not None and recipe.follower_iterations and role_of(policy, env, p) == "follower":
                    params.update(iterations=recipe.follower_iterations, leader_iterations=iterations)
                if cfg.ppo is not None:  # the batch and runner overrides (its options are in options below)
                    params.update({k: v for k, v in cfg.ppo.model_dump(exclude=set(PPO_OPTIONS)).items()
                                   if v is not None})
                params.update(own_batch)
                # the options set (the stage's, then the policy's recipe), for the trials whose role
                # uses them; only when set: other sweeps keep their trial keys
                params.update(for_role({**options, **own_options}, role_of(policy, env, p), policy))
                if "select_seeds" in params:
                    from endurl.rl.config import SELECTION_FORMAT

                    params["selection_format"] = SELECTION_FORMAT  # a new selection code trains anew
                tags = {"stage": "train", "env": env, "controller": policy, "penetration": _num(p),
                        "seed": str(seed)}
                readable = f"train-{env}-{policy}-{penetration_code(p)}" + (f"-t{seed}" if seed != cfg.seed else "")
                trials.append(Trial("train", "train", "train_policy", trial_key(readable, params), params, tags))
    # lowest penetrations first: a follower trial waits for its 5 % leader, so leaders train first
    # and the waiting never holds a slot while the leader itself is still queued
    trials.sort(key=lambda t: t.params["penetration"])
    return [Phase("train", "train", trials, self_tracked=True)]  # train_policy_trial logs its own run


STAGES: dict[str, StageSpec] = {
    "csc": StageSpec("csc", plan_csc, heavy_plan=True, reused=csc_reused),
    "train": StageSpec("train", plan_train),
    "evaluate": StageSpec("evaluate", plan_evaluate),
    "stability": StageSpec("stability", plan_stability),
    "report": StageSpec("report", lambda sweep: []),
}
assert tuple(STAGES) == STAGE_ORDER


def pin_models(phases: list[Phase], models: dict[str, str]) -> list[Phase]:
    """Trials that drive a ``models:/`` policy carry the version it resolved to (param
    ``policy_version``): their key changes when the alias moves, so a new version is evaluated
    anew instead of being taken for the old one's results (docs/sweeps.md, "Model registry")."""
    for ph in phases:
        pinned = []
        for t in ph.trials:
            version = models.get(str(t.params.get("policy")))
            if version is not None:
                params = {**t.params, "policy_version": version}
                t = dataclasses.replace(t, params=params, key=trial_key(t.key.rsplit("-", 1)[0], params))
            pinned.append(t)
        ph.trials = pinned
    return phases


def _current_pins(sweep: Sweep) -> dict[str, str]:
    """The versions the sweep's ``models:/`` policies name in its store now, or none when they do
    not resolve (the launcher then refuses the sweep, naming the reference)."""
    from endurl.experiments.sweeps.records import store_dir
    from endurl.experiments.tracking.registry import model_references, resolve_references

    if not model_references(sweep):
        return {}

    try:
        return resolve_references(sweep, store_dir(sweep))
    except ValueError:
        return {}


def build_plan(sweep: Sweep, check_available: bool = True, models: dict[str, str] | None = None) -> list[StagePlan]:
    """Every stage of ``sweep`` in order, with its trials (pure but for reading the store when
    the sweep names ``models:/`` policies; imports stage code only to check it). ``models``: the
    ``NAME/VERSION`` each such reference resolved to (:func:`pin_models`; default: looked up when
    ``check_available``). Raises :class:`SweepError` when a stage's own configuration check refuses it."""
    if models is None and check_available:
        models = _current_pins(sweep)
    out: list[StagePlan] = []
    for name in STAGE_ORDER:
        cfg = getattr(sweep.stages, name)
        spec = STAGES[name]
        if cfg is None:
            out.append(StagePlan(name, "absent", "not in the sweep file"))
            continue
        if not cfg.enabled:
            phases = [] if spec.heavy_plan else spec.plan(sweep)
            out.append(StagePlan(name, "disabled", "enabled: false", phases))
            continue
        reason = spec.available(sweep) if check_available else None
        phases = []
        if reason is None or not spec.heavy_plan:
            try:
                phases = spec.plan(sweep)
            except ImportError as e:
                reason = reason or f"not implemented yet ({e})"
        if models:
            phases = pin_models(phases, models)
        out.append(StagePlan(name, "unavailable" if reason else "run", reason or "", phases))
    return out

"""What to train and the RLlib PPO configuration of docs/method.md §5.

:class:`TrainSpec` names one policy (controller × env × penetration) and its budget, and holds the
options of what it learns (:class:`endurl.rl.options.TrainOptions`, with the table of which role
uses which); it is validated on construction (``ValueError`` naming the field). :func:`ppo_config` turns it into
RLlib's ``PPOConfig`` (new API stack) with the hyperparameters of docs/method.md §5: lr 5e-5, γ 0.999, GAE λ
0.97, KL target 0.02, entropy coefficient 0.1 → 0.01 (linear over the budget), no clip of the
value-function loss (docs/rl.md), 2 SGD epochs per batch, the critic on an Adam of its own when
``critic_lr`` is set (:mod:`endurl.rl.learner`), tanh MLPs (ring leader and follower [64, 32, 16], RL+L
[32, 32, 32]), separate policy and value networks (``model_config`` as a plain dict:
``DefaultModelConfig`` would turn on ``vf_share_layers``).

Roles: ``leader`` (EnduRL at 5 %: the single ring RV, the platoon leader above 5 %),
``follower`` (EnduRL above 5 %: the platoon followers, multi-agent, one shared policy, behind
the frozen 5 % leader), ``local`` (RL+L: one RV; above 5 % every RV runs the 5 % policy),
``dispersed`` (EnduRL in the bottleneck: every RV an agent of one shared policy [32, 16, 8],
trained at the spec's penetration), ``global`` (RL+G: one agent setting desired speeds by
cell, [256, 256]).

Choices where the paper is silent: train batch 9000 steps (two 4500-step episodes) per iteration,
minibatch 128 (RLlib 0.8's default, which the reference ran: at lr 5e-5 the number of updates
per batch sets how fast the policy moves), PPO clip 0.3 (RLlib's default), sub-envs in their own processes
(:mod:`endurl.rl.envs`, 16 per env runner: measured fastest on 2 cores), one env runner in the
training process by default (``num_env_runners = 0``: no sample transfer between processes;
``num_env_runners ≥ 1`` uses remote runners). The multi-agent platoon env is not vectorised by
RLlib: followers sample one env in the training process (≈ 300 steps/s on the shared 2 cores)
unless ``num_env_runners`` adds remote runners.
"""
from __future__ import annotations

import hashlib
import json
import math
from functools import partial
from typing import Annotated, Literal

from pydantic import Field, model_validator

from endurl.drivers.base import RV_ACCEL_BOUND_MPS2
from endurl.drivers.registry import TRAINABLE_CONTROLLERS, controller_envs
from endurl.envs.bottleneck import (
    BOTTLENECK_HORIZON_STEPS,
    BOTTLENECK_INFLOW_VEH_PER_H,
    BOTTLENECK_WARMUP_STEPS,
    GLOBAL_OBS_SIZE,
)
from endurl.envs.observations import FOLLOWER_OBS_SIZE, LEADER_OBS_SIZE, RL_LOCAL_OBS_SIZE
from endurl.envs.ring import RING_HORIZON_STEPS, RING_WARMUP_STEPS
from endurl.rl.options import (
    ENTROPY_END,
    ENTROPY_START,
    LEARNING_RATE,
    ROLE_OPTIONS,
    TrainOptions,
    env_options,
    key_options,
    role_of,
    role_problems,
)
from endurl.sim.networks import NETWORKS, RING_LENGTH_M

LearnedController = Literal[TRAINABLE_CONTROLLERS]
EnvName = Literal[NETWORKS]
# bumped whenever an env or reward changes what a role's policy learns, so the policy cache never
# hands back a policy trained on other code (leader 2 was the realised-acceleration reward, since
# withdrawn); a follower's key also holds its leader's key
# checkpoint selection's behaviour (in the policy key and the sweep's train trial key when
# select_seeds is set): 2 = the validation leaves the trainer's RNGs as they were (rl/train.py);
# 3 = a checkpoint safe on every validation seed with WAR ≥ 0.8 outranks one safe only on the mean
SELECTION_FORMAT = 3
# 2: no value clip, scaled rewards
# follower 3: selects its own checkpoints (driving the platoon) where select_seeds chose the leader's only
# follower 4, dispersed 3: trained under a fixed hash seed (rl/envs.py), so the agents' sampling order
# no longer depends on the process; the ones cached before came from processes with random hashing
# follower 5: a platoon checkpoint's selection bonus also needs a mean worst TTC of 4 s
# dispersed 4: sampled by the fleet runner (rl/fleet_runner.py) by default, one module "default_policy"
FORMAT = {"leader": 2, "follower": 5, "local": 2, "dispersed": 4, "global": 2}
REWARD_OF = {"endurl_safety": "safety", "endurl_efficiency": "efficiency"}
LEADER_PENETRATION = 0.05  # docs/method.md §1.1: one RV; the leader policy of every platoon
MULTI_AGENT_ROLES = ("follower", "dispersed")
DEFAULT_MODULE_ID = "default_policy"  # RLlib's id of a single-agent config's module

# docs/method.md §5. No value clip: RLlib 2.x's vf_clip_param clamps the *squared* value error
# (RLlib 0.8, the paper's, clipped the change of the value prediction), and with returns in the
# hundreds the paper's 20 zeroes the critic's gradient (docs/method.md §8). The critic learns
# scaled rewards instead (REWARD_SCALE).
PPO_HYPERPARAMETERS = {
    "lr": LEARNING_RATE,
    "gamma": 0.999,
    "lambda_": 0.97,
    "kl_target": 0.02,
    "vf_clip_param": math.inf,
    "num_epochs": 2,
}
# Rewards × this in training (per role) so that discounted returns (γ 0.999: ~1000-step horizon)
# are O(10) and the critic can fit them: PPO standardises its advantages, so the scale changes
# what the critic fits, not what the policy prefers. Measured on the ring safety leader:
# explained variance 0.02 unscaled without the clip, 0.93 after 30 iterations at 0.02 (docs/rl.md).
# Per step the leader, RL+L and the bottleneck RVs earn ~0.5-2, a platoon follower up to 10 and
# RL+G's outflow reward a few vehicles.
REWARD_SCALE = {"leader": 0.02, "local": 0.02, "follower": 0.002, "dispersed": 0.01, "global": 0.01}
HIDDEN = {"leader": (64, 32, 16), "follower": (64, 32, 16), "local": (32, 32, 32), "dispersed": (32, 16, 8),
          "global": (256, 256)}
OBS_SIZE = {"leader": LEADER_OBS_SIZE, "follower": FOLLOWER_OBS_SIZE, "local": RL_LOCAL_OBS_SIZE,
            "dispersed": LEADER_OBS_SIZE, "global": GLOBAL_OBS_SIZE}
MODULE_ID = {"leader": "default_policy", "local": "default_policy", "follower": "follower", "dispersed": "rv",
             "global": "default_policy"}
ENV_KIND = {"leader": "ring_leader", "follower": "ring_platoon", "local": "ring_local", "dispersed": "bottleneck_rv",
            "global": "bottleneck_global"}
# per-env defaults of the episode (docs/method.md §1.1, §1.2) and of the batch (two episodes)
EPISODE_DEFAULTS = {"ring": (RING_WARMUP_STEPS, RING_HORIZON_STEPS), "bottleneck": (BOTTLENECK_WARMUP_STEPS,
                                                                                  BOTTLENECK_HORIZON_STEPS)}
BATCH_DEFAULT = {"ring": 9000, "bottleneck": 2600}
# the fleet runner's defaults for the dispersed RVs (docs/method.md §8 "Sampling the dispersed
# RVs"): eight sub-envs, one process each, stepped in two groups of four, so that both cores run
# SUMO while the runner batches the policy over a group (with four, the cores idle while a group
# waits on its slowest sub-env: 272 against 326 env steps/s, measured); a batch of one 1300-step
# episode per sub-env, 10,400 env steps (the reference's batch); and a minibatch sized for its
# ~450 k RV-steps at 20 %, so that an update (2 epochs, ~900 SGD steps, ~6 s) costs less than its
# sampling (~30 s); the reference's 128 would take ~80 s an update
FLEET_DEFAULTS = {"num_envs_per_env_runner": 8, "train_batch_size": 10400, "minibatch_size": 1024}
# RLlib's multi-agent env runner holds one env; remote runners only when asked for (Ray runs its
# workers at nice 15, so on a busy machine they starve: 80-126 steps/s with 4 remote runners
# against ~300 with the local one, measured)
MULTI_AGENT_ENV_RUNNERS = 0
# TrainSpec fields outside the policy key: the follower's leader budget (in the leader's key) and
# the resources of the remote env runners
KEYLESS_FIELDS = ("leader_iterations", "cpus_per_env_runner")


Count = Annotated[int, Field(ge=1)]
NO_STAGE_CONTROLLERS = ("rl_local", "rl_global")  # RL+L and RL+G: no CSC in their observation


class TrainSpec(TrainOptions):
    """One policy to train and its budget: the structure below plus the options of
    :class:`endurl.rl.options.TrainOptions`. ``TrainSpec("endurl_safety", penetration=0.2,
    perturb=True)``; invalid values raise ``ValueError`` with one line naming the field. The
    structure is in every policy key, the options as their key rule says (``key``)."""

    controller: LearnedController
    env: EnvName = "ring"
    penetration: Annotated[float, Field(gt=0, lt=1)] = LEADER_PENETRATION
    iterations: Count = 100
    seed: Annotated[int, Field(ge=0)] = 0
    num_env_runners: Annotated[int, Field(ge=0)] = 0
    # CPUs Ray reserves for each remote env runner inside a Tune trial's placement group (where it
    # runs, not what it samples: not in the key)
    cpus_per_env_runner: Annotated[float, Field(gt=0)] = 1.0
    num_envs_per_env_runner: Count = 16
    train_batch_size: Count | None = None  # None: two episodes of the env (ring 9000, bottleneck 2600)
    minibatch_size: Count = 128
    csc: str | None = None  # path/URI of a trained CSC; None: ground-truth-label fallback
    ring_length_m: Annotated[float, Field(gt=0)] = RING_LENGTH_M
    warmup_steps: Annotated[int, Field(ge=0)] | None = None  # None: the env's (ring 2500, bottleneck 100)
    horizon_steps: Count | None = None  # None: the env's (ring 4500, bottleneck 1300)
    inflow_veh_per_h: Annotated[float, Field(gt=0, allow_inf_nan=False)] = BOTTLENECK_INFLOW_VEH_PER_H
    # a follower: the iterations of the 5 % leader it trains behind (None: its own ``iterations``)
    leader_iterations: Count | None = None

    def __init__(self, controller: str | None = None, /, **data) -> None:
        if controller is not None:
            if "controller" in data:
                raise TypeError("TrainSpec: controller given twice")
            data["controller"] = controller
        super().__init__(**data)

    @model_validator(mode="before")
    @classmethod
    def _env_defaults(cls, data):
        env = data.get("env", "ring") if isinstance(data, dict) else None
        if isinstance(env, str) and env in EPISODE_DEFAULTS:
            # the bottleneck's dispersed RVs (every learned bottleneck controller but RL+G), fleet-sampled
            if (env == "bottleneck" and data.get("controller") not in NO_STAGE_CONTROLLERS
                    and data.get("sampler", "fleet") == "fleet"):
                data = {**data, **{k: v for k, v in FLEET_DEFAULTS.items() if data.get(k) is None}}
            warmup, horizon = EPISODE_DEFAULTS[env]
            for name, default in (("warmup_steps", warmup), ("horizon_steps", horizon),
                                  ("train_batch_size", BATCH_DEFAULT[env])):
                if data.get(name) is None:
                    data = {**data, name: default}
        if isinstance(data, dict) and data.get("controller") in NO_STAGE_CONTROLLERS and data.get("csc") is not None:
            data = {**data, "csc": None}  # they observe no congestion stage: a CSC changes nothing
        return data

    @model_validator(mode="after")
    def _consistent(self) -> TrainSpec:
        allowed = controller_envs(self.controller)
        problems = [] if self.env in allowed else [f"env: {self.controller} trains on {', '.join(allowed)}, got "
                                                   + repr(self.env)]
        # RLlib's PPO refuses it (even where a batch of env steps holds many RV-steps, as the dispersed RVs')
        if self.minibatch_size > self.train_batch_size:
            problems.append(f"minibatch_size: must not exceed train_batch_size ({self.minibatch_size} > "
                            f"{self.train_batch_size})")
        problems += role_problems(self, self.role, self.controller)
        if self.leader_iterations is not None and self.role != "follower":
            problems.append(f"leader_iterations: only a platoon follower trains behind a leader, not role {self.role!r}")
        if problems:
            raise ValueError("; ".join(problems))
        return self

    @property
    def role(self) -> str:
        return role_of(self.controller, self.env, self.penetration)

    @property
    def effective_reward_scale(self) -> float:
        """The rewards' scale in training: the field, else the role's (REWARD_SCALE)."""
        return float(self.reward_scale if self.reward_scale is not None else REWARD_SCALE[self.role])

    @property
    def fleet(self) -> bool:
        """The bottleneck's dispersed RVs sampled by the fleet runner (:mod:`endurl.rl.fleet_runner`)."""
        return self.role == "dispersed" and self.sampler == "fleet"

    @property
    def multi_agent(self) -> bool:
        """Sampled as an RLlib multi-agent env (the platoon followers; the dispersed RVs on request)."""
        return self.role in MULTI_AGENT_ROLES and not self.fleet

    @property
    def module_id(self) -> str:
        """The trained module's id in the checkpoint: the fleet runner's one single-agent module is RLlib's default."""
        return DEFAULT_MODULE_ID if self.fleet else MODULE_ID[self.role]

    @property
    def n_rv(self) -> int:
        from endurl.envs.scenario import ring_rv_count

        return ring_rv_count(self.penetration)

    @property
    def trained_penetration(self) -> float:
        """RL+L is trained with one RV (Wu et al.); above 5 % its policy is shared by every RV."""
        return LEADER_PENETRATION if self.role == "local" else self.penetration

    def replace(self, **changes) -> TrainSpec:
        """This spec with ``changes``, validated."""
        return TrainSpec(**{**self.fields(), **changes})

    def leader_spec(self) -> TrainSpec:
        """The frozen 5 % leader a follower policy trains behind (same kind, seed and budget, or
        ``leader_iterations``, and the options a leader uses: ROLE_OPTIONS)."""
        follower_only = [n for n in TrainOptions.model_fields if not ROLE_OPTIONS[n].allows("leader", self.controller)]
        follower_only.append("leader_iterations")
        return TrainSpec(**{**{k: v for k, v in self.fields().items() if k not in follower_only},
                            "penetration": LEADER_PENETRATION, "iterations": self.leader_iterations or self.iterations})

    def fields(self) -> dict:
        """Every field, the structure first."""
        return {**self.model_dump(exclude=set(TrainOptions.model_fields)), **self.options()}

    def key(self) -> str:
        """Readable name + hash of everything that changes the trained policy (the reuse key): the
        structure, the options as :func:`endurl.rl.options.key_options` gives them (a new option at
        its default leaves every key alone), the hyperparameters, the role's network and format."""
        # leader_iterations reaches the key through the leader's key; resources change where it trains only
        options = key_options(self)
        if options.get("reward_scale") == REWARD_SCALE[self.role]:  # the role's own scale is its default
            del options["reward_scale"]
        data = {**self.model_dump(exclude={*TrainOptions.model_fields, *KEYLESS_FIELDS}), **options,
                "penetration": self.trained_penetration, "hyper": {**PPO_HYPERPARAMETERS, "lr": self.lr},
                "hidden": HIDDEN[self.role], "format": FORMAT[self.role]}
        if self.role == "follower":
            data["leader"] = self.leader_spec().key()
        if self.select_seeds:  # with selection, the snapshot interval changes the result
            data["selection_format"] = SELECTION_FORMAT
        digest = hashlib.sha1(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()[:10]
        pct = f"{round(self.trained_penetration * 100, 6):g}"
        return f"{self.env}-{self.controller}-{self.role}-p{pct}-{digest}"

    def env_config(self, leader_policy_dir: str | None = None, csc_path: str | None = None) -> dict:
        """The env's keyword arguments; ``csc_path`` is a local copy of ``csc`` (an MLflow URI
        cannot be resolved inside the sub-env processes). The options the role's env takes
        (ROLE_OPTIONS) are passed when not at their defaults."""
        cfg = {"kind": ENV_KIND[self.role], "warmup_steps": self.warmup_steps, "horizon_steps": self.horizon_steps,
               "reward_scale": self.effective_reward_scale}
        if self.env == "ring":
            cfg["ring_length_m"] = float(self.ring_length_m)
        else:
            cfg["inflow_veh_per_h"] = float(self.inflow_veh_per_h)
            cfg["penetration"] = float(self.penetration)
        if self.role in ("leader", "follower", "dispersed"):
            cfg["csc"] = csc_path or self.csc
        if self.role in ("leader", "dispersed"):
            cfg["reward"] = REWARD_OF[self.controller]
        cfg.update(env_options(self, self.role))
        if self.role == "follower":
            if leader_policy_dir is None:
                raise ValueError("leader_policy_dir: a follower policy trains behind a leader policy")
            cfg["leader_policy_dir"] = str(leader_policy_dir)
            cfg["penetration"] = float(self.penetration)
        return cfg


def _to_module(module_id: str, agent_id, episode=None, **kwargs) -> str:
    """Policy mapping: every agent of a multi-agent env shares the one trained module."""
    return module_id


def model_config(role: str) -> dict:
    """Plain-dict RLModule config: tanh MLPs of docs/method.md §5, separate value network."""
    hidden = list(HIDDEN[role])
    return {"fcnet_hiddens": hidden, "fcnet_activation": "tanh", "head_fcnet_hiddens": [],
            "vf_share_layers": False, "free_log_std": False}


def _set_log_std(learner, module_id: str, log_std: float) -> None:
    import torch

    module = learner.module[module_id]
    last = [m for m in module.pi.modules() if isinstance(m, torch.nn.Linear)][-1]
    half = last.out_features // 2
    with torch.no_grad():
        last.weight[half:] = 0.0
        last.bias[half:] = log_std


def set_initial_action_std(algo, module_id: str, std_mps2: float) -> None:
    """Start ``algo``'s policy ``module_id`` with action std ``std_mps2`` (m/s²) for every observation.

    RLlib's diagonal-Gaussian head outputs ``[mean, log_std]`` from one linear layer: the
    log-std half gets zero weights and the bias ``log(std_mps2 / 3)`` (RLlib's actions are
    normalised to [−1, 1]) in the learner(s), then the env runners are synced.
    """
    algo.learner_group.foreach_learner(partial(_set_log_std, module_id=module_id,
                                               log_std=math.log(std_mps2 / RV_ACCEL_BOUND_MPS2)))
    algo.env_runner_group.sync_weights(from_worker_or_learner_group=algo.learner_group, inference_only=True)


def entropy_schedule(total_env_steps: int, start: float = ENTROPY_START, end: float = ENTROPY_END) -> list[list[float]]:
    """``start`` → ``end`` (docs/method.md §5: 0.1 → 0.01) linearly over the training budget."""
    return [[0, start], [max(1, int(total_env_steps)), end]]


def ppo_config(spec: TrainSpec, leader_policy_dir: str | None = None, csc_path: str | None = None,
               remote_runners: bool = True, cpus_per_env_runner: float = 0.0):
    """RLlib ``PPOConfig`` for ``spec`` (new API stack). ``remote_runners=False`` samples in this
    process only (a Tune trial whose placement group has no bundles for env runners);
    ``cpus_per_env_runner`` is what each remote runner asks Ray for (0 outside a placement group:
    the sub-envs are processes of their own, so a runner never waits on CPU bookkeeping; inside
    one, the size of its bundle, so that Ray places it in that bundle, on whichever node holds it)."""
    from ray.rllib.algorithms.ppo import PPOConfig

    from endurl.rl.envs import RLLIB_ENV_NAME, register_rllib_env
    from endurl.rl.learner import CRITIC_LR_KEY, CriticStepPPOLearner

    register_rllib_env()
    role = spec.role
    multi = spec.multi_agent
    total = spec.iterations * spec.train_batch_size
    runners = {}
    if spec.fleet:  # its own runner, no connectors: nothing to merge or broadcast between runners
        from endurl.envs.bottleneck_agents import BottleneckRVEnv
        from endurl.rl.fleet_runner import FleetEnvRunner

        runners = {"env_runner_cls": FleetEnvRunner, "merge_env_runner_states": False,
                   "broadcast_env_runner_states": False}
    cfg = (
        PPOConfig()
        .environment(env=RLLIB_ENV_NAME, env_config=spec.env_config(leader_policy_dir, csc_path),
                     disable_env_checking=True,
                     **({"observation_space": BottleneckRVEnv.shared_observation_space(),
                         "action_space": BottleneckRVEnv.shared_action_space()} if spec.fleet else {}))
        .env_runners(
            num_env_runners=(spec.num_env_runners or (MULTI_AGENT_ENV_RUNNERS if multi else 0)) if remote_runners else 0,
            num_envs_per_env_runner=1 if multi else spec.num_envs_per_env_runner,
            num_cpus_per_env_runner=cpus_per_env_runner,
            gym_env_vectorize_mode="sync" if multi else "vector_entry_point",
            rollout_fragment_length="auto",
            batch_mode="truncate_episodes",
            sample_timeout_s=None,
            **runners,
        )
        .learners(num_learners=0, learner_config_dict={} if spec.critic_lr is None else {CRITIC_LR_KEY: spec.critic_lr})
        .training(
            **{**PPO_HYPERPARAMETERS, "lr": spec.lr},
            learner_class=CriticStepPPOLearner,
            use_kl_loss=True,
            entropy_coeff=entropy_schedule(total, *spec.entropy_coeff),
            train_batch_size_per_learner=spec.train_batch_size,
            minibatch_size=spec.minibatch_size,
        )
        .debugging(seed=spec.seed, log_level="ERROR")
        .reporting(metrics_num_episodes_for_smoothing=5)
    )
    if multi:
        from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
        from ray.rllib.core.rl_module.rl_module import RLModuleSpec

        module_id = MODULE_ID[role]
        spaces = {}
        if role == "dispersed":  # agents come and go: RLlib cannot read the spaces off possible_agents
            from endurl.envs.bottleneck_agents import BottleneckRVEnv

            spaces = {"observation_space": BottleneckRVEnv.shared_observation_space(),
                      "action_space": BottleneckRVEnv.shared_action_space()}
        cfg = cfg.multi_agent(policies={module_id}, policy_mapping_fn=partial(_to_module, module_id),
                              policies_to_train=[module_id])
        cfg = cfg.rl_module(rl_module_spec=MultiRLModuleSpec(
            rl_module_specs={module_id: RLModuleSpec(model_config=model_config(role), **spaces)}))
    else:
        cfg = cfg.rl_module(model_config=model_config(role))
    return cfg

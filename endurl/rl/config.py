"""What to train and the RLlib PPO configuration of SPEC §5.

:class:`TrainSpec` names one policy (controller × env × penetration) and its budget; it is
validated on construction (``ValueError`` naming the field). :func:`ppo_config` turns it into
RLlib's ``PPOConfig`` (new API stack) with SPEC §5's hyperparameters: lr 5e-5, γ 0.999, GAE λ
0.97, KL target 0.02, entropy coefficient 0.1 → 0.01 (linear over the budget), value-function
2 SGD epochs per batch, tanh MLPs (ring leader and follower [64, 32, 16], RL+L
[32, 32, 32]), separate policy and value networks (``model_config`` as a plain dict:
``DefaultModelConfig`` would turn on ``vf_share_layers``).

Roles: ``leader`` (EnduRL at 5 %: the single ring RV, the platoon leader above 5 %),
``follower`` (EnduRL above 5 %: the platoon followers, multi-agent, one shared policy, behind
the frozen 5 % leader), ``local`` (RL+L: one RV; above 5 % every RV runs the 5 % policy),
``dispersed`` (EnduRL in the bottleneck: every RV an agent of one shared policy [32, 16, 8],
trained at the spec's penetration), ``global`` (RL+G: one agent setting desired speeds by
cell, [256, 256]).

Choices where SPEC is silent: train batch 9000 steps (two 4500-step episodes) per iteration,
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
from dataclasses import asdict, dataclass, field
from functools import partial

from endurl.drivers.base import CONTROLLER_ENVS, RV_ACCEL_BOUND_MPS2
from endurl.envs.bottleneck import (
    BOTTLENECK_HORIZON_STEPS,
    BOTTLENECK_INFLOW_VEH_PER_H,
    BOTTLENECK_WARMUP_STEPS,
    GLOBAL_OBS_SIZE,
)
from endurl.envs.observations import FOLLOWER_OBS_SIZE, LEADER_OBS_SIZE, RL_LOCAL_OBS_SIZE
from endurl.envs.rewards import check_forming_penalty, check_reward_accel, check_ttc_penalty_below
from endurl.envs.ring import RING_HORIZON_STEPS, RING_LENGTH_M, RING_WARMUP_STEPS

CONTROLLERS = ("endurl_safety", "endurl_efficiency", "rl_local", "rl_global")
# bumped whenever an env or reward changes what a role's policy learns, so the policy cache never
# hands back a policy trained on other code (leader 2 was the realised-acceleration reward, since
# withdrawn); a follower's key also holds its leader's key
# checkpoint selection's behaviour (in the policy key and the sweep's train trial key when
# select_seeds is set): 2 = the validation leaves the trainer's RNGs as they were (rl/train.py);
# 3 = a checkpoint safe on every validation seed with WAR ≥ 0.8 outranks one safe only on the mean
SELECTION_FORMAT = 3
# 2: no value clip, scaled rewards
FORMAT = {"leader": 2, "follower": 2, "local": 2, "dispersed": 2, "global": 2}
REWARD_OF = {"endurl_safety": "safety", "endurl_efficiency": "efficiency"}
LEADER_PENETRATION = 0.05  # SPEC §1.1: one RV; the leader policy of every platoon
ENVS = ("ring", "bottleneck")
MULTI_AGENT_ROLES = ("follower", "dispersed")

# docs/method.md §5. No value clip: RLlib 2.x's vf_clip_param clamps the *squared* value error
# (RLlib 0.8, the paper's, clipped the change of the value prediction), and with returns in the
# hundreds the paper's 20 zeroes the critic's gradient (docs/method.md §8). The critic learns
# scaled rewards instead (REWARD_SCALE).
PPO_HYPERPARAMETERS = {
    "lr": 5e-5,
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
ENTROPY_START, ENTROPY_END = 0.1, 0.01
HIDDEN = {"leader": (64, 32, 16), "follower": (64, 32, 16), "local": (32, 32, 32), "dispersed": (32, 16, 8),
          "global": (256, 256)}
OBS_SIZE = {"leader": LEADER_OBS_SIZE, "follower": FOLLOWER_OBS_SIZE, "local": RL_LOCAL_OBS_SIZE,
            "dispersed": LEADER_OBS_SIZE, "global": GLOBAL_OBS_SIZE}
MODULE_ID = {"leader": "default_policy", "local": "default_policy", "follower": "follower", "dispersed": "rv",
             "global": "default_policy"}
ENV_KIND = {"leader": "ring_leader", "follower": "ring_platoon", "local": "ring_local", "dispersed": "bottleneck_rv",
            "global": "bottleneck_global"}
# per-env defaults of the episode (SPEC §1.1, §1.2) and of the batch (two episodes)
EPISODE_DEFAULTS = {"ring": (RING_WARMUP_STEPS, RING_HORIZON_STEPS), "bottleneck": (BOTTLENECK_WARMUP_STEPS,
                                                                                  BOTTLENECK_HORIZON_STEPS)}
BATCH_DEFAULT = {"ring": 9000, "bottleneck": 2600}
# RLlib's multi-agent env runner holds one env; remote runners only when asked for (Ray runs its
# workers at nice 15, so on a busy machine they starve: 80-126 steps/s with 4 remote runners
# against ~300 with the local one, measured)
MULTI_AGENT_ENV_RUNNERS = 0


def _int(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name}: must be an integer ≥ {minimum}, got {value!r}")
    return value


@dataclass(frozen=True)
class TrainSpec:
    """One policy to train and its budget."""

    controller: str
    env: str = "ring"
    penetration: float = LEADER_PENETRATION
    iterations: int = 100
    seed: int = 0
    num_env_runners: int = 0
    num_envs_per_env_runner: int = 16
    train_batch_size: int | None = None  # None: two episodes of the env (ring 9000, bottleneck 2600)
    minibatch_size: int = 128
    csc: str | None = None  # path/URI of a trained CSC; None: ground-truth-label fallback
    ring_length_m: float = RING_LENGTH_M
    warmup_steps: int | None = None  # None: the env's (ring 2500, bottleneck 100)
    horizon_steps: int | None = None  # None: the env's (ring 4500, bottleneck 1300)
    inflow_veh_per_h: float = BOTTLENECK_INFLOW_VEH_PER_H
    checkpoint_every: int = 10
    lr: float = PPO_HYPERPARAMETERS["lr"]
    entropy_coeff: tuple[float, float] = (ENTROPY_START, ENTROPY_END)  # linear over the budget
    # the Gaussian policy's action std (m/s²) before training; None: RLlib's (1 in its normalised
    # action space, i.e. 3 m/s²)
    initial_action_std: float | None = None
    perturb: bool = False  # ring: SPEC §2.2 real-world perturbations of the HVs in training episodes
    # ring leader (a follower's: its leader's): a_n of the reward: commanded, realised or larger (envs/rewards.py)
    reward_accel: str = "commanded"
    # ring safety+stability leader: Forming penalty "always" (SPEC §5) or only when a_n ≥ 0
    # ("accelerating", the reference code's rule; envs/rewards.py)
    forming_penalty: str = "always"
    # ring leader: validation seeds (never the evaluation's) on which every checkpoint is evaluated
    # under the perturbed protocol; the policy keeps the best one (rl/train.py). Empty: the last.
    select_seeds: tuple[int, ...] = ()
    # ring leader: add −max(0, ttc_penalty_below_s − TTC) to its reward (envs/rewards.py; not in SPEC §5)
    ttc_penalty: bool = False
    ttc_penalty_below_s: float = 4.0
    # rewards × this in training (None: the role's REWARD_SCALE); the critic's targets scale with it
    reward_scale: float | None = None
    extra: dict = field(default_factory=dict, compare=False, hash=False)

    def __post_init__(self) -> None:
        if self.controller not in CONTROLLERS:
            raise ValueError(f"policy: unknown learned controller {self.controller!r} "
                             f"(choose from {', '.join(CONTROLLERS)})")
        allowed = CONTROLLER_ENVS.get(self.controller, ENVS)
        if self.env not in allowed:
            raise ValueError(f"env: {self.controller} trains on {', '.join(allowed)}, got {self.env!r}")
        warmup, horizon = EPISODE_DEFAULTS[self.env]
        for name, default in (("warmup_steps", warmup), ("horizon_steps", horizon),
                              ("train_batch_size", BATCH_DEFAULT[self.env])):
            if getattr(self, name) is None:
                object.__setattr__(self, name, default)
        q = self.inflow_veh_per_h
        if isinstance(q, bool) or not isinstance(q, (int, float)) or not (q > 0) or not math.isfinite(q):
            raise ValueError(f"inflow_veh_per_h: must be a positive number, got {q!r}")
        p = self.penetration
        if isinstance(p, bool) or not isinstance(p, (int, float)) or not (0 < p < 1) or not math.isfinite(p):
            raise ValueError(f"penetration: must be in (0, 1), got {p!r}")
        _int("iterations", self.iterations, 1)
        _int("seed", self.seed, 0)
        _int("num_env_runners", self.num_env_runners, 0)
        _int("num_envs_per_env_runner", self.num_envs_per_env_runner, 1)
        _int("train_batch_size", self.train_batch_size, 1)
        _int("minibatch_size", self.minibatch_size, 1)
        _int("warmup_steps", self.warmup_steps, 0)
        _int("horizon_steps", self.horizon_steps, 1)
        _int("checkpoint_every", self.checkpoint_every, 1)
        if not (isinstance(self.lr, (int, float)) and not isinstance(self.lr, bool) and 0 < self.lr < 1):
            raise ValueError(f"lr: must be in (0, 1), got {self.lr!r}")
        ent = tuple(self.entropy_coeff) if isinstance(self.entropy_coeff, (list, tuple)) else ()
        if len(ent) != 2 or not all(isinstance(e, (int, float)) and not isinstance(e, bool) and e >= 0 for e in ent):
            raise ValueError(f"entropy_coeff: must be (start, end) with non-negative numbers, got {self.entropy_coeff!r}")
        object.__setattr__(self, "entropy_coeff", (float(ent[0]), float(ent[1])))
        std = self.initial_action_std
        if std is not None and (isinstance(std, bool) or not isinstance(std, (int, float))
                                or not 0 < std <= RV_ACCEL_BOUND_MPS2):
            raise ValueError(f"initial_action_std: must be in (0, {RV_ACCEL_BOUND_MPS2:g}] m/s², got {std!r}")
        if not isinstance(self.perturb, bool):
            raise ValueError(f"perturb: must be true or false, got {self.perturb!r}")
        check_reward_accel(self.reward_accel)
        if self.reward_accel != "commanded" and self.role not in ("leader", "follower"):
            raise ValueError("reward_accel: only the ring leader's reward (also of a platoon's leader) can charge "
                             "the realised acceleration")
        check_forming_penalty(self.forming_penalty)
        if not isinstance(self.ttc_penalty, bool):
            raise ValueError(f"ttc_penalty: must be true or false, got {self.ttc_penalty!r}")
        if self.ttc_penalty and self.role not in ("leader", "follower"):
            raise ValueError("ttc_penalty: only the ring leader's reward (also of a platoon's leader) takes it")
        object.__setattr__(self, "ttc_penalty_below_s", check_ttc_penalty_below(self.ttc_penalty_below_s))
        if self.ttc_penalty_below_s != 4.0 and not self.ttc_penalty:
            raise ValueError("ttc_penalty_below_s: sets the TTC penalty's threshold; turn on ttc_penalty with it")
        rs = self.reward_scale
        if rs is not None and (isinstance(rs, bool) or not isinstance(rs, (int, float)) or not (0 < rs < math.inf)):
            raise ValueError(f"reward_scale: must be a positive number, got {rs!r}")
        seeds = self.select_seeds
        if isinstance(seeds, (str, bytes)) or not isinstance(seeds, (list, tuple)):
            raise ValueError(f"select_seeds: must be a list of seeds, got {seeds!r}")
        for s in seeds:
            _int("select_seeds", s, 0)
        if len(set(seeds)) != len(seeds):
            raise ValueError(f"select_seeds: repeated seed in {list(seeds)}")
        object.__setattr__(self, "select_seeds", tuple(seeds))
        if seeds and self.role not in ("leader", "follower"):  # a follower's: its leader's
            raise ValueError("select_seeds: checkpoint selection is built for the ring leader only")
        if self.forming_penalty != "always" and (self.role not in ("leader", "follower")
                                                 or REWARD_OF.get(self.controller) != "safety"):
            raise ValueError("forming_penalty: only the ring safety+stability leader's reward (also of a platoon's "
                             "leader) has a Forming penalty")
        if self.perturb and self.env != "ring":
            raise ValueError("perturb: training under perturbations is built for the ring envs only")
        if self.minibatch_size > self.train_batch_size:
            raise ValueError(f"minibatch_size: must not exceed train_batch_size ({self.minibatch_size} > "
                             f"{self.train_batch_size})")

    @property
    def role(self) -> str:
        if self.controller == "rl_local":
            return "local"
        if self.controller == "rl_global":
            return "global"
        if self.env == "bottleneck":
            return "dispersed"
        return "leader" if self.n_rv == 1 else "follower"

    @property
    def effective_reward_scale(self) -> float:
        """The rewards' scale in training: the field, else the role's (REWARD_SCALE)."""
        return float(self.reward_scale if self.reward_scale is not None else REWARD_SCALE[self.role])

    @property
    def multi_agent(self) -> bool:
        return self.role in MULTI_AGENT_ROLES

    @property
    def n_rv(self) -> int:
        from endurl.envs.scenario import ring_rv_count

        return ring_rv_count(self.penetration)

    @property
    def trained_penetration(self) -> float:
        """RL+L is trained with one RV (Wu et al.); above 5 % its policy is shared by every RV."""
        return LEADER_PENETRATION if self.role == "local" else self.penetration

    def leader_spec(self) -> TrainSpec:
        """The frozen 5 % leader a follower policy trains behind (same kind, budget and seed)."""
        return TrainSpec(**{**self.fields(), "penetration": LEADER_PENETRATION})

    def fields(self) -> dict:
        return {k: v for k, v in asdict(self).items() if k != "extra"}

    def key(self) -> str:
        """Readable name + hash of everything that changes the trained policy (the reuse key)."""
        data = {**self.fields(), "penetration": self.trained_penetration,
                "hyper": {**PPO_HYPERPARAMETERS, "lr": self.lr}, "hidden": HIDDEN[self.role], "format": FORMAT[self.role]}
        if self.role == "follower":
            data["leader"] = self.leader_spec().key()
        if not self.select_seeds:  # with selection, the snapshot interval changes the result
            data.pop("checkpoint_every")
        else:
            data["selection_format"] = SELECTION_FORMAT
        for k, default in (("initial_action_std", None), ("perturb", False), ("reward_accel", "commanded"),
                           ("forming_penalty", "always"), ("select_seeds", ()),
                           ("ttc_penalty", False), ("ttc_penalty_below_s", 4.0),
                           ("reward_scale", None)):  # keys from before these options
            if data[k] == default:
                data.pop(k)
        digest = hashlib.sha1(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()[:10]
        pct = f"{round(self.trained_penetration * 100, 6):g}"
        return f"{self.env}-{self.controller}-{self.role}-p{pct}-{digest}"

    def env_config(self, leader_policy_dir: str | None = None, csc_path: str | None = None) -> dict:
        """The env's keyword arguments; ``csc_path`` is a local copy of ``csc`` (an MLflow URI
        cannot be resolved inside the sub-env processes)."""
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
        if self.perturb:
            cfg["perturb"] = True
        if self.reward_accel != "commanded" and self.role == "leader":
            cfg["reward_accel"] = self.reward_accel
        if self.forming_penalty != "always" and self.role == "leader":
            cfg["forming_penalty"] = self.forming_penalty
        if self.ttc_penalty and self.role == "leader":
            cfg["ttc_penalty"] = True
            if self.ttc_penalty_below_s != 4.0:
                cfg["ttc_penalty_below_s"] = self.ttc_penalty_below_s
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
    """Plain-dict RLModule config: tanh MLPs of SPEC §5, separate value network."""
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
    """``start`` → ``end`` (SPEC §5: 0.1 → 0.01) linearly over the training budget."""
    return [[0, start], [max(1, int(total_env_steps)), end]]


def ppo_config(spec: TrainSpec, leader_policy_dir: str | None = None, csc_path: str | None = None,
               remote_runners: bool = True):
    """RLlib ``PPOConfig`` for ``spec`` (new API stack). ``remote_runners=False`` samples in this
    process only (inside a Tune trial's placement group RLlib cannot place remote env runners)."""
    from ray.rllib.algorithms.ppo import PPOConfig

    from endurl.rl.envs import RLLIB_ENV_NAME, register_rllib_env

    register_rllib_env()
    role = spec.role
    multi = spec.multi_agent
    total = spec.iterations * spec.train_batch_size
    cfg = (
        PPOConfig()
        .environment(env=RLLIB_ENV_NAME, env_config=spec.env_config(leader_policy_dir, csc_path),
                     disable_env_checking=True)
        .env_runners(
            num_env_runners=(spec.num_env_runners or (MULTI_AGENT_ENV_RUNNERS if multi else 0)) if remote_runners else 0,
            num_envs_per_env_runner=1 if multi else spec.num_envs_per_env_runner,
            num_cpus_per_env_runner=0,  # sub-envs are processes of their own; never block on CPU bookkeeping
            gym_env_vectorize_mode="sync" if multi else "vector_entry_point",
            rollout_fragment_length="auto",
            batch_mode="truncate_episodes",
            sample_timeout_s=None,
        )
        .learners(num_learners=0)
        .training(
            **{**PPO_HYPERPARAMETERS, "lr": spec.lr},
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

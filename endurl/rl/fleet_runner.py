"""The bottleneck's batched sampler: one policy forward pass for every RV on the road, each RV its
own trajectory (docs/method.md §5, §8 "Sampling the dispersed RVs"; docs/rl.md).

RLlib's ``MultiAgentEnvRunner`` pays its connectors, metrics and episode bookkeeping once per
agent per step; with 60-90 RVs on the bottleneck that is three quarters of its sampling time.
:class:`FleetEnvRunner` is an env runner of RLlib's own extension point
(``config.env_runners(env_runner_cls=...)``) that steps :class:`endurl.envs.bottleneck_agents.BottleneckFleet`
directly, with no connectors:

- each env step, one ``forward_exploration`` of the shared module over every live RV of a group
  of sub-envs, actions drawn from its distribution with their ``action_logp`` and
  ``action_dist_inputs`` (what PPO's learner needs), mapped onto the action box as RLlib's
  runners map them (``normalize_actions``: ``unsquash_action``);
- rows are kept in flat arrays while sampling, and each RV's life becomes one
  ``SingleAgentEpisode`` at the end of ``sample()``: terminated when the RV leaves the road,
  truncated at the horizon with its last observation, cut at the sample boundary and continued
  (same id, ``t_started``) in the next sample. The learner therefore sees exactly the per-RV
  samples, rewards and advantages the multi-agent path gives it: only the sampling is batched;
- metrics are logged once per ``sample()`` call: env steps, RV steps (as agent and module
  steps), episodes and the fleet return (the sum of every RV's reward over an env episode, the
  multi-agent runner's episode return).

Sub-envs (``num_envs_per_env_runner``, :mod:`endurl.rl.fleet_subenvs`): with 1 the fleet lives in
the runner's process; with more, each is a process of its own (forked when the runner is built,
before SUMO runs: libsumo allows one simulation per process), in two groups stepped in turn, so that while one group's
SUMOs step the runner turns the other group's observations into actions. Sub-env ``i`` is
seeded ``seed + i`` at its first reset (gymnasium's vector convention), its later episodes from
its own generator. Remote runners (``num_env_runners ≥ 1``) each hold their own sub-envs.
"""
from __future__ import annotations

import contextlib
from collections.abc import Collection
from dataclasses import dataclass, field

import numpy as np
from ray.rllib.core import COMPONENT_RL_MODULE, DEFAULT_AGENT_ID, DEFAULT_MODULE_ID, Columns
from ray.rllib.env import INPUT_ENV_SPACES
from ray.rllib.env.env_runner import EnvRunner
from ray.rllib.env.single_agent_episode import SingleAgentEpisode
from ray.rllib.utils.checkpoints import Checkpointable
from ray.rllib.utils.metrics import (
    EPISODE_LEN_MAX,
    EPISODE_LEN_MEAN,
    EPISODE_LEN_MIN,
    EPISODE_RETURN_MAX,
    EPISODE_RETURN_MEAN,
    EPISODE_RETURN_MIN,
    NUM_AGENT_STEPS_SAMPLED,
    NUM_AGENT_STEPS_SAMPLED_LIFETIME,
    NUM_ENV_STEPS_SAMPLED,
    NUM_ENV_STEPS_SAMPLED_LIFETIME,
    NUM_EPISODES,
    NUM_EPISODES_LIFETIME,
    NUM_MODULE_STEPS_SAMPLED,
    NUM_MODULE_STEPS_SAMPLED_LIFETIME,
    WEIGHTS_SEQ_NO,
)
from ray.rllib.utils.spaces.space_utils import unsquash_action

from endurl.rl.fleet_subenvs import fleet_env_kwargs, make_subenvs

# what one sample() returns per RV life besides the module's outputs (metrics keys of our own)
RV_LIVES_DONE = "rv_lives_done"
RV_RETURN_MEAN = "rv_return_mean"  # mean return of an RV's whole life on the road (scaled reward)


# -- per-RV trajectories --------------------------------------------------------------------------
@dataclass
class _Life:
    """One RV's life on the road: its episode id, how many of its steps earlier samples returned
    and their rewards."""

    uid: str
    t_started: int = 0
    rewards: float = 0.0  # summed over the chunks returned so far


@dataclass
class _Rows:
    """The rows of one sample() call, in the order they were stepped (flat arrays at the end)."""

    life: list = field(default_factory=list)
    obs: list = field(default_factory=list)
    actions: list = field(default_factory=list)
    logp: list = field(default_factory=list)
    dist_inputs: list = field(default_factory=list)
    rewards: list = field(default_factory=list)
    next_obs: list = field(default_factory=list)
    terminated: list = field(default_factory=list)
    truncated: list = field(default_factory=list)


@dataclass
class _SubEnv:
    """A sub-env's current RVs (``ids``, ``obs``), their lives, its episode's fleet return and length."""

    ids: list = field(default_factory=list)
    obs: np.ndarray | None = None
    lives: dict = field(default_factory=dict)  # vehicle id → life index
    fleet_return: float = 0.0
    length: int = 0
    episodes: int = 0
    needs_reset: bool = True
    pending: tuple | None = None  # (actions, logp, dist inputs) of the step in flight


class FleetEnvRunner(EnvRunner, Checkpointable):
    """RLlib env runner of the bottleneck's dispersed RVs: one batched forward pass per env step,
    one ``SingleAgentEpisode`` per RV life (module docstring). Single-agent PPO, one module."""

    def __init__(self, *, config, **kwargs) -> None:
        super().__init__(config=config, **kwargs)
        self.worker_index = int(kwargs.get("worker_index") or 0)
        self.num_envs = int(self.config.num_envs_per_env_runner)
        self._weights_seq_no = 0
        self._env_kwargs, self.reward_scale = fleet_env_kwargs(self.config.env_config)
        self._subenvs: list = []
        self._state: list[_SubEnv] = []
        self._lives: dict[int, _Life] = {}  # the RV lives on the road (and ones this sample ended)
        self._next_life = 0
        self._episode_metrics: list[tuple[float, int]] = []
        self._rv_returns: list[float] = []
        # the local runner of a group with remote runners samples nothing: no env for it
        if self.worker_index > 0 or not self.config.num_env_runners or self.config.create_env_on_local_worker:
            self.make_env()
        import torch

        self._torch = torch
        self.module = self.config.get_rl_module_spec(spaces=self.get_spaces(), inference_only=True).build()
        # kept in eval mode: TorchRLModule.forward_exploration / forward_inference switch every
        # submodule to eval and back on each call (a tenth of the runner's time); _act calls the
        # modules' own forward hooks, which those wrap
        self.module.eval()
        self._explore_dist = self.module.get_exploration_action_dist_cls()
        self._inference_dist = self.module.get_inference_action_dist_cls()

    # -- EnvRunner --------------------------------------------------------------------------
    def make_env(self) -> None:
        """The sub-envs: one fleet in this process, or (more than one) a process each."""
        self.stop()
        self._subenvs = make_subenvs(self._env_kwargs, self.num_envs)
        self._state = [_SubEnv() for _ in range(self.num_envs)]

    def assert_healthy(self) -> None:
        assert self.module is not None, "FleetEnvRunner: no module"

    def get_spaces(self) -> dict:
        spaces = (self.config.observation_space, self.config.action_space)
        return {INPUT_ENV_SPACES: spaces, DEFAULT_MODULE_ID: spaces}

    def _first_seed(self, i: int) -> int | None:
        return None if self._seed is None else self._seed + i

    def _reset_where_needed(self, group: list[int]) -> None:
        """Reset the sub-envs of ``group`` whose episode ended (together: each warms up in its own process)."""
        todo = [i for i in group if self._state[i].needs_reset]
        for i in todo:
            self._subenvs[i].send("reset", self._first_seed(i) if self._state[i].episodes == 0 else None)
        for i in todo:
            sub = self._state[i]
            ids, obs, _ = self._subenvs[i].receive()
            sub.ids, sub.obs, sub.lives = list(ids), obs, {}
            sub.fleet_return, sub.length, sub.needs_reset = 0.0, 0, False
            for vid in ids:
                sub.lives[vid] = self._new_life(i, sub, vid)

    def _new_life(self, i: int, sub: _SubEnv, vid: str) -> int:
        k = self._next_life
        self._lives[k] = _Life(f"w{self.worker_index}-e{i}-{sub.episodes}-{vid}")
        self._next_life += 1
        return k

    def _act(self, obs: np.ndarray, explore: bool):
        """One forward pass over ``obs`` (n, 9): (actions in the module's space, env actions,
        logp, dist inputs)."""
        torch = self._torch
        with torch.no_grad():
            batch = {Columns.OBS: torch.from_numpy(obs)}
            out = self.module._forward_exploration(batch) if explore else self.module._forward_inference(batch)
            inputs = out[Columns.ACTION_DIST_INPUTS]
            dist = (self._explore_dist if explore else self._inference_dist).from_logits(inputs)
            if not explore:
                dist = dist.to_deterministic()
            actions = dist.sample()
            logp = dist.logp(actions)
        actions, logp, inputs = actions.numpy(), logp.numpy(), inputs.numpy()
        env_actions = actions
        if self.config.normalize_actions:
            env_actions = unsquash_action(actions, self.config.action_space)
        elif self.config.clip_actions:
            space = self.config.action_space
            env_actions = np.clip(actions, space.low, space.high)
        return actions, env_actions, logp, inputs

    def _groups(self) -> list[list[int]]:
        """The sub-envs in two groups stepped in turn (one group when there is one sub-env): while
        one group's SUMOs step, the runner turns the other's observations into actions."""
        n = self.num_envs
        return [list(range(n))] if n == 1 else [list(range(n // 2)), list(range(n // 2, n))]

    def _send_actions(self, group: list[int], explore: bool) -> None:
        """One forward pass over every RV of ``group``'s sub-envs; each sub-env gets its rows."""
        live = [i for i in group if self._state[i].ids]
        if live:
            obs = np.concatenate([self._state[i].obs for i in live]).astype(np.float32, copy=False)
            actions, env_actions, logp, inputs = self._act(obs, explore)
            bounds = np.cumsum([0, *(len(self._state[i].ids) for i in live)]).tolist()
            for k, i in enumerate(live):
                sl = slice(bounds[k], bounds[k + 1])
                self._state[i].pending = (actions[sl], logp[sl], inputs[sl])
                self._subenvs[i].send("step", np.asarray(env_actions[sl, 0], dtype=np.float64))
        for i in group:
            if not self._state[i].ids:
                self._state[i].pending = None
                self._subenvs[i].send("step", np.zeros(0))

    def _receive_step(self, i: int, rows: _Rows) -> bool:
        """Sub-env ``i``'s step: its RVs' rows into ``rows``, its lives updated; True if its episode ended."""
        sub = self._state[i]
        step = self._subenvs[i].receive()
        sub.length += 1
        n = len(step.acted)
        if n:
            actions, logp, inputs = sub.pending
            rewards = step.rewards * self.reward_scale
            rows.life.append(np.fromiter((sub.lives[v] for v in step.acted), np.int64, n))
            rows.obs.append(sub.obs)
            rows.actions.append(actions)
            rows.logp.append(logp)
            rows.dist_inputs.append(inputs)
            rows.rewards.append(rewards)
            rows.next_obs.append(step.next_obs)
            rows.terminated.append(step.left)
            rows.truncated.append(np.full(n, step.truncated))  # an RV leaving at the horizon: both, as RLlib's
            sub.fleet_return += float(rewards.sum())
        if step.truncated:
            self._episode_metrics.append((sub.fleet_return, sub.length))
            sub.episodes += 1
            sub.needs_reset = True
            sub.ids, sub.obs = [], None
            return True
        for k_left in np.flatnonzero(step.left):
            del sub.lives[step.acted[k_left]]
        for vid in step.ids:
            if vid not in sub.lives:
                sub.lives[vid] = self._new_life(i, sub, vid)
        sub.ids, sub.obs = list(step.ids), step.obs
        return False

    def sample(self, *, num_timesteps: int | None = None, num_episodes: int | None = None, explore: bool = True,
               random_actions: bool = False, force_reset: bool = False, **kwargs) -> list[SingleAgentEpisode]:
        """Step the sub-envs ``num_timesteps`` env steps in all (default: the rollout fragment ×
        sub-envs; a reset is not a step; with two groups in flight the last round may add up to
        half the sub-envs' steps) and return one episode chunk per RV life touched."""
        if num_episodes is not None or random_actions:
            raise NotImplementedError("FleetEnvRunner samples by env steps with the module's actions")
        if num_timesteps is None:
            num_timesteps = self.config.get_rollout_fragment_length(self.worker_index) * self.num_envs
        if force_reset:
            for sub in self._state:
                sub.needs_reset = True
        rows = _Rows()
        env_steps = episodes_done = 0
        groups = self._groups()
        for group in groups:
            self._reset_where_needed(group)
            self._send_actions(group, explore)
        in_flight = list(range(len(groups)))
        g = 0
        while in_flight:
            group = groups[g]
            for i in group:
                episodes_done += self._receive_step(i, rows)
            env_steps += len(group)
            if env_steps + sum(len(groups[h]) for h in in_flight if h != g) < num_timesteps:
                self._reset_where_needed(group)
                self._send_actions(group, explore)
            else:
                in_flight.remove(g)
            g = (g + 1) % len(groups)
            while in_flight and g not in in_flight:
                g = (g + 1) % len(groups)
        episodes = self._episodes(rows)
        self._log_sample(env_steps, sum(len(e) for e in episodes), episodes_done)
        return episodes

    def _episodes(self, rows: _Rows) -> list[SingleAgentEpisode]:
        """One ``SingleAgentEpisode`` per RV life in ``rows`` (its rows in step order)."""
        if not rows.life:
            return []
        life = np.concatenate(rows.life)
        order = np.argsort(life, kind="stable")
        life = life[order]

        def flat(parts):
            return np.concatenate(parts)[order]

        obs, next_obs = flat(rows.obs), flat(rows.next_obs)
        actions, logp, inputs = flat(rows.actions), flat(rows.logp), flat(rows.dist_inputs)
        rewards, terminated, truncated = flat(rows.rewards), flat(rows.terminated), flat(rows.truncated)
        starts = np.flatnonzero(np.r_[True, life[1:] != life[:-1]])
        ends = np.r_[starts[1:], len(life)]
        obs_space, act_space = self.config.observation_space, self.config.action_space
        out = []
        for a, b in zip(starts.tolist(), ends.tolist()):
            rec = self._lives[int(life[a])]
            T = b - a
            done_term, done_trunc = bool(terminated[b - 1]), bool(truncated[b - 1])
            eps = SingleAgentEpisode(
                id_=rec.uid, observations=np.concatenate([obs[a:b], next_obs[b - 1:b]]),
                infos=[{} for _ in range(T + 1)], actions=actions[a:b], rewards=rewards[a:b],
                extra_model_outputs={Columns.ACTION_LOGP: logp[a:b], Columns.ACTION_DIST_INPUTS: inputs[a:b],
                                     WEIGHTS_SEQ_NO: np.full(T, self._weights_seq_no)},
                terminated=done_term, truncated=done_trunc, t_started=rec.t_started, len_lookback_buffer=0,
                observation_space=obs_space, action_space=act_space,
            )
            rec.t_started += T
            rec.rewards += float(rewards[a:b].sum())
            if done_term or done_trunc:
                self._rv_returns.append(rec.rewards)
                del self._lives[int(life[a])]
            out.append(eps)
        return out

    def _log_sample(self, env_steps: int, rv_steps: int, episodes_done: int) -> None:
        """The metrics of one sample() call, logged once (not per RV)."""
        log = self.metrics.log_value
        self.num_env_steps_sampled_lifetime += env_steps
        log(NUM_ENV_STEPS_SAMPLED, env_steps, reduce="sum")
        log((NUM_AGENT_STEPS_SAMPLED, DEFAULT_AGENT_ID), rv_steps, reduce="sum")
        log((NUM_MODULE_STEPS_SAMPLED, DEFAULT_MODULE_ID), rv_steps, reduce="sum")
        log(NUM_EPISODES, episodes_done, reduce="sum")
        log(NUM_ENV_STEPS_SAMPLED_LIFETIME, env_steps, reduce="lifetime_sum", with_throughput=True)
        log((NUM_AGENT_STEPS_SAMPLED_LIFETIME, DEFAULT_AGENT_ID), rv_steps, reduce="lifetime_sum")
        log((NUM_MODULE_STEPS_SAMPLED_LIFETIME, DEFAULT_MODULE_ID), rv_steps, reduce="lifetime_sum")
        log(NUM_EPISODES_LIFETIME, episodes_done, reduce="lifetime_sum")

    def get_metrics(self) -> dict:
        win = max(1, -(-self.config.metrics_num_episodes_for_smoothing // (self.config.num_env_runners or 1)))
        log = self.metrics.log_value
        for ret, length in self._episode_metrics:  # the fleet's return over each finished env episode
            log(EPISODE_RETURN_MEAN, ret, window=win)
            log(EPISODE_LEN_MEAN, length, window=win)
            log(EPISODE_RETURN_MIN, ret, reduce="min", window=win)
            log(EPISODE_RETURN_MAX, ret, reduce="max", window=win)
            log(EPISODE_LEN_MIN, length, reduce="min", window=win)
            log(EPISODE_LEN_MAX, length, reduce="max", window=win)
        if self._rv_returns:
            log(RV_RETURN_MEAN, float(np.mean(self._rv_returns)), window=win)
            log(RV_LIVES_DONE, len(self._rv_returns), reduce="sum")
        self._episode_metrics, self._rv_returns = [], []
        return self.metrics.reduce()

    def stop(self) -> None:
        for env in self._subenvs:
            env.close()
        self._subenvs = []

    def __del__(self) -> None:
        with contextlib.suppress(Exception):  # interpreter shutdown: nothing left to close
            self.stop()

    # -- Checkpointable ---------------------------------------------------------------------
    def get_ctor_args_and_kwargs(self):
        return (), {"config": self.config}

    def get_checkpointable_components(self):
        return [(COMPONENT_RL_MODULE, self.module)]

    def get_state(self, components: str | Collection[str] | None = None, *,
                  not_components: str | Collection[str] | None = None, **kwargs) -> dict:
        return {COMPONENT_RL_MODULE: self.module.get_state(), WEIGHTS_SEQ_NO: self._weights_seq_no,
                NUM_ENV_STEPS_SAMPLED_LIFETIME: self.num_env_steps_sampled_lifetime}

    def set_state(self, state: dict) -> None:
        import ray

        if COMPONENT_RL_MODULE in state:
            seq = state.get(WEIGHTS_SEQ_NO, 0)
            if seq == 0 or self._weights_seq_no < seq:
                weights = state[COMPONENT_RL_MODULE]
                if isinstance(weights, ray.ObjectRef):
                    weights = ray.get(weights)
                if isinstance(weights, dict) and DEFAULT_MODULE_ID in weights:
                    weights = weights[DEFAULT_MODULE_ID]
                self.module.set_state(weights)
            if seq > 0:
                self._weights_seq_no = seq
        if NUM_ENV_STEPS_SAMPLED_LIFETIME in state:
            self.num_env_steps_sampled_lifetime = int(state[NUM_ENV_STEPS_SAMPLED_LIFETIME])

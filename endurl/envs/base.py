"""The base of the learned RVs' training envs (docs/rl.md): what every env shares, and the hooks a
new env fills in (FLOW's base env names its extension points the same way).

:class:`TrainingEnv` holds

- **the episode seed** (:meth:`TrainingEnv.episode_seed`): each episode's SUMO/IDM seed is drawn
  below :data:`SEED_BOUND` from the env's own generator ``np_random``, which ``reset(seed=s)``
  reseeds, so one seed reproduces a whole sequence of episodes;
- **reset and close**: ``reset`` draws the episode's seed, restarts the simulation with it and
  returns the first observation; ``close`` ends the simulation;
- **the options**: the research knobs the env takes (its training options,
  ``endurl.rl.options.ROLE_OPTIONS``), checked in its constructor and kept by
  :meth:`TrainingEnv.keep_options`, as attributes and in ``self.options``;
- **step**: the action commands the RVs, the simulation steps, then the reward and the
  observation; the episode is truncated (never terminated) at the run's horizon, with the run's
  collision and override counts in the last ``info``.

A new env sets ``self.run`` (its simulation, an :class:`endurl.envs.episode.EpisodeRun`; SUMO starts
at the first reset) and fills in

- ``_first_observation(state, episode_seed) -> (obs, info)``: after the reset's warm-up;
- ``_act(action) -> rv_accel``: the RVs' accelerations (m/s²) the action commands;
- ``_reward(state) -> float``: after the step;
- ``_observe(state) -> obs``: after the step (and in ``_first_observation``);

and where it needs to, ``_start(episode_seed) -> state`` (default: ``self.run.reset``) and
``_advance(rv_accel) -> state`` (default: ``self.run.step``). A multi-agent env (dicts of
agents) or an array face of the RVs overrides ``step`` itself.
"""
from __future__ import annotations

import numpy as np

from endurl.envs.episode import EpisodeRun
from endurl.sim.session import VehicleState

SEED_BOUND = 2**31 - 1


def check_flag(value, name: str) -> bool:
    """``value`` if it is true or false, else ``ValueError`` naming the option."""
    if not isinstance(value, bool):
        raise ValueError(f"{name}: must be true or false, got {value!r}")  # noqa: TRY004
    return value


class TrainingEnv:
    """The shared part of a training env (module doc); mixed in before ``gymnasium.Env`` or
    RLlib's ``MultiAgentEnv``."""

    run: EpisodeRun
    options: dict

    def keep_options(self, **options) -> None:
        """Keep the env's checked options, as attributes and in ``self.options``."""
        self.options = dict(options)
        for name, value in options.items():
            setattr(self, name, value)

    def episode_seed(self, seed: int | None = None) -> int:
        """The next episode's seed, drawn from ``np_random`` (a fresh generator of ``seed`` when given)."""
        if seed is not None:
            self.np_random = np.random.default_rng(seed)
        return int(self.np_random.integers(SEED_BOUND))

    def reset(self, seed: int | None = None, options: dict | None = None):
        episode_seed = self.episode_seed(seed)
        return self._first_observation(self._start(episode_seed), episode_seed)

    def step(self, action):
        state = self._advance(self._act(action))
        reward = self._reward(state)
        obs = self._observe(state)
        truncated = self.run.truncated
        return obs, reward, False, truncated, (self.run.episode_info() if truncated else {})

    def close(self) -> None:
        self.run.close()

    # -- the hooks --------------------------------------------------------------------------------
    def _start(self, episode_seed: int) -> VehicleState:
        return self.run.reset(episode_seed)

    def _advance(self, rv_accel: np.ndarray) -> VehicleState:
        return self.run.step(rv_accel)

    def _first_observation(self, state: VehicleState, episode_seed: int):
        raise NotImplementedError

    def _act(self, action) -> np.ndarray:
        raise NotImplementedError

    def _reward(self, state: VehicleState) -> float:
        raise NotImplementedError

    def _observe(self, state: VehicleState):
        raise NotImplementedError

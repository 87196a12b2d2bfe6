"""Training throughput: environment steps per second of PPO training on this machine, and
where the time goes.

:func:`bench_training` trains the ring safety+stability leader (the configuration of docs/method.md §5, full
2500-step warm-up and 4500-step horizon) for about ``seconds`` and reports env steps/s over
whole training iterations (sampling + learning, the warm-up inside ``reset`` included in the
wall time but not counted as steps) and the learner's time per iteration, against the
reference 11.7 M steps in 16,007 s on 6 workers (≈ 730 steps/s). With ``env="bottleneck"`` it
trains the bottleneck's dispersed safety+stability RVs instead (the fleet runner, or with
``sampler="multi_agent"`` RLlib's multi-agent runner, at ``penetration``, default 20 %), against
the reference's 4.52 M steps in 12,286 s (≈ 370 steps/s); :func:`bench_bottleneck_env` steps
their env alone. :func:`profile_env_step` times one ring env's step in parts (SUMO + IDM, CSC
zone + stage, observation, reward) in this process. ``jobs/bench.py`` calls both in fresh processes.
"""
from __future__ import annotations

import os
import time

REFERENCE_STEPS = 11.7e6
REFERENCE_SECONDS = 16007.0
REFERENCE_STEPS_PER_S = REFERENCE_STEPS / REFERENCE_SECONDS  # ≈ 731
# the reference's bottleneck training: 4.52 M env steps in 12,286 s
REFERENCE_BOTTLENECK_STEPS_PER_S = 4.52e6 / 12286.0  # ≈ 368
BENCH_ENVS = ("ring", "bottleneck")
# Env steps/s of one training trial per role on this 2-core machine with a second trial beside
# it (``steps_per_s`` of the policies: leader, follower and RL+L in docs/results/ring-rl/, the
# dispersed RVs and RL+G in docs/results/bottleneck-rl/): what a sweep's dry run turns a budget
# into core-hours with.
MEASURED_TRAINING_STEPS_PER_S = {"leader": 470.0, "follower": 85.0, "local": 350.0, "dispersed": 124.0,
                                 "global": 159.0}


def bench_training(seconds: float = 60.0, num_envs_per_env_runner: int | None = None, num_env_runners: int = 0,
                   train_batch_size: int | None = None, controller: str = "endurl_safety", warmup_iterations: int = 1,
                   csc=None, env: str = "ring", penetration: float | None = None, sampler: str = "fleet") -> dict:
    """PPO training throughput (env steps/s) of the ring leader (``env="ring"``) or of the
    bottleneck's dispersed RVs (``env="bottleneck"``) over ``seconds`` of training (after
    ``warmup_iterations`` untimed iterations that start the sub-envs); the training defaults of
    :class:`endurl.rl.config.TrainSpec` (ring: 16 sub-envs, batch 9000; bottleneck: the fleet
    runner with eight sub-envs, batch 10,400, minibatch 1024) unless told otherwise. ``sampler``: the
    bottleneck RVs' (``"multi_agent"``: RLlib's multi-agent runner on the same recipe)."""
    import torch

    from endurl.rl.config import TrainSpec, ppo_config
    from endurl.rl.loop import _ensure_ray

    if not (isinstance(seconds, (int, float)) and seconds > 0):
        raise ValueError(f"seconds: must be a positive number, got {seconds!r}")
    if env not in BENCH_ENVS:
        raise ValueError(f"env: must be one of {', '.join(BENCH_ENVS)}, got {env!r}")
    given = {"num_envs_per_env_runner": num_envs_per_env_runner, "train_batch_size": train_batch_size,
             "penetration": penetration if penetration is not None else (0.2 if env == "bottleneck" else None)}
    if env == "bottleneck":
        given["sampler"] = sampler
    spec = TrainSpec(controller, env=env, iterations=10**6, num_env_runners=num_env_runners, csc=csc,
                     **{k: v for k, v in given.items() if v is not None})
    if spec.multi_agent and spec.role == "dispersed":  # the same recipe: the fleet's batch and learner
        fleet = TrainSpec(controller, env=env, penetration=spec.penetration)
        spec = spec.replace(minibatch_size=fleet.minibatch_size,
                            train_batch_size=train_batch_size or fleet.train_batch_size)
    torch.set_num_threads(1)
    started = _ensure_ray()
    num_envs_per_env_runner = 1 if spec.multi_agent else spec.num_envs_per_env_runner
    algo = ppo_config(spec).build_algo()
    try:
        for _ in range(warmup_iterations):
            algo.train()
        steps = learn_s = 0.0
        iters = 0
        load0 = os.getloadavg()[0]
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds or iters == 0:
            r = algo.train()
            steps += r["env_runners"]["num_env_steps_sampled"]
            learn_s += r["timers"]["learner_update_timer"]  # RLlib's timer, smoothed over iterations
            iters += 1
        wall = time.perf_counter() - t0
    finally:
        algo.stop()
        if started:
            import ray

            ray.shutdown()
    rate = steps / wall
    reference = REFERENCE_STEPS_PER_S if env == "ring" else REFERENCE_BOTTLENECK_STEPS_PER_S
    return {
        "env": env, "role": spec.role, "penetration": spec.penetration,
        "sampler": "fleet" if spec.fleet else "multi_agent" if spec.multi_agent else "single_agent",
        "minibatch_size": spec.minibatch_size,
        "env_steps": int(steps), "wall_s": round(wall, 2), "iterations": iters,
        "env_steps_per_s": round(rate, 1), "learn_s_per_iteration": round(learn_s / iters, 3),
        "num_envs_per_env_runner": num_envs_per_env_runner, "num_env_runners": num_env_runners,
        "train_batch_size": spec.train_batch_size, "cpus": os.cpu_count(),
        "load_average_1min_before": round(load0, 2), "load_average_1min_after": round(os.getloadavg()[0], 2),
        "reference_steps_per_s": round(reference, 1),
        "ratio_to_reference": round(rate / reference, 2),
    }


def bench_bottleneck_env(seconds: float = 60.0, penetration: float = 0.2, csc=None) -> dict:
    """Env steps/s of the bottleneck's dispersed-RV env alone (:class:`endurl.envs.bottleneck_agents.BottleneckFleet`),
    in this process, every RV commanded 0 m/s², over whole episodes for about ``seconds``: each
    reset's warm-up is in the wall time and not counted as steps, as in :func:`bench_training`."""
    import numpy as np

    from endurl.envs.bottleneck_agents import BottleneckFleet

    fleet = BottleneckFleet(reward="safety", csc=csc, penetration=penetration)
    steps, episodes = 0, 0
    try:
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds or episodes == 0:
            ids, _, _ = fleet.reset(seed=episodes)
            episodes += 1
            while True:
                step = fleet.step(np.zeros(len(ids)))
                steps += 1
                ids = step.ids
                if step.truncated or time.perf_counter() - t0 >= seconds:
                    break
        wall = time.perf_counter() - t0
    finally:
        fleet.close()
    return {"env_steps": steps, "wall_s": round(wall, 2), "episodes": episodes, "env_steps_per_s": round(steps / wall, 1)}


def profile_env_step(steps: int = 3000, csc=None) -> dict:
    """Microseconds per step of one ring-leader env, by part, in this process (one SUMO)."""
    import numpy as np

    from endurl.envs.observations import leader_observations
    from endurl.envs.rewards import ring_leader_reward
    from endurl.envs.ring import RingLeaderEnv

    env = RingLeaderEnv(csc=csc, warmup_steps=500, horizon_steps=10**7)
    env.reset(seed=0)
    run, src = env.run, env.stage_source
    rv = run.rv_indices
    a = np.array([0.0])
    parts = {"sumo_and_idm": 0.0, "csc_stage": 0.0, "observation": 0.0, "reward": 0.0}
    clock = time.perf_counter
    try:
        t_all = clock()
        for _ in range(steps):
            t = clock()
            state = run.step(a)
            t1 = clock()
            stage = src.stages(state, rv, run.ring_length_m)
            t2 = clock()
            leader_observations(state, rv, stage)
            t3 = clock()
            ring_leader_reward("safety", state.speed_mps, 0.0, stage[0])
            t4 = clock()
            parts["sumo_and_idm"] += t1 - t
            parts["csc_stage"] += t2 - t1
            parts["observation"] += t3 - t2
            parts["reward"] += t4 - t3
        total = clock() - t_all
        t = clock()
        for _ in range(steps):
            env.step(a)
        env_step = clock() - t
    finally:
        env.close()
    out = {f"{k}_us": round(v / steps * 1e6, 1) for k, v in parts.items()}
    out.update(total_us=round(total / steps * 1e6, 1), env_step_us=round(env_step / steps * 1e6, 1),
               csc_source=src.name, steps=steps)
    return out

# The bottleneck's learned RVs (docs/method.md §5, §3): EnduRL's dispersed safety+stability and
# efficiency RVs (one shared policy per kind, every RV an agent) and RL+G, each trained at 20 %
# and 3600 veh/h for a budget of env steps and kept at its best checkpoint on the validation
# seeds 1000-1001 (never the evaluation's 0-1; endurl/experiments/protocol/selection.py: no collision,
# safety+stability at ≥ 0.9 × IDM's throughput), then the perturbed protocol at 5-60 % against
# IDM. Results: results/bottleneck-rl/ (a copy of one run is in docs/results/bottleneck-rl/).
#
#   .venv/bin/python jobs/launch.py tune_configs/bottleneck-rl.yaml
#
# Budgets are env steps. The dispersed RVs are sampled by the fleet runner (one forward pass of
# the shared policy for every RV each step, each RV its own trajectory; docs/rl.md) with eight
# sub-envs: an iteration is 10,400 steps (one 1300-step episode per sub-env, the reference's
# batch), 25 iterations 260 k env steps, a 1024-row minibatch. RL+G: 2600-step iterations, 50 iterations, 130 k steps.
# Where the recipes leave the paper's settings (as tune_configs/ring-rl.yaml does):
# - the dispersed RVs keep the paper's PPO exploration (RLlib's 3 m/s² starting action std,
#   entropy 0.1 → 0.01); the ring's low starting noise (0.3 m/s², entropy 0.01 → 0.001) left
#   them at IDM's outflow or below (docs/results/bottleneck-rl/README.md);
# - RL+G keeps that low noise, and its global_action speed: the policy's output is each cell's
#   desired speed (the speed limit at 0). FLOW's [−1.5, 1] m/s changes brake every cell to 0 under
#   an untrained policy, and centred changes add a trained policy's small bias up into a jam
#   (docs/method.md §8).
name: bottleneck-rl
description: bottleneck EnduRL RVs (safety+stability, efficiency) and RL+G with checkpoint selection, against IDM at 5-60 %
tracking:
  store: mlruns
results_dir: results
ray:
  cpus_per_trial: 1
stages:
  csc:
    preset: quick              # a few minutes; reused by every sweep that asks for the same CSC
    envs: [bottleneck]
  train:
    policies: [endurl_safety, endurl_efficiency, rl_global]
    envs: [bottleneck]
    penetrations: [0.2]        # more RVs per episode: more samples for the one shared policy
    iterations: 25             # dispersed RVs: 260 k env steps in 10,400-step iterations
    checkpoint_every: 5        # every 52 k env steps
    num_env_runners: 0
    select_seeds: [1000, 1001]
    recipes:
      rl_global:
        iterations: 50           # 130 k env steps in 2600-step iterations
        checkpoint_every: 10
        global_action: speed
        ppo: {num_envs_per_env_runner: 4, entropy_coeff: [0.01, 0.001], initial_action_std: 0.3}
  evaluate:
    protocol: perturbed
    envs:
      bottleneck: {inflows: [3600]}
    controllers: [idm, endurl_safety, endurl_efficiency, rl_global]
    penetrations: [0.05, 0.2, 0.4, 0.6]
    seeds: [0, 1, 2]
  report:
    figures: true

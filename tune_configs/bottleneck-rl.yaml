# The bottleneck's learned RVs (docs/method.md §5, §3): EnduRL's dispersed safety+stability and
# efficiency RVs (one shared policy per kind, every RV an agent) and RL+G, each trained at 20 %
# and 3600 veh/h for a budget of env steps and kept at its best checkpoint on the validation
# seeds 1000-1001 (never the evaluation's 0-1; endurl/experiments/selection.py: no collision,
# safety+stability at ≥ 0.9 × IDM's throughput), then the perturbed protocol at 5-60 % against
# IDM. Results: results/bottleneck-rl/ (a copy of one run is in docs/results/bottleneck-rl/).
#
#   .venv/bin/python jobs/launch.py tune_configs/bottleneck-rl.yaml
#
# Budgets are env steps: an iteration is 2600 steps (two 1300-step episodes), 50 iterations
# 130 k steps: 71-74 minutes per dispersed-RV policy on 2 cores shared by two trials (29-30
# env steps/s, docs/rl.md), about 15 minutes for RL+G.
# Where the recipe leaves the paper's settings (as tune_configs/ring-rl.yaml does):
# - initial_action_std 0.3 (RLlib starts at 3 m/s² on ±3 m/s²) and entropy 0.01 → 0.001 (the
#   paper's 0.1 → 0.01 is for millions of steps);
# - rl_global's global_action speed: the policy's output is each cell's desired speed (the speed
#   limit at 0). FLOW's [−1.5, 1] m/s changes brake every cell to 0 under an untrained policy, and
#   centred changes add a trained policy's small bias up into a jam (docs/method.md §8).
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
    iterations: 50
    checkpoint_every: 10
    num_env_runners: 0
    select_seeds: [1000, 1001]
    ppo:
      entropy_coeff: [0.01, 0.001]
      initial_action_std: 0.3
    recipes:
      rl_global: {global_action: speed, ppo: {num_envs_per_env_runner: 4}}
  evaluate:
    protocol: perturbed
    envs:
      bottleneck: {inflows: [3600]}
    controllers: [idm, endurl_safety, endurl_efficiency, rl_global]
    penetrations: [0.05, 0.2, 0.4, 0.6]
    seeds: [0, 1]
  report:
    figures: true

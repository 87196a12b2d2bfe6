# RL+L (Wu et al., docs/method.md §3) stabilises the 260 m ring with one RV. RL+L
# needs a longer budget than the EnduRL leader of ring-leader.yaml: with 540 k steps it did not
# stabilise the ring (results/ring-rl), with up to 28 minutes (1.41 M steps here) it does.
#
#   .venv/bin/python jobs/launch.py tune_configs/ring-rl-local.yaml
name: ring-rl-local
description: RL+L with one RV on the 260 m ring - stability study and perturbed protocol against IDM
tracking:
  store: mlruns
results_dir: results
ray:
  cpus_per_trial: 1
stages:
  train:
    policies: [rl_local]
    envs: [ring]
    penetrations: [0.05]
    iterations: 400
    time_budget_s: 1680
    num_env_runners: 0
    ppo:
      entropy_coeff: [0.01, 0.001]
  evaluate:
    protocol: perturbed
    envs:
      ring: {densities: [84.615]}
    controllers: [idm, rl_local]
    penetrations: [0.05]
    seeds: [0, 1, 2]
  stability:
    density: 84.615
    controllers: [idm, rl_local]
    min_rvs: 1
    max_rvs: 1
    seeds: [0, 1, 2]
  report:
    figures: true

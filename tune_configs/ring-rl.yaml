# Issue 7, must-shows 3-4: the safety+stability platoon (the 5 % leader of ring-leader.yaml and the
# followers trained at 20 %, one follower policy run at 20 / 40 / 60 %) and RL+L (Wu et al., one
# RV's policy on every RV) against IDM and FS on the 260 m ring, and the stability study with one
# RV. Same PPO budget as tune_configs/ring-leader.yaml, so the leader trained there is reused
# (results/.policies/), and so is anything trained before with jobs/train_policy.py and the same
# settings. The efficiency RV: tune_configs/ring-efficiency.yaml.
#
#   .venv/bin/python jobs/launch.py tune_configs/ring-rl.yaml
name: ring-rl
description: EnduRL safety+stability platoon and RL+L against IDM and FS at 5-60 %
tracking:
  store: mlruns
results_dir: results
ray:
  cpus_per_trial: 1
stages:
  train:
    policies: [endurl_safety, rl_local]
    envs: [ring]
    penetrations: [0.05, 0.2]     # 0.2: the followers (one policy for 20, 40, 60 %); RL+L is one-RV
    iterations: 60
    time_budget_s: 1680
    num_env_runners: 0
    ppo:
      entropy_coeff: [0.01, 0.0064]
  evaluate:
    protocol: perturbed
    envs:
      ring: {densities: [84.615]}
    controllers: [idm, fs, rl_local, endurl_safety]
    penetrations: [0.05, 0.2, 0.4, 0.6]
    seeds: [0, 1, 2]
  stability:
    density: 84.615
    controllers: [idm, fs, rl_local, endurl_safety]
    min_rvs: 1
    max_rvs: 1
    seeds: [0, 1, 2]
  report:
    figures: true

# The efficiency RV (docs/method.md §5) on the 260 m ring at 5 %: its throughput
# against IDM's and FS's under the perturbed protocol (docs/method.md §7), 3 seeds. Same PPO budget as
# tune_configs/ring-leader.yaml (a policy trained before with the same settings is reused).
#
#   .venv/bin/python jobs/launch.py tune_configs/ring-efficiency.yaml
name: ring-efficiency
description: EnduRL efficiency RV against IDM and FS at 5 % on the 260 m ring
tracking:
  store: mlruns
results_dir: results
ray:
  cpus_per_trial: 1
stages:
  train:
    policies: [endurl_efficiency]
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
    controllers: [idm, fs, endurl_efficiency]
    penetrations: [0.05]
    seeds: [0, 1, 2]
  report:
    figures: true

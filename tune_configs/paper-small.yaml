# The paper's study at laptop scale (docs/method.md §7): the grids of paper.yaml with 2 seeds, and PPO
# budgets of 10 minutes per policy, so that the whole study finishes within 2 hours on 2 cores.
#   python jobs/launch.py tune_configs/paper-small.yaml        # resumable: rerun after an interruption
# The CSC is paper.yaml's (preset paper); a CSC trained by paper-csc.yaml or paper.yaml is reused.
# Policies: ring leaders at 5 % (both kinds), the shared platoon followers at 20 % (they also drive
# the 40 % and 60 % platoons), RL+L; in the bottleneck one shared dispersed-RV policy per kind and
# RL+G, trained at 20 % and used at every rate. Results: results/paper-small/; what to expect:
# docs/results/paper-small/.
name: paper-small
description: EnduRL paper study, small - the paper's grids with 2 seeds and 10-minute PPO budgets
tracking:
  store: mlruns
results_dir: results
ray:
  cpus_per_trial: 1
stages:
  csc:
    preset: paper
    envs: [ring, bottleneck]
  train:
    policies: [endurl_safety, endurl_efficiency, rl_local, rl_global]
    envs: [ring, bottleneck]
    penetrations: [0.05, 0.2]         # ring: the 5 % leader, the followers at 20 %; RL+L at 5 %
    bottleneck_penetrations: [0.2]    # one dispersed-RV policy per kind, and RL+G
    iterations: 2000                  # bounded by the time budget
    time_budget_s: 600
    num_env_runners: 0
    ppo:
      entropy_coeff: [0.01, 0.001]
  evaluate:
    envs:
      ring: {densities: [84.615]}      # 22000 / 84.615 = 260 m (docs/method.md §1.1)
      bottleneck: {inflows: [3600]}
    controllers: [idm, fs, piws, bcm, lacc, rl_local, rl_global, endurl_safety, endurl_efficiency]
    penetrations: [0.05, 0.2, 0.4, 0.6]
    seeds: [0, 1]
  stability:
    density: 81
    controllers: [idm, fs, piws, bcm, lacc, endurl_safety]
    max_rvs: 13
    seeds: [0, 1]
  report:
    figures: true

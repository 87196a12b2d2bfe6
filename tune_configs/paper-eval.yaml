# The paper's ring rows from the shipped policies (policies/ring/, no training): the main table
# (docs/method.md §7, the perturbed protocol at 5-60 % on the 260 m ring) with every classic
# controller and the learned ones, and paper Table I (the stabilisation study at 81 veh/km).
# No csc or train stage: the learned controllers drive the policies committed in policies/ring/
# (policies/README.md), each registered in the MLflow store on first use (alias "shipped").
#
#   .venv/bin/python jobs/launch.py tune_configs/paper-eval.yaml
#
# The learned rows reproduce docs/results/ring-rl/runs.csv, which the same policies produced
# where they were trained (docs/results/paper-eval/README.md has the comparison).
name: paper-eval
description: ring main-table rows and Table I from the shipped policies (policies/ring), no training
tracking:
  store: mlruns
results_dir: results
ray:
  cpus_per_trial: 1
stages:
  evaluate:
    protocol: perturbed
    envs:
      ring: {densities: [84.615]}      # 22000 / 84.615 = the 260 m ring
    controllers: [idm, fs, piws, bcm, lacc, rl_local, endurl_safety, endurl_safety_shielded, endurl_efficiency]
    penetrations: [0.05, 0.2, 0.4, 0.6]
    seeds: [0, 1, 2]
    policies:                          # a follower's policy.json names the 5 % leader beside it
      endurl_safety: policies/ring/safety-follower
      endurl_safety_shielded: policies/ring/safety-follower
      endurl_efficiency: policies/ring/efficiency-follower
      rl_local: policies/ring/rl-local
  stability:
    density: 81
    controllers: [idm, fs, piws, bcm, lacc, rl_local, endurl_safety]
    max_rvs: 3
    platoons: [0.2, 0.4]
    seeds: [0, 1, 2]
    policies:
      endurl_safety: policies/ring/safety-follower
      rl_local: policies/ring/rl-local
  report:
    figures: true

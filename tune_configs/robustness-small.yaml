# The robustness study (tune_configs/robustness.yaml) cut to fit one 2-core machine: ring
# densities 60-120 veh/km (7 levels) and bottleneck inflows 2400-4200 veh/h (4 levels), 5 % and
# 40 % RVs, 2 seeds, perturbed protocol with 300 s (not 1200 s) for the ring's RVs to stabilise
# before the measured window. The ring's learned controllers drive the policies of
# tune_configs/ring-rl.yaml (trained on the 260 m ring; run that sweep first, its policies are
# taken from the policy cache); the bottleneck has the classic controllers only.
#   .venv/bin/python jobs/launch.py tune_configs/robustness-small.yaml
# Results: results/robustness-small/ (a copy is in docs/results/robustness/).
name: robustness-small
description: robustness across ring densities and bottleneck inflows, reduced to one small machine
tracking:
  store: mlruns
results_dir: results
ray:
  cpus_per_trial: 1
stages:
  csc:
    enabled: false
  train:
    enabled: false
    policies: [endurl_safety]
  evaluate:
    protocol: perturbed
    envs:
      ring: {densities: [60, 70, 80, 90, 100, 110, 120]}
      bottleneck: {inflows: [2400, 3000, 3600, 4200], controllers: [idm, fs, piws, bcm, lacc]}
    controllers: [idm, fs, piws, bcm, lacc, rl_local, endurl_safety, endurl_safety_shielded, endurl_efficiency]
    penetrations: [0.05, 0.4]
    controller_penetrations: {endurl_efficiency: [0.05]}   # no efficiency followers yet
    seeds: [0, 1]
    horizon_s: 300             # ring: an unstable controller would otherwise simulate 20 minutes first
    policies:
      endurl_safety: results/.policies/ring-endurl_safety-follower-p20-4553dce4cc         # with its leader
      endurl_safety_shielded: results/.policies/ring-endurl_safety-follower-p20-4553dce4cc
      endurl_efficiency: results/.policies/ring-endurl_efficiency-leader-p5-b5c5c819fb
      rl_local: results/.policies/ring-rl_local-local-p5-40238fd67d
  stability:
    enabled: false
    controllers: [idm]
  report:
    figures: true

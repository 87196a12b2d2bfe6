# The robustness study (tune_configs/robustness.yaml) cut to a quick look: ring densities
# 60-120 veh/km (7 levels) and bottleneck inflows 2400-4200 veh/h (4 levels), 5 % and 40 % RVs,
# 2 seeds, perturbed protocol with 300 s (not 1200 s) for the ring's RVs to stabilise before the
# measured window. The ring's learned controllers drive the shipped policies (policies/ring/,
# trained on the 260 m ring by tune_configs/ring-rl.yaml); the bottleneck has the classic
# controllers only. The full study runs in about 52 minutes on 2 cores
# (docs/results/robustness/README.md); this cut in a few minutes.
#   .venv/bin/python jobs/launch.py tune_configs/robustness-small.yaml
# Results: results/robustness-small/.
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
    seeds: [0, 1]
    horizon_s: 300             # ring: an unstable controller would otherwise simulate 20 minutes first
    policies:
      endurl_safety: policies/ring/safety-follower         # with its 5 % leader beside it
      endurl_safety_shielded: policies/ring/safety-follower
      endurl_efficiency: policies/ring/efficiency-follower
      rl_local: policies/ring/rl-local
  stability:
    enabled: false
    controllers: [idm]
  report:
    figures: true

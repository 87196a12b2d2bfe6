# Robustness: how every controller behaves away from the paper's operating points (ring 85 veh/km,
# bottleneck 3600 veh/h). Ring densities 60-120 veh/km (ring lengths 367-183 m with 22 vehicles)
# and bottleneck inflows 2400-4200 veh/h, x every controller x 5/20/40/60 % RVs x 5 seeds, under
# the perturbed protocol (docs/method.md §7): 2,080 runs. The learned rows drive the shipped
# policies (policies/: the ring's trained on the 260 m ring by tune_configs/ring-rl.yaml, the
# bottleneck's at 3600 veh/h by tune_configs/bottleneck-rl.yaml), so nothing is trained here;
# tune_configs/robustness-train.yaml is the same grid with policies trained on drawn ring
# lengths, a cluster's job. The report draws each metric against density and inflow
# (figures/robustness_ring.png, robustness_bottleneck.png). On 2 cores (52 min measured):
#   .venv/bin/python jobs/launch.py tune_configs/robustness.yaml
# Results: results/robustness/ (a copy is in docs/results/robustness/).
name: robustness
description: every controller across ring densities and bottleneck inflows, 5-60 % RVs, 5 seeds, shipped policies
tracking:
  store: mlruns
results_dir: results
ray:
  cpus_per_trial: 1
stages:
  evaluate:
    protocol: perturbed
    envs:
      ring: {densities: [60, 70, 80, 85, 90, 100, 110, 120]}
      bottleneck: {inflows: [2400, 3000, 3600, 4200]}
    controllers: [idm, fs, piws, bcm, lacc, rl_local, rl_global, endurl_safety, endurl_safety_shielded,
                  endurl_efficiency]
    penetrations: [0.05, 0.2, 0.4, 0.6]
    seeds: [0, 1, 2, 3, 4]
    policies:
      endurl_safety: {ring: policies/ring/safety-follower, bottleneck: policies/bottleneck/safety}  # the ring's with its 5 % leader
      endurl_safety_shielded: {ring: policies/ring/safety-follower, bottleneck: policies/bottleneck/safety}
      endurl_efficiency: {ring: policies/ring/efficiency-follower, bottleneck: policies/bottleneck/efficiency}
      rl_local: policies/ring/rl-local
      rl_global: policies/bottleneck/rl-global
  report:
    figures: true

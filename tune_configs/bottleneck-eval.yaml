# The bottleneck's rows from the shipped policies (policies/bottleneck/, no training): IDM, the
# EnduRL safety+stability and efficiency RVs and RL+G under the perturbed protocol at 5-60 %,
# 3600 veh/h, seeds 0-2, as in tune_configs/bottleneck-rl.yaml, whose run trained them; its
# copy in docs/results/bottleneck-rl/runs.csv is what these rows reproduce.
#
#   .venv/bin/python jobs/launch.py tune_configs/bottleneck-eval.yaml
name: bottleneck-eval
description: bottleneck learned rows from the shipped policies (policies/bottleneck), no training
tracking:
  store: mlruns
results_dir: results
ray:
  cpus_per_trial: 1
stages:
  evaluate:
    protocol: perturbed
    envs:
      bottleneck: {inflows: [3600]}
    controllers: [idm, endurl_safety, endurl_efficiency, rl_global]
    penetrations: [0.05, 0.2, 0.4, 0.6]
    seeds: [0, 1, 2]
    policies:
      endurl_safety: policies/bottleneck/safety
      endurl_efficiency: policies/bottleneck/efficiency
      rl_global: policies/bottleneck/rl-global
  report:
    figures: false

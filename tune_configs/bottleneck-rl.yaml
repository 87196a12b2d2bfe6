# The bottleneck's EnduRL RVs with a longer PPO budget than paper-small.yaml (25 minutes per
# policy, the entropy schedule of docs/method.md §5), evaluated against IDM at 5 % and 40 % (the
# protocol of docs/method.md §7).
#   python jobs/launch.py tune_configs/bottleneck-rl.yaml
name: bottleneck-rl
description: bottleneck EnduRL RVs (safety+stability, efficiency) - 25-minute PPO, evaluation against IDM
tracking:
  store: mlruns
results_dir: results
ray:
  cpus_per_trial: 1
stages:
  csc:
    preset: paper
    envs: [bottleneck]
  train:
    policies: [endurl_safety, endurl_efficiency]
    envs: [bottleneck]
    penetrations: [0.2]        # more RVs per episode: more samples for the one shared policy
    iterations: 2000           # bounded by the time budget
    time_budget_s: 1500
    num_env_runners: 0
  evaluate:
    envs:
      bottleneck: {inflows: [3600]}
    controllers: [idm, endurl_safety, endurl_efficiency]
    penetrations: [0.05, 0.4]
    seeds: [0, 1]
  report:
    figures: true

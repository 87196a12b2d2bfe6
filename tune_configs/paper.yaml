# The paper's study (docs/method.md §7): the main table on {Ring 85 veh/km (the 260 m ring), Bottleneck
# 3600 veh/h} x {IDM, FS, PIwS, BCM, LACC, RL+L / RL+G, EnduRL safety+stability, EnduRL
# efficiency} x {5, 20, 40, 60 %} x 5 seeds, the stabilisation study of Table I (ring at
# 81 veh/km), the CSC (docs/method.md §4) and the PPO policies (docs/method.md §5). Hours on a cluster:
#   ray start --head --port 6379 ...; python jobs/launch.py tune_configs/paper.yaml --address 127.0.0.1:6379
name: paper
description: EnduRL paper study - main table, stabilisation study, CSC, policies
tracking:
  store: mlruns
results_dir: results
ray:
  cpus_per_trial: 1
stages:
  csc:
    preset: paper              # the paper's CSC data (ring 70-140 veh/km, bottleneck 3000-4500 veh/h) and
                               # budgets (docs/csc.md)
    envs: [ring, bottleneck]
  train:
    policies: [endurl_safety, endurl_efficiency, rl_local, rl_global]
    envs: [ring, bottleneck]
    penetrations: [0.05, 0.2]             # ring: 5 % leaders; one follower policy (20 %) drives 20/40/60 % platoons
    bottleneck_penetrations: [0.05, 0.2, 0.4, 0.6]   # a dispersed-RV policy and RL+G per rate
    iterations: 1000                      # ring 9 M, bottleneck 2.6 M env steps per policy (the reference: 8-12 M)
    num_env_runners: 4                    # remote env runners per policy (1 CPU each), placed on any node of the cluster
  evaluate:
    envs:
      ring: {densities: [84.615]}      # 22000 / 84.615 = 260 m (docs/method.md §1.1)
      bottleneck: {inflows: [3600]}
    controllers: [idm, fs, piws, bcm, lacc, rl_local, rl_global, endurl_safety, endurl_efficiency]
    penetrations: [0.05, 0.2, 0.4, 0.6]
    seeds: [0, 1, 2, 3, 4]
  stability:
    density: 81
    controllers: [idm, fs, piws, bcm, lacc, endurl_safety]
    max_rvs: 13
    seeds: [0, 1, 2, 3, 4]
  report:
    figures: true

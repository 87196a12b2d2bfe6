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
    iterations: 1300                      # ring 11.7 M env steps per policy, the reference's leader budget
    checkpoint_every: 50
    num_env_runners: 4                    # remote env runners per policy (1 CPU each), placed on any node of the cluster
    perturb: true                         # the recipes of tune_configs/ring-rl.yaml and bottleneck-rl.yaml
    reward_accel: larger
    follower_reward: headway
    select_seeds: [1000, 1001, 1002, 1003, 1004, 1005]
    recipes:                              # every recipe but the bottleneck RVs': ppo entropy 0.01 → 0.001, std 0.3
      endurl_safety: {follower_iterations: 300, forming_penalty: beyond_zone, follower_override_penalty: 20,
                      accel_charge: square, ttc_penalty: true, select_penetrations: [0.2, 0.4, 0.6],
                      platoon_penetrations: [0.2, 0.4, 0.6],
                      ppo: {critic_lr: 1.0e-4, entropy_coeff: [0.01, 0.001], initial_action_std: 0.3}}
      endurl_efficiency: {follower_iterations: 300, select_seeds: [1000, 1001, 1002, 1003], override_penalty: 10,
                          follower_override_penalty: 10, follower_time_headway_s: 0.8,
                          select_penetrations: [0.2, 0.4, 0.6],
                          ppo: {critic_lr: 1.0e-3, entropy_coeff: [0.01, 0.001], initial_action_std: 0.3}}
      rl_local: {local_accel_weight: 0.5, select_seeds: [1000, 1001, 1002, 1003],
                 ppo: {entropy_coeff: [0.01, 0.001], initial_action_std: 0.3}}
      rl_global: {iterations: 1740, global_action: speed, select_seeds: [1000, 1001, 1002, 1003],
                  ppo: {entropy_coeff: [0.01, 0.001], initial_action_std: 0.3}}
    bottleneck_recipes:                   # 4.52 M env steps, the reference's bottleneck budget: 435 iterations
                                          # of 10,400 steps (the fleet runner's batch), the paper's exploration
      endurl_safety: {iterations: 435, checkpoint_every: 25, select_seeds: [1000, 1001, 1002, 1003],
                      ppo: {critic_lr: null, entropy_coeff: null, initial_action_std: null}}
      endurl_efficiency: {iterations: 435, checkpoint_every: 25, select_seeds: [1000, 1001, 1002, 1003],
                          ppo: {critic_lr: null, entropy_coeff: null, initial_action_std: null}}
  evaluate:
    envs:
      ring: {densities: [84.615]}      # 22000 / 84.615 = 260 m (docs/method.md §1.1)
      bottleneck: {inflows: [3600]}
    controllers: [idm, fs, piws, bcm, lacc, rl_local, rl_global, endurl_safety, endurl_safety_shielded,
                  endurl_efficiency]
    penetrations: [0.05, 0.2, 0.4, 0.6]
    seeds: [0, 1, 2, 3, 4]
  stability:
    density: 81
    controllers: [idm, fs, piws, bcm, lacc, endurl_safety]
    max_rvs: 13
    seeds: [0, 1, 2, 3, 4]
  report:
    figures: true

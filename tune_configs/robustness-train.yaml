# Robustness with policies trained for it, a cluster's job (about 54 core-hours of training): the
# grid of tune_configs/robustness.yaml, ring densities 60-120 veh/km (ring lengths 367-183 m with
# 22 vehicles) and bottleneck inflows 2400-4200 veh/h, x every controller x 5/20/40/60 % RVs x 5
# seeds under the perturbed protocol (docs/method.md §7), with the learned policies trained here:
# the ring's on ring lengths drawn per episode from 220-270 m (ring_length_range_m), as the
# reference code did. tune_configs/robustness.yaml runs the same grid on one machine with the
# shipped policies (policies/). Sized for a cluster (docs/sweeps.md, "Clusters"):
#   python jobs/launch.py tune_configs/robustness-train.yaml --dry-run     # counts the runs and core-hours
#   python jobs/launch.py tune_configs/robustness-train.yaml --address HEAD_IP:6379
name: robustness-train
description: every controller across ring densities and bottleneck inflows, 5-60 % RVs, 5 seeds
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
    penetrations: [0.05, 0.2]                        # ring: 5 % leaders, one follower policy for every platoon
    bottleneck_penetrations: [0.05, 0.2, 0.4, 0.6]
    iterations: 200
    checkpoint_every: 10
    num_env_runners: 4                               # remote env runners per policy, on any node
    cpus_per_env_runner: 1
    perturb: true
    reward_accel: larger
    follower_reward: headway
    ring_length_range_m: [220, 270]
    select_seeds: [1000, 1001, 1002, 1003, 1004, 1005]
    ppo:
      entropy_coeff: [0.01, 0.001]
      initial_action_std: 0.3
  evaluate:
    protocol: perturbed
    envs:
      ring: {densities: [60, 70, 80, 85, 90, 100, 110, 120]}
      bottleneck: {inflows: [2400, 3000, 3600, 4200]}
    controllers: [idm, fs, piws, bcm, lacc, rl_local, rl_global, endurl_safety, endurl_safety_shielded,
                  endurl_efficiency]
    penetrations: [0.05, 0.2, 0.4, 0.6]
    seeds: [0, 1, 2, 3, 4]
  stability:
    enabled: false
    controllers: [idm]
  report:
    figures: true

# The paper's study at laptop scale (docs/method.md §7): the grids of paper.yaml with 2 seeds, and
# the recipes of tune_configs/ring-rl.yaml and tune_configs/bottleneck-rl.yaml (budgets in env
# steps, checkpoints selected on validation seeds). Its dry run: 3.71 M PPO env steps, ≈ 5.5
# core-hours at the throughputs measured on 2 cores. Measured (with the bottleneck's earlier
# multi-agent recipe, 4 core-hours slower to train): about 3 hours of training and validation on 2 cores from an
# empty policy cache, then ~35 minutes of evaluation and stability runs; 63 minutes when the
# policies are cached (docs/results/paper-small/README.md; measured before the ring efficiency
# followers trained 40 iterations instead of 25, about 10 minutes more).
#   python jobs/launch.py tune_configs/paper-small.yaml        # resumable: rerun after an interruption
# The CSC is the quick preset that ring-rl.yaml and bottleneck-rl.yaml train with (held-out
# accuracy ring 0.92, bottleneck 0.76; paper.yaml's preset paper: 0.963 / 0.885 and ~7 more
# minutes), so every policy here has the key of one of theirs and a policy either trained is
# reused.
# Policies: ring leaders at 5 % (both kinds), the shared platoon followers at 20 % (they also drive
# the 40 % and 60 % platoons), RL+L; in the bottleneck one shared dispersed-RV policy per kind and
# RL+G, trained at 20 % and used at every rate. Results: results/paper-small/; what to expect:
# docs/results/paper-small/.
name: paper-small
description: EnduRL paper study, small - the paper's grids with 2 seeds and the 2-core recipes
tracking:
  store: mlruns
results_dir: results
ray:
  cpus_per_trial: 1
stages:
  csc:
    preset: quick
    envs: [ring, bottleneck]
  train:
    policies: [endurl_safety, endurl_efficiency, rl_local, rl_global]
    envs: [ring, bottleneck]
    penetrations: [0.05, 0.2]         # ring: the 5 % leaders, the followers at 20 %; RL+L at 5 %
    bottleneck_penetrations: [0.2]    # one dispersed-RV policy per kind, and RL+G
    iterations: 50                    # ring 450 k env steps (9000 per iteration); RL+G 130 k (2600); bottleneck RVs 25: 260 k (10,400)
    checkpoint_every: 5
    num_env_runners: 0
    perturb: true                     # the ring recipes (tune_configs/ring-rl.yaml says why each)
    reward_accel: larger
    follower_reward: headway
    select_seeds: [1000, 1001, 1002, 1003, 1004, 1005]
    recipes:                              # every recipe but the bottleneck RVs': ppo entropy 0.01 → 0.001, std 0.3
      # the headline learned cells' policies train under three seeds each: their cells give the
      # spread over the trainings (docs/sweeps.md, "Training seeds"); seed 0 is ring-rl's and bottleneck-rl's
      endurl_safety: {train_seeds: [0, 1, 2], follower_iterations: 50, forming_penalty: beyond_zone, follower_override_penalty: 20,
                      accel_charge: square, ttc_penalty: true, select_penetrations: [0.2, 0.4, 0.6],
                      platoon_penetrations: [0.2, 0.4, 0.6],
                      ppo: {critic_lr: 1.0e-4, entropy_coeff: [0.01, 0.001], initial_action_std: 0.3}}
      endurl_efficiency: {train_seeds: [0, 1, 2], iterations: 150, checkpoint_every: 10, follower_iterations: 40, follower_override_penalty: 10,
                          follower_time_headway_s: 0.8, select_seeds: [1000, 1001, 1002, 1003], override_penalty: 10,
                          select_penetrations: [0.2, 0.4, 0.6],
                          ppo: {critic_lr: 1.0e-3, entropy_coeff: [0.01, 0.001], initial_action_std: 0.3}}
      rl_local: {iterations: 50, checkpoint_every: 10, select_seeds: [1000, 1001, 1002, 1003], local_accel_weight: 0.5,
                 ppo: {entropy_coeff: [0.01, 0.001], initial_action_std: 0.3}}
      rl_global: {global_action: speed, checkpoint_every: 10, select_seeds: [1000, 1001],
                  ppo: {num_envs_per_env_runner: 4, entropy_coeff: [0.01, 0.001], initial_action_std: 0.3}}
    bottleneck_recipes:               # tune_configs/bottleneck-rl.yaml's: the paper's exploration, RLlib's one Adam
      endurl_safety: {iterations: 25, checkpoint_every: 5, select_seeds: [1000, 1001],
                      ppo: {critic_lr: null, entropy_coeff: null, initial_action_std: null}}
      endurl_efficiency: {iterations: 25, checkpoint_every: 5, select_seeds: [1000, 1001],
                          ppo: {critic_lr: null, entropy_coeff: null, initial_action_std: null}}
  evaluate:
    envs:
      ring: {densities: [84.615]}      # 22000 / 84.615 = 260 m (docs/method.md §1.1)
      bottleneck: {inflows: [3600]}
    controllers: [idm, fs, piws, bcm, lacc, rl_local, rl_global, endurl_safety, endurl_safety_shielded,
                  endurl_efficiency]
    penetrations: [0.05, 0.2, 0.4, 0.6]
    seeds: [0, 1]
  stability:
    density: 81
    controllers: [idm, fs, piws, bcm, lacc, rl_local, endurl_safety]
    max_rvs: 13
    platoons: [0.2, 0.4]             # Table I's "Ours 20 %" and "Ours 40 %": EnduRL's platoons
    seeds: [0, 1]
  report:
    figures: true

# The ring safety+stability leader (docs/method.md §5): train it, select a checkpoint on
# validation seeds, evaluate it against IDM at 5 % on the 260 m ring (3 seeds) under the perturbed
# protocol and the stability study; the same policy under the hand-written safe-approach bound is
# its own row (endurl_safety_shielded). Results: results/ring-leader/.
#
#   .venv/bin/python jobs/launch.py tune_configs/ring-leader.yaml
#
# Budget: 250 PPO iterations of 9000 env steps (two 4500-step episodes) with 16 sub-envs (2.25 M
# steps). Every 20 iterations (and the last) the checkpoint, the policy alone, runs the perturbed
# protocol on the validation seeds 1000-1003 (never the evaluation's 0-2) and the policy keeps the
# best one (endurl/experiments/protocol/selection.py).
# Where the recipe leaves the paper's settings (docs/rl.md says what each choice fixed):
# - initial_action_std 0.3 m/s²: RLlib starts a Gaussian policy at std 3 m/s² on ±3 m/s², whose
#   noise alone costs ~10 per step under the −4|a| penalty, so the policy learns to crawl;
# - entropy 0.01 → 0.001 (the paper: 0.1 → 0.01, for 8-12 M steps);
# - perturb: the HVs get the real-world perturbations in training too;
# - reward_accel larger: a_n is the larger of the commanded and the realised acceleration, so the
#   RV pays for SUMO's safe-speed braking and for commands it cannot follow;
# - no value clip and scaled rewards (endurl/rl/config.py), so that the critic learns.
name: ring-leader
description: ring safety+stability leader - PPO training with checkpoint selection, the policy alone and with the safe-approach bound against IDM at 5 %
tracking:
  store: mlruns
results_dir: results
ray:
  cpus_per_trial: 1
stages:
  csc:
    preset: paper            # the paper CSC (reused when paper-csc.yaml / paper.yaml trained it)
    envs: [ring]
  train:
    policies: [endurl_safety]
    envs: [ring]
    penetrations: [0.05]
    iterations: 250
    checkpoint_every: 20
    num_env_runners: 0         # sample in the trial's process; the 16 sub-envs are processes of their own
    perturb: true
    reward_accel: larger
    select_seeds: [1000, 1001, 1002, 1003]
    ppo:
      entropy_coeff: [0.01, 0.001]
      initial_action_std: 0.3
  evaluate:
    protocol: perturbed
    envs:
      ring: {densities: [84.615]}      # 22000 / 84.615 = the 260 m ring
    controllers: [idm, endurl_safety, endurl_safety_shielded]
    penetrations: [0.05]
    seeds: [0, 1, 2]
  stability:
    density: 84.615
    controllers: [idm, endurl_safety]
    min_rvs: 1
    max_rvs: 1
    seeds: [0, 1, 2]
  report:
    figures: true

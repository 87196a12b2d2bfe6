# Issue 7, must-show 1: train the ring safety+stability leader (SPEC §5) on this machine in at most
# 30 minutes, then evaluate it against IDM at 5 % on the 260 m ring (3 seeds): the perturbed
# protocol (SPEC §7: stabilisation, standard perturbation → WAR, 6 minutes of real-world
# perturbations → worst TTC, ...) and the stability study (SPEC §6: does one RV stabilise the ring,
# and how fast). Results: results/ring-leader/runs.csv, table.md, stabilization.md.
#
#   .venv/bin/python jobs/launch.py tune_configs/ring-leader.yaml
#
# Budget: 250 PPO iterations of 9000 env steps (two 4500-step episodes) with 16 sub-envs (2.25 M
# steps, ~27 minutes here with the selection), with a 28-minute cap (time_budget_s) that includes the checkpoint
# selection: every 20 iterations (and the last) the checkpoint runs the perturbed protocol on
# the validation seeds 1000-1003 (never the evaluation's 0-2) and the policy keeps the best one
# (endurl/experiments/selection.py: stable, moving, mean worst TTC above IDM's; then mean WAR,
# a checkpoint above IDM's worst TTC on every seed with WAR >= 0.8 first).
# Long PPO runs of this reward swing between driving and crawling or halting the ring (docs/rl.md),
# so the last iteration alone is a lottery.
# Where the recipe leaves SPEC §5 (docs/rl.md, "What training taught", says what each choice fixed):
# - initial_action_std 0.3 m/s²: RLlib starts a Gaussian policy at std 3 m/s² on ±3 m/s², whose
#   noise alone costs ~10 per step under the −4|a| penalty, so the policy learns to crawl;
# - entropy 0.01 → 0.001 (SPEC: 0.1 → 0.01, tuned for 8-12 M steps; at 0.1 the noise is never shed);
# - perturb: the HVs get SPEC §2.2's real-world perturbations in training too (they are what the
#   RV is evaluated under);
# - reward_accel larger: a_n is the larger of the commanded and the realised acceleration, so the
#   RV pays for SUMO's safe-speed braking (with the commanded one it never brakes for a stopped
#   leader and lets SUMO do it: worst TTC 1-2 s) and for commands it cannot follow (with the
#   realised one braking at a standstill is free and it learns to stop the ring);
# - select_seeds: checkpoint selection on validation seeds (above);
# - safe_approach deployed: the trained policy drives with the safe-approach bound
#   (endurl/drivers/base.py): once the deceleration that brings the RV to its leader's speed 2 m
#   behind it reaches 0.3 m/s², the RV brakes at least that hard (a stopped leader is approached
#   at TTC >= 3.7 s; the IDM gets ~2 s). It acts in the evaluation and the checkpoint validation,
#   not in the training episodes: with it there too ("always") the runs never stabilised the ring
#   after iteration 100 (docs/rl.md).
# Every other hyperparameter is SPEC §5's (lr 5e-5, γ 0.999, λ 0.97, KL 0.02, vf clip 20,
# 2 epochs, tanh [64, 32, 16]).
name: ring-leader
description: ring safety+stability leader - 30-minute PPO training, evaluation against IDM at 5 %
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
    time_budget_s: 1680
    num_env_runners: 0         # sample in the trial's process; the 16 sub-envs are processes of their own
    perturb: true
    reward_accel: larger
    select_seeds: [1000, 1001, 1002, 1003]
    safe_approach: deployed
    ppo:
      entropy_coeff: [0.01, 0.001]
      initial_action_std: 0.3
  evaluate:
    protocol: perturbed
    envs:
      ring: {densities: [84.615]}      # 22000 / 84.615 = the 260 m ring
    controllers: [idm, endurl_safety]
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

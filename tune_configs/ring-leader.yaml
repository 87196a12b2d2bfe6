# Issue 7, must-show 1: train the ring safety+stability leader (SPEC §5) on this machine in at most
# 30 minutes, then evaluate it against IDM at 5 % on the 260 m ring (3 seeds): the perturbed
# protocol (SPEC §7: stabilisation, standard perturbation → WAR, 6 minutes of real-world
# perturbations → worst TTC, ...) and the stability study (SPEC §6: does one RV stabilise the ring,
# and how fast). Results: results/ring-leader/runs.csv, table.md, stabilization.md.
#
#   .venv/bin/python jobs/launch.py tune_configs/ring-leader.yaml
#
# Budget: 60 PPO iterations of 9000 env steps (two 4500-step episodes) with 16 sub-envs (540 k
# steps, 10-25 minutes here depending on the load), with a 28-minute cap (time_budget_s). SPEC
# §5's entropy coefficient 0.1 → 0.01 is tuned for 8-12 M steps; within this budget it keeps the
# policy's action noise near ±3 m/s² and the return falls (measured, docs/rl.md), so it is 0.01 →
# 0.0064 here, the schedule of the first 60 iterations of a 150-iteration pilot run (whose policy at
# iteration 70-80 stabilised the ring with worst TTC 15-25 s; longer training under the SPEC
# reward drives faster and closer: 1.2 M steps gave WAR ≈ 0.5 and a worst TTC below IDM's;
# docs/rl.md). Every other hyperparameter is SPEC §5's
# (lr 5e-5, γ 0.999, λ 0.97, KL 0.02, vf clip 20, 2 epochs, tanh [64, 32, 16]).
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
    iterations: 60
    time_budget_s: 1680
    num_env_runners: 0         # sample in the trial's process; the 16 sub-envs are processes of their own
    ppo:
      entropy_coeff: [0.01, 0.0064]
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

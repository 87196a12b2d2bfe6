# The learned RVs of the 260 m ring (docs/method.md §5): the EnduRL safety+stability leader (5 %)
# and its platoon followers (trained at 20 %, driving 20, 40 and 60 %), the efficiency leader (5 %)
# and its followers,
# and RL+L with its RVs spread evenly; each policy keeps its best checkpoint on the validation
# seeds 1000-1005 (never the evaluation's 0-2), then the perturbed protocol at 5-60 % against
# IDM and FS, and paper Table I with EnduRL's platoons. Results: results/ring-rl/ (a copy of one
# run is in docs/results/ring-rl/).
#
#   .venv/bin/python jobs/launch.py tune_configs/ring-rl.yaml
#
# Budgets are env steps (iterations of 9000 steps); on 2 cores each policy trains in about 30
# minutes or less, validation apart (docs/results/ring-rl/README.md has the measured times; the
# safety+stability followers, at three platoon sizes, trained 19.8 min and validated 20.2 min). Where the recipe leaves the
# paper's settings (docs/rl.md says what each fixed):
# - initial_action_std 0.3 m/s² (RLlib starts at 3 m/s² on ±3 m/s²: the noise alone makes the
#   −4|a| penalty teach crawling) and entropy 0.01 → 0.001 (the paper's 0.1 → 0.01 is for 8-12 M steps);
# - perturb: the HVs get the real-world perturbations in training too;
# - reward_accel larger: the leader pays for SUMO's safe-speed braking and for commands it
#   cannot follow;
# - follower_reward headway: followers are rewarded for the gap 2 m + 1.2 s·v instead of for
#   closing to the bumper, and pay for SUMO's braking (docs/method.md §8);
# - the safety+stability leader's forming_penalty beyond_zone: with the paper's form it hangs back
#   more than 50 m behind its leader, out of the CSC's zone, where the Forming term never applies;
# - the safety+stability leader's accel_charge square and ttc_penalty: under the paper's −4|a| a
#   stop costs the same however gently it is made, and the leaders that met the safety bars ran the
#   ring at half IDM's speed; a² makes early gentle braking and small corrections cheap, and the
#   TTC charge below 4 s keeps it from closing in late (the ring at IDM's speed: docs/rl.md);
# - the efficiency leader's override_penalty 10: without it the fastest checkpoints lean on SUMO's
#   safe-speed check on 6-28 % of their steps; at 2 they still do (docs/rl.md); 150 iterations;
# - the followers' follower_override_penalty (efficiency 10, safety+stability 20): without it
#   SUMO corrects them on 44-71 % of their steps; behind the slow safety+stability leader a charge
#   of 10 leaves a policy that cruises and lets SUMO brake (75-92 %), 20 makes it respond (0 %);
#   efficiency followers 40 iterations at the gap 2 m + 0.8 s·v (at 10 iterations they crawled at
#   40 and 60 % at SUMO's 0.2 m minGap; at 25 they held ~7.5 m whatever their target, more than the
#   HVs' 5.9 m, and the 40 % platoon moved 1.10-1.15 x IDM's throughput),
#   safety+stability followers 50 (at 25 none was eligible on validation and the 60 % platoon
#   kept its own wave on one seed: docs/results/ring-rl/README.md);
# - the efficiency leader's ppo critic_lr 1e-3: its critic steps with an Adam of its own and
#   follows the return (1.23 x IDM's throughput at < 1 % corrections, 1.12 x without: docs/rl.md);
# - the safety+stability leader's ppo critic_lr 1e-4: with RLlib's one Adam its critic fits
#   nothing (explained variance 0.09), at 3e-4 and 1e-3 it learns the return and the policy
#   stops damping (docs/results/ring-rl/README.md); the recipe's followers use the same step;
# - RL+L's local_accel_weight 0.5 instead of 4: at 4 a stopped ring is its best policy, at 0.25
#   it tailgates and never stabilises the ring (docs/rl.md);
# - the followers' select_penetrations: one follower policy drives the 20, 40 and 60 % platoons,
#   so each checkpoint is validated at all three (judged at 20 % alone, the kept safety+stability
#   checkpoint let the 60 % platoon's leader close in to a worst TTC of 1.5 s); the safety+stability
#   followers also train on all three (platoon_penetrations: trained at 20 % alone, every
#   checkpoint after iteration 25 failed to stabilise the 40 % platoon on a validation seed);
# - no value clip and scaled rewards (endurl/rl/config.py), so that the critic learns.
name: ring-rl
description: EnduRL leaders and platoons, RL+L, IDM and FS on the 260 m ring at 5-60 % with Table I
tracking:
  store: mlruns
results_dir: results
ray:
  cpus_per_trial: 1
stages:
  csc:
    preset: quick              # a few minutes; the same CSC is reused by every sweep that asks for it
    envs: [ring]
  train:
    policies: [endurl_safety, endurl_efficiency, rl_local]
    envs: [ring]
    penetrations: [0.05, 0.2]  # 0.2: the followers (one policy for 20, 40, 60 %); RL+L trains one RV
    iterations: 50
    checkpoint_every: 5
    num_env_runners: 0         # sample in the trial's process; the 16 sub-envs are processes of their own
    perturb: true
    reward_accel: larger
    follower_reward: headway
    select_seeds: [1000, 1001, 1002, 1003, 1004, 1005]
    ppo:
      entropy_coeff: [0.01, 0.001]
      initial_action_std: 0.3
    recipes:
      endurl_safety: {follower_iterations: 50, forming_penalty: beyond_zone,   # no refuge beyond the sensing zone (docs/rl.md)
                      accel_charge: square,   # a² not |a|: early gentle braking is cheaper than late hard braking
                      ttc_penalty: true,      # charged below 4 s of time to collision
                      follower_override_penalty: 20,   # SUMO braking a follower costs two steps' reward
                      platoon_penetrations: [0.2, 0.4, 0.6],   # the followers train in platoons of each size
                      select_penetrations: [0.2, 0.4, 0.6],   # the followers' checkpoints judged at every platoon size
                      ppo: {critic_lr: 1.0e-4}}   # the critic's own Adam (at 3e-4 and 1e-3 the policy stops damping)
      endurl_efficiency: {iterations: 150, checkpoint_every: 10, follower_iterations: 40,
                          follower_override_penalty: 10, select_seeds: [1000, 1001, 1002, 1003],
                          select_penetrations: [0.2, 0.4, 0.6],
                          follower_time_headway_s: 0.8,   # the followers' gap 2 m + 0.8 s·v, below the HVs' (docs/rl.md)
                          override_penalty: 10,   # SUMO's corrections cost more than the speed they buy (docs/rl.md)
                          ppo: {critic_lr: 1.0e-3}}   # the critic's own Adam, so that it follows the returns
      rl_local: {iterations: 50, checkpoint_every: 10, select_seeds: [1000, 1001, 1002, 1003],
                 local_accel_weight: 0.5}   # the paper's 4 makes standing still its optimum (docs/rl.md)
  evaluate:
    protocol: perturbed
    envs:
      ring: {densities: [84.615]}      # 22000 / 84.615 = the 260 m ring
    controllers: [idm, fs, rl_local, endurl_safety, endurl_safety_shielded, endurl_efficiency]
    penetrations: [0.05, 0.2, 0.4, 0.6]
    seeds: [0, 1, 2]
  stability:
    density: 81
    controllers: [idm, fs, rl_local, endurl_safety]
    max_rvs: 3
    platoons: [0.2, 0.4]
    seeds: [0, 1, 2]
  report:
    figures: true

# The `make run` study: every stage of the paper's pipeline, small enough for a laptop. Grids:
# 2 environments x 5 classic controllers x 2 penetration rates x 2 seeds and a small learned
# ring leader at 5 %, full evaluation budgets (docs/method.md §7), and the stabilisation study
# of paper Table I.
# Schema and every key: docs/sweeps.md.
name: quick
description: quick study - classic controllers on the ring and the bottleneck, stabilisation study
tracking:
  store: mlruns            # mlruns/mlflow.db + mlruns/artifacts; one MLflow experiment "quick"
results_dir: results       # results/quick/
ray:
  cpus_per_trial: 1        # trials at a time = CPUs / cpus_per_trial
stages:
  csc:
    # Congestion Stage Classifier (docs/method.md §4), endurl.csc's "quick" preset (a few minutes):
    # collection runs as trials, then one training per environment. A CSC with the same
    # configuration is reused by later sweeps.
    enabled: true
    preset: quick
    envs: [ring, bottleneck]
  train:
    # A small ring safety+stability leader (docs/method.md §5; a few minutes): 20 PPO
    # iterations of 9000 env steps with the quick CSC, starting from a calm policy (action std
    # 0.3 m/s²). Far from the paper's 8-12 M steps: it shows the method run end to end;
    # tune_configs/ring-leader.yaml is the full recipe.
    policies: [endurl_safety]
    envs: [ring]
    penetrations: [0.05]
    iterations: 20
    num_env_runners: 0
    perturb: true
    reward_accel: larger
    ppo:
      entropy_coeff: [0.01, 0.001]
      initial_action_std: 0.3
  evaluate:
    envs:
      ring: {densities: [84.615]}      # 22000 / 84.615 = the paper's 260 m ring
      bottleneck: {inflows: [3600]}
    controllers: [idm, fs, piws, bcm, lacc, endurl_safety]
    penetrations: [0.05, 0.2]
    controller_penetrations: {endurl_safety: [0.05]}   # the leader alone; platoons need followers
    seeds: [0, 1]
  stability:
    density: 81
    controllers: [idm, fs, piws, bcm, lacc]
    max_rvs: 10
    seeds: [0]
  report:
    figures: true

# The `make run` study: every stage of the paper's pipeline, small enough for a laptop (about
# 4 minutes on 2 cores; 6 with the venv install of a fresh clone). Grids: 2 environments x 5
# classic controllers x 2 penetration rates x 2 seeds, full SPEC §7 budgets, and the
# stabilisation study of paper Table I.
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
    # Congestion Stage Classifier (SPEC §4), endurl.csc's "quick" preset (a few minutes):
    # collection runs as trials, then one training per environment. A CSC with the same
    # configuration is reused by later sweeps.
    enabled: true
    preset: quick
    envs: [ring, bottleneck]
  train:
    # PPO policies of the EnduRL RVs (SPEC §5), off in the quick study (minutes per policy): set
    # enabled: true and add the learned controllers to evaluate, or run paper-small.yaml.
    enabled: false
    policies: [endurl_safety, endurl_efficiency]
    envs: [ring]
    penetrations: [0.05]
    iterations: 5
  evaluate:
    envs:
      ring: {densities: [84.615]}      # 22000 / 84.615 = the paper's 260 m ring
      bottleneck: {inflows: [3600]}
    controllers: [idm, fs, piws, bcm, lacc]
    penetrations: [0.05, 0.2]
    seeds: [0, 1]
  stability:
    density: 81
    controllers: [idm, fs, piws, bcm, lacc]
    max_rvs: 10
    seeds: [0]
  report:
    figures: true

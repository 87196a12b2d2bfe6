# The paper's CSC stage alone (docs/method.md §4, preset paper: ring 70-140 veh/km x 3 seeds x 6000 steps,
# bottleneck 3000-4500 veh/h x 4 seeds x 1300 steps, the paper's training budgets of docs/csc.md). The same CSC
# configuration as paper.yaml and paper-small.yaml: they find and reuse these classifiers.
#   python jobs/launch.py tune_configs/paper-csc.yaml
name: paper-csc
description: EnduRL paper CSC stage (docs/method.md §4) - data collection and training for both networks
tracking:
  store: mlruns
results_dir: results
ray:
  cpus_per_trial: 1
stages:
  csc:
    preset: paper
    envs: [ring, bottleneck]
  report:
    figures: true

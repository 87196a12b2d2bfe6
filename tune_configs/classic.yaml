# The classic controllers alone, on the paper's grids: the main table's IDM / FS / PIwS / BCM /
# LACC rows (ring 84.6 veh/km and bottleneck 3600 veh/h, 5-60 % penetration, 3 seeds) and the
# stabilisation study of paper Table I (81 veh/km, 2 seeds). No classifier, no training:
# about 15 minutes on 2 cores. Schema and every key: docs/sweeps.md.
name: classic
description: classic controllers - the paper's main-table rows and Table I, no learning
tracking:
  store: mlruns
results_dir: results
ray:
  cpus_per_trial: 1
stages:
  evaluate:
    envs:
      ring: {densities: [84.615]}
      bottleneck: {inflows: [3600]}
    controllers: [idm, fs, piws, bcm, lacc]
    penetrations: [0.05, 0.2, 0.4, 0.6]
    seeds: [0, 1, 2]
  stability:
    density: 81
    controllers: [idm, fs, piws, bcm, lacc]
    max_rvs: 13
    seeds: [0, 1]
  report:
    figures: true

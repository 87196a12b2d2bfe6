"""Experiments: the study built from the layers below, in rooms by capability (docs/developing.md,
"Layers"); each room imports only from the rooms before it in this list:

- :mod:`.tracking`: every MLflow call (runs, the model registry, fetching models from a store);
- :mod:`.reports`: a sweep's tables and figures;
- :mod:`.protocol`: the evaluation protocol (docs/method.md §7): the request, its phases and
  measures, the controllers' factories, checkpoint selection;
- :mod:`.training`: a CSC and a policy from their configuration to the tracking store;
- :mod:`.sweeps`: the sweep file, its plan and trials, the driver that runs them.
"""

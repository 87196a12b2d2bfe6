"""Tracking: every MLflow call of the project (docs/sweeps.md, "Finding things in MLflow").

- :mod:`.store`: the store's URI, its experiments, downloads from a remote store;
- :mod:`.lineage`: what made a run (git commit, lock digest, the stack's versions);
- :mod:`.runs`: a sweep's runs as a tree (:class:`.runs.Tracker`);
- :mod:`.registry`: the model registry of the CSCs and policies, ``models:/`` references;
- :mod:`.fetch`: policies and CSCs named in a store, fetched to the local files ``endurl.rl``
  and ``endurl.csc`` read;
- :mod:`.csc`: a CSC's training run, and finding a CSC by configuration;
- :mod:`.training`: a policy's training run.

The layers below (``endurl.csc``, ``endurl.rl``) take paths and return results; the rooms above
(``endurl.experiments.training``, ``endurl.experiments.sweeps``) log those results here.
"""

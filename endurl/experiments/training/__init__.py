"""Training: the models the study learns, from their configuration to the tracking store.

- :mod:`.csc`: a CSC: collected (one process per run), trained, logged, or reused by its key;
- :mod:`.policy`: a PPO policy: its CSC found and fetched, trained or reused from the policy
  cache, its figures drawn, logged.

The sweep's ``csc`` and ``train`` stages and ``jobs/train_csc.py`` / ``jobs/train_policy.py``
call these.
"""

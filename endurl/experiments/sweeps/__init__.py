"""Sweeps: one YAML file per study, planned, run as Ray Tune trials and resumed (docs/sweeps.md).

- :mod:`.schema`: the sweep file's models; :mod:`.loading`: reading and validating one;
- :mod:`.plan`: its stages' trials (pure: the grid, the trial keys; evaluation trials carry
  their request);
- :mod:`.trials`: what runs inside each trial (one process each);
- :mod:`.driver`: the run (resume, Tune, MLflow, model registration, the report);
  :mod:`.recorder`: each trial's record as it ends; :mod:`.progress`: the progress line;
  :mod:`.describe`: the plan as text (``--dry-run``);
- :mod:`.records`: ``results/<sweep>/`` on disk; :mod:`.policies`: the policy directories a
  sweep names.
"""

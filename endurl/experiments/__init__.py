"""Experiments: the controller registry, the evaluation protocol (docs/method.md §7), sweeps and reports."""

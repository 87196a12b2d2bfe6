"""Experiments: the controller registry, the evaluation protocol (SPEC §7), sweeps and reports."""

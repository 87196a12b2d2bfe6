"""EnduRL platform: mixed-traffic RL under real-world driving perturbations (see docs/method.md)."""
__version__ = "0.1.0"

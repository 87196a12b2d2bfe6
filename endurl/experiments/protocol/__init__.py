"""The evaluation protocol (docs/method.md §6, §7): what one run of a table's cell is and does.

- :mod:`.request`: :class:`EvaluationRequest`, one run as data, validated once;
- :mod:`.phases`: the run's phases (warm-up, settling, the standard perturbation, the measured
  window) and the segments they return;
- :mod:`.measures`: what a run measures (:class:`WindowMetrics`, :class:`RunMetrics`);
- :mod:`.run`: :func:`evaluate` (one request through its phases, measured) and :func:`run_steps`
  (a plain run of a number of steps);
- :mod:`.stabilization`: the minimum-RV search of paper Table I (:func:`min_stabilizing_rvs`);
- :mod:`.controllers`: the RV controllers' factories (:func:`make_controller`);
- :mod:`.selection`: checkpoint selection of the learned RVs under this protocol;
- :mod:`.fields`: the value types the request and the sweep schema share.

The names below load their module on first use: ``from endurl.experiments.protocol import evaluate``.
"""
from __future__ import annotations

_LAZY = {
    "evaluate": "run", "check_inputs": "run", "EvalResult": "run", "run_steps": "run", "write_figures": "run",
    "EvaluationRequest": "request", "min_stabilizing_rvs": "stabilization", "StabilizationStudy": "stabilization",
    "make_controller": "controllers", "WindowMetrics": "measures", "RunMetrics": "measures",
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = list(_LAZY)

"""Congestion Stage Classifier (docs/method.md §4): labels, zone observations, data, network, training."""

"""Congestion Stage Classifier (SPEC §4): labels, zone observations, data, network, training."""

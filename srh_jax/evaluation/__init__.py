"""Evaluation: the loop over a dataset (loop.py), the metrics (metrics.py) and the classical
baselines measured beside the network (baselines.py)."""

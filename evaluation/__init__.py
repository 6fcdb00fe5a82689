"""Evaluation: run a scenario with a controller (Pharos, A-star, Ipopt, greedy, hover), write its
trajectory (``pharos.trajectory/1``) and metrics, and reproduce the paper's Table 2."""

"""Evaluation: the metrics (fidelity: PSNR and ITF; path_error: RMSE against the truth; transform_metrics:
Liu et al.'s scores; latency: lag of a path), and compare (the compare and metrics commands).
"""

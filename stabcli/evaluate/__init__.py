"""Evaluation: metrics (ITF, RMSE against the truth, Liu et al.'s scores), compare (the compare and
metrics commands), plots.
"""

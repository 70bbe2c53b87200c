"""Evaluation helpers: the Table III metrics and the figures."""

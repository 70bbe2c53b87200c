"""Evaluation: the agent protocol (``agents``), sources (``sources``), batched sweeps
(``sweep``), outputs (``report``), the Table III metrics and the figures."""

"""faultquad: fault-tolerant quadruped locomotion with residual meta-RL on MuJoCo MJX."""

__version__ = "0.1.0"

"""The robot, its faults, the trot reference generator, the action modes and the MJX env.

No imports here: :mod:`faultquad.envs.gaitcore` and :mod:`faultquad.envs.robot` stay importable
without jax or mujoco (the numpy-only controller of :mod:`faultquad.export.inference` uses them).
"""

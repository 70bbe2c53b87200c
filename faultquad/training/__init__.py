"""Training infrastructure: typed configs <-> CLI, run directories, checkpoints, devices."""

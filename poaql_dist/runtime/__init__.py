"""Runtime: checkpoints, metrics, the driver loop, and (in one module) the Ray wrappers."""

"""A training run: its directory, metrics, checkpoints, resume state and plots."""

"""Reproducing the paper's experiments: many seeded learner runs, aggregated into figures.

`python -m mixcvar_ros.experiments <domain> --methods mix cvar_pg reinforce --seeds 10`; see
docs/results.md for what it produced on this machine.
"""

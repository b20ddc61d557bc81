# The maze of Sec. 3.3 / appendix A.2 (layout reconstructed: see docs/environments.md).
# Select with `-p experiment:=maze` or `--ros-args --params-file <this file>`.
/**:
  ros__parameters:
    experiment: maze
    env: mixcvar/RiskyMaze-v0
    seed: 0
    alpha: 0.1            # CVaR level (appendix)
    batch_size: 50        # N episodes per update (appendix)
    gamma: 0.999          # (appendix)
    run_dir: ""
learner:
  ros__parameters:
    algorithm: mix
    optimizer: sgd        # the appendix uses plain SGD in the maze
    lr: 0.01              # MIX / CVaR-PG / REINFORCE policy learning rate (appendix)
    value_lr: 0.1         # REINFORCE baseline: 10x the policy rate (appendix)
    max_updates: 600       # ~30k episodes: MIX passes a 0.9 long-path rate (docs/algorithms.md)
    neutral_source: maze_precomputed
    neutral_temperature: 0.1   # the paper leaves it open ("small entropy"): see docs
    checkpoint_every: 50

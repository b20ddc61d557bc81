# LunarLander with noise on right-side landings (appendix A.3).
/**:
  ros__parameters:
    experiment: lunar_lander
    env: mixcvar/RiskyLunarLander-v0
    seed: 0
    alpha: 0.1
    batch_size: 30
    gamma: 0.999
    run_dir: ""
learner:
  ros__parameters:
    algorithm: mix
    optimizer: adam
    lr: 0.0007            # pi_adj and w (appendix)
    value_lr: 0.007       # REINFORCE baseline: 10x
    hidden_sizes: [128, 128]
    max_updates: 1000
    neutral_source: iql
    checkpoint_every: 50
    # Off-policy baselines (algorithm:=sac | drl_mkv | drl_lim), appendix values; the
    # rest (replay, batch, targets, exploration) are documented in docs/algorithms.md.
    drl_mkv_lr: 7.0e-4
    drl_lim_lr: 1.0e-4
    n_quantiles: 80
iql:
  ros__parameters:
    iql_every: 50         # C (appendix)
    iql_lr: 0.0001
    iql_expectile: 0.8    # eta
    iql_beta: 1.0
    iql_transitions: 200000
    iql_batch_size: 256

# ant with noise at X < -3 and a distance-from-origin reward (appendix A.6).
/**:
  ros__parameters:
    experiment: ant
    env: mixcvar/RiskyAnt-v0
    seed: 0
    alpha: 0.2
    batch_size: 15
    gamma: 0.99
    run_dir: ""
learner:
  ros__parameters:
    algorithm: mix
    optimizer: adam
    lr: 0.0003
    value_lr: 0.003
    hidden_sizes: [256, 256]
    max_updates: 1000
    neutral_source: iql
    checkpoint_every: 50
    # Off-policy baselines (algorithm:=sac | drl_mkv | drl_lim), appendix values; the
    # rest (replay, batch, targets, exploration) are documented in docs/algorithms.md.
    sac_lr: 3.0e-4
    drl_mkv_lr: 7.0e-5
    drl_lim_lr: 7.0e-5
    n_quantiles: 80
iql:
  ros__parameters:
    iql_every: 30
    iql_lr: 0.0003        # the same as the policy rate (appendix)
    iql_expectile: 0.8
    iql_beta: 2.0
    iql_transitions: 200000
    iql_batch_size: 256

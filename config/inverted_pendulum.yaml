# InvertedPendulum with noise at cart X > 0.04 (appendix A.4).
/**:
  ros__parameters:
    experiment: inverted_pendulum
    env: mixcvar/RiskyInvertedPendulum-v0
    seed: 0
    alpha: 0.2
    batch_size: 30
    gamma: 0.999
    run_dir: ""
learner:
  ros__parameters:
    algorithm: mix
    optimizer: adam
    lr: 0.0003
    value_lr: 0.003
    hidden_sizes: [128, 128]
    max_updates: 600       # 18k episodes: MIX balances (return 300) by ~13k (docs/results.md)
    neutral_source: iql
    checkpoint_every: 50
    # Off-policy baselines (algorithm:=sac | drl_mkv | drl_lim), appendix values; the
    # rest (replay, batch, targets, exploration) are documented in docs/algorithms.md.
    drl_mkv_lr: 7.0e-4
    drl_lim_lr: 1.0e-3
    n_quantiles: 80
iql:
  ros__parameters:
    iql_every: 50
    iql_lr: 0.0001
    iql_expectile: 0.9
    iql_beta: 2.0
    iql_transitions: 100000   # the appendix samples 1e5 here
    iql_batch_size: 256

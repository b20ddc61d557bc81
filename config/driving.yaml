# CeSoR's Driving Game (Greenberg et al. 2022), the paper's appendix "Driving Game".
/**:
  ros__parameters:
    experiment: driving
    env: mixcvar/DrivingGame-v0
    seed: 0
    alpha: 0.05
    batch_size: 80         # N
    gamma: 1.0             # CeSoR scores the undiscounted return
    run_dir: ""
learner:
  ros__parameters:
    algorithm: mix
    optimizer: adam
    lr: 0.01               # CVaR-PG, CeSoR, pi_adj and w (appendix)
    value_lr: 0.1          # REINFORCE baseline: 10x
    hidden_sizes: [32, 32]
    activation: tanh
    max_updates: 500       # not in the paper; docs/results.md "Driving Game" gives the reason
    neutral_source: iql
    checkpoint_every: 50
    # SoR and CeSoR's sampler (methods cesor, mix_sor, mix_cesor set them); CeSoR's code values.
    risk_schedule: none
    soft_risk_start: 1.0
    soft_risk_fraction: 0.8
    episode_sampler: original
    ce_reference_fraction: 0.2
    ce_alpha: 0.2
    ce_w_clip: 5.0
iql:
  ros__parameters:
    iql_every: 50          # C
    iql_lr: 0.005
    iql_expectile: 0.8     # eta
    iql_beta: 2.0
    iql_transitions: 20000
    iql_batch_size: 256

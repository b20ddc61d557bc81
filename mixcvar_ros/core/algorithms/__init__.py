"""The algorithms: risk measures, CVaR-PG, IQL, DQN, SAC, the quantile critics, CeSoR."""

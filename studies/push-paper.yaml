# FetchPushDense at the paper's scale (Section 4, Appendix A): for GPU machines, days on a CPU.
#
#   autorl optimize studies/push-paper.yaml --storage postgresql://... # and `autorl worker` elsewhere
#
# Data: SB3 DDPG+HER expert/medium-expert (Section 4.2), 300000 episodes as in Table 1;
# K = 2000 clusters (Appendix C); α = 0.5; the paper's (δ, W) settings with P = 2; 500k policy
# steps per trial (the coupled baseline's 1M total minus its 50% warm-up).
name: push-paper
task: FetchPushDense
seed: 0

dataset:
  path: studies/data/push-paper.h5
  collect: {behaviour: ddpg-her, episodes: 300000, seed: 0}

distill: {k: 2000, w_tq: 1.0, w_saco: 1.0, tau: 0.05, min_length: 2}

latent:
  delta: {type: categorical, choices: [0.03, 0.06, 0.10]}
  window: {type: categorical, choices: [5000, 10000, 15000]}
  patience: 2
  alpha: 0.5
  max_steps: 1000000

policy:
  actor_learning_rate: {type: float, low: 1.0e-5, high: 1.0e-3, log: true}
  critic_learning_rate: {type: float, low: 1.0e-4, high: 3.0e-3, log: true}
  batch_size: {type: categorical, choices: [100, 256, 512]}
  lam: {type: float, low: 0.5, high: 1.0}
  tau: {type: float, low: 0.001, high: 0.02, log: true}
  gamma: {type: categorical, choices: [0.95, 0.98, 0.99]}

budget: {preset: paper}

sampler: {name: TPESampler, kwargs: {n_startup_trials: 10, multivariate: true}}
pruner: {name: HyperbandPruner, kwargs: {min_resource: 50000, max_resource: 500000, reduction_factor: 3}}

storage:
  url: sqlite:///studies/push-paper.db
  artifacts: studies/artifacts
  heartbeat_interval: 60
  grace_period: 300

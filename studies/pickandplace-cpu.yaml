# FetchPickAndPlaceDense at a `cpu` budget: hours on a laptop (2 cores), not minutes.
#
#   autorl optimize studies/pickandplace-cpu.yaml --workers 2
#
# Data: 2,000 scripted episodes (NOT the paper's DDPG+HER protocol; for that see
# studies/pickandplace-paper.yaml). The latent windows are scaled from the paper's 5k–15k to the
# smaller budget (W = 1k–3k), keeping the paper's (δ, W) pairing as the search space.
name: pickandplace-cpu
task: FetchPickAndPlaceDense
seed: 0

dataset:
  path: studies/data/pickandplace-cpu.h5
  collect: {behaviour: scripted, episodes: 2000, seed: 0}

distill: {k: 2000, w_tq: 1.0, w_saco: 1.0, tau: 0.05, min_length: 2}

latent:
  delta: {type: categorical, choices: [0.03, 0.06, 0.10]}
  window: {type: categorical, choices: [1000, 2000, 3000]}
  patience: 2
  alpha: 0.5
  max_steps: 50000

policy:
  actor_learning_rate: {type: float, low: 1.0e-5, high: 1.0e-3, log: true}
  critic_learning_rate: {type: float, low: 1.0e-4, high: 3.0e-3, log: true}
  batch_size: {type: categorical, choices: [100, 256]}
  lam: {type: float, low: 0.5, high: 1.0}
  tau: {type: float, low: 0.001, high: 0.02, log: true}

budget: {preset: cpu}

sampler: {name: TPESampler, kwargs: {n_startup_trials: 8, multivariate: true}}
pruner: {name: MedianPruner, kwargs: {n_startup_trials: 5, n_warmup_steps: 4000}}

storage:
  url: sqlite:///studies/pickandplace-cpu.db
  artifacts: studies/artifacts

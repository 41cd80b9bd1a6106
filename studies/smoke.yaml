# autorl smoke study: the old quickstart, kept for CI. It runs in about a minute and does NOT learn
# (scripted data, 600 policy steps: best held-out success ~0.1, a random policy gets 0.17). For a study
# that learns, run studies/quickstart.yaml.
#
#   autorl optimize studies/smoke.yaml
#
# It collects its own dataset (scripted controllers: NOT the paper's DDPG+HER protocol),
# trains two latent spaces (δ = 3% and 10%) once each, and reuses them frozen across 8
# policy/critic trials, pruning on evaluation reward. The study database, the dataset and the
# CVAE artifacts land next to this file (studies/smoke.db, studies/data/, studies/artifacts/).
name: smoke
task: FetchReachDense
seed: 0

dataset:
  path: studies/data/smoke-reach.h5   # relative paths resolve against the current directory
  collect: {behaviour: scripted, episodes: 300, seed: 0}

distill: {k: 200, w_tq: 1.0, w_saco: 1.0, tau: 0.05, min_length: 2}

latent:
  delta: {type: categorical, choices: [0.03, 0.10]}   # two latent keys, each trained once
  window: 200          # W scaled down from the paper's 5k–15k for a smoke budget
  patience: 2
  alpha: 0.5
  max_steps: 3000

policy:                # the policy/critic search space (PolicyConfig field names)
  actor_learning_rate: {type: float, low: 1.0e-5, high: 1.0e-3, log: true}
  critic_learning_rate: {type: float, low: 1.0e-4, high: 3.0e-3, log: true}
  lam: {type: float, low: 0.5, high: 1.0}

budget: {preset: smoke, policy_steps: 600, eval_every: 200, eval_seeds: 2, eval_episodes: 5, n_trials: 8}

sampler: {name: TPESampler, kwargs: {n_startup_trials: 4}}
pruner: {name: MedianPruner, kwargs: {n_startup_trials: 2, n_warmup_steps: 0}}

storage:
  url: sqlite:///studies/smoke.db
  artifacts: studies/artifacts

# FetchReachDense from noisier episodes: a candidate second task of the head-to-head (issue 22),
# measured and NOT chosen: trials saturate here as on DDPG+HER Reach data.
#
#   autorl optimize studies/reach-scripted.yaml
#
# The data are 2,000 scripted episodes (NOT the paper's DDPG+HER protocol): half from a controller
# with little noise, half from one with Gaussian noise 0.3 and 10% random actions; collecting them
# takes seconds. The space is the quickstart's plus α ∈ {0.5, 1.0} (as studies/hopper.yaml).
# Measured on 2026-12-24 (one core of a 2-core AMD EPYC with AVX-512-BF16, autorl in bf16):
# - this study (16 trials, batch 8, 76 s of training): tuning values -1.92 … -3.24 (10 complete,
#   6 pruned), the top 3 held out at -1.99 / -2.16 / -2.04 with success 1.00 / 0.99 / 1.00;
# - stock PLAS searched over the CVAE lr {1e-4, 1e-3} and warm-up [0.2, 0.6] (benchmarks/search.py,
#   `coupled-tuned`, 5 minutes, cut short at 22 trials): the trials of its last minutes reached
#   -2.39 … -2.71 at 2,000 steps with success 0.8–1.0 (a few sat at success 0 at step 500).
# So hyperparameters decide little on this data either; the head-to-head's second task is
# studies/inverted-double-pendulum.yaml (dashboards/results/search-InvertedDoublePendulum/).
name: reach-scripted
task: FetchReachDense
seed: 0

dataset:
  path: studies/data/reach-scripted.h5
  collect: {behaviour: scripted, episodes: 2000, seed: 0}

distill: {k: 200, w_tq: 1.0, w_saco: 1.0, tau: 0.05, min_length: 2}

latent:
  delta: {type: categorical, choices: [0.03, 0.10]}
  window: 1000
  patience: 2
  alpha: {type: categorical, choices: [0.5, 1.0]}
  learning_rate: 1.0e-3
  max_steps: 10000

policy:
  actor_learning_rate: {type: float, low: 1.0e-5, high: 1.0e-3, log: true}
  critic_learning_rate: {type: float, low: 1.0e-4, high: 3.0e-3, log: true}
  lam: {type: float, low: 0.5, high: 1.0}

budget: {policy_steps: 2000, eval_every: 500, eval_seeds: 5, eval_episodes: 2, n_trials: 16, batch: 8}

evaluation: {test_top_k: 3}

sampler: {name: TPESampler, kwargs: {n_startup_trials: 8}}
pruner: {name: MedianPruner, kwargs: {n_startup_trials: 4, n_warmup_steps: 0}}

storage:
  url: sqlite:///studies/reach-scripted.db
  artifacts: studies/artifacts

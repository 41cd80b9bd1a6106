# FetchReachDense from noisier episodes: the in-between task of the head-to-head (issue 22).
#
#   autorl optimize studies/reach-scripted.yaml
#   python benchmarks/search.py --spec studies/reach-scripted.yaml ...   (dashboards/results/search-FetchReachDense-scripted/)
#
# Why this task: on the paper's DDPG+HER Reach data every trial solves the task (the quickstart:
# 16 of 16 trials at 1.00 success), and on FetchPushDense at a budget that fits here every arm
# stays at random level, so neither can show search efficiency. Here the data are 2,000 scripted
# episodes (NOT the paper's DDPG+HER protocol): half from a controller with little noise, half
# from one with Gaussian noise 0.3 and 10% random actions. Collecting them takes seconds, so a
# fresh checkout needs no agents and no committed file. On these data the outcome depends on
# the CVAE and on what it was trained on (`autorl reproduce studies/reproduce-reach.yaml`:
# -1.66 … -5.51 reward, 0.30–0.94 success across latent settings), and the space below searches
# α ∈ {0.5, 1.0} as studies/hopper.yaml does. The measured spread of trial outcomes is in the
# results README.
#
# Everything else is the quickstart's: two latent keys per α, W = 1,000, P = 2, CVAE lr 1e-3,
# 2,000 policy steps per trial, evaluations every 500, batches of 8.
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

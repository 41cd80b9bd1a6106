# autorl on InvertedDoublePendulum-v5 (gymnasium[mujoco]): the second task of the head-to-head
# (issue 22; dashboards/results/search-InvertedDoublePendulum/).
#
#   autorl optimize studies/inverted-double-pendulum.yaml
#
# Why this task: the head-to-head needs tasks where tuning matters. On the paper's DDPG+HER
# FetchReach data every trial solves the task (the quickstart: 16 of 16 at 1.00 success), and so it
# does on scripted Reach data (a 16-trial study of studies/reach-scripted.yaml: tuning values
# -1.92 … -3.24, held-out success 1.00); on FetchPushDense every arm stays at random level at any
# budget that fits here. On this task a policy either balances the pendulum for the whole episode
# (return ~9,350) or drops it within tens of steps (~50–500), so trials spread over the whole range.
#
# The data is collected here by an SB3 SAC agent that autorl trains first (behaviour: sac), as for
# studies/hopper.yaml: 200 episodes, half from its best-evaluated checkpoint ("expert") and half
# from the checkpoint nearest 30% of its training ("medium"), each acting deterministically plus
# N(0, 0.1²) noise. The file is committed with its fingerprint (a fresh checkout trains nothing;
# to collect anew, delete the file and the fingerprint line; SAC training took about 6 minutes on
# one core of a 2-core AMD EPYC with AVX-512-BF16). Hopper's protocol otherwise, at the quickstart's
# per-trial budget (2,000 policy steps, an evaluation every 500): the space searches α ∈ {0.5, 1.0}.
name: inverted-double-pendulum
task: InvertedDoublePendulum-v5
seed: 0

dataset:
  path: studies/datasets/inverted-double-pendulum-sac.h5
  fingerprint: 317a398530f826e601ef278577832a04fe8dffa357b0283d37c8e4689a597241
  collect: {behaviour: sac, episodes: 200, timesteps: 50000, seed: 0}

distill: {k: 200, w_tq: 1.0, w_saco: 1.0, min_length: 2}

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

evaluation: {test_top_k: 3, test_episodes: 5}

sampler: {name: TPESampler, kwargs: {n_startup_trials: 8}}
pruner: {name: MedianPruner, kwargs: {n_startup_trials: 4, n_warmup_steps: 0}}

storage:
  url: sqlite:///studies/inverted-double-pendulum.db
  artifacts: studies/artifacts

# autorl quickstart: a study on FetchReachDense that learns, in minutes on a 2-core laptop.
#
#   autorl optimize studies/quickstart.yaml
#
# It collects its own dataset (the paper's protocol: DDPG+HER expert + medium-expert; the two
# agents are committed in studies/agents/FetchReachDense-ddpg/, 4.2 MB, trimmed by
# `autorl trim-agents` from a run of these settings that took 86 s; drop `agents:` to train
# them afresh beside the dataset), trains two latent spaces (δ = 3% and 10%) once each with the
# plateau rule, reuses them frozen across 16 policy/critic trials trained 8 at a time, prunes on
# evaluation reward, and re-tests the 3 best trials on held-out seeds 100–109. The study database,
# the dataset and the CVAE artifacts land under studies/ (quickstart.db, data/, artifacts/).
#
# Why these settings (measured on this 2-core machine, issue 14; benchmarks/search.py and
# dashboards/results/search-FetchReachDense/):
# - The latent space decides whether PLAS can learn, more than the policy budget does. On
#   DDPG+HER Reach data, default PLAS reached 0.35–0.45 success on a CVAE of 1,500 steps
#   (recon. loss 0.070) and 0.95–1.0 on one of 10,000 (0.013). At the imitator learning rate
#   1e-3 instead of d3rlpy's 1e-4 the CVAE gets there in 2,000 steps (0.013, 1.0 success), so
#   the plateau rule (W = 1,000) stops it trained, in ~10–20 s.
# - So does distillation: the same CVAE trained on D_full instead of D′ (top 50% of episodes)
#   left PLAS at 0.55 success, and stock (coupled) PLAS at 0.50; tuned head to head for 15 min,
#   autorl's best trial reached 0.99 held-out success, the coupled search's 0.49.
# - Scripted data is no substitute: its noisy medium-expert half leaves the CVAE at a recon.
#   loss of ~0.085 however long it trains, and PLAS at 0.15–0.6 success.
# - With a trained decoder a good policy appears within the first 1,000 policy steps, so
#   2,000 steps per trial with an evaluation every 500 are enough, the pruner acts from the
#   first evaluation, and batching 8 trials per worker is the throughput lever.
name: quickstart
task: FetchReachDense
seed: 0

dataset:
  path: studies/data/quickstart-reach-ddpg.h5   # relative paths resolve against the current directory
  collect: {behaviour: ddpg-her, episodes: 1000, seed: 0, agents: studies/agents/FetchReachDense-ddpg}

distill: {k: 200, w_tq: 1.0, w_saco: 1.0, tau: 0.05, min_length: 2}

latent:
  delta: {type: categorical, choices: [0.03, 0.10]}   # two latent keys, each trained once
  window: 1000         # W scaled down from the paper's 5k–15k: this CVAE converges in ~2k steps
  patience: 2
  alpha: 0.5
  learning_rate: 1.0e-3
  max_steps: 10000

policy:                # the policy/critic search space (PolicyConfig field names)
  actor_learning_rate: {type: float, low: 1.0e-5, high: 1.0e-3, log: true}
  critic_learning_rate: {type: float, low: 1.0e-4, high: 3.0e-3, log: true}
  lam: {type: float, low: 0.5, high: 1.0}

budget: {policy_steps: 2000, eval_every: 500, eval_seeds: 5, eval_episodes: 2, n_trials: 16, batch: 8}

evaluation: {test_top_k: 3}   # held-out seeds 100–109 × 10 episodes (the defaults)

sampler: {name: TPESampler, kwargs: {n_startup_trials: 8}}
pruner: {name: MedianPruner, kwargs: {n_startup_trials: 4, n_warmup_steps: 0}}

storage:
  url: sqlite:///studies/quickstart.db
  artifacts: studies/artifacts

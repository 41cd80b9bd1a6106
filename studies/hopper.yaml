# autorl on a MuJoCo locomotion task: Hopper-v5 (gymnasium[mujoco]), not a Fetch task.
#
#   autorl optimize studies/hopper.yaml
#
# The data is collected here by an SB3 SAC agent that autorl trains first (behaviour: sac;
# resumable, in studies/data/hopper-sac-agents/): 200 episodes, half from its best-evaluated
# checkpoint ("expert") and half from the checkpoint nearest 30% of its training ("medium"), each acting
# deterministically plus N(0, 0.1²) noise. Episodes end as Hopper says: terminated when it falls
# (terminal), truncated at 1,000 steps (timeout). Hopper has no goal, so Algorithm 1's success
# term is off: D′ is ranked by trajectory quality and state-action coverage alone.
#
# Measured here (2-core CPU, SAC on one core beside other work, ~77 env+gradient steps/s):
# 200,000 SAC timesteps took 2,555 s (43 min) of training; deterministic evaluation returns
# (5 episodes) by checkpoint: 60k: 419 (the medium), 100k: 585, 160k: 1,103, 170k: 2,103,
# 190k: 3,252 (the best: the expert), 200k: 2,071. Collecting the 200 episodes then took 21 s:
# 49,806 transitions; with the N(0, 0.1²) collection noise the expert's episodes return
# 1,181 ± 215 (350 steps on average, all end by falling) and the medium's 415 ± 4 (148 steps).
# A uniform-random policy returns 17 ± 13 (20 episodes). So this is a medium + medium-expert mix, not
# D4RL's 1M-step expert. The same search space, 16 trials × 5,000 policy steps (benchmarks/ope.py,
# pruning off, 19.7 min on one core): held-out returns 402 … 3,102, the best above the data's best
# episode (2,403); see dashboards/results/ope-Hopper/.
name: hopper
task: Hopper-v5
seed: 0

dataset:
  # committed (8.6 MB, issue 26): a fresh checkout trains no SAC agent (to collect anew: delete the file and the fingerprint line). It was
  # collected on 2026-12-22 on a slower machine than the figures above, with these settings (SAC 200k timesteps,
  # 2 h 10 min at 19-32 steps/s): 200 episodes (100 expert, 100 medium), 119,237 transitions, returns
  # 572 ... 3,395 (mean 1,953). The same seed gave other checkpoints than the run described above.
  path: studies/datasets/hopper-sac.h5
  fingerprint: a933f2e39c56b59d97749b71a0d61aa4bdaa3c39a0b5e023d58c163daf9b2e12
  collect: {behaviour: sac, episodes: 200, timesteps: 200000, seed: 0}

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

budget: {policy_steps: 5000, eval_every: 1000, eval_seeds: 5, eval_episodes: 2, n_trials: 16, batch: 8}

evaluation: {test_top_k: 3, test_episodes: 5}

sampler: {name: TPESampler, kwargs: {n_startup_trials: 8}}
pruner: {name: MedianPruner, kwargs: {n_startup_trials: 4, n_warmup_steps: 1000}}

storage:
  url: sqlite:///studies/hopper.db
  artifacts: studies/artifacts

# FetchPickAndPlaceDense: the paper's five configurations (Section 4.3) at three budgets.
#
#   autorl reproduce studies/reproduce-pickandplace.yaml --scale smoke                              # CI, ~1-2 min
#   autorl reproduce studies/reproduce-pickandplace.yaml --scale cpu --train-seeds 3 --workers 2    # a laptop
#   autorl reproduce studies/reproduce-pickandplace.yaml --scale paper                              # GPUs, days
#
# Configurations: baseline (coupled PLAS, warm-up = warmup_fraction * T on D_full), fixed (CVAE on
# D' for exactly the baseline's warm-up, frozen), and one adaptive run per (delta, window) below,
# capped at cvae_max_steps (default: the baseline's warm-up). Every configuration trains the
# policy for T - warm-up steps on D_full and is evaluated on the same env seeds.
# Below the paper's budget the windows are multiplied by window_scale (results record the W used);
# k_scale multiplies Algorithm 1's K and the K sweep's Ks (Figure 5) to fit the smaller dataset.
#
# DDPG+HER agents on the paper's protocol (issue 26), tries so far, each on one core:
# - 2026-12-22, Push's settings (studies/reproduce-push-ddpg.yaml: sparse training reward, normalised
#   observations, random_eps 0.3, action_l2 1.0, Gaussian noise 0.2, gamma 0.98, tau 0.002, batch 512,
#   lr 1e-3, 3 x 256; resume_every 100k): stopped by hand at 96,656 timesteps after 1,928 s (50
#   timesteps/s on a machine ~2x slower than the one Push was trained on, 107/s there), success 0.05 at
#   every evaluation (20k ... 80k; the 5% of episodes that start solved), 0.00 at the stop. Push sat at
#   0.05 as long before it learned (0.95 at 480k), so this says nothing yet; at 50 timesteps/s the 1M
#   timesteps PickAndPlace likely needs are 5.5 h, longer than a session, and a run's resume point (its
#   replay buffer, hundreds of MB) does not outlive the session that wrote it.
reproduce:
  name: pickandplace
  task: FetchPickAndPlaceDense
  seed: 0
  alpha: 0.5            # D' = top 50% of episodes by TQ-SACo (Section 4.3, Stage 1)
  warmup_fraction: 0.5  # baseline warm-up: 50% of the total steps (Appendix A.3)
  patience: 2           # P (Section 4.3)
  adaptive:             # (delta, W) at the paper's scale; the first is the conservative one (Appendix B)
    - {delta: 0.03, window: 5000}
    - {delta: 0.06, window: 10000}
    - {delta: 0.10, window: 15000}
  distill: {k: 2000, w_tq: 1.0, w_saco: 1.0, tau: 0.05, min_length: 2}
  k_sweep: {ks: [500, 1000, 2000, 4000, 5000], n_neighbors: 50, grid_size: 50, max_points: 20000}
  cvae: {learning_rate: 1.0e-4, beta: 0.5, hidden_units: [256, 256]}  # d3rlpy's PLAS defaults
  policy: {}           # d3rlpy's PLAS defaults (Appendix A.3)
  storage: {url: "sqlite:///studies/reproduce.db", artifacts: studies/artifacts}
  output: dashboards/results
  scales:
    smoke:                # CI: T = 600, W = 20 / 40 / 60, 2 x 5 evaluation
      total_steps: 600
      window_scale: 0.004
      k_scale: 0.02       # K = 40; sweep Ks 10 / 20 / 40 / 80 / 100
      eval: {n_seeds: 2, n_episodes: 5}
      dataset: {collect: {behaviour: scripted, episodes: 150, seed: 0}}
    cpu:                  # a laptop: T = 20k, W = 500 / 1000 / 1500, 10 x 10 evaluation
      total_steps: 20000
      window_scale: 0.1
      eval: {n_seeds: 10, n_episodes: 10}
      dataset: {collect: {behaviour: scripted, episodes: 2000, seed: 0}}
    paper:                # the paper's protocol: 1M steps, W unscaled, DDPG+HER data of Table 1's size
      total_steps: 1000000
      window_scale: 1.0
      eval: {n_seeds: 10, n_episodes: 10}
      dataset: {collect: {behaviour: ddpg-her, episodes: 300000, seed: 0}}

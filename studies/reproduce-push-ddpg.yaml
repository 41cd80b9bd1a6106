# FetchPushDense on the paper's data protocol (Section 4.2): DDPG+HER expert (> 90% evaluated
# success) + medium-expert (the checkpoint at 60-70% of the expert's training time), 50/50.
#
#   autorl reproduce studies/reproduce-push-ddpg.yaml --scale cpu --train-seeds 5 --workers 2
#   autorl reproduce studies/reproduce-push-ddpg.yaml --scale cpu --train-seeds 5 --window-scale proportional
#
# Results go to dashboards/results/FetchPushDense-cpu-ddpg/ (the second command: ...-ddpg-proportional/),
# (scripted data: studies/reproduce-push.yaml; no cpu result of it is committed).
# W rules: window_scale 0.1 (W = 500 / 1,000 / 1,500 at T = 20k) or `proportional`, which keeps the
# paper's W / T (5k-15k of 1M: W = 100 / 200 / 300 at T = 20k). Why 0.1: "W scaling" in
# dashboards/results/FetchReachDense-cpu-ddpg/COMPARISON.md (proportional windows stop the CVAE 2-7x too early).
reproduce:
  name: push-ddpg
  task: FetchPushDense
  results: "{task}-{scale}-ddpg"
  seed: 0
  alpha: 0.5
  warmup_fraction: 0.5
  patience: 2
  adaptive:
    - {delta: 0.03, window: 5000}
    - {delta: 0.06, window: 10000}
    - {delta: 0.10, window: 15000}
  distill: {k: 2000, w_tq: 1.0, w_saco: 1.0, tau: 0.05, min_length: 2}
  k_sweep: {ks: [500, 1000, 2000, 4000, 5000], n_neighbors: 50, grid_size: 50, max_points: 20000}
  cvae: {learning_rate: 1.0e-4, beta: 0.5, hidden_units: [256, 256]}  # d3rlpy's PLAS defaults
  policy: {}
  storage: {url: "sqlite:///studies/reproduce.db", artifacts: studies/artifacts}
  output: dashboards/results
  scales:
    cpu:                  # T = 20k; 2,000 DDPG+HER episodes
      total_steps: 20000
      window_scale: 0.1
      eval: {n_seeds: 10, n_episodes: 10}
      dataset:
        collect:
          behaviour: ddpg-her
          episodes: 2000
          seed: 0
          # The two agents below are committed (4.5 MB, `autorl trim-agents`), so collecting the
          # 2,000 episodes trains nothing. They were retrained with these settings on 2026-12-22:
          # expert 0.95 success at 480k timesteps, as before; medium-expert 310k, 65% of the
          # time, 0.50. That took 107 min on a loaded core. Drop `agents:` to train them afresh.
          agents: studies/agents/FetchPushDense-ddpg
          # The paper's agent settings stay at 0.05 success through 980k timesteps here (the
          # 5% of episodes whose block starts on the goal); so did OpenAI's DDPG+HER settings
          # (Plappert et al. 2018: sparse reward, normalised observations, 30% random actions,
          # Gaussian noise 0.2, action L2 penalty 1.0, gamma 0.98, lr 1e-3, 3 x 256 layers) with
          # SB3's per-gradient-step tau = 0.05 (through 420k) or 0.002 (through 560k) at batch 256.
          # What learns here: those settings with tau 0.002 and batch 512 (expert: 0.95 success
          # after 480k timesteps, 75 min on one core; medium-expert: 320k, 66%, 0.65). OpenAI applies polyak
          # 0.95 once per 40 gradient steps (tau 0.002 matches it per transition), and averages its
          # 256-batches over 19 MPI workers (a single-process batch of 256 does not learn Push;
          # TianhongDai/hindsight-experience-replay#19).
          ddpg_her:
            train_reward: sparse
            normalize_observations: true
            random_eps: 0.3
            action_l2: 1.0
            action_noise: normal
            noise_sigma: 0.2
            gamma: 0.98
            tau: 0.002
            batch_size: 512
            learning_rate: 1.0e-3
            net_arch: [256, 256, 256]

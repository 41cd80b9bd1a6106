# FetchReachDense on the paper's data protocol (Section 4.2): DDPG+HER expert (> 90% evaluated
# success) + medium-expert (the checkpoint at 60-70% of the expert's training time), 50/50.
#
#   autorl reproduce studies/reproduce-reach-ddpg.yaml --scale cpu --train-seeds 5 --workers 2
#   autorl reproduce studies/reproduce-reach-ddpg.yaml --scale cpu --train-seeds 5 --window-scale proportional
#
# Results go to dashboards/results/FetchReachDense-cpu-ddpg/ (the second command: ...-ddpg-proportional/),
# beside FetchReachDense-cpu/ (the same protocol on scripted data, studies/reproduce-reach.yaml).
# W rules: window_scale 0.1 (W = 500 / 1,000 / 1,500 at T = 20k) or `proportional`, which keeps the
# paper's W / T (5k-15k of 1M: W = 100 / 200 / 300 at T = 20k). Why 0.1: "W scaling" in
# dashboards/results/FetchReachDense-cpu-ddpg/COMPARISON.md (proportional windows stop the CVAE 2-7x too early).
reproduce:
  name: reach-ddpg
  task: FetchReachDense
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
    cpu:                  # T = 20k; 2,000 DDPG+HER episodes (expert: ~70 s of training here)
      total_steps: 20000
      window_scale: 0.1
      eval: {n_seeds: 10, n_episodes: 10}
      dataset: {collect: {behaviour: ddpg-her, episodes: 2000, seed: 0}}

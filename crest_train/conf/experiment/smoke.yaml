# @package _global_
# Same code path as dart_recovery on a tiny budget (< 3 min on 2 CPU cores).
name: smoke
stages: 1
demos:
  n_train: 6
  n_audit: 2
policy:
  bc_steps: 200
audit:
  phases: [0.5, 0.75]
  sigmas: [0.03]
  n_seeds: 1
  buffer_steps: 20
  official_starts: 4
  n_envs: 4
algo:
  n_episodes: 6
  finetune_steps: 100

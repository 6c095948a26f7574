# @package _global_
# Every intervention and its initial-state twin, branched from the same base checkpoints and
# audited on the same matched states of the default suite; report.md ranks them by AUC gain
# among the stages that hold the clean rate. Budgets are shared: every expert-labelling arm
# spends algo.label_budget labels per task (bc, dart, dagger), filtered_bc keeps at most that
# many of the policy's own frames, residual_rl collects its rl_frames env steps per task;
# every BC-type arm fine-tunes algo.finetune_steps gradient steps. With train_seeds: 3 every arm
# is trained three times; the report's 'Arms over training seeds' gives the seed-level gains.
defaults:
  - override /task: suite_default
  - override /audit: thin
name: compare_interventions
stages: 1
train_seeds: 3  # each arm trained from the same base once per seed (issue 18)
arms:
  - {algo: bc}
  - {algo: dart}
  - {algo: dart, resets: initial_states}
  - {algo: dagger}
  - {algo: dagger, resets: initial_states}
  - {algo: filtered_bc}
  - {algo: filtered_bc, resets: initial_states}
  - {algo: residual_rl, overrides: {rl_frames: 3000}}
  - {algo: residual_rl, resets: initial_states, overrides: {rl_frames: 3000}}
demos:
  n_train: 40
  n_audit: 8
audit:
  phases: [0.5, 0.75]
  sigmas: [0.01, 0.03]  # rad
  n_seeds: 2
  official_starts: 10
algo:
  n_episodes: 100
  label_budget: 3000
  finetune_steps: 1000

# @package _global_
# Which CREST-reset design beats its initial-state twin (issue 18). DART from CREST resets, from
# CREST resets mixed half-and-half with initial states, from late-phase CREST resets only, with
# reset sigmas cut to the audit's small range, drawn toward the base audit's fragile (task,
# phase) cells (algo.fragility_weighted), and the twin (DART from the demos' initial states,
# which the four variants share as theirs): each trained from the same base once per training
# seed and audited on the same matched states and noise seeds. Same label budget
# (algo.label_budget) and gradient budget (algo.finetune_steps) per arm. 20 audit demos x 3
# phases = 60 states per task: enough for the one-sided clean bound to reach 0.05.
defaults:
  - override /audit: thin
name: compare_resets
stages: 1
train_seeds: 3
arms:
  - {algo: dart}
  - {algo: dart, resets: initial_states}
  - {algo: dart, resets: mixed, twin: dart_twin}
  - {algo: dart, name: dart_late, overrides: {reset_phases: [0.75]}, twin: dart_twin}
  - {algo: dart, name: dart_small, overrides: {reset_sigmas: [0.0, 0.01, 0.03]}, twin: dart_twin}
  - {algo: dart, name: dart_fragile, overrides: {fragility_weighted: true}, twin: dart_twin}
demos:
  n_train: 40
  n_audit: 20
audit:
  phases: [0.25, 0.5, 0.75]
  sigmas: [0.01, 0.03]  # rad
  n_seeds: 2
  official_starts: 20
algo:
  n_episodes: 100
  label_budget: 3000
  finetune_steps: 1000

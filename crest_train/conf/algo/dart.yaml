# DART from CREST resets: noisy expert from perturbed verified train states, clean labels.
defaults:
  - dart_schema
name: dart
n_episodes: 200
reset_family: robot_joint
reset_sigmas: [0.0, 0.01, 0.03, 0.1]  # rad, drawn uniformly per episode
action_noise: 0.1
buffer_steps: 40
finetune_steps: 2000

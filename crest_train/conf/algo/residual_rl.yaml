# Residual RL from CREST resets: PPO (torchrl) on a small residual over the frozen policy,
# sparse task-predicate reward, curriculum over the reset sigma (next level when success is high).
defaults:
  - residual_rl_schema
name: residual_rl
reset_family: robot_joint
reset_sigmas: [0.0, 0.01, 0.03, 0.1]  # rad, curriculum levels (smallest first)
buffer_steps: 40
rl_frames: 4000
rl_frames_per_batch: 400
ppo_epochs: 4
ppo_minibatch: 100
rl_lr: 3.0e-4
residual_scale: 0.2
curriculum_threshold: 0.8

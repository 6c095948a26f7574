# Filtered BC: the policy rolls out from perturbed verified train states (with exploration
# noise); episodes where the task predicate fires are added with the policy's own actions.
defaults:
  - filtered_bc_schema
name: filtered_bc
n_episodes: 200
reset_family: robot_joint
reset_sigmas: [0.0, 0.01, 0.03, 0.1]  # rad
action_noise: 0.1
buffer_steps: 40
finetune_steps: 2000

# @package _global_
# The default loop with images: agentview + wrist cameras on lift, a CPU-trainable vision
# policy (crest_mlp_vision: conv encoder + MLP, chunks of 8) that reads the proprio state and
# both images (not the object state), one DART stage from CREST resets with images, audited
# before and after. Reflections are off (about half of a render's cost on a CPU box; recorded
# in every row and beside every checkpoint). Budgets are cut to fit ~30 min on 2 CPU cores:
# fewer BC / fine-tune steps and DART episodes than the state default, 20 official starts,
# no full-horizon control; the audit's grid (phases, sigmas, seeds) is the default's.
defaults:
  - override /policy: crest_mlp_vision
name: dart_recovery_vision
stages: 1
task:
  cameras: [agentview, wrist]
  image_size: 64
  render:
    reflections: false
policy:
  bc_steps: 1500
audit:
  executor: process
  n_workers: 2
  official_starts: 20
  full_horizon: false
algo:
  n_episodes: 60
  finetune_steps: 1000

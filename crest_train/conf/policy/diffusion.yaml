# LeRobot Diffusion Policy on proprioception + object state: SMALL_DIFFUSION (crest_train.policies:
# a (64, 128, 256) 1-D conv U-Net, 16-step horizon of which 8 actions are executed, 10 DDPM
# inference steps), built offline. Needs the diffusers package: `uv sync --extra diffusion`
# (without it building the policy fails with one line naming it). Each action chunk costs 10
# U-Net passes, so rollouts are slower than crest_mlp's; bc_steps as crest_mlp's preset.
defaults:
  - policy_schema
type: diffusion
bc_steps: 3000
batch_size: 64

# LeRobot Diffusion Policy on images + proprioception: SMALL_DIFFUSION (crest_train.policies)
# with a resnet18 per camera from scratch (GroupNorm, spatial-softmax keypoints, random 56 px
# crops of 64 px images), pretrained_backbone_weights null: no download. Needs the diffusers
# package: `uv sync --extra diffusion`; without it building the policy fails with one line naming
# it. Slow on CPU: meant for a GPU. The state-only preset: policy=diffusion.
defaults:
  - policy_schema
type: diffusion
bc_steps: 3000
batch_size: 32
overrides:
  n_obs_steps: 2
  horizon: 16
  n_action_steps: 8
  vision_backbone: resnet18
  pretrained_backbone_weights: null
  use_group_norm: true
  crop_shape: [56, 56]
  crop_is_random: true
  spatial_softmax_num_keypoints: 32
  use_separate_rgb_encoder_per_camera: true

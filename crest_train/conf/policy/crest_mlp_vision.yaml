defaults:
  - policy_schema
type: crest_mlp
bc_steps: 3000
batch_size: 64
overrides:
  chunk_size: 8
  n_action_steps: 8
  image_channels: [16, 32, 32]
  image_strides: [2, 2, 1]
  image_group_norm_groups: 0
  image_pooling: spatial_softmax
  image_keypoints: 32
  image_feature_dim: 64
  image_random_shift: 4

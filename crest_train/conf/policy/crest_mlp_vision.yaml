# crest_mlp reading images: observation.state + every camera of the task (agentview and wrist at
# 64 px); no object state needed. Per camera: 3 conv layers (16, 32, 32 channels, stride 2
# each: 64 -> 8 px), the 8 x 8 x 32 map flattened into 64 features; then the (512, 512, 512) MLP
# head predicting chunks of 8 actions, all 8 executed. Measured with
# scripts/train_vision_check.py on 40 lift demos (1,396 frames), 50 clean starts (seeds 100000+):
# this preset 50/50 (the state default: 50/50), ~5 min of BC on one CPU thread of a shared
# 2-core box. Worse on the same data: a spatial softmax on 16 x 16 maps (37/50), and with a 4 px
# random shift too (24/50: the shift exceeds agentview's +-3 px range of cube positions).
defaults:
  - policy_schema
type: crest_mlp
bc_steps: 1500
batch_size: 64
overrides:
  chunk_size: 8
  n_action_steps: 8
  image_channels: [16, 32, 32]
  image_strides: [2, 2, 2]
  image_group_norm_groups: 0
  image_pooling: flatten
  image_feature_dim: 64
  image_random_shift: 0

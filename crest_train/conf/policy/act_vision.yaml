# LeRobot ACT on images + proprioception: ~12 M parameters, one resnet18 applied to each camera,
# trained from scratch (pretrained_backbone_weights null: no download). The settings of the
# 2026-12-18 image record (experiments/2026-12-18_image_policy_audit: lift 7/10 official starts
# after 1,200 steps); over SMALL_ACT (crest_train.policies): chunk 10 of which 5 are executed, no
# VAE. Images are normalised MEAN_STD with per-channel stats. Slow on CPU (~0.9 s per step at
# batch 16 with two 64 px cameras, ~18 min for 1,200 steps): meant for a GPU or a patient run.
defaults:
  - policy_schema
type: act
bc_steps: 1200
batch_size: 16
overrides:
  chunk_size: 10
  n_action_steps: 5
  use_vae: false
  vision_backbone: resnet18
  pretrained_backbone_weights: null
  optimizer_lr: 1.0e-4
  optimizer_lr_backbone: 1.0e-4

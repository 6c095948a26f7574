#!/bin/bash
# lerobot-train (LeRobot's own training CLI) of a small ACT image policy on CPU (1 thread).
# usage: experiments/2026-12-18_image_policy_audit/train_act.sh DATASET_ROOT OUTPUT_DIR STEPS
# (accelerate is lerobot[training]'s; uv --with installs it for this command only)
export HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 OMP_NUM_THREADS=1
cd "$(dirname "$0")/../.."
exec uv run --with accelerate lerobot-train --dataset.repo_id=crest_train/export --dataset.root=$1 \
  --policy.type=act --policy.device=cpu --policy.push_to_hub=false --policy.pretrained_backbone_weights=null \
  --policy.dim_model=128 --policy.n_heads=4 --policy.dim_feedforward=512 --policy.n_encoder_layers=2 \
  --policy.n_decoder_layers=1 --policy.chunk_size=10 --policy.n_action_steps=5 --policy.use_vae=false --policy.optimizer_lr=1e-4 --policy.optimizer_lr_backbone=1e-4 \
  --batch_size=16 --steps=$3 --save_freq=$3 --log_freq=100 --num_workers=0 --seed=0 \
  --wandb.enable=false --output_dir=$2

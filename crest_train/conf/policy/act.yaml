# LeRobot ACT at a small size (~1.1 M params; preset SMALL_ACT in crest_train.policies), built
# offline. ~110 ms per training step at batch 64 on one CPU thread: use for GPU or patient runs.
defaults:
  - policy_schema
type: act
bc_steps: 3000
batch_size: 64

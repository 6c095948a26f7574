defaults:
  - policy_schema
type: crest_mlp
bc_steps: 3000
batch_size: 256

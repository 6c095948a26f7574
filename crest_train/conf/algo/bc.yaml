# The control arm: more BC on more clean expert demos from fresh seeded starts, fine-tuned with
# the same gradient budget. Set algo.label_budget to another stage's label count to match data.
defaults:
  - bc_schema
name: bc
n_episodes: 130
finetune_steps: 2000

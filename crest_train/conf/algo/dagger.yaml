# DAgger from CREST resets: the learner (mixed with the expert, beta_i = beta * beta_decay^(i-1))
# rolls out from perturbed verified train states; the expert labels every visited state; all
# rounds aggregate. One round per stage: `stages=3 algo=dagger` = three rounds, each audited.
defaults:
  - dagger_schema
name: dagger
n_episodes: 200
reset_family: robot_joint
reset_sigmas: [0.0, 0.01, 0.03, 0.1]  # rad
buffer_steps: 40
finetune_steps: 2000
beta: 1.0
beta_decay: 0.5

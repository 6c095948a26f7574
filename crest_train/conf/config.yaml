# crest_train: demos -> BC policy -> CREST audit -> (training stage -> re-audit) x stages.
defaults:
  - crest_schema
  - task: lift
  - policy: crest_mlp
  - audit: thin
  - algo: dart
  - _self_

hydra:
  job:
    chdir: false

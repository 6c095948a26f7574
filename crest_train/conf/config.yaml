# crest_train: demos -> BC policy -> CREST audit -> (training stage -> re-audit) x stages.
defaults:
  - crest_schema
  - task: lift
  - policy: crest_mlp
  - audit: crest
  - algo: dart
  - _self_

hydra:
  job:
    chdir: false
  callbacks:
    collect:  # after a multirun (-m algo=dart,dagger): one ranked comparison in <sweep>/compare
      _target_: crest_train.compare.CollectOnMultirunEnd

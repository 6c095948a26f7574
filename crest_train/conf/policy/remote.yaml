# A policy served by `python -m crest_train.policies.serve` (raw observations over POST /act).
defaults:
  - policy_schema
type: remote
url: http://127.0.0.1:8777

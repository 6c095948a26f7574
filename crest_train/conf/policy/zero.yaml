# Control policy 'zero', audited as it is (use stages=0).
defaults:
  - policy_schema
type: zero

# @package _global_
# Audit only: no training stage. Pair with policy.checkpoint=<dir> or a control/remote policy,
# e.g. `+experiment=audit policy=remote policy.url=http://127.0.0.1:8777`.
name: audit
stages: 0

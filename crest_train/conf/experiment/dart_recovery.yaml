# @package _global_
# The default: one DART stage on lift, audited before and after (~15 min on 2 CPU cores).
name: dart_recovery
stages: 1

# @package _global_
# DAgger from CREST resets: three rounds (beta 1, 0.5, 0.25), each aggregated and audited.
defaults:
  - override /algo: dagger
name: dagger_recovery
stages: 3

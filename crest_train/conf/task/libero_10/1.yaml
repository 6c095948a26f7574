# @package task
# LIBERO task libero_10/1 alone (`task=libero_10/1`); needs the `libero` extra.
defaults:
  - /task/task_schema@_here_
name: libero_10/1
horizon: 0  # 0: OFT's step limit (520)

# @package task
# LIBERO task libero_10/7 alone (`task=libero_10/7`); needs the `libero` extra.
defaults:
  - /task/task_schema@_here_
name: libero_10/7
horizon: 0  # 0: OFT's step limit (520)

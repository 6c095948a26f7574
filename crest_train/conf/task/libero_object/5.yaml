# @package task
# LIBERO task libero_object/5 alone (`task=libero_object/5`); needs the `libero` extra.
defaults:
  - /task/task_schema@_here_
name: libero_object/5
horizon: 0  # 0: OFT's step limit (280)

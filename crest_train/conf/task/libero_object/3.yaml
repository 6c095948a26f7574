# @package task
# LIBERO task libero_object/3 alone (`task=libero_object/3`); needs the `libero` extra.
defaults:
  - /task/task_schema@_here_
name: libero_object/3
horizon: 0  # 0: OFT's step limit (280)

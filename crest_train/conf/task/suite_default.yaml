defaults:
  - task_schema
# The embedded suite: lift, stack, pick_place_can, door (crest_train.tasks.SUITES).
# Each task gets its own demos, policy and stages; the report pools over tasks.
name: suite_default
horizon: 0  # 0: each task's default

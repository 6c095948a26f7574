defaults:
  - task_schema
name: pick_place_can
horizon: 0  # 0: the task's default

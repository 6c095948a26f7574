defaults:
  - task_schema
name: door
horizon: 0  # 0: the task's default

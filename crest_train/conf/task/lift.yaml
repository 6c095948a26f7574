defaults:
  - task_schema
name: lift
horizon: 0  # 0: the task's default

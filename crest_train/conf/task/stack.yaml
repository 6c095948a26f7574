defaults:
  - task_schema
name: stack
horizon: 0  # 0: the task's default

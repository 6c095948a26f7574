defaults:
  - task_schema
# LIBERO-10 (LIBERO-Long), the tasks that have a scripted expert: the three two-object basket
# tasks 0 (alphabet soup + tomato sauce), 1 (cream cheese box + butter) and 7 (alphabet soup +
# cream cheese box); OFT's 520-step limit as horizon (crest_train.tasks.libero.SUITES). Needs the
# `libero` extra. One task alone: task.name=libero_10/<i>.
name: libero_10
horizon: 0  # 0: each task's default (OFT's step limit)

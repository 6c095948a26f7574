defaults:
  - task_schema
# LIBERO-Object: its ten tasks (pick X, place it in the basket), each with the scripted basket
# expert (crest_train.tasks.libero.basket), official initial states and OFT's
# 280-step limit as horizon (crest_train.tasks.libero.SUITES). Needs the `libero` extra.
# One task alone: task.name=libero_object/<i>.
name: libero_object
horizon: 0  # 0: each task's default (OFT's step limit)

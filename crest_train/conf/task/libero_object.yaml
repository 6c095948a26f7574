defaults:
  - task_schema
# LIBERO-Object: its ten tasks (pick X, place it in the basket), each with the scripted basket
# expert (crest_train.envs.experts.libero_basket_expert), official initial states and OFT's
# 280-step limit as horizon (crest_train.envs.tasks.SUITES). Needs the `libero` extra.
# One task alone: task.name=libero_object/<i>.
name: libero_object
horizon: 0  # 0: each task's default (OFT's step limit)

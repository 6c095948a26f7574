"""The stages' labellers: the task's scripted expert, or the demo-tracking corrective expert."""

from __future__ import annotations

from crest_train.registry import Registry

LABELLERS: Registry = Registry("labeller")
"""``algo.expert`` name -> ``fn(task, train_demos) -> expert`` (``reset()``, ``action(env)``)."""


@LABELLERS.register("scripted")
def scripted(task: str, train_demos):
    """The built-in task's closed-loop scripted expert."""
    from crest_train.tasks import make_expert

    return make_expert(task)


@LABELLERS.register("corrective")
def corrective(task: str, train_demos):
    """Servo toward the reset state's own demo, then its suffix (any demo file)."""
    from crest_train.states.corrective import CorrectiveLabeller

    return CorrectiveLabeller(train_demos)

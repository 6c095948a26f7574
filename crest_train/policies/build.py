"""Policies that are audited as they are, built from the ``policy`` config by the registry."""

from __future__ import annotations

from collections.abc import Callable

from crest_train.config import PolicyConfig

REMOTE = ("remote", "openvla_oft_remote")
"""Policies that act through a server at ``policy.url``."""


def trainable(policy_type: str) -> bool:
    """Whether BC and the stages can train a policy of this type (the LeRobot types)."""
    from crest_train.policies import TRAINABLE

    return policy_type in TRAINABLE


def fixed_policy(
    p: PolicyConfig,
    envs: Callable[[], list],
    n_envs: int,
    instruction: str = "",
    blind: bool = False,
):
    """``zero``, ``expert`` (bound to ``envs()``), or a remote client of ``p.url``.

    Args:
        p: the policy config.
        envs: gives the in-process envs the audit steps (only ``expert`` reads them).
        n_envs: rollouts stepped together (a remote client's batch).
        instruction: the task's language instruction; a remote client sends
            ``p.instruction`` when given, else this.
        blind: ``openvla_oft_remote``: the explicit state-only opt-out (the run renders no
            cameras: ``task.cameras=[]``): black images and an empty instruction are sent as
            they are instead of stopping the run (``RemotePolicy``'s ``blind``).
    """
    from crest_train.policies import POLICIES

    if p.type == "expert":
        return POLICIES.make("expert", envs=envs())
    if p.type in REMOTE:
        kwargs = {"url": p.url, "instruction": p.instruction or instruction, "n_envs": n_envs}
        kwargs |= {"tries": p.tries, "backoff_s": p.backoff_s, "give_up_after": p.give_up_after}
        kwargs |= {"max_workers": p.max_in_flight}
        if p.type == "openvla_oft_remote":
            kwargs |= {
                "binarize_gripper": p.binarize_gripper,
                "send_obs": p.send_obs,
                "blind": blind,
            }
        return POLICIES.make(p.type, **kwargs)
    return POLICIES.make(p.type)

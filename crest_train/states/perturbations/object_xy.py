"""``object_xy``: N(0, sigma^2) on the x, y of every object free joint (sigma in metres).

z, orientation, qvel and ctrl are untouched; ``mj_forward`` runs and the observation is
refreshed (through ``env.set_qpos``). No overlap check: a displaced object may start in
contact, which the ``contacts_after`` measurement shows. Tasks whose objects have no free joint
(door: hinge joints and a model body pose) are rejected.
"""

from __future__ import annotations

import numpy as np

from crest_train.envs.base import SimEnv
from crest_train.states.fidelity import capture, measure_change
from crest_train.states.perturbations import PERTURBATIONS


def object_xy_addresses(env: SimEnv) -> np.ndarray:
    """The x qpos address of each object free joint, int (n_objects,); y is address + 1.

    Raises:
        ValueError: the task has no object free joint, or a listed joint is not free.
    """
    import mujoco

    names = tuple(env.object_joints)
    if not names:
        raise ValueError(
            f"perturbation family 'object_xy' needs object free joints; task {env.task!r} has none"
        )
    model = env.sim.model._model
    addrs = []
    for name in names:
        jnt = model.joint(name)
        if int(jnt.type[0]) != mujoco.mjtJoint.mjJNT_FREE:
            raise ValueError(
                f"perturbation family 'object_xy': joint {name!r} of task {env.task!r} is not free"
            )
        addrs.append(int(jnt.qposadr[0]))
    return np.asarray(addrs, dtype=np.int64)


@PERTURBATIONS.register("object_xy")
def object_xy(env: SimEnv, sigma: float, rng: np.random.Generator) -> dict[str, float]:
    """Shift every object horizontally in place.

    ``z ~ N(0, I)`` of shape (n_objects, 2) is drawn before ``sigma`` is used (same seed, same
    direction at every sigma); ``sigma == 0`` leaves the state bitwise untouched.

    Args:
        env: at the state to perturb.
        sigma: std of the per-axis horizontal offset, metres.
        rng: the noise source (seeded by the caller, seed recorded in the row).

    Returns:
        ``object_xy_l2`` (L2 of all objects' x, y offsets together, m) and the fidelity
        measurements (``crest_train.states.fidelity.measure_change``; ``qpos_l2`` is the arm's,
        zero here, the object shift shows in ``other_qpos_l2``).

    Raises:
        ValueError: the task has no object free joint (door).
    """
    addrs = object_xy_addresses(env)
    z = rng.standard_normal((addrs.size, 2))
    before = capture(env)
    if sigma != 0.0:
        q = env.qpos()
        for adr, dz in zip(addrs, sigma * z, strict=True):
            q[adr : adr + 2] += dz
        env.set_qpos(q)
    dq = env.qpos() - before.qpos
    shift = np.concatenate([dq[adr : adr + 2] for adr in addrs])
    return {"object_xy_l2": float(np.linalg.norm(shift)), **measure_change(env, before)}

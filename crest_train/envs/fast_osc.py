"""The faster OSC substep: robosuite's OSC, torque clip and gripper fused into one function.

Opt-in (``task.fast_osc``), rounding-only, not bitwise: one compiled ``numba`` function per
substep in place of robosuite's numpy calls.

``envs.fast_step`` runs substeps 1..n-1 of a control step as ``mj_step1``, the controller's
kinematics read, robosuite's OSC (``OperationalSpaceController.run_controller`` with numba's
``opspace_matrices``: a 7x7 inverse and three SVD pseudo-inverses), the torque clip, the
gripper and ``mj_step2``, transcribed call for call so that every number is robosuite's
bitwise: about 25 small numpy calls and a kinematics read per substep. Here the middle of that
substep is one ``numba`` function (:func:`osc_substep`) that reads MuJoCo's buffers in place
and writes ``ctrl``::

    bad_state(qpos, qvel)   fast_step's NaN / mjMAXVAL guard in one call (stock order if bad)
    mj_step1                unchanged
    osc_substep             the arm block of the mass matrix gathered from the sparse qM (the
                            values mj_fullM copies), the grip site's Jacobian from cdof and
                            subtree_com (mj_jac's formula), end-effector velocity J qvel,
                            orientation error and PD wrench (robosuite's elementwise formulas,
                            same order), the OSC solve by Cholesky, nullspace torques, torque
                            clip, Panda gripper (format_action), ctrl
    mj_step2                unchanged

What changes is floating-point rounding only; in exact arithmetic every value is robosuite's:

- ``Lambda = (J M^-1 J^T)^+`` and its 3x3 diagonal blocks' pseudo-inverses are solved through
  Cholesky factors of ``M`` and of the (symmetrised) ``A = J M^-1 J^T``. A pseudo-inverse is
  the inverse when no singular value falls below numpy's cut-off (1e-15 x the largest); the
  function checks the bound ``||A||_F ||A^-1||_F < COND_LIMIT`` (1e10; it bounds the 2-norm
  condition number of ``A``, hence of its diagonal blocks, by interlacing) and declines the
  substep otherwise, as it does when a factor is not positive definite: robosuite's own
  controller (``env._pre_action``) then runs that substep on the same state.
- The nullspace torques ``N^T M e`` with ``N = I - M^-1 J^T Lambda J`` are computed as
  ``M e - J^T Lambda J e`` (``M^-1 M e = e``).
- Dot products are plain loops in a fixed order (numpy's and numba's BLAS kernels sum in
  theirs); the Jacobian is summed over the site's dof chain, not all ``nv`` columns.

The policy substep (substep 0) keeps the full ``mj_forward``, the exact kinematics read,
robosuite's ``set_goal`` and the ``recent_*`` buffers (``SingleArm.control``'s lines); only its
OSC, clip and gripper are the fused function's, and only where the controller's cached
kinematics are the current state's (``new_update``; right after a reset robosuite computes the
first substep from kinematics cached before the objects were placed, and so does this path,
through robosuite). On the last substep the controller's kinematics are read through
``fast_step``'s exact read first, so the controller attributes a snapshot records are
robosuite's own reads of that state; the torques (controller and robot) and the gripper's
``current_action`` are written back from the fused values.
``benchmarks/osc_agreement.py`` measures what the rounding does to states and to rollout
outcomes.

:func:`supported` adds a Panda gripper (its ``format_action`` is fused) to
``fast_step.supported``; elsewhere ``FastStepper`` runs the exact path.
"""

from __future__ import annotations

import math

import numba
import numpy as np

COND_LIMIT = 1e10
"""Largest ``||A||_F ||A^-1||_F`` of ``A = J M^-1 J^T`` the fused solve accepts; above it
robosuite's controller runs the substep (its pseudo-inverses cut singular values below 1e-15 x
the largest: condition numbers far beyond this bound). Compiled into :func:`osc_substep`."""

NULLSPACE_KP = 10.0
"""``control_utils.nullspace_torques``'s default ``joint_kp`` (what the OSC calls it with)."""

# Layout of the integer plan (per compiled model) and the float parameters (per control step).
_I_SITE, _I_N, _I_UNCOUPLE, _I_NG, _I_NCHAIN, _I_ROOT, _I_HEAD = 0, 1, 2, 3, 4, 5, 6


@numba.njit(cache=True)
def _cholesky(a, n, low) -> bool:
    """Lower Cholesky factor of the leading ``n x n`` block of ``a`` into ``low``.

    Returns False (``low`` partly written) where the block is not positive definite or not
    finite.
    """
    for j in range(n):
        s = a[j, j]
        for k in range(j):
            s -= low[j, k] * low[j, k]
        if not s > 0.0:
            return False
        d = math.sqrt(s)
        low[j, j] = d
        for i in range(j + 1, n):
            t = a[i, j]
            for k in range(j):
                t -= low[i, k] * low[j, k]
            low[i, j] = t / d
    return True


@numba.njit(cache=True)
def _chol_solve(low, n, b) -> None:
    """Solve ``L L^T x = b`` in place (``b``: length ``n``)."""
    for i in range(n):
        t = b[i]
        for k in range(i):
            t -= low[i, k] * b[k]
        b[i] = t / low[i, i]
    for i in range(n - 1, -1, -1):
        t = b[i]
        for k in range(i + 1, n):
            t -= low[k, i] * b[k]
        b[i] = t / low[i, i]


@numba.njit(cache=True)
def bad_state(qpos, qvel) -> bool:
    """``fast_step._maybe_bad(qpos) or _maybe_bad(qvel)`` in one call.

    Conservative as it is: True where a sum of squares is NaN, inf or beyond mjMAXVAL^2.
    """
    s = 0.0
    for x in qpos:
        s += x * x
    if not s <= 1e20:
        return True
    s = 0.0
    for x in qvel:
        s += x * x
    return not s <= 1e20


@numba.njit(cache=True)
def osc_substep(
    qM,
    gather,
    cdof,
    subtree_com,
    qpos,
    qvel,
    qfrc_bias,
    site_xpos,
    site_xmat,
    plan,
    par,
    grip,
    ctrl,
    out,
) -> int:
    """One substep's OSC, torque clip and Panda gripper; writes ``ctrl``.

    Returns 0 (done), 1 (declined: the condition bound) or 2 (declined: a Cholesky factor
    failed); a declined call has written nothing.

    Args:
        qM: (nM,) MuJoCo's sparse inertia (``data.qM``).
        gather: (K, 3) int: ``(qM address, row, col)`` of the arm block's lower-triangle entries.
        cdof: (nv, 6) MuJoCo's com-based motion axes (the grip site's Jacobian is ``mj_jac``'s
            from them and ``subtree_com``).
        subtree_com: (nbody, 3) MuJoCo's subtree centres of mass.
        qpos: (nq,) MuJoCo's positions.
        qvel: (nv,) MuJoCo's velocities.
        qfrc_bias: (nv,) MuJoCo's bias forces (robosuite's gravity compensation).
        site_xpos: (nsite, 3) MuJoCo's site positions, m.
        site_xmat: (nsite, 9) MuJoCo's site orientations, row-major.
        plan: int ``[site, n, uncouple, ng, nchain, root body, qpos_index(n), qvel_index(n),
            arm_actuators(n), grip_actuators(ng), chain dofs(nchain)]`` (the chain: every dof
            the site's body moves with, as ``mj_jac`` walks them).
        par: float ``[goal_pos(3), goal_ori(9, row-major), kp(6), kd(6), initial_joint(n),
            torque_low(n), torque_high(n), grip_bias(ng), grip_weight(ng), grip_step(ng)]``
            (``grip_step``: ``[-1, 1] * speed * sign(action)``).
        grip: (ng,) the gripper's ``current_action``, advanced in place.
        ctrl: (nu,) MuJoCo's controls.
        out: (2n,) the unclipped torques (the controller's), then the clipped ones (the robot's).
    """
    site, n, uncouple, ng = plan[_I_SITE], plan[_I_N], plan[_I_UNCOUPLE], plan[_I_NG]
    nchain, root = plan[_I_NCHAIN], plan[_I_ROOT]
    o_qpos, o_qvel = _I_HEAD, _I_HEAD + n
    o_act, o_grip = _I_HEAD + 2 * n, _I_HEAD + 3 * n
    o_chain = o_grip + ng
    # arm mass matrix: the entries mj_fullM copies out of the sparse qM
    mass = np.zeros((n, n))
    for k in range(gather.shape[0]):
        v = qM[gather[k, 0]]
        mass[gather[k, 1], gather[k, 2]] = v
        mass[gather[k, 2], gather[k, 1]] = v
    # the site Jacobian (mj_jac: jacp = cdof_lin + cdof_ang x offset, jacr = cdof_ang) on the
    # chain dofs, the end-effector velocity J qvel, and the arm columns
    off0 = site_xpos[site, 0] - subtree_com[root, 0]
    off1 = site_xpos[site, 1] - subtree_com[root, 1]
    off2 = site_xpos[site, 2] - subtree_com[root, 2]
    vel = np.zeros(6)
    jac = np.zeros((6, n))
    for h in range(nchain):
        i = plan[o_chain + h]
        w0, w1, w2 = cdof[i, 0], cdof[i, 1], cdof[i, 2]
        p0 = cdof[i, 3] + (w1 * off2 - w2 * off1)
        p1 = cdof[i, 4] + (w2 * off0 - w0 * off2)
        p2 = cdof[i, 5] + (w0 * off1 - w1 * off0)
        qd = qvel[i]
        vel[0] += p0 * qd
        vel[1] += p1 * qd
        vel[2] += p2 * qd
        vel[3] += w0 * qd
        vel[4] += w1 * qd
        vel[5] += w2 * qd
        for a in range(n):
            if plan[o_qvel + a] == i:
                jac[0, a], jac[1, a], jac[2, a] = p0, p1, p2
                jac[3, a], jac[4, a], jac[5, a] = w0, w1, w2
    # PD wrench (OperationalSpaceController.run_controller's elementwise formulas)
    force = np.empty(3)
    torque = np.empty(3)
    for r in range(3):
        force[r] = (par[r] - site_xpos[site, r]) * par[12 + r] + (-vel[r]) * par[18 + r]
    # orientation_error(desired, current): 0.5 * sum_j cross(current[:, j], desired[:, j])
    err = np.zeros(3)
    for j in range(3):
        c0, c1, c2 = site_xmat[site, j], site_xmat[site, 3 + j], site_xmat[site, 6 + j]
        d0, d1, d2 = par[3 + j], par[6 + j], par[9 + j]
        err[0] += c1 * d2 - c2 * d1
        err[1] += c2 * d0 - c0 * d2
        err[2] += c0 * d1 - c1 * d0
    for r in range(3):
        torque[r] = (0.5 * err[r]) * par[15 + r] + (-vel[3 + r]) * par[21 + r]
    # X = M^-1 J^T, A = J X (symmetrised)
    low_m = np.zeros((n, n))
    if not _cholesky(mass, n, low_m):
        return 2
    x = np.empty((n, 6))
    col_buf = np.empty(n)
    for r in range(6):
        for a in range(n):
            col_buf[a] = jac[r, a]
        _chol_solve(low_m, n, col_buf)
        for a in range(n):
            x[a, r] = col_buf[a]
    amat = np.empty((6, 6))
    for r in range(6):
        for s in range(r + 1):
            t = 0.0
            u = 0.0
            for a in range(n):
                t += jac[r, a] * x[a, s]
                u += jac[s, a] * x[a, r]
            amat[r, s] = 0.5 * (t + u)
            amat[s, r] = amat[r, s]
    low_a = np.zeros((6, 6))
    if not _cholesky(amat, 6, low_a):
        return 2
    # Lambda = A^-1 (columns by solves), the condition bound
    lam = np.empty((6, 6))
    e6 = np.empty(6)
    norm_a = 0.0
    norm_l = 0.0
    for s in range(6):
        for r in range(6):
            e6[r] = 0.0
            norm_a += amat[r, s] * amat[r, s]
        e6[s] = 1.0
        _chol_solve(low_a, 6, e6)
        for r in range(6):
            lam[r, s] = e6[r]
            norm_l += e6[r] * e6[r]
    if not math.sqrt(norm_a) * math.sqrt(norm_l) < COND_LIMIT:
        return 1
    # decoupled wrench
    wrench = np.empty(6)
    if uncouple:
        blk = np.empty((3, 3))
        low_b = np.zeros((3, 3))
        for h in range(2):
            for r in range(3):
                for s in range(3):
                    blk[r, s] = amat[3 * h + r, 3 * h + s]
            if not _cholesky(blk, 3, low_b):
                return 2
            for r in range(3):
                wrench[3 * h + r] = force[r] if h == 0 else torque[r]
            _chol_solve(low_b, 3, wrench[3 * h : 3 * h + 3])
    else:
        for r in range(6):
            t = 0.0
            for s in range(3):
                t += lam[r, s] * force[s] + lam[r, s + 3] * torque[s]
            wrench[r] = t
    # nullspace: N^T M e = M e - J^T Lambda J e, e = kp (q0 - q) - kv qd
    kv = math.sqrt(NULLSPACE_KP) * 2.0
    o_q0, o_lo, o_hi = 24, 24 + n, 24 + 2 * n
    e = np.empty(n)
    for a in range(n):
        e[a] = NULLSPACE_KP * (par[o_q0 + a] - qpos[plan[o_qpos + a]]) - kv * qvel[plan[o_qvel + a]]
    je = np.zeros(6)
    for r in range(6):
        t = 0.0
        for a in range(n):
            t += jac[r, a] * e[a]
        je[r] = t
    y = np.zeros(6)
    for r in range(6):
        t = 0.0
        for s in range(6):
            t += lam[r, s] * je[s]
        y[r] = t
    # torques = (J^T wrench + bias) + (M e - J^T y), clipped; the gripper; ctrl
    for a in range(n):
        t = 0.0
        z = 0.0
        me = 0.0
        for r in range(6):
            t += jac[r, a] * wrench[r]
            z += jac[r, a] * y[r]
        for b in range(n):
            me += mass[a, b] * e[b]
        tau = (t + qfrc_bias[plan[o_qvel + a]]) + (me - z)
        out[a] = tau
        lo, hi = par[o_lo + a], par[o_hi + a]
        if tau < lo:
            tau = lo
        elif tau > hi:
            tau = hi
        out[n + a] = tau
    o_gb = 24 + 3 * n
    for g in range(ng):
        v = grip[g] + par[o_gb + 2 * ng + g]
        if v < -1.0:
            v = -1.0
        elif v > 1.0:
            v = 1.0
        grip[g] = v
        ctrl[plan[o_grip + g]] = par[o_gb + g] + par[o_gb + ng + g] * v
    for a in range(n):
        ctrl[plan[o_act + a]] = out[n + a]
    return 0


class FusedPlan:
    """Per compiled model: the integer plan, the qM gather and reused buffers."""

    def __init__(self, cache) -> None:
        m = cache.m
        c = cache.controller
        qvel_index = [int(i) for i in cache.qvel_index]
        n = len(qvel_index)
        row_of = {dof: a for a, dof in enumerate(qvel_index)}
        gather = []
        for a, dof in enumerate(qvel_index):
            adr, j = int(m.dof_Madr[dof]), dof
            while j >= 0:
                if j in row_of:
                    gather.append((adr, a, row_of[j]))
                j, adr = int(m.dof_parentid[j]), adr + 1
        self.gather = np.asarray(gather, dtype=np.int64).reshape(-1, 3)
        ng = len(cache.grip_actuators)
        self.n, self.ng = n, ng
        # mj_jac's walk: from the site's body (or its first moving ancestor), dof by dof up
        body = int(m.site_bodyid[cache.site_id])
        while body and not m.body_dofnum[body]:
            body = int(m.body_parentid[body])
        chain = []
        dof = int(m.body_dofadr[body] + m.body_dofnum[body] - 1) if body else -1
        while dof >= 0:
            chain.append(dof)
            dof = int(m.dof_parentid[dof])
        root = int(m.body_rootid[m.site_bodyid[cache.site_id]])
        self.plan = np.asarray(
            [cache.site_id, n, int(bool(c.uncoupling)), ng, len(chain), root]
            + [int(i) for i in cache.qpos_index]
            + qvel_index
            + [int(i) for i in cache.arm_actuators]
            + [int(i) for i in cache.grip_actuators]
            + chain,
            dtype=np.int64,
        )
        self.out = np.zeros(2 * n)
        d = cache.d
        self.data_args = (d.qM, self.gather, d.cdof, d.subtree_com, d.qpos, d.qvel, d.qfrc_bias)
        self.site_args = (d.site_xpos, d.site_xmat, self.plan)

    def grip_array(self, current_action) -> np.ndarray:
        """A fresh (ng,) float64 copy of the gripper's ``current_action`` for the kernel.

        A Panda gripper starts an episode at ``zeros(dof)`` = (1,), which ``format_action``'s
        ``current + [-1, 1] * step`` broadcasts to (2,): broadcast the same way here (the
        kernel does not check bounds).
        """
        if np.shape(current_action) == (self.ng,):
            return np.array(current_action, dtype=np.float64)
        return np.array(np.broadcast_to(current_action, (self.ng,)), dtype=np.float64)

    def params(self, cache, c, grip_step: np.ndarray) -> np.ndarray:
        """The float parameters of one control step (goal, gains, limits, gripper)."""
        return np.concatenate(
            [
                np.asarray(c.goal_pos, dtype=np.float64).reshape(3),
                np.asarray(c.goal_ori, dtype=np.float64).reshape(9),
                np.asarray(c.kp, dtype=np.float64).reshape(6),
                np.asarray(c.kd, dtype=np.float64).reshape(6),
                np.asarray(c.initial_joint, dtype=np.float64).reshape(self.n),
                np.asarray(cache.torque_low, dtype=np.float64).reshape(self.n),
                np.asarray(cache.torque_high, dtype=np.float64).reshape(self.n),
                cache.grip_bias,
                cache.grip_weight,
                grip_step,
            ]
        )

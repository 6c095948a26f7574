"""A control step of robosuite 1.4 without its redundant work, bitwise equal to the stock loop.

The stock substep (``RobosuiteEnv.step(..., fast_step=False)``, robosuite's own loop minus the
observable bookkeeping) is ``sim.forward(); env._pre_action(action, policy_step); sim.step()``,
and the controller's ``update()`` runs one more ``sim.forward()`` whenever it re-reads the
kinematics (every substep but the first after a reset). ``mj_step`` then runs the full forward
pass again with the new ``ctrl`` before integrating: three forward passes per substep.

``FastStepper`` runs each substep as MuJoCo's split step instead::

    substep 0 (policy step): mj_forward           (the stock forward: full pass, old ctrl)
    substeps 1..n-1:         mj_step1             (position + velocity stages only)
    controller kinematics re-read without a forward (``Controller.update`` minus its forward)
    controller, gripper, ctrl                     (substep 0: robosuite's ``_pre_action``)
    mj_step2                                      (acceleration stage with the new ctrl, integrate)

Why this is bitwise the stock result:

- ``mj_forward`` is a pure function of the state (time, qpos, qvel, act, ctrl, applied forces,
  the warm-start ``qacc_warmstart``, which only the integrator writes), so the controller's
  second forward on an unchanged state recomputes the same numbers; ``mj_step``'s own forward
  recomputes the position and velocity stages from the same state again, and ``mj_step1`` +
  ``mj_step2`` is exactly ``mj_step`` split at the point where ``ctrl`` is read (same checks,
  same stages, same Euler / implicit integration; RK4 is not split, so such models step stock).
- Between the forward and ``mj_step``, robosuite reads only position- and velocity-stage
  outputs on substeps 1..n-1 (site pose, site Jacobians, mass matrix, ``qfrc_bias``, qpos, qvel;
  the gripper reads nothing from mjData). The acceleration-stage outputs (force/torque sensors)
  are read only on the policy step, by the robot's ``recent_*`` buffers: that substep keeps
  the full ``mj_forward`` and robosuite's own ``_pre_action``.
- On substeps 1..n-1 the controller, the torque clip and the gripper run as a transcription
  of ``SingleArm.control`` (policy_step False), ``OperationalSpaceController.run_controller``
  and ``Manipulator.grip_action`` with the same numpy / numba calls on the same arrays (same
  memory layouts), minus the per-call name lookups, property chains and asserts; model-derived
  constants (site id, torque limits, gripper ctrl bias / weight) are cached per compiled model.
- ``mj_step1`` resets the data on a bad qpos / qvel before the controller runs, where
  ``mj_step`` would reset after it: a substep that starts from a state MuJoCo would reject
  (NaN or beyond ``mjMAXVAL``) runs the stock way.

``substeps(..., fused=True)`` (``task.fast_osc``, opt-in) runs the OSC, torque clip and gripper
of every substep through ``envs.fast_osc`` instead: one compiled function, the same equations,
other floating-point rounding, so not bitwise (see that module; ``FastStepper.fused_substeps``
and ``declined_substeps`` count what ran).

``supported`` tells whether an env fits the transcription (one single-arm robot with robosuite's
OSC without interpolators, robosuite's ``Controller.update`` / ``SingleArm.control`` /
``RobotEnv._pre_action`` or a registered pure pass-through of it such as LIBERO's, no MuJoCo
control callback, no RK4); otherwise ``RobosuiteEnv`` steps stock. The per-control-step work
(``_post_action``, the observation) is unchanged.
"""

from __future__ import annotations

import numpy as np

_MJ_MAXVAL_SQ = 1e20
"""``mjMAXVAL`` (1e10) squared (``mj_checkPos`` / ``mj_checkVel`` reset beyond mjMAXVAL, on NaN)."""


def _maybe_bad(values: np.ndarray) -> bool:
    """True when MuJoCo's ``mju_isBad`` might hold for an entry (NaN, inf or |x| > 1e10).

    Conservative: ``x @ x`` is NaN / inf / > 1e20 whenever one entry is bad; a false alarm only
    sends the substep down the stock path.
    """
    return not values.dot(values) <= _MJ_MAXVAL_SQ


PASSTHROUGH_PRE_ACTIONS: set = set()
"""``_pre_action`` overrides that only call ``RobotEnv._pre_action`` (LIBERO's
``BDDLBaseDomain._pre_action``), registered with ``register_passthrough_pre_action``; an env
whose ``_pre_action`` is one of them steps the fast way too."""


def register_passthrough_pre_action(fn) -> None:
    """Mark ``fn`` (a class's ``_pre_action``) as a pure call of ``RobotEnv._pre_action``.

    Only for overrides whose body is ``super()._pre_action(action, policy_step)``; the fast path
    still calls ``env._pre_action`` on the policy substep, but not on the others.
    """
    PASSTHROUGH_PRE_ACTIONS.add(fn)


def supported(env) -> bool:
    """Whether the robosuite env ``env`` fits the fast step (see the module docstring)."""
    import mujoco
    from robosuite.controllers.base_controller import Controller
    from robosuite.controllers.osc import OperationalSpaceController
    from robosuite.environments.robot_env import RobotEnv
    from robosuite.robots.single_arm import SingleArm

    if not isinstance(env, RobotEnv) or len(env.robots) != 1:
        return False
    robot = env.robots[0]
    controller = robot.controller
    return (
        (
            type(env)._pre_action is RobotEnv._pre_action
            or type(env)._pre_action in PASSTHROUGH_PRE_ACTIONS
        )
        and isinstance(robot, SingleArm)
        and type(robot).control is SingleArm.control
        and type(controller) is OperationalSpaceController
        and type(controller).update is Controller.update
        and controller.interpolator_pos is None
        and controller.interpolator_ori is None
        and robot.has_gripper
        and mujoco.get_mjcb_control() is None
        and env.sim.model._model.opt.integrator != mujoco.mjtIntegrator.mjINT_RK4
    )


def fused_supported(env) -> bool:
    """Whether the robosuite env ``env`` fits ``envs.fast_osc``'s fused substep.

    The fast step's conditions (:func:`supported`) and a Panda gripper.
    """
    from robosuite.models.grippers.panda_gripper import PandaGripper

    return supported(env) and type(env.robots[0].gripper) is PandaGripper


class _ModelCache:
    """Constants of one compiled model / robot / controller, read as robosuite reads them."""

    def __init__(self, env):
        import mujoco
        from numpy._core import umath
        from robosuite.models.grippers.panda_gripper import PandaGripper
        from robosuite.utils import control_utils

        sim = env.sim
        robot = env.robots[0]
        controller = robot.controller
        gripper = robot.gripper
        # identity keys (strong references: ids are never reused while held)
        self.sim, self.model, self.data = sim, sim.model, sim.data
        self.robot, self.controller, self.gripper = robot, controller, gripper
        self.supported = supported(env)
        self.m, self.d = sim.model._model, sim.data._data
        self.nv = sim.model.nv
        # mjData views (valid for the data's lifetime; the buffers are never reallocated)
        d = self.d
        self.qpos, self.qvel, self.ctrl = d.qpos, d.qvel, d.ctrl
        self.qfrc_bias, self.qM = d.qfrc_bias, d.qM
        self.site_xpos, self.site_xmat = d.site_xpos, d.site_xmat
        # Controller.update: the grip site and robosuite's index lists as index arrays
        self.site_id = sim.model.site_name2id(controller.eef_name)
        self.qpos_index = np.asarray(controller.qpos_index, dtype=np.intp)
        self.qvel_index = np.asarray(controller.qvel_index, dtype=np.intp)
        # SingleArm.control: torque clip limits (Robot.torque_limits)
        self.torque_low, self.torque_high = robot.torque_limits
        self.arm_actuators = np.asarray(robot._ref_joint_actuator_indexes, dtype=np.intp)
        self.control_dim = controller.control_dim
        # Manipulator.grip_action; PandaGripper.format_action is inlined (others are called)
        self.grip_actuators = np.asarray(
            [sim.model.actuator_name2id(a) for a in gripper.actuators], dtype=np.intp
        )
        ctrl_range = sim.model.actuator_ctrlrange[self.grip_actuators]
        self.grip_bias = 0.5 * (ctrl_range[:, 1] + ctrl_range[:, 0])
        self.grip_weight = 0.5 * (ctrl_range[:, 1] - ctrl_range[:, 0])
        self.panda_gripper = type(gripper) is PandaGripper
        self.n_substeps = int(env.control_timestep / env.model_timestep)
        # functions
        self.mj_forward, self.mj_step1, self.mj_step2 = (
            mujoco.mj_forward,
            mujoco.mj_step1,
            mujoco.mj_step2,
        )
        self.mj_jacSite, self.mj_fullM = mujoco.mj_jacSite, mujoco.mj_fullM
        self.get_mjcb_control = mujoco.get_mjcb_control
        self.rk4 = mujoco.mjtIntegrator.mjINT_RK4
        self.clip = umath.clip  # what np.clip(float array, lo, hi) dispatches to
        self.orientation_error = control_utils.orientation_error
        self.opspace_matrices = control_utils.opspace_matrices
        self.nullspace_torques = control_utils.nullspace_torques
        self._fused = None  # envs.fast_osc.FusedPlan, built on first fused use

    def fused_plan(self):
        """``envs.fast_osc``'s plan for this model; None where the fused substep does not fit.

        It fits where ``fused_supported`` holds: the fast step's conditions, a Panda gripper.
        """
        if self._fused is None:
            from crest_train.envs import fast_osc

            fits = self.supported and self.panda_gripper
            self._fused = fast_osc.FusedPlan(self) if fits else False
        return self._fused or None

    def valid_for(self, env) -> bool:
        sim = env.sim
        robot = env.robots[0]
        return (
            sim is self.sim
            and sim.model is self.model
            and sim.data is self.data
            and sim.data._data is self.d
            and robot is self.robot
            and robot.controller is self.controller
            and robot.gripper is self.gripper
        )

    def update_controller(self, c) -> None:
        """``Controller.update(force=True)`` minus its ``sim.forward()`` (the caller ran one).

        The same values in the same memory layouts as robosuite's (the site Jacobians are
        computed once instead of twice: ``mj_jacSite`` is deterministic; the ``np.array``
        copies of fresh arrays are dropped; index lists are index arrays).
        """
        nv, site_id = self.nv, self.site_id
        qvel, qvel_index = self.qvel, self.qvel_index
        c.ee_pos = np.array(self.site_xpos[site_id])
        c.ee_ori_mat = np.array(self.site_xmat[site_id].reshape([3, 3]))
        jacp = np.zeros((3, nv))
        jacr = np.zeros((3, nv))
        self.mj_jacSite(self.m, self.d, jacp, jacr, site_id)
        c.ee_pos_vel = np.dot(jacp, qvel)
        c.ee_ori_vel = np.dot(jacr, qvel)
        c.joint_pos = self.qpos[self.qpos_index]
        c.joint_vel = qvel[qvel_index]
        c.J_pos = jacp[:, qvel_index]
        c.J_ori = jacr[:, qvel_index]
        c.J_full = np.concatenate((c.J_pos, c.J_ori))  # vstack of 2-D arrays: same layout
        mass_matrix = np.empty((nv, nv))
        self.mj_fullM(self.m, mass_matrix, self.qM)
        c.mass_matrix = mass_matrix[qvel_index, :][:, qvel_index]
        c.new_update = False


class FastStepper:
    """Runs the substep loop of one robosuite env the fast way (module docstring)."""

    def __init__(self):
        self._cache: _ModelCache | None = None
        self.fused_substeps = 0
        """Substeps run through ``envs.fast_osc`` so far (``substeps(..., fused=True)``)."""
        self.declined_substeps = 0
        """Substeps the fused solve declined so far (robosuite's controller ran them)."""

    def clear(self) -> None:
        """Drop the cached model constants (and the references to the sim they hold)."""
        self._cache = None

    def substeps(self, env, action: np.ndarray, fused: bool = False) -> bool:
        """Run all substeps of one control step; False (nothing run) if ``env`` is unsupported.

        ``env.timestep``, ``cur_time`` and ``_post_action`` stay the caller's.

        Args:
            env: the robosuite env.
            action: (action_dim,) float64 action.
            fused: run the OSC, clip and gripper of every substep through ``envs.fast_osc``
                (rounding-only, not bitwise) where it fits (``fused_supported``; the policy
                substep's only where the controller's cached kinematics are current); elsewhere,
                and on a substep the fused solve declines, robosuite's controller runs.
        """
        k = self._cache
        if k is None or not k.valid_for(env):
            k = self._cache = _ModelCache(env)
        m, d = k.m, k.d
        if not k.supported or k.get_mjcb_control() is not None or m.opt.integrator == k.rk4:
            return False
        sim, robot, c, gripper = k.sim, k.robot, k.controller, k.gripper
        qpos, qvel, ctrl = k.qpos, k.qvel, k.ctrl
        mj_step1, mj_step2 = k.mj_step1, k.mj_step2

        # policy substep: the stock forward (its force-torque sensors feed the recent_* buffers)
        # and robosuite's own _pre_action (goal, buffers); only the controller's forward goes
        plan = k.fused_plan() if fused else None
        par = None
        if _maybe_bad(qpos) or _maybe_bad(qvel):
            sim.forward()
            env._pre_action(action, True)
            sim.step()
        else:
            k.mj_forward(m, d)
            fresh = c.new_update  # False right after a reset: robosuite keeps stale kinematics
            if fresh:
                k.update_controller(c)
            if plan is not None and fresh:  # the kernel reads the current state, not a cache
                par = self._fused_policy_substep(k, action, plan)
                if par is None:
                    self.declined_substeps += 1
                else:
                    self.fused_substeps += 1
            if par is None:
                env._pre_action(action, True)
            mj_step2(m, d)

        if plan is not None:
            self._fused_substeps(k, env, action, plan, par)
            return True

        # constant over the remaining substeps (set_goal runs on the policy substep only)
        desired_pos = np.array(c.goal_pos)
        desired_ori = np.array(c.goal_ori)
        kp, kd = c.kp, c.kd
        kp_pos, kd_pos = np.array(kp[0:3]), kd[0:3]
        kp_ori, kd_ori = np.array(kp[3:6]), kd[3:6]
        uncoupling, initial_joint = c.uncoupling, c.initial_joint
        qvel_index = k.qvel_index
        qfrc_bias = k.qfrc_bias
        clip = k.clip
        orientation_error = k.orientation_error
        opspace_matrices = k.opspace_matrices
        nullspace_torques = k.nullspace_torques
        torque_low, torque_high = k.torque_low, k.torque_high
        arm_actuators, grip_actuators = k.arm_actuators, k.grip_actuators
        grip_bias, grip_weight = k.grip_bias, k.grip_weight
        gripper_action = action[k.control_dim :]
        # PandaGripper.format_action: clip(current + [-1, 1] * speed * sign(action), -1, 1)
        panda_gripper = k.panda_gripper
        if panda_gripper:
            grip_increment = np.array([-1.0, 1.0]) * gripper.speed * np.sign(gripper_action)

        for _ in range(1, k.n_substeps):
            if _maybe_bad(qpos) or _maybe_bad(qvel):
                sim.forward()
                env._pre_action(action, False)
                sim.step()
                continue
            mj_step1(m, d)
            if c.new_update:
                k.update_controller(c)

            # OperationalSpaceController.run_controller (fixed goal, no interpolators)
            ee_ori_mat = c.ee_ori_mat
            ori_error = orientation_error(desired_ori, ee_ori_mat)
            position_error = desired_pos - c.ee_pos
            desired_force = np.multiply(position_error, kp_pos) + np.multiply(-c.ee_pos_vel, kd_pos)
            desired_torque = np.multiply(ori_error, kp_ori) + np.multiply(-c.ee_ori_vel, kd_ori)
            mass_matrix, J_full = c.mass_matrix, c.J_full
            lambda_full, lambda_pos, lambda_ori, nullspace_matrix = opspace_matrices(
                mass_matrix, J_full, c.J_pos, c.J_ori
            )
            if uncoupling:
                decoupled_wrench = np.concatenate(
                    [np.dot(lambda_pos, desired_force), np.dot(lambda_ori, desired_torque)]
                )
            else:
                decoupled_wrench = np.dot(
                    lambda_full, np.concatenate([desired_force, desired_torque])
                )
            torques = np.dot(J_full.T, decoupled_wrench) + qfrc_bias[qvel_index]
            torques += nullspace_torques(
                mass_matrix, nullspace_matrix, initial_joint, c.joint_pos, c.joint_vel
            )
            c.torques = torques
            c.new_update = True

            # SingleArm.control (policy_step False): torque clip, gripper, ctrl
            robot.torques = clip(torques, torque_low, torque_high)
            if panda_gripper:
                gripper.current_action = clip(gripper.current_action + grip_increment, -1.0, 1.0)
                gripper_action_actual = gripper.current_action
            else:
                gripper_action_actual = gripper.format_action(gripper_action)
            ctrl[grip_actuators] = grip_bias + grip_weight * gripper_action_actual
            ctrl[arm_actuators] = robot.torques
            mj_step2(m, d)
        return True

    @staticmethod
    def _fused_policy_substep(k: _ModelCache, action: np.ndarray, plan) -> np.ndarray | None:
        """``RobotEnv._pre_action(action, True)`` with ``envs.fast_osc``'s OSC, clip, gripper.

        robosuite's ``set_goal``, then the fused solve, then the ``recent_*`` buffers as
        ``SingleArm.control`` writes them. Returns the step's fused parameters, or None where
        the solve declines: nothing is written then but the goal, which robosuite's
        ``_pre_action`` sets again to the same values (``set_goal`` reads only the cached
        kinematics).
        """
        from robosuite.utils import transform_utils

        from crest_train.envs.fast_osc import osc_substep

        c, robot, gripper = k.controller, k.robot, k.gripper
        c.set_goal(action[: k.control_dim])  # SingleArm.control, policy_step
        gripper_action = action[k.control_dim :]
        grip_step = np.array([-1.0, 1.0]) * gripper.speed * np.sign(gripper_action)
        par = plan.params(k, c, grip_step)
        grip = plan.grip_array(gripper.current_action)
        out = plan.out
        if osc_substep(*plan.data_args, *plan.site_args, par, grip, k.ctrl, out) != 0:
            return None
        n = plan.n
        gripper.current_action = grip
        c.torques, robot.torques = out[:n].copy(), out[n:].copy()
        c.new_update = True
        # SingleArm.control's policy-step buffers, line for line
        robot.recent_qpos.push(robot._joint_positions)
        robot.recent_actions.push(action)
        robot.recent_torques.push(robot.torques)
        robot.recent_ee_forcetorques.push(np.concatenate((robot.ee_force, robot.ee_torque)))
        robot.recent_ee_pose.push(
            np.concatenate((c.ee_pos, transform_utils.mat2quat(c.ee_ori_mat)))
        )
        robot.recent_ee_vel.push(np.concatenate((c.ee_pos_vel, c.ee_ori_vel)))
        robot.recent_ee_vel_buffer.push(np.concatenate((c.ee_pos_vel, c.ee_ori_vel)))
        diffs = np.vstack(
            [
                robot.recent_ee_acc.current,
                robot.control_freq * np.diff(robot.recent_ee_vel_buffer.buf, axis=0),
            ]
        )
        ee_acc = np.array(
            [np.convolve(col, np.ones(10) / 10.0, mode="valid")[0] for col in diffs.transpose()]
        )
        robot.recent_ee_acc.push(ee_acc)
        return par

    def _fused_substeps(
        self, k: _ModelCache, env, action: np.ndarray, plan, par: np.ndarray | None
    ) -> None:
        """Substeps 1..n-1 through ``envs.fast_osc`` (rounding-only).

        A substep it declines (an ill-conditioned OSC solve) runs robosuite's controller, a bad
        state the stock order. ``par``: the fused policy substep's parameters (None: robosuite
        ran that substep; they are built here).
        """
        from crest_train.envs.fast_osc import bad_state, osc_substep

        m, d, c, robot, gripper = k.m, k.d, k.controller, k.robot, k.gripper
        qpos, qvel, ctrl, sim = k.qpos, k.qvel, k.ctrl, k.sim
        mj_step1, mj_step2, last = k.mj_step1, k.mj_step2, k.n_substeps - 1
        if par is None:
            gripper_action = action[k.control_dim :]
            grip_step = np.array([-1.0, 1.0]) * gripper.speed * np.sign(gripper_action)
            par = plan.params(k, c, grip_step)
        data_args, site_args, out = plan.data_args, plan.site_args, plan.out
        gripper.current_action = plan.grip_array(gripper.current_action)  # unshared
        fused_last = False
        for i in range(1, k.n_substeps):
            fused_last = False
            if bad_state(qpos, qvel):
                sim.forward()
                env._pre_action(action, False)
                sim.step()
                continue
            mj_step1(m, d)
            if i == last:  # the kinematics a snapshot records: robosuite's exact read
                k.update_controller(c)
            status = osc_substep(*data_args, *site_args, par, gripper.current_action, ctrl, out)
            if status == 0:
                fused_last = True
                self.fused_substeps += 1
            else:  # robosuite's controller on the same state (its update forward is pure)
                self.declined_substeps += 1
                env._pre_action(action, False)
            mj_step2(m, d)
        if fused_last:  # the fused torques, where run_controller / control leave them
            n = plan.n
            c.torques, robot.torques = out[:n].copy(), out[n:].copy()
            c.new_update = True

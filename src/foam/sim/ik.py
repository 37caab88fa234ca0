"""Differential IK with mink on the recorded model: one frame task per active arm's tcp, a
posture task toward home, joint and velocity limits; every other dof is held exactly."""

from __future__ import annotations

from dataclasses import dataclass

import mink
import mujoco
import numpy as np

from foam.sim.handles import Sim


@dataclass(frozen=True)
class IKConfig:
    """Solver settings.

    Attributes:
        iterations: solver iterations per control step (targets move a few mm per step).
        position_cost, orientation_cost: frame-task weights.
        posture_cost: pull toward home, resolving the arm's redundancy near singularities.
        max_joint_speed: joint velocity limit (rad/s).
        damping: Levenberg-Marquardt damping of the QP.
    """

    iterations: int = 2
    position_cost: float = 1.0
    orientation_cost: float = 0.5
    posture_cost: float = 2e-3
    max_joint_speed: float = 2.5
    damping: float = 1e-4


class ArmIK:
    """Turns tcp pose targets into joint targets for the arms given at construction."""

    def __init__(self, sim: Sim, sides: tuple[str, ...], config: IKConfig = IKConfig()):
        self.sim = sim
        self.sides = sides
        self.config = config
        model = sim.model
        self.configuration = mink.Configuration(model)
        self.tasks = {side: mink.FrameTask(f"{side}/tcp", "site", position_cost=config.position_cost,
                                           orientation_cost=config.orientation_cost, lm_damping=1e-3)
                      for side in sides}
        self.posture = mink.PostureTask(model, cost=config.posture_cost)
        q_home = sim.data.qpos.copy()
        for arm in sim.arms.values():
            q_home[arm.qpos] = arm.home
        self.posture.set_target(q_home)
        moving = np.concatenate([sim.arms[side].dof for side in sides])
        frozen = sorted(set(range(model.nv)) - set(moving.tolist()))
        self.constraints = [mink.DofFreezingTask(model, dof_indices=frozen)] if frozen else []
        joint_names = [model.joint(int(model.dof_jntid[dof])).name for dof in moving]
        self.limits = [mink.ConfigurationLimit(model),
                       mink.VelocityLimit(model, {name: config.max_joint_speed for name in joint_names})]
        self.q = sim.data.qpos.copy()

    def reset(self, q: np.ndarray) -> None:
        """Start from a full qpos (e.g. the measured state)."""
        self.q = q.copy()

    def solve(self, targets: dict[str, tuple[np.ndarray, np.ndarray]], dt: float) -> dict[str, np.ndarray]:
        """Joint targets per arm after tracking ``targets`` (side -> (position, rotation matrix))."""
        for side, (pos, rot) in targets.items():
            self.tasks[side].set_target(mink.SE3.from_rotation_and_translation(mink.SO3.from_matrix(rot), pos))
        self.configuration.update(self.q)
        tasks = [self.tasks[side] for side in targets] + [self.posture]
        step = dt / self.config.iterations
        for _ in range(self.config.iterations):
            velocity = mink.solve_ik(self.configuration, tasks, step, "daqp", damping=self.config.damping,
                                     limits=self.limits, constraints=self.constraints)
            self.configuration.integrate_inplace(velocity, step)
        self.q = self.configuration.q.copy()
        return {side: self.q[self.sim.arms[side].qpos].copy() for side in self.sides}

    def tracking_error(self, side: str) -> float:
        """Position error (m) of the last solve for ``side``."""
        return float(np.linalg.norm(self.tasks[side].compute_error(self.configuration)[:3]))


def forward_tcp(model: mujoco.MjModel, qpos: np.ndarray, site: int) -> tuple[np.ndarray, np.ndarray]:
    """tcp pose for an arbitrary qpos, without touching the simulation's data."""
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    return data.site_xpos[site].copy(), data.site_xmat[site].reshape(3, 3).copy()

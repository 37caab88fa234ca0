"""Scripted experts: a plan (per-arm tcp waypoints, data) and a tracker (min-jerk timing,
slerp, mink IK in the recorded model) that emits absolute joint targets each control step."""

from __future__ import annotations

from dataclasses import dataclass, field

import mink
import numpy as np

from foam.sim.handles import Sim
from foam.sim.ik import ArmIK, IKConfig, forward_tcp
from foam.sim.robot import ARM_DOF
from foam.sim.scene import CONTROL_HZ


@dataclass(frozen=True)
class Waypoint:
    """Reach ``pos``/``rot`` (tcp, world frame) with the gripper at ``gripper`` over ``steps``.

    A waypoint with ``joints`` is reached in joint space instead (no IK), which returns an arm
    to exactly its home posture rather than to another posture with the same tcp pose. One
    marked ``via_joints`` is solved by IK when the plan starts and then reached in joint space:
    large reorienting moves (home to a frontal grasp) stay smooth and collision-free that way,
    while short Cartesian segments keep straight tcp paths where contact happens.
    """

    pos: np.ndarray | None
    rot: np.ndarray | None
    gripper: float
    steps: int
    label: str = ""
    joints: np.ndarray | None = None
    via_joints: bool = False


@dataclass
class Plan:
    """Waypoints per acting arm; arms without waypoints hold their current joints."""

    arms: dict[str, list[Waypoint]] = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return max((sum(w.steps for w in waypoints) for waypoints in self.arms.values()), default=0)


def min_jerk(tau: float) -> float:
    """Smooth 0→1 timing with zero velocity and acceleration at both ends."""
    tau = min(max(tau, 0.0), 1.0)
    return tau**3 * (10 - 15 * tau + 6 * tau**2)


@dataclass
class _Segment:
    """The segment an arm is in; its start is captured from the command when it is entered."""

    index: int = -1
    pos: np.ndarray | None = None
    rot: mink.SO3 | None = None
    joints: np.ndarray | None = None
    gripper: float = 0.0


class Expert:
    """Follows a plan from the current state; ``act()`` returns the next 14-dim action.

    The plan is made from the sampled initial state, so the expert is the same function of
    the state whether the scene came from ``reset(seed)`` or from a restored initial state.
    ``action_noise`` (rad, std) perturbs joint targets for data diversity, from its own
    generator so that it never touches the env's randomness.
    """

    def __init__(self, sim: Sim, plan: Plan, ik: IKConfig = IKConfig(), action_noise: float = 0.0,
                 noise_seed: int | None = None):
        self.sim = sim
        self.step_count = 0
        self.ik = ArmIK(sim, tuple(plan.arms), ik)
        self.ik.reset(sim.data.qpos)
        self.plan = Plan({side: self._resolve_joint_moves(side, waypoints) for side, waypoints in plan.arms.items()})
        self.command = sim.robot_qpos()
        self.ends = {side: np.cumsum([w.steps for w in waypoints]) for side, waypoints in plan.arms.items()}
        self.segments = {side: _Segment() for side in plan.arms}
        self.action_noise = action_noise
        self.noise = np.random.default_rng(noise_seed)
        self.max_ik_error = 0.0

    def _resolve_joint_moves(self, side: str, waypoints: list[Waypoint]) -> list[Waypoint]:
        """Replace ``via_joints`` waypoints by joint-space ones solved from the preceding pose."""
        if not any(w.via_joints for w in waypoints):
            return waypoints
        solver = ArmIK(self.sim, (side,), IKConfig(iterations=1, max_joint_speed=20.0))
        solver.reset(self.sim.data.qpos)
        resolved = []
        for waypoint in waypoints:
            if waypoint.joints is not None:
                solver.q[self.sim.arms[side].qpos] = waypoint.joints
            elif waypoint.via_joints:
                for _ in range(150):
                    joints = solver.solve({side: (waypoint.pos, waypoint.rot)}, 0.05)[side]
                waypoint = Waypoint(None, None, waypoint.gripper, waypoint.steps, waypoint.label, joints=joints)
            else:
                solver.solve({side: (waypoint.pos, waypoint.rot)}, 0.05)
            resolved.append(waypoint)
        return resolved

    @property
    def done(self) -> bool:
        return self.step_count >= self.plan.steps

    def _enter(self, side: str, index: int) -> _Segment:
        """Capture the commanded pose, joints and gripper as the new segment's start."""
        arm = self.sim.arms[side]
        pos, rot = forward_tcp(self.sim.model, self.ik.q, arm.tcp_site)
        segment = _Segment(index, pos, mink.SO3.from_matrix(rot), self.ik.q[arm.qpos].copy(),
                           float(self.command[arm.action_slice][ARM_DOF]))
        self.segments[side] = segment
        return segment

    def act(self, observation: object = None) -> np.ndarray:
        self.step_count += 1
        targets, joint_moves, grippers = {}, {}, {}
        for side, waypoints in self.plan.arms.items():
            ends = self.ends[side]
            index = min(int(np.searchsorted(ends, self.step_count, side="left")), len(waypoints) - 1)
            segment = self.segments[side]
            if segment.index != index:
                segment = self._enter(side, index)
            waypoint = waypoints[index]
            start = 0 if index == 0 else int(ends[index - 1])
            s = min_jerk((self.step_count - start) / max(waypoint.steps, 1))
            grippers[side] = segment.gripper + s * (waypoint.gripper - segment.gripper)
            if waypoint.joints is not None:
                joint_moves[side] = segment.joints + s * (np.asarray(waypoint.joints) - segment.joints)
            else:
                pos = segment.pos + s * (waypoint.pos - segment.pos)
                targets[side] = (pos, segment.rot.interpolate(mink.SO3.from_matrix(waypoint.rot), s).as_matrix())
        joints = self.ik.solve(targets, 1.0 / CONTROL_HZ) if targets else {}
        for side in targets:
            self.max_ik_error = max(self.max_ik_error, self.ik.tracking_error(side))
        for side, q in joint_moves.items():
            self.ik.q[self.sim.arms[side].qpos] = q
            joints[side] = q
        for side, q in joints.items():
            chunk = self.command[self.sim.arms[side].action_slice]
            chunk[:ARM_DOF] = q
            chunk[ARM_DOF] = grippers[side]
        action = self.command.copy()
        if self.action_noise > 0:
            for side in joints:
                action[self.sim.arms[side].action_slice][:ARM_DOF] += self.noise.normal(0, self.action_noise, ARM_DOF)
        return action.astype(np.float32)

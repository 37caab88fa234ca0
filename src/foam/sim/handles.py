"""Names resolved to ids once after compiling; the 14-value action layout; small state helpers."""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from foam.sim.robot import ARM_DOF, ARMS, PER_ARM, RobotParams, home_joints


@dataclass(frozen=True)
class ArmHandles:
    """Index arrays of one arm into qpos, qvel, ctrl, and its sites and pads."""

    side: str
    qpos: np.ndarray  # (6,) qpos addresses of the arm joints
    dof: np.ndarray  # (6,) dof addresses
    ctrl: np.ndarray  # (6,) actuator ids
    gripper_ctrl: int
    finger_qpos: np.ndarray  # (2,) qpos addresses of the two finger slides
    finger_dof: np.ndarray
    tcp_site: int
    pad_geoms: tuple[int, int]
    half_stroke: float
    home: np.ndarray

    @property
    def action_slice(self) -> slice:
        start = ARMS.index(self.side) * PER_ARM
        return slice(start, start + PER_ARM)


def resolve_arm(model: mujoco.MjModel, side: str, robot: RobotParams) -> ArmHandles:
    joints = [model.joint(f"{side}/joint{i + 1}") for i in range(ARM_DOF)]
    fingers = [model.joint(f"{side}/finger_{f}") for f in ("a", "b")]
    return ArmHandles(
        side=side,
        qpos=np.array([j.qposadr[0] for j in joints]),
        dof=np.array([j.dofadr[0] for j in joints]),
        ctrl=np.array([model.actuator(f"{side}/joint{i + 1}").id for i in range(ARM_DOF)]),
        gripper_ctrl=model.actuator(f"{side}/gripper").id,
        finger_qpos=np.array([f.qposadr[0] for f in fingers]),
        finger_dof=np.array([f.dofadr[0] for f in fingers]),
        tcp_site=model.site(f"{side}/tcp").id,
        pad_geoms=(model.geom(f"{side}/finger_a_pad").id, model.geom(f"{side}/finger_b_pad").id),
        half_stroke=robot.arm.stroke / 2,
        home=home_joints(robot, side),
    )


class Sim:
    """A compiled model with its data and resolved handles: what predicates and experts read."""

    def __init__(self, model: mujoco.MjModel, robot: RobotParams):
        self.model = model
        self.data = mujoco.MjData(model)
        self.robot = robot
        self.arms = {side: resolve_arm(model, side, robot) for side in ARMS}

    # --- robot state in the action layout -------------------------------------------------
    def gripper_closure(self, side: str) -> float:
        """Measured closure in [0, 1] (0 open, 1 closed), the same scale as the command."""
        arm = self.arms[side]
        return float(np.clip(self.data.qpos[arm.finger_qpos].mean() / arm.half_stroke, 0.0, 1.0))

    def robot_qpos(self) -> np.ndarray:
        out = np.empty(PER_ARM * len(ARMS), dtype=np.float64)
        for side, arm in self.arms.items():
            out[arm.action_slice] = [*self.data.qpos[arm.qpos], self.gripper_closure(side)]
        return out

    def robot_qvel(self) -> np.ndarray:
        out = np.empty(PER_ARM * len(ARMS), dtype=np.float64)
        for arm in self.arms.values():
            finger_speed = self.data.qvel[arm.finger_dof].mean() / arm.half_stroke
            out[arm.action_slice] = [*self.data.qvel[arm.dof], finger_speed]
        return out

    def apply_action(self, action: np.ndarray) -> None:
        for arm in self.arms.values():
            chunk = action[arm.action_slice]
            self.data.ctrl[arm.ctrl] = chunk[:ARM_DOF]
            self.data.ctrl[arm.gripper_ctrl] = float(np.clip(chunk[ARM_DOF], 0.0, 1.0)) * arm.half_stroke

    def set_robot_home(self) -> None:
        for arm in self.arms.values():
            self.data.qpos[arm.qpos] = arm.home
            self.data.qpos[arm.finger_qpos] = 0.0
            self.data.ctrl[arm.ctrl] = arm.home
            self.data.ctrl[arm.gripper_ctrl] = 0.0

    def home_action(self) -> np.ndarray:
        action = np.zeros(PER_ARM * len(ARMS))
        for arm in self.arms.values():
            action[arm.action_slice] = [*arm.home, 0.0]
        return action

    # --- frames --------------------------------------------------------------------------
    def tcp_pose(self, side: str) -> tuple[np.ndarray, np.ndarray]:
        site = self.arms[side].tcp_site
        return self.data.site_xpos[site].copy(), self.data.site_xmat[site].reshape(3, 3).copy()

    def body_pos(self, name: str) -> np.ndarray:
        return self.data.body(name).xpos.copy()

    def body_mat(self, name: str) -> np.ndarray:
        return self.data.body(name).xmat.reshape(3, 3).copy()

    def site_pos(self, name: str) -> np.ndarray:
        return self.data.site(name).xpos.copy()

    def joint_value(self, name: str) -> float:
        return float(self.data.qpos[self.model.joint(name).qposadr[0]])

    def set_joint_value(self, name: str, value: float) -> None:
        self.data.qpos[self.model.joint(name).qposadr[0]] = value

    def set_free_pose(self, joint: str, pos: np.ndarray, quat: np.ndarray) -> None:
        address = self.model.joint(joint).qposadr[0]
        self.data.qpos[address:address + 3] = pos
        self.data.qpos[address + 3:address + 7] = quat

    def set_mocap_pose(self, body: str, pos: np.ndarray, quat: np.ndarray) -> None:
        mocap = self.model.body(body).mocapid[0]
        self.data.mocap_pos[mocap] = pos
        self.data.mocap_quat[mocap] = quat

    def in_frame(self, point: np.ndarray, side: str) -> np.ndarray:
        """A world point in the arm's tcp frame."""
        pos, mat = self.tcp_pose(side)
        return mat.T @ (point - pos)

    def geoms_touch(self, geom_a: int, body_b: int) -> bool:
        """Whether geom ``geom_a`` is in contact with any geom of body ``body_b``."""
        for contact in self.data.contact[: self.data.ncon]:
            pair = (contact.geom1, contact.geom2)
            bodies = (self.model.geom_bodyid[contact.geom1], self.model.geom_bodyid[contact.geom2])
            if geom_a in pair and body_b in bodies and self.model.geom_bodyid[geom_a] != body_b:
                return True
        return False

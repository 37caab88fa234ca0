"""The dual-arm robot: a static torso with two UR3e-kinematics arms and parallel grippers.

Every arm body frame is exactly the Denavit-Hartenberg frame of Universal Robots' published
UR3e parameters (joint i turns about the local z axis of body ``link{i}``), so the model's
forward kinematics is the DH chain by construction and a test checks it independently.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

ARMS: tuple[str, ...] = ("left", "right")
ARM_DOF = 6
# Per-arm action/observation layout: 6 joint targets then one gripper scalar.
PER_ARM = ARM_DOF + 1
ACTION_DIM = PER_ARM * len(ARMS)

# Collision bits: the robot touches the environment but not itself (adjacent UR links overlap
# at their housings, and the experts never drive one arm through the other).
ROBOT_BIT = 2
ENV_BIT = 1


@dataclass(frozen=True)
class DH:
    """Standard DH parameters of one joint: T = Rz(theta) Tz(d) Tx(a) Rx(alpha)."""

    d: float
    a: float
    alpha: float


# Universal Robots' published UR3e DH values (metres, radians).
UR3E_DH: tuple[DH, ...] = (
    DH(0.15185, 0.0, math.pi / 2),
    DH(0.0, -0.24355, 0.0),
    DH(0.0, -0.2132, 0.0),
    DH(0.13105, 0.0, math.pi / 2),
    DH(0.08535, 0.0, -math.pi / 2),
    DH(0.0921, 0.0, 0.0),
)


@dataclass(frozen=True)
class ArmParams:
    """Physical parameters of one arm and its gripper.

    Attributes:
        dh: the six DH joints.
        link_masses: UR3e published link masses (kg), links 1-6.
        link_radius: visual/collision radius of the links (m).
        joint_range: symmetric joint limit (rad) per joint; the elbow's is where the forearm
            would meet the upper arm (UR3e allows ±360° elsewhere).
        kp: position-servo stiffness per joint (N·m/rad).
        kv: servo damping per joint (N·m·s/rad).
        damping: passive joint damping (N·m·s/rad).
        armature: reflected rotor inertia per joint (kg·m²); UR joints have ~100:1 gears.
        torque_limit: actuator torque limit per joint (N·m), UR3e size-1/size-0 joints.
        gravity_compensation: the controller cancels gravity on the arm (as UR's does).
        stroke: total gripper opening (m), Robotiq 2F-85-like.
        finger_kp: finger position-servo stiffness (N/m).
        grip_force: maximum finger force (N).
        pad_friction: sliding friction of the finger pads.
        gripper_mass: mass of the gripper palm (kg).
        finger_mass: mass of each finger (kg).
    """

    dh: tuple[DH, ...] = UR3E_DH
    link_masses: tuple[float, ...] = (2.0, 3.42, 1.26, 0.8, 0.8, 0.35)
    link_radius: float = 0.04
    joint_range: tuple[float, ...] = (2 * math.pi, 2 * math.pi, 2.8, 2 * math.pi, 2 * math.pi, 2 * math.pi)
    kp: tuple[float, ...] = (3000.0, 3000.0, 1500.0, 600.0, 600.0, 300.0)
    kv: tuple[float, ...] = (120.0, 120.0, 60.0, 20.0, 20.0, 10.0)
    damping: tuple[float, ...] = (2.0, 2.0, 1.0, 0.5, 0.5, 0.5)
    armature: tuple[float, ...] = (0.2, 0.2, 0.1, 0.05, 0.05, 0.05)
    torque_limit: tuple[float, ...] = (56.0, 56.0, 28.0, 12.0, 12.0, 12.0)
    gravity_compensation: bool = True
    stroke: float = 0.085
    finger_kp: float = 1500.0
    grip_force: float = 40.0
    pad_friction: float = 1.5
    gripper_mass: float = 0.6
    finger_mass: float = 0.08

    def __post_init__(self) -> None:
        for name in ("joint_range", "link_masses", "kp", "kv", "damping", "armature", "torque_limit"):
            if len(getattr(self, name)) != ARM_DOF:
                raise ValueError(f"ArmParams.{name} needs {ARM_DOF} values, got {len(getattr(self, name))}")
        if len(self.dh) != ARM_DOF:
            raise ValueError(f"ArmParams.dh needs {ARM_DOF} joints, got {len(self.dh)}")


@dataclass(frozen=True)
class GripperGeometry:
    """Gripper dimensions (m), measured from the flange along the tool axis (+z)."""

    palm_length: float = 0.07
    palm_width: float = 0.11
    palm_depth: float = 0.05
    finger_length: float = 0.06
    finger_thickness: float = 0.012
    finger_depth: float = 0.022
    pad_thickness: float = 0.004

    @property
    def tcp_offset(self) -> float:
        """Flange to the grasp centre between the finger pads."""
        return self.palm_length + 0.6 * self.finger_length


@dataclass(frozen=True)
class RobotParams:
    """The whole robot: torso, shoulder mounts, arm and gripper parameters, home posture."""

    arm: ArmParams = field(default_factory=ArmParams)
    gripper: GripperGeometry = field(default_factory=GripperGeometry)
    shoulder: tuple[float, float, float] = (0.08, 0.08, 0.43)
    torso_size: tuple[float, float, float] = (0.09, 0.07, 0.23)
    # Home joints per arm: the gripper pointing down in front of its shoulder.
    # Home joints of the left arm (elbow up and out, gripper pointing down in front of the
    # shoulder); the right arm's home is its mirror image (``home_joints``).
    home: tuple[float, ...] = (0.2576, -1.824, -2.4494, 1.1318, 2.884, 0.0)
    rgba: tuple[float, float, float, float] = (0.72, 0.74, 0.78, 1.0)
    accent_rgba: tuple[float, float, float, float] = (0.15, 0.35, 0.65, 1.0)


def mount_quat(side: str) -> np.ndarray:
    """Base frame of an arm: z (joint 1) points sideways out of the torso, x points forward."""
    angle = -math.pi / 2 if side == "left" else math.pi / 2
    return np.array([math.cos(angle / 2), math.sin(angle / 2), 0.0, 0.0])


def mount_pos(params: RobotParams, side: str) -> np.ndarray:
    x, y, z = params.shoulder
    return np.array([x, y if side == "left" else -y, z])


def mirror_joints(q: np.ndarray) -> np.ndarray:
    """Joints of the other arm that give the pose mirrored through the x-z plane."""
    q1, q2, q3, q4, q5, q6 = q
    return np.array([math.pi - q1, -math.pi - q2, -q3, math.pi - q4, -q5, q6 - math.pi])


def home_joints(params: RobotParams, side: str) -> np.ndarray:
    home = np.array(params.home)
    return home if side == "left" else mirror_joints(home)


def _rx(angle: float) -> np.ndarray:
    return np.array([math.cos(angle / 2), math.sin(angle / 2), 0.0, 0.0])


def _link_inertia(mass: float, length: float, radius: float) -> list[float]:
    """Diagonal inertia of a solid cylinder along z (an adequate link approximation)."""
    axial = 0.5 * mass * radius**2
    transverse = mass * (3 * radius**2 + length**2) / 12
    return [transverse, transverse, axial]


def _robot_geom(body: mujoco.MjsBody, **kwargs) -> mujoco.MjsGeom:
    geom = body.add_geom(contype=ROBOT_BIT, conaffinity=ENV_BIT, **kwargs)
    return geom


def add_arm(spec: mujoco.MjSpec, parent: mujoco.MjsBody, side: str, params: RobotParams) -> None:
    """Attach one UR3e arm with its gripper under ``parent``; every name is prefixed ``side/``."""
    arm = params.arm
    base = parent.add_body(name=f"{side}/base", pos=mount_pos(params, side), quat=mount_quat(side))
    _robot_geom(base, type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.05, 0.02, 0], pos=[0, 0, -0.02],
                rgba=params.accent_rgba)
    body = base
    previous = DH(0.0, 0.0, 0.0)
    for index, joint in enumerate(arm.dh):
        # Body i sits where DH frame i-1 is: the previous joint's translation and twist.
        body = body.add_body(name=f"{side}/link{index + 1}", pos=[previous.a, 0, previous.d],
                             quat=_rx(previous.alpha))
        if arm.gravity_compensation:
            body.gravcomp = 1.0
        body.add_joint(name=f"{side}/joint{index + 1}", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1],
                       range=[-arm.joint_range[index], arm.joint_range[index]], damping=arm.damping[index],
                       armature=arm.armature[index])
        # Link geometry spans this joint's housing to the next frame (x for a, z for d).
        end = np.array([joint.a, 0.0, joint.d])
        length = float(np.linalg.norm(end))
        radius = arm.link_radius * (1.0 if index < 3 else 0.8)
        _robot_geom(body, type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[radius * 1.05, radius * 1.1, 0],
                    rgba=params.accent_rgba if index % 2 else params.rgba)
        if length > 1e-6:
            _robot_geom(body, type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[0, 0, 0, *end],
                        size=[radius * 0.85, 0, 0], rgba=params.rgba)
        body.explicitinertial = True
        body.mass = arm.link_masses[index]
        body.ipos = end / 2
        body.inertia = _link_inertia(arm.link_masses[index], max(length, 0.05), radius)
        previous = joint
    flange = body.add_body(name=f"{side}/flange", pos=[previous.a, 0, previous.d], quat=_rx(previous.alpha))
    flange.add_site(name=f"{side}/flange", size=[0.005, 0, 0])
    _add_gripper(spec, flange, side, params)
    for index in range(ARM_DOF):
        actuator = spec.add_actuator(name=f"{side}/joint{index + 1}", target=f"{side}/joint{index + 1}",
                                     trntype=mujoco.mjtTrn.mjTRN_JOINT)
        actuator.set_to_position(kp=arm.kp[index], kv=arm.kv[index])
        actuator.ctrlrange = [-arm.joint_range[index], arm.joint_range[index]]
        actuator.forcerange = [-arm.torque_limit[index], arm.torque_limit[index]]
        actuator.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE


def _add_gripper(spec: mujoco.MjSpec, flange: mujoco.MjsBody, side: str, params: RobotParams) -> None:
    """A parallel-jaw gripper along the flange's +z: palm, two fingers on coupled slides."""
    arm, geo = params.arm, params.gripper
    palm = flange.add_body(name=f"{side}/gripper")
    if arm.gravity_compensation:
        palm.gravcomp = 1.0
    palm.explicitinertial = True
    palm.mass = arm.gripper_mass
    palm.ipos = [0, 0, geo.palm_length / 2]
    palm.inertia = _link_inertia(arm.gripper_mass, geo.palm_length, geo.palm_width / 2)
    _robot_geom(palm, type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.035, 0.012, 0], pos=[0, 0, 0.012],
                rgba=params.accent_rgba)
    _robot_geom(palm, type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[geo.palm_depth / 2, geo.palm_width / 2, (geo.palm_length - 0.024) / 2],
                pos=[0, 0, 0.024 + (geo.palm_length - 0.024) / 2], rgba=(0.2, 0.2, 0.22, 1))
    palm.add_site(name=f"{side}/tcp", pos=[0, 0, geo.tcp_offset], size=[0.006, 0, 0], rgba=(1, 0, 0, 0.0))
    half_stroke = arm.stroke / 2
    for finger, sign in (("finger_a", 1.0), ("finger_b", -1.0)):
        # At q = 0 the pad's inner face is half a stroke from the centre; q closes it.
        body = palm.add_body(name=f"{side}/{finger}",
                             pos=[0, sign * (half_stroke + geo.pad_thickness + geo.finger_thickness / 2),
                                  geo.palm_length])
        if arm.gravity_compensation:
            body.gravcomp = 1.0
        body.add_joint(name=f"{side}/{finger}", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, -sign, 0],
                       range=[0, half_stroke], damping=12.0, armature=0.01)
        body.explicitinertial = True
        body.mass = arm.finger_mass
        body.ipos = [0, 0, geo.finger_length / 2]
        body.inertia = _link_inertia(arm.finger_mass, geo.finger_length, geo.finger_depth / 2)
        _robot_geom(body, type=mujoco.mjtGeom.mjGEOM_BOX,
                    size=[geo.finger_depth / 2, geo.finger_thickness / 2, geo.finger_length / 2],
                    pos=[0, 0, geo.finger_length / 2], rgba=(0.25, 0.25, 0.28, 1))
        pad = _robot_geom(body, name=f"{side}/{finger}_pad", type=mujoco.mjtGeom.mjGEOM_BOX,
                          size=[geo.finger_depth / 2, geo.pad_thickness / 2, geo.finger_length * 0.4],
                          pos=[0, -sign * (geo.finger_thickness + geo.pad_thickness) / 2, geo.finger_length * 0.6],
                          rgba=(0.05, 0.05, 0.05, 1), friction=[arm.pad_friction, 0.02, 0.001],
                          condim=4, priority=1)
        pad.solref = [0.004, 1.0]
    # Both fingers move as one (the 2F-85's linkage): finger_b follows finger_a.
    spec.add_equality(name=f"{side}/finger_coupling", type=mujoco.mjtEq.mjEQ_JOINT,
                      name1=f"{side}/finger_b", name2=f"{side}/finger_a", data=[0, 1, 0, 0, 0] + [0] * 7)
    actuator = spec.add_actuator(name=f"{side}/gripper", target=f"{side}/finger_a",
                                 trntype=mujoco.mjtTrn.mjTRN_JOINT)
    actuator.set_to_position(kp=arm.finger_kp, kv=0.0)
    actuator.ctrlrange = [0, half_stroke]
    actuator.forcerange = [-arm.grip_force, arm.grip_force]
    actuator.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE


def add_torso(body: mujoco.MjsBody, params: RobotParams) -> None:
    """The static torso between the shoulders, standing on the floor."""
    sx, sy, sz = params.torso_size
    x = params.shoulder[0] - 0.02
    _robot_geom(body, name="torso", type=mujoco.mjtGeom.mjGEOM_BOX, size=[sx, sy, sz],
                pos=[x, 0, params.shoulder[2] + 0.05 - sz], rgba=params.rgba)
    _robot_geom(body, type=mujoco.mjtGeom.mjGEOM_BOX, size=[sx * 1.05, params.shoulder[1] + 0.01, 0.04],
                pos=[x, 0, params.shoulder[2]], rgba=params.accent_rgba)

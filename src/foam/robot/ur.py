"""URRobot: a Universal Robots arm (the UR3e the simulator models) through ``ur-rtde``.

``pip install 'foam[ur]'``; the SDK is imported only when a URRobot is made. The arm runs
under RTDE's external control: ``servoJ`` once per tick with the tick's duration as its
``time`` (joint targets in rad), ``servoStop`` to stop, ``moveJ`` for the slow, planned move
home, ``getForwardKinematics`` for the tool position the workspace check uses (metres, the
robot's base frame, the active TCP). The action layout is 6 joints then one gripper closure.

A gripper is optional and separate (Robotiq grippers speak their own socket protocol):
anything with ``set_closure(value in [0, 1])`` and ``closure() -> float``. Without one the
gripper column is not sent, and the column observed is the last command, not a measurement.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from typing import Any, Protocol

import numpy as np

from foam.robot.base import JointLimits, Observation, RobotError
from foam.robot.cameras import Camera, read_cameras
from foam.robot.sim import GRIPPER_MAX_SPEED, UR3E_MAX_SPEED

__all__ = ["Gripper", "URRobot", "UR_HOME"]

# Upright, elbow up, tool pointing down: a common UR home pose (rad).
UR_HOME = (0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0)
UR_NAMES = ("joint1", "joint2", "joint3", "joint4", "joint5", "joint6", "gripper")
# servoJ: lookahead_time (s, 0.03-0.2) smooths the trajectory, gain (100-2000) stiffens it;
# ur-rtde's defaults. Its speed and acceleration arguments are unused by the controller.
SERVO_LOOKAHEAD = 0.1
SERVO_GAIN = 300
HOME_SPEED = 0.5  # rad/s
HOME_ACCELERATION = 0.5  # rad/s^2
STOP_DECELERATION = 2.0  # rad/s^2


class Gripper(Protocol):
    def set_closure(self, value: float) -> None: ...

    def closure(self) -> float: ...


class URRobot:
    """The arm at ``host``, servoed at ``hz``, with ``cameras`` (``head`` among them)."""

    def __init__(self, host: str, *, cameras: Mapping[str, Camera], hz: float = 30.0,
                 gripper: Gripper | None = None, home: Sequence[float] = UR_HOME):
        try:
            import rtde_control
            import rtde_receive
        except ModuleNotFoundError:
            raise RobotError("UR arms need ur-rtde: pip install 'foam[ur]'") from None
        self.name = f"ur:{host}"
        self.control_hz = float(hz)
        self.camera_sources = dict(cameras)
        self.cameras = tuple(self.camera_sources)
        self.gripper = gripper
        self.home_q = tuple(float(v) for v in home)
        self.limits = JointLimits(names=UR_NAMES, low=(-2 * math.pi,) * 6 + (0.0,),
                                  high=(2 * math.pi,) * 6 + (1.0,),
                                  max_speed=(*UR3E_MAX_SPEED, GRIPPER_MAX_SPEED), grippers=(6,))
        self.receive = rtde_receive.RTDEReceiveInterface(host)
        self.control = rtde_control.RTDEControlInterface(host)
        self._gripper_command = 0.0
        self._initial = None

    def observe(self) -> Observation:
        if not self.receive.isConnected():
            raise RobotError(f"{self.name}: the RTDE receive connection dropped; check the cable "
                             "and that the robot is in remote control")
        stamp = time.monotonic()
        joints = np.asarray(self.receive.getActualQ(), np.float32)
        speeds = np.asarray(self.receive.getActualQd(), np.float32)
        closure = self.gripper.closure() if self.gripper is not None else self._gripper_command
        images, oldest = read_cameras(self.camera_sources)
        qpos = np.append(joints, np.float32(closure))
        if self._initial is None:
            self._initial = qpos.astype(np.float64)
        return Observation(qpos=qpos, images=images, stamp=min(stamp, oldest),
                           qvel=np.append(speeds, np.float32(0.0)))

    def command(self, action: np.ndarray) -> None:
        joints = [float(v) for v in action[:6]]
        if not self.control.servoJ(joints, 0.5, 0.5, 1.0 / self.control_hz, SERVO_LOOKAHEAD, SERVO_GAIN):
            raise RobotError(f"{self.name}: servoJ was refused (protective stop or the control "
                             "script ended); check the teach pendant")
        self._gripper_command = float(action[6])
        if self.gripper is not None:
            self.gripper.set_closure(self._gripper_command)

    def home(self) -> None:
        self.control.servoStop(STOP_DECELERATION)
        if not self.control.moveJ(list(self.home_q), HOME_SPEED, HOME_ACCELERATION):
            raise RobotError(f"{self.name}: moveJ home was refused; check the teach pendant")

    def stop(self) -> None:
        self.control.servoStop(STOP_DECELERATION)

    def close(self) -> None:
        self.control.stopScript()
        self.control.disconnect()
        self.receive.disconnect()
        for camera in self.camera_sources.values():
            camera.close()

    def tool_positions(self, qpos: np.ndarray) -> np.ndarray:
        pose = self.control.getForwardKinematics([float(v) for v in qpos[:6]])
        return np.asarray(pose[:3], np.float64)[None]

    def episode_info(self) -> dict[str, Any]:
        return {"task": "deploy", "scenario": "ur", "category": "others", "seed": 0, "sim": False,
                "initial_state": self._initial if self._initial is not None else np.zeros(7)}

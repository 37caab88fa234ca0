"""XArmRobot: a UFACTORY xArm7 (the paper's arm) through ``xarm-python-sdk``.

``pip install 'foam[xarm]'``; the SDK is imported only when an XArmRobot is made. Units: the
API is opened with ``is_radian=True`` and every angle is passed with ``is_radian=True`` too
(the SDK's default is degrees); the tool position of ``get_forward_kinematics`` is in mm and
becomes metres here. The gripper's position runs 0 (shut) to 850 (open); the action's closure
c in [0, 1] is sent as ``850 * (1 - c)``, and only when it changed (each call is a
round trip). Motion uses servo mode (mode 1, ``set_servo_angle_j``) while deploying and
position mode (mode 0, ``set_servo_angle(wait=True)``) for the move home; ``set_state(4)``
stops. Every SDK call returns a code; a non-zero code is a RobotError naming the call.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from foam.robot.base import JointLimits, Observation, RobotError
from foam.robot.cameras import Camera, read_cameras
from foam.robot.sim import GRIPPER_MAX_SPEED

__all__ = ["XArmRobot", "XARM7_HOME"]

XARM7_NAMES = tuple(f"joint{i}" for i in range(1, 8)) + ("gripper",)
# xArm7 data sheet, degrees: J1, J3, J5, J7 +-360; J2 -118..120; J4 -11..225; J6 -97..180.
_LOW_DEG = (-360, -118, -360, -11, -360, -97, -360)
_HIGH_DEG = (360, 120, 360, 225, 360, 180, 360)
XARM7_MAX_SPEED = math.pi  # rad/s, every joint (180 deg/s)
XARM7_HOME = (0.0, 0.0, 0.0, math.radians(60), 0.0, math.radians(60), 0.0)
GRIPPER_OPEN = 850.0
GRIPPER_EPSILON = 0.01  # closure changes smaller than this are not sent
SERVO_MODE, POSITION_MODE = 1, 0
READY_STATE, STOP_STATE = 0, 4
HOME_SPEED = 0.35  # rad/s


class XArmRobot:
    """The xArm at ``host`` with ``cameras`` (``head`` among them)."""

    def __init__(self, host: str, *, cameras: Mapping[str, Camera], hz: float = 30.0,
                 gripper: bool = True, home: Sequence[float] = XARM7_HOME):
        try:
            from xarm.wrapper import XArmAPI
        except ModuleNotFoundError:
            raise RobotError("xArm arms need xarm-python-sdk: pip install 'foam[xarm]'") from None
        self.name = f"xarm:{host}"
        self.control_hz = float(hz)
        self.camera_sources = dict(cameras)
        self.cameras = tuple(self.camera_sources)
        self.has_gripper = gripper
        self.home_q = [float(v) for v in home]
        self.limits = JointLimits(
            names=XARM7_NAMES, low=(*map(math.radians, _LOW_DEG), 0.0), high=(*map(math.radians, _HIGH_DEG), 1.0),
            max_speed=(XARM7_MAX_SPEED,) * 7 + (GRIPPER_MAX_SPEED,), grippers=(7,))
        self.arm = XArmAPI(host, is_radian=True)
        self._call("clean_error")
        self._call("clean_warn")
        self._call("motion_enable", enable=True)
        if gripper:
            self._call("set_gripper_mode", 0)
            self._call("set_gripper_enable", True)
        self._servo_mode()
        self._gripper_sent: float | None = None
        self._initial = None

    def _call(self, method: str, *args, **kwargs):
        result = getattr(self.arm, method)(*args, **kwargs)
        code, value = (result[0], result[1]) if isinstance(result, tuple) else (result, None)
        if code != 0:
            raise RobotError(f"{self.name}: {method} returned code {code}; see the xArm error "
                             "code table, clear the error in xArm Studio and retry")
        return value

    def _servo_mode(self) -> None:
        self._call("set_mode", SERVO_MODE)
        self._call("set_state", READY_STATE)

    def observe(self) -> Observation:
        stamp = time.monotonic()
        joints = np.asarray(self._call("get_servo_angle", is_radian=True)[:7], np.float32)
        closure = 0.0
        if self.has_gripper:
            position = float(self._call("get_gripper_position"))
            closure = float(np.clip(1.0 - position / GRIPPER_OPEN, 0.0, 1.0))
        images, oldest = read_cameras(self.camera_sources)
        qpos = np.append(joints, np.float32(closure))
        if self._initial is None:
            self._initial = qpos.astype(np.float64)
        return Observation(qpos=qpos, images=images, stamp=min(stamp, oldest))

    def command(self, action: np.ndarray) -> None:
        self._call("set_servo_angle_j", [float(v) for v in action[:7]], is_radian=True)
        closure = float(action[7])
        if self.has_gripper and (self._gripper_sent is None or abs(closure - self._gripper_sent) >= GRIPPER_EPSILON):
            self._call("set_gripper_position", GRIPPER_OPEN * (1.0 - closure), wait=False)
            self._gripper_sent = closure

    def home(self) -> None:
        self._call("set_mode", POSITION_MODE)
        self._call("set_state", READY_STATE)
        self._call("set_servo_angle", angle=self.home_q, speed=HOME_SPEED, is_radian=True, wait=True)
        self._servo_mode()

    def stop(self) -> None:
        self._call("set_state", STOP_STATE)

    def close(self) -> None:
        self.arm.disconnect()
        for camera in self.camera_sources.values():
            camera.close()

    def tool_positions(self, qpos: np.ndarray) -> np.ndarray:
        pose = self._call("get_forward_kinematics", [float(v) for v in qpos[:7]], input_is_radian=True,
                          return_is_radian=True)
        return np.asarray(pose[:3], np.float64)[None] / 1000.0

    def episode_info(self) -> dict[str, Any]:
        return {"task": "deploy", "scenario": "xarm", "category": "others", "seed": 0, "sim": False,
                "initial_state": self._initial if self._initial is not None else np.zeros(8)}

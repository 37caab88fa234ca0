"""Recording fakes of the robot SDKs and cameras (ur-rtde, xarm-python-sdk, cv2, pyrealsense2).

Each fake mirrors the real API's names and argument order and logs every call as
``(method, args...)``, so tests assert which calls were made, in which order, in which units.
``install_*`` puts a fake module into ``sys.modules`` (via monkeypatch) where the SDK would be.
"""

from __future__ import annotations

import threading
import time
import types

import numpy as np


class FakeRTDEReceive:
    """rtde_receive.RTDEReceiveInterface: joints in rad, speeds in rad/s."""

    def __init__(self, host: str, log: list):
        self.host, self.log = host, log
        self.q = [0.1, -1.5, 1.4, -1.4, -1.6, 0.2]
        self.connected = True

    def isConnected(self) -> bool:
        return self.connected

    def getActualQ(self) -> list[float]:
        return list(self.q)

    def getActualQd(self) -> list[float]:
        return [0.0] * 6

    def disconnect(self) -> None:
        self.log.append(("receive.disconnect",))


class FakeRTDEControl:
    """rtde_control.RTDEControlInterface: servoJ(q, speed, acceleration, time, lookahead, gain)."""

    def __init__(self, host: str, log: list, receive: FakeRTDEReceive):
        self.host, self.log, self.receive = host, log, receive

    def servoJ(self, q, speed, acceleration, time, lookahead_time, gain) -> bool:
        self.log.append(("servoJ", list(q), speed, acceleration, time, lookahead_time, gain))
        self.receive.q = list(q)  # a perfect servo
        return True

    def servoStop(self, a: float = 10.0) -> None:
        self.log.append(("servoStop", a))

    def moveJ(self, q, speed=1.05, acceleration=1.4, asynchronous=False) -> bool:
        self.log.append(("moveJ", list(q), speed, acceleration))
        self.receive.q = list(q)
        return True

    def getForwardKinematics(self, q=(), tcp_offset=()) -> list[float]:
        self.log.append(("getForwardKinematics", list(q)))
        return [0.3 + q[0], 0.1, 0.2 + q[1], 0.0, 3.14, 0.0]  # metres, then the rotation vector

    def stopScript(self) -> None:
        self.log.append(("stopScript",))

    def disconnect(self) -> None:
        self.log.append(("control.disconnect",))


def install_ur(monkeypatch) -> list:
    """Fake ``rtde_control`` and ``rtde_receive`` modules; returns their shared call log."""
    log: list = []
    receivers: list[FakeRTDEReceive] = []
    receive_module = types.ModuleType("rtde_receive")
    control_module = types.ModuleType("rtde_control")

    def make_receive(host):
        receivers.append(FakeRTDEReceive(host, log))
        return receivers[-1]

    receive_module.RTDEReceiveInterface = make_receive
    control_module.RTDEControlInterface = lambda host: FakeRTDEControl(host, log, receivers[-1])
    monkeypatch.setitem(__import__("sys").modules, "rtde_receive", receive_module)
    monkeypatch.setitem(__import__("sys").modules, "rtde_control", control_module)
    return log


class FakeXArmAPI:
    """xarm.wrapper.XArmAPI opened with is_radian=True: angles in rad, positions in mm, every
    call returning a code (and a value as ``(code, value)`` for getters)."""

    instances: list[FakeXArmAPI] = []

    def __init__(self, port=None, is_radian=False, **kwargs):
        self.port, self.is_radian = port, is_radian
        self.log: list = [("XArmAPI", port, is_radian)]
        self.angles = [0.0, 0.1, 0.0, 1.0, 0.0, 1.0, 0.0]
        self.gripper = 850.0
        self.failing: str | None = None
        FakeXArmAPI.instances.append(self)

    def _record(self, name, *args, **kwargs) -> int:
        self.log.append((name, *args, *(f"{k}={v}" for k, v in sorted(kwargs.items()))))
        return 1 if name == self.failing else 0

    def clean_error(self):
        return self._record("clean_error")

    def clean_warn(self):
        return self._record("clean_warn")

    def motion_enable(self, enable=True, servo_id=None):
        return self._record("motion_enable", enable=enable)

    def set_mode(self, mode=0):
        return self._record("set_mode", mode)

    def set_state(self, state=0):
        return self._record("set_state", state)

    def set_gripper_mode(self, mode):
        return self._record("set_gripper_mode", mode)

    def set_gripper_enable(self, enable):
        return self._record("set_gripper_enable", enable)

    def get_servo_angle(self, servo_id=None, is_radian=None):
        return self._record("get_servo_angle", is_radian=is_radian), list(self.angles)

    def get_gripper_position(self):
        return self._record("get_gripper_position"), self.gripper

    def set_servo_angle_j(self, angles, speed=None, mvacc=None, mvtime=None, is_radian=None):
        self.angles = list(angles)
        return self._record("set_servo_angle_j", [round(a, 6) for a in angles], is_radian=is_radian)

    def set_servo_angle(self, servo_id=None, angle=None, speed=None, mvacc=None, is_radian=None, wait=False):
        self.angles = list(angle)
        return self._record("set_servo_angle", [round(a, 6) for a in angle], is_radian=is_radian, speed=speed,
                            wait=wait)

    def set_gripper_position(self, pos, wait=False, speed=None):
        self.gripper = float(pos)
        return self._record("set_gripper_position", round(float(pos), 3), wait=wait)

    def get_forward_kinematics(self, angles, input_is_radian=None, return_is_radian=None):
        code = self._record("get_forward_kinematics", input_is_radian=input_is_radian,
                            return_is_radian=return_is_radian)
        return code, [400.0 + 100 * angles[0], 0.0, 300.0 + 100 * angles[1], 3.14, 0.0, 0.0]  # mm, rad

    def disconnect(self):
        self._record("disconnect")


def install_xarm(monkeypatch) -> type[FakeXArmAPI]:
    FakeXArmAPI.instances = []
    package, wrapper = types.ModuleType("xarm"), types.ModuleType("xarm.wrapper")
    wrapper.XArmAPI = FakeXArmAPI
    package.wrapper = wrapper
    modules = __import__("sys").modules
    monkeypatch.setitem(modules, "xarm", package)
    monkeypatch.setitem(modules, "xarm.wrapper", wrapper)
    return FakeXArmAPI


class StaticCamera:
    """A Camera whose frame is always fresh (the protocol, without a thread)."""

    def __init__(self, name: str = "head", size=(32, 40), value: int = 100):
        self.name = name
        self.frame = np.full((*size, 3), value, np.uint8)
        self.closed = False

    def read(self):
        return self.frame, time.monotonic()

    def close(self) -> None:
        self.closed = True


class StallingSource:
    """A FrameSource that delivers ``frames`` frames, one per ``period`` s, then blocks in
    grab() (a hung driver) until closed."""

    def __init__(self, frames: int, period: float = 0.005, size=(32, 40)):
        self.frames, self.period, self.size = frames, period, size
        self.delivered = 0
        self.released = threading.Event()

    def grab(self) -> np.ndarray:
        if self.delivered >= self.frames:
            self.released.wait()
            raise RuntimeError("device closed")
        time.sleep(self.period)
        self.delivered += 1
        return np.full((*self.size, 3), self.delivered % 256, np.uint8)

    def close(self) -> None:
        self.released.set()


class FakeArm:
    """A Robot of two joints and a gripper that records every command and whether it was
    stopped; its tool sits at (q1, q2, 0.5) m. Cameras are any Camera objects."""

    def __init__(self, cameras=None, hz: float = 50.0):
        from foam.robot.base import JointLimits

        self.name = "fake:arm"
        self.control_hz = hz
        self.camera_sources = cameras if cameras is not None else {"head": StaticCamera()}
        self.cameras = tuple(self.camera_sources)
        self.limits = JointLimits(names=("joint1", "joint2", "gripper"), low=(-1.0, -1.0, 0.0),
                                  high=(1.0, 1.0, 1.0), max_speed=(100.0, 100.0, 100.0), grippers=(2,))
        self.q = np.zeros(3)
        self.commands: list[np.ndarray] = []
        self.stopped = self.closed = False

    def observe(self):
        from foam.robot.base import Observation
        from foam.robot.cameras import read_cameras

        images, oldest = read_cameras(self.camera_sources)
        return Observation(qpos=self.q.astype(np.float32), images=images, stamp=min(oldest, time.monotonic()))

    def command(self, action) -> None:
        assert not self.stopped, "commanded after stop()"
        self.commands.append(np.array(action))
        self.q = np.array(action)

    def home(self) -> None:
        self.q = np.zeros(3)

    def stop(self) -> None:
        self.stopped = True

    def close(self) -> None:
        self.closed = True
        for camera in self.camera_sources.values():
            camera.close()

    def tool_positions(self, qpos):
        return np.array([[qpos[0], qpos[1], 0.5]])

    def episode_info(self):
        return {"task": "fake", "scenario": "fake", "category": "others", "seed": 0, "sim": False,
                "initial_state": np.zeros(3)}


def install_cv2(monkeypatch, size=(4, 5)) -> list:
    """A fake ``cv2`` whose VideoCapture streams pure-blue BGR frames (a few ms apart) and
    logs its calls; returns the log."""
    calls: list = []

    class VideoCapture:
        def __init__(self, device):
            calls.append(("VideoCapture", device))

        def isOpened(self):
            return True

        def set(self, prop, value):
            calls.append(("set", prop, value))

        def read(self):
            time.sleep(0.002)
            frame = np.zeros((*size, 3), np.uint8)
            frame[..., 0] = 255  # blue, in OpenCV's BGR order
            return True, frame

        def release(self):
            calls.append(("release",))

    cv2 = types.SimpleNamespace(VideoCapture=VideoCapture, CAP_PROP_FRAME_HEIGHT=4, CAP_PROP_FRAME_WIDTH=3,
                                CAP_PROP_FPS=5, COLOR_BGR2RGB=4, cvtColor=lambda frame, code: frame[..., ::-1])
    monkeypatch.setitem(__import__("sys").modules, "cv2", cv2)
    return calls

"""Cameras behind one small protocol: a frame source grabs (blocking), a ThreadedCamera keeps
the newest frame with the time it arrived, so the control loop never waits on a device.

A stalled camera (unplugged USB, a hung driver) then shows up as a frame that gets older
while the loop keeps its rate, and the loop's staleness check stops the arm. Sources:

- :class:`OpenCVSource`: any V4L2/UVC device or video file through OpenCV (``cv2``);
- :class:`RealSenseSource`: an Intel RealSense colour stream (``pyrealsense2``).

Both libraries are optional (``pip install 'foam[cameras]'``) and imported only when used.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol

import numpy as np

from foam.robot.base import RobotError

__all__ = ["Camera", "FrameSource", "OpenCVSource", "RealSenseSource", "ThreadedCamera", "make_camera",
           "read_cameras"]


class FrameSource(Protocol):
    """A device that returns its next frame, blocking until there is one."""

    def grab(self) -> np.ndarray:
        """The next (H, W, 3) uint8 RGB frame; raises when the device fails."""

    def close(self) -> None:
        """Release the device."""


class Camera(Protocol):
    """What a robot reads: the newest frame and when it was taken, without blocking."""

    name: str

    def read(self) -> tuple[np.ndarray, float]:
        """(frame, ``time.monotonic()`` of its arrival)."""

    def close(self) -> None:
        """Stop and release."""


class ThreadedCamera:
    """Grabs from ``source`` on a daemon thread; ``read()`` returns the newest frame at once.

    The constructor waits up to ``first_frame_timeout`` seconds for a first frame (a camera
    that never delivers is an error before the arm moves). A grab that raises ends the thread;
    the frame then ages and the loop's staleness check stops the robot.
    """

    def __init__(self, name: str, source: FrameSource, first_frame_timeout: float = 5.0):
        self.name = name
        self.source = source
        self.error: BaseException | None = None
        self._frame: np.ndarray | None = None
        self._stamp = 0.0
        self._lock = threading.Lock()
        self._first = threading.Event()
        self._stopping = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"camera-{name}", daemon=True)
        self._thread.start()
        if not self._first.wait(first_frame_timeout):
            self.close()
            raise RobotError(f"camera {name!r} gave no frame in {first_frame_timeout:.0f} s"
                             + (f" ({self.error})" if self.error else "")
                             + "; check that it is connected and not used by another program")

    def _run(self) -> None:
        try:
            while not self._stopping.is_set():
                frame = self.source.grab()
                with self._lock:
                    self._frame, self._stamp = frame, time.monotonic()
                self._first.set()
        except Exception as error:  # the aging frame is the signal; keep the reason for the log
            self.error = error

    def read(self) -> tuple[np.ndarray, float]:
        with self._lock:
            if self._frame is None:
                raise RobotError(f"camera {self.name!r} has no frame yet")
            return self._frame, self._stamp

    def close(self) -> None:
        self._stopping.set()
        # A source blocked in grab() may never return; the thread is a daemon, so not joining
        # it forever is safe, and closing the device usually unblocks it.
        self.source.close()
        self._thread.join(timeout=1.0)


class OpenCVSource:
    """A camera (device index or path) through ``cv2.VideoCapture``; frames become RGB."""

    def __init__(self, device: int | str = 0, size: tuple[int, int] | None = None, fps: float | None = None):
        try:
            import cv2
        except ModuleNotFoundError:
            raise RobotError("OpenCV cameras need opencv: pip install 'foam[cameras]'") from None
        self._cv2 = cv2
        self.capture = cv2.VideoCapture(device)
        if not self.capture.isOpened():
            raise RobotError(f"OpenCV cannot open camera {device!r}; check the index (ls /dev/video*)")
        if size is not None:
            self.capture.set(cv2.CAP_PROP_FRAME_HEIGHT, size[0])
            self.capture.set(cv2.CAP_PROP_FRAME_WIDTH, size[1])
        if fps is not None:
            self.capture.set(cv2.CAP_PROP_FPS, fps)

    def grab(self) -> np.ndarray:
        ok, frame = self.capture.read()
        if not ok:
            raise RobotError("OpenCV camera returned no frame")
        return self._cv2.cvtColor(frame, self._cv2.COLOR_BGR2RGB)

    def close(self) -> None:
        self.capture.release()


class RealSenseSource:
    """The colour stream of a RealSense camera (``serial`` picks one of several), RGB8."""

    def __init__(self, serial: str | None = None, size: tuple[int, int] = (480, 640), fps: int = 30,
                 timeout_ms: int = 1000):
        try:
            import pyrealsense2 as rs
        except ModuleNotFoundError:
            raise RobotError("RealSense cameras need pyrealsense2: pip install 'foam[cameras]'") from None
        self.timeout_ms = int(timeout_ms)
        self.pipeline = rs.pipeline()
        config = rs.config()
        if serial:
            config.enable_device(serial)
        config.enable_stream(rs.stream.color, int(size[1]), int(size[0]), rs.format.rgb8, int(fps))
        self.pipeline.start(config)

    def grab(self) -> np.ndarray:
        frames = self.pipeline.wait_for_frames(self.timeout_ms)
        color = frames.get_color_frame()
        if not color:
            raise RobotError("RealSense returned a frame set without colour")
        return np.asanyarray(color.get_data()).copy()  # the SDK reuses its buffer

    def close(self) -> None:
        self.pipeline.stop()


def make_camera(spec: str) -> ThreadedCamera:
    """A camera from ``NAME=opencv:DEVICE`` or ``NAME=realsense[:SERIAL]`` (the CLI's --camera)."""
    name, sep, source = spec.partition("=")
    kind, _, argument = source.partition(":")
    if not sep or not name or kind not in ("opencv", "realsense"):
        raise ValueError(f"camera {spec!r} is not NAME=opencv:DEVICE or NAME=realsense[:SERIAL], "
                         "e.g. head=opencv:0 or wrist=realsense:123456789")
    if kind == "opencv":
        device: int | str = int(argument) if argument.isdigit() else (argument or 0)
        return ThreadedCamera(name, OpenCVSource(device))
    return ThreadedCamera(name, RealSenseSource(argument or None))


def read_cameras(cameras: dict[str, Camera]) -> tuple[dict[str, np.ndarray], float]:
    """Every camera's newest frame and the oldest of their stamps (inf with no cameras)."""
    images, oldest = {}, float("inf")
    for name, camera in cameras.items():
        images[name], stamp = camera.read()
        oldest = min(oldest, stamp)
    return images, oldest

"""The robot protocol every deployment target implements, and what it hands out.

A robot speaks in one flat action layout, the same for what it measures and what it is told:
joint positions in radians, then gripper closures in [0, 1] (0 open, 1 closed), in the order
of ``limits.names``. That is the layout of our episode files, so a deployed episode can be
replayed, relabelled or trained on like a recorded one.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = ["JointLimits", "Observation", "Robot", "RobotError"]


class RobotError(RuntimeError):
    """The robot or its SDK refused or failed a call; the message names the call and the fix."""


@dataclass(frozen=True)
class Observation:
    """One measurement of the robot.

    Attributes:
        qpos: (D,) float32 in the action layout (joints in rad, grippers in [0, 1]).
        images: camera name -> (H, W, 3) uint8 RGB frame.
        stamp: ``time.monotonic()`` when the oldest part of it (joints or any frame) was taken;
            the deploy loop stops when it grows older than its staleness limit.
        qvel: (D,) float32 joint velocities where the robot reports them, else None.
    """

    qpos: np.ndarray
    images: dict[str, np.ndarray]
    stamp: float
    qvel: np.ndarray | None = None


@dataclass(frozen=True)
class JointLimits:
    """Per-column bounds of the action layout.

    Attributes:
        names: column names (``joint1`` .. ``gripper``).
        low, high: position limits (rad; [0, 1] for grippers).
        max_speed: the fastest each column may move (rad/s; closure/s for grippers), from the
            arm's data sheet: the per-tick step clamp never exceeds ``max_speed / hz``.
        grippers: indices of the gripper columns (they snap open or shut, so no step clamp).
    """

    names: tuple[str, ...]
    low: tuple[float, ...]
    high: tuple[float, ...]
    max_speed: tuple[float, ...]
    grippers: tuple[int, ...] = field(default=())

    def __post_init__(self) -> None:
        sizes = {len(self.names), len(self.low), len(self.high), len(self.max_speed)}
        if len(sizes) != 1:
            raise ValueError(f"JointLimits fields differ in length: names {len(self.names)}, low "
                             f"{len(self.low)}, high {len(self.high)}, max_speed {len(self.max_speed)}")
        if any(lo > hi for lo, hi in zip(self.low, self.high)):
            raise ValueError(f"JointLimits: some low limit is above its high limit ({self.low}, {self.high})")
        if any(i < 0 or i >= len(self.names) for i in self.grippers):
            raise ValueError(f"JointLimits: gripper columns {self.grippers} outside 0..{len(self.names) - 1}")

    @property
    def dim(self) -> int:
        return len(self.names)


@runtime_checkable
class Robot(Protocol):
    """What ``foam deploy`` drives. Implementations: SimRobot, URRobot, XArmRobot.

    Attributes:
        name: e.g. ``sim:open_top_drawer`` or ``ur:192.168.1.10``.
        control_hz: the rate the robot's servo interface is made for (the loop's default).
        limits: the action layout's bounds.
        cameras: camera names ``observe()`` returns, ``head`` first.
    """

    name: str
    control_hz: float
    limits: JointLimits
    cameras: tuple[str, ...]

    def observe(self) -> Observation:
        """The newest measurement; never blocks on a stalled camera (its stamp ages instead)."""

    def command(self, action: np.ndarray) -> None:
        """Servo to the (already safety-filtered) target ``action`` until the next command."""

    def home(self) -> None:
        """Move to the home posture and wait until there (slow, planned motion)."""

    def stop(self) -> None:
        """Bring the arm to rest now and hold; safe to call twice or after a failure."""

    def close(self) -> None:
        """Release the connection, the cameras and their threads."""

    def tool_positions(self, qpos: np.ndarray) -> np.ndarray | None:
        """(n_tools, 3) tool-centre positions in metres, in the robot's base frame, for the
        joint targets ``qpos`` (forward kinematics); None where it cannot tell."""

    def episode_info(self) -> dict[str, Any]:
        """Episode-file metadata of a deployment: task, scenario, category, seed, sim and
        ``initial_state`` (float64, what restores the start where that is possible); ``fps``
        where the robot's time runs at its own rate (the simulator's control step), else the
        loop's rate is used."""

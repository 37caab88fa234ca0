"""Safety that does not trust the policy: every action passes here before the arm sees it.

Per control tick, in this order:

1. **non-finite** (NaN/inf) anywhere in the action: the episode stops; nothing is sent.
2. **joint limits**: each column is clipped into ``[low, high]`` (grippers into [0, 1]).
3. **joint step**: each joint moves at most ``max_joint_speed / hz`` rad from the last
   command sent (from the measured posture on the first tick); grippers are exempt.
4. **workspace**: when the tool centres of the clamped target (the robot's forward kinematics)
   leave the box, the last command is held instead.

Every change is an event ``{"step", "kind", "detail"}`` kept for the episode's metadata. The
loop adds its own stops (stale observations, overrunning ticks, a signal) to the same list.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from foam.robot.base import JointLimits

__all__ = ["SafetyConfig", "SafetyFilter", "SafetyStop"]

Box = tuple[tuple[float, float, float], tuple[float, float, float]]


@dataclass(frozen=True)
class SafetyConfig:
    """Attributes:
        max_joint_speed: rad/s cap for every joint (None: the robot's data-sheet speeds); the
            per-tick step is this over the loop rate, and never above the data sheet's.
        workspace: ((x, y, z) low, (x, y, z) high) in metres, the robot's base frame, for
            every tool centre; None turns the check off.
        stale_after_s: stop when the observation (joints or any frame) is older than this.
        max_overruns: stop when this many ticks in a row overran their time budget (K).
    """

    max_joint_speed: float | None = 1.0
    workspace: Box | None = None
    stale_after_s: float = 0.25
    max_overruns: int = 5

    def __post_init__(self) -> None:
        if self.max_joint_speed is not None and not self.max_joint_speed > 0:
            raise ValueError(f"max_joint_speed must be > 0 rad/s, got {self.max_joint_speed}")
        if not self.stale_after_s > 0 or self.max_overruns < 1:
            raise ValueError(f"need stale_after_s > 0 and max_overruns >= 1, got {self.stale_after_s}, "
                             f"{self.max_overruns}")
        if self.workspace is not None:
            low, high = (np.asarray(corner, float) for corner in self.workspace)
            if low.shape != (3,) or high.shape != (3,) or np.any(low >= high):
                raise ValueError(f"workspace {self.workspace} is not ((x0, y0, z0), (x1, y1, z1)) with "
                                 "each low below its high")


class SafetyStop(Exception):
    """The action cannot be made safe; the loop stops the arm. ``str()`` says why."""


class SafetyFilter:
    """The per-tick filter of one episode; ``events`` lists what it changed."""

    def __init__(self, limits: JointLimits, hz: float, config: SafetyConfig,
                 tool_positions: Callable[[np.ndarray], np.ndarray | None] | None = None):
        self.config = config
        self.low = np.asarray(limits.low, np.float64)
        self.high = np.asarray(limits.high, np.float64)
        speed = np.asarray(limits.max_speed, np.float64)
        if config.max_joint_speed is not None:
            speed = np.minimum(speed, config.max_joint_speed)
        self.max_step = speed / float(hz)
        self.joints = np.ones(limits.dim, bool)
        self.joints[list(limits.grippers)] = False
        self.tool_positions = tool_positions if config.workspace is not None else None
        self.events: list[dict[str, Any]] = []
        self._last: np.ndarray | None = None

    def reset(self, measured: np.ndarray) -> None:
        """Start an episode from the measured posture (the first step is limited from it)."""
        self._last = np.clip(np.asarray(measured, np.float64), self.low, self.high)

    def event(self, step: int, kind: str, detail: str) -> None:
        self.events.append({"step": int(step), "kind": kind, "detail": detail})

    def __call__(self, action: np.ndarray, step: int) -> np.ndarray:
        """The action to send at ``step``; raises SafetyStop when none may be sent."""
        assert self._last is not None, "reset() first"
        action = np.asarray(action, np.float64)
        if action.shape != self.low.shape:
            self.event(step, "bad_shape", f"action of shape {action.shape}")
            raise SafetyStop(f"action has shape {action.shape}, the robot takes {self.low.shape}")
        if not np.all(np.isfinite(action)):
            bad = np.flatnonzero(~np.isfinite(action)).tolist()
            self.event(step, "non_finite", f"columns {bad} are NaN/inf")
            raise SafetyStop(f"the policy produced NaN/inf in columns {bad} at step {step}")
        safe = np.clip(action, self.low, self.high)
        if not np.array_equal(safe, action):
            columns = np.flatnonzero(safe != action).tolist()
            self.event(step, "joint_limit", f"columns {columns} clipped into their limits")
        step_limited = np.where(self.joints, np.clip(safe, self._last - self.max_step, self._last + self.max_step),
                                safe)
        if not np.array_equal(step_limited, safe):
            jumps = np.abs(safe - self._last)
            worst = int(np.argmax(np.where(step_limited != safe, jumps, -1.0)))
            self.event(step, "joint_step", f"a {jumps[worst]:.3f} rad jump of column {worst} limited to "
                                           f"{self.max_step[worst]:.3f} rad per tick")
        safe = step_limited
        if self.tool_positions is not None:
            tools = self.tool_positions(safe)
            low, high = (np.asarray(corner, np.float64) for corner in self.config.workspace)
            if tools is not None and not np.all((tools >= low) & (tools <= high)):
                outside = np.round(tools[~np.all((tools >= low) & (tools <= high), axis=1)][0], 3).tolist()
                self.event(step, "workspace", f"tool at {outside} m would leave the box; holding")
                safe = self._last.copy()
        self._last = safe
        return safe.copy()

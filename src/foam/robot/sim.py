"""SimRobot: any benchmark task behind the robot protocol (the tests' robot and a dry run).

``command`` steps the task's env once (one 1/50 s control step of simulated time, whatever
rate the loop runs at), so a deployment on SimRobot acts exactly as ``foam eval`` does from
the same seed. ``home`` and ``stop`` need no planned motion in a simulator: ``home`` restores
the episode's initial state, ``stop`` holds the measured posture.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from foam.data.episode import STATE_NAMES
from foam.robot.base import JointLimits, Observation

__all__ = ["SimRobot", "UR3E_MAX_SPEED"]

# UR3e data sheet: base, shoulder and elbow 180 deg/s, the three wrist joints 360 deg/s.
UR3E_MAX_SPEED = (math.pi,) * 3 + (2 * math.pi,) * 3
GRIPPER_MAX_SPEED = 5.0  # closure per second: fully shut in 0.2 s


class SimRobot:
    """Task ``task`` reset with ``seed``, rendering ``cameras`` at ``image_size``."""

    def __init__(self, task: str, *, seed: int = 0, image_size: tuple[int, int] = (480, 640),
                 cameras: tuple[str, ...] = ("head",), max_steps: int = 450):
        import mujoco

        from foam.sim.env import FoamEnv
        from foam.sim.scene import CONTROL_HZ

        self.env = FoamEnv(task, image_size=image_size, cameras=cameras, max_steps=max_steps)
        self.name = f"sim:{task}"
        self.control_hz = float(CONTROL_HZ)
        self.cameras = tuple(cameras)
        self.seed = int(seed)
        space = self.env.action_space
        grippers = tuple(i for i, name in enumerate(STATE_NAMES) if name.endswith("gripper"))
        speed = [GRIPPER_MAX_SPEED if i in grippers else UR3E_MAX_SPEED[i % 7] for i in range(len(STATE_NAMES))]
        self.limits = JointLimits(names=STATE_NAMES, low=tuple(map(float, space.low)),
                                  high=tuple(map(float, space.high)), max_speed=tuple(speed), grippers=grippers)
        self._mujoco = mujoco
        self._kinematics = mujoco.MjData(self.env.sim.model)  # scratch data: FK never disturbs the episode
        self.last_info: dict[str, Any] = {}
        self._set(*self.env.reset(seed=self.seed))
        self.stopped = False

    def _set(self, observation: dict[str, Any], info: dict[str, Any]) -> None:
        self._observation, self.last_info = observation, info

    def observe(self) -> Observation:
        # Simulated time stands still between commands, so the last step's frame is current.
        observation = self._observation
        return Observation(qpos=observation["qpos"], images=observation.get("images", {}),
                           stamp=time.monotonic(), qvel=observation["qvel"])

    def command(self, action: np.ndarray) -> None:
        observation, _, _, _, info = self.env.step(action)
        self._set(observation, info)

    def home(self) -> None:
        self._set(*self.env.reset(options={"initial_state": self.env.initial_state, "seed": self.seed}))

    def stop(self) -> None:
        # Hold where the arm is: the position servos then keep it there on any later step.
        self.env.sim.apply_action(self._observation["qpos"].astype(np.float64))
        self.stopped = True

    def close(self) -> None:
        self.env.close()

    def tool_positions(self, qpos: np.ndarray) -> np.ndarray:
        """Both arms' tool centres (world frame, m) with the arm joints at ``qpos``."""
        sim, data = self.env.sim, self._kinematics
        data.qpos[:] = sim.data.qpos
        for arm in sim.arms.values():
            data.qpos[arm.qpos] = qpos[arm.action_slice][:len(arm.qpos)]
        self._mujoco.mj_kinematics(sim.model, data)
        return np.stack([data.site_xpos[arm.tcp_site] for arm in sim.arms.values()])

    def episode_info(self) -> dict[str, Any]:
        env = self.env
        return {"task": env.task.name, "instruction": env.task.instruction, "scenario": env.task.scenario,
                "category": env.task.category, "seed": self.seed, "sim": True, "fps": round(self.control_hz),
                "initial_state": env.initial_state, "success": bool(self.last_info.get("success", False))}

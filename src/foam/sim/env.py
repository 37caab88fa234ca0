"""The gymnasium Env of one task. The env alone owns time: the hold time of success,
``terminated`` and ``truncated`` at ``max_steps``."""

from __future__ import annotations

import dataclasses
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from foam.sim.handles import Sim
from foam.sim.registry import get_scenario, get_task
from foam.sim.render import CameraRenderer
from foam.sim.robot import ACTION_DIM, ARM_DOF, ARMS, PER_ARM
from foam.sim.scenario import Scenario
from foam.sim.scene import CONTROL_HZ, SUBSTEPS, WRIST_CAMERAS, SceneConfig, compiled_model

STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION


def scenario_options(scenario: Scenario, overrides: dict[str, Any] | None) -> Any:
    """The scenario's default options with ``overrides`` (field name -> value) applied.

    Raises ValueError naming the scenario and its known options for an unknown field.
    """
    try:
        return dataclasses.replace(scenario.options, **(overrides or {}))
    except TypeError as error:
        known = [f.name for f in dataclasses.fields(scenario.options)]
        raise ValueError(f"bad option for scenario {scenario.name!r} ({error}); known options: {known}") from None


class FoamEnv(gym.Env):
    """A FoAM benchmark task.

    Args:
        task: task name (see ``foam.tasks()``).
        image_size: (H, W) of every camera image.
        cameras: cameras to render each step; ``()`` renders nothing (fast expert runs).
        max_steps: episode length; ``truncated`` becomes true at this step.
        hold_steps: control steps the success predicate must hold before ``success``.
        scene: shared scene options (table, colours, lights, shadows, wrist cameras, robot).
        options: scenario options as a dict of field overrides (ranges, sizes, colours...).
        render_mode: "rgb_array" renders the first camera (or head) for ``render()``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}

    def __init__(self, task: str, image_size: tuple[int, int] = (480, 640), cameras: tuple[str, ...] = ("head",),
                 max_steps: int = 450, hold_steps: int = 10, scene: SceneConfig | None = None,
                 options: dict[str, Any] | None = None, render_mode: str | None = None):
        self.task = get_task(task)
        self.scenario = get_scenario(self.task.scenario)
        self.scene = scene if scene is not None else self.scenario.scene
        if any(camera in WRIST_CAMERAS for camera in cameras) and not self.scene.wrist_cameras:
            # Asking for a wrist camera is asking for the scene that has it (no physics change).
            self.scene = dataclasses.replace(self.scene, wrist_cameras=True)
        self.options = scenario_options(self.scenario, options)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.cameras = tuple(cameras)
        self.max_steps = int(max_steps)
        self.hold_steps = int(hold_steps)
        self.render_mode = render_mode
        self.sim = Sim(compiled_model(self.scenario, self.options, self.scene), self.scene.robot)
        for camera in self.cameras:
            if mujoco.mj_name2id(self.sim.model, mujoco.mjtObj.mjOBJ_CAMERA, camera) < 0:
                known = [self.sim.model.camera(i).name for i in range(self.sim.model.ncam)]
                raise ValueError(f"unknown camera {camera!r}; this scene has {known} "
                                 "(wrist cameras need scene=SceneConfig(wrist_cameras=True))")
        self._renderer: CameraRenderer | None = None
        self.observation_space = self._make_observation_space()
        self.action_space = self._make_action_space()
        self._step = 0
        self._held = 0
        self._seed: int | None = None
        self._initial_state: np.ndarray | None = None

    # --- spaces ---------------------------------------------------------------------------
    def _make_action_space(self) -> gym.spaces.Box:
        low = np.empty(ACTION_DIM, np.float32)
        high = np.empty(ACTION_DIM, np.float32)
        for arm in self.sim.arms.values():
            ranges = self.sim.model.jnt_range[[self.sim.model.dof_jntid[d] for d in arm.dof]]
            low[arm.action_slice] = [*ranges[:, 0], 0.0]
            high[arm.action_slice] = [*ranges[:, 1], 1.0]
        return gym.spaces.Box(low, high, dtype=np.float32)

    def _make_observation_space(self) -> gym.spaces.Dict:
        h, w = self.image_size
        spaces = {
            "qpos": gym.spaces.Box(-np.inf, np.inf, (ACTION_DIM,), np.float32),
            "qvel": gym.spaces.Box(-np.inf, np.inf, (ACTION_DIM,), np.float32),
        }
        # With no cameras there is no "images" entry at all (gymnasium rejects an empty Dict).
        if self.cameras:
            spaces["images"] = gym.spaces.Dict(
                {camera: gym.spaces.Box(0, 255, (h, w, 3), np.uint8) for camera in self.cameras})
        return gym.spaces.Dict(spaces)

    # --- gymnasium API --------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        model, data = self.sim.model, self.sim.data
        mujoco.mj_resetData(model, data)
        state = (options or {}).get("initial_state")
        if state is not None:
            state = np.asarray(state, dtype=np.float64)
            expected = mujoco.mj_stateSize(model, STATE_SPEC)
            if state.shape != (expected,):
                raise ValueError(f"initial_state has shape {state.shape}, this task's state has ({expected},): "
                                 "it was recorded for another task or scene configuration")
            mujoco.mj_setState(model, data, state, STATE_SPEC)
            self._seed = (options or {}).get("seed", seed)
        else:
            self._seed = seed
            self.sim.set_robot_home()
            self.scenario.sample(self.sim, self.task, self.options, self.scene, self.np_random)
        mujoco.mj_forward(model, data)
        self._initial_state = self.get_state()
        self._step = 0
        self._held = 0
        return self._observation(), self._info(success=False, progress=self.progress())

    def step(self, action):
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (ACTION_DIM,) or not np.all(np.isfinite(action)):
            raise ValueError(f"action must be {ACTION_DIM} finite floats [left j1..j6, left gripper, right j1..j6, "
                             f"right gripper], got shape {action.shape}")
        self.sim.apply_action(action)
        mujoco.mj_step(self.sim.model, self.sim.data, nstep=SUBSTEPS)
        self._step += 1
        # MuJoCo resets the data itself when accelerations blow up; both count as unstable.
        unstable = (self.sim.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number > 0
                    or not np.all(np.isfinite(self.sim.data.qpos)))
        # Stage 4 is the success predicate, so one progress call per step serves both.
        progress = 0 if unstable else self.progress()
        self._held = self._held + 1 if progress == 4 else 0
        success = self._held >= self.hold_steps
        info = self._info(success=success, progress=progress)
        info["unstable"] = bool(unstable)
        reward = float(progress)
        return self._observation(), reward, success or unstable, self._step >= self.max_steps, info

    def render(self):
        camera = self.cameras[0] if self.cameras else "head"
        return self._render_camera(camera)

    def render_camera(self, camera: str) -> np.ndarray:
        """The current (H, W, 3) uint8 frame of any camera of the scene, observed or not."""
        return self._render_camera(camera)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # --- helpers --------------------------------------------------------------------------
    def progress(self) -> int:
        return int(self.scenario.progress(self.sim, self.task, self.options, self.scene))

    @property
    def initial_state(self) -> np.ndarray | None:
        """The state the current episode started from (restores it with reset options)."""
        return None if self._initial_state is None else self._initial_state.copy()

    def get_state(self) -> np.ndarray:
        state = np.empty(mujoco.mj_stateSize(self.sim.model, STATE_SPEC))
        mujoco.mj_getState(self.sim.model, self.sim.data, state, STATE_SPEC)
        return state

    def _render_camera(self, camera: str) -> np.ndarray:
        if self._renderer is None:
            self._renderer = CameraRenderer(self.sim.model, *self.image_size)
        return self._renderer.render(self.sim.data, camera)

    def _observation(self) -> dict[str, Any]:
        observation = {
            "qpos": self.sim.robot_qpos().astype(np.float32),
            "qvel": self.sim.robot_qvel().astype(np.float32),
        }
        if self.cameras:
            observation["images"] = {camera: self._render_camera(camera) for camera in self.cameras}
        return observation

    def _info(self, success: bool, progress: int) -> dict[str, Any]:
        return {
            "task": self.task.name,
            "instruction": self.task.instruction,
            "seed": self._seed,
            "initial_state": self.initial_state,
            "step": self._step,
            "success": bool(success),
            "progress": progress,
        }


__all__ = ["FoamEnv", "ACTION_DIM", "ARMS", "ARM_DOF", "PER_ARM"]

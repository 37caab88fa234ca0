"""Disturbances for the robustness tests: the scene changes under the policy mid-episode.

Two kinds, after the paper's robustness experiments:

- ``distractor``: a small box (the scene's optional ``distractor`` prop, see
  ``SceneConfig.distractor``) is dropped into the workspace at a fixed control step.
- ``snatch``: the object in the gripper is pulled out of it when it is first grasped and put
  back on the table at a random spot, so the policy has to notice and grasp it again.

A disturbance is a frozen config (what, when, where) with three hooks: ``scene`` adds what it
needs to the model before compiling, ``check`` rejects a task it cannot disturb, and ``start``
returns the per-episode state, whose ``before_step(step, info)`` the evaluator calls before the
action of every control step ``step`` (``info`` is the last step's or the reset's). A change
made there is integrated by that step's physics, so the observation returned by the step is
the first to show it: the policy reacts one control step (20 ms) later, as a real one would.
Every random choice comes from the generator given to ``start`` (the evaluator derives it
from the episode seed), so a disturbed episode is as reproducible as an undisturbed one.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from collections.abc import Callable
from typing import Any, ClassVar, Protocol

import mujoco
import numpy as np

from foam.sim.handles import Sim
from foam.sim.props import yaw_quat
from foam.sim.sampling import Range
from foam.sim.scene import DISTRACTOR, DISTRACTOR_HALF, SceneConfig

__all__ = ["DISTURBANCES", "Disturbance", "DisturbanceRun", "Distractor", "Snatch", "free_props",
           "held_prop", "make_disturbance"]


class DisturbanceRun(Protocol):
    """One episode's disturbance."""

    def before_step(self, step: int, info: dict[str, Any]) -> None:
        """Called before the action of control step ``step``; may change the sim state."""

    def record(self) -> dict[str, Any]:
        """What happened, JSON-ready: at least ``kind``, ``applied`` and ``step``."""


class Disturbance(Protocol):
    name: ClassVar[str]

    def scene(self, scene: SceneConfig) -> SceneConfig:
        """The scene with whatever the disturbance needs in the model."""

    def check(self, env) -> None:
        """Raise ValueError naming the task if this disturbance cannot act in ``env``."""

    def start(self, env, rng: np.random.Generator) -> DisturbanceRun:
        """The disturbance of the episode ``env`` was just reset to."""

    def to_dict(self) -> dict[str, Any]:
        """``{"kind": name, **parameters}`` for the results' config."""


# --- sim helpers ----------------------------------------------------------------------------

def free_props(sim: Sim, exclude: tuple[str, ...] = (DISTRACTOR,)) -> list[int]:
    """Ids of the bodies on a free joint (the movable props), except those named ``exclude``."""
    model = sim.model
    bodies = [int(model.jnt_bodyid[j]) for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
    return [b for b in bodies if model.body(b).name not in exclude]


def held_prop(sim: Sim, candidates: list[int]) -> tuple[str, int] | None:
    """(arm, body id) of a candidate touched by both finger pads of one gripper, if any."""
    for side, arm in sim.arms.items():
        for body in candidates:
            if all(sim.geoms_touch(pad, body) for pad in arm.pad_geoms):
                return side, body
    return None


def _free_joint(sim: Sim, body: int) -> int:
    return int(sim.model.body_jntadr[body])


def _place(sim: Sim, body: int, pos: np.ndarray, quat: np.ndarray) -> None:
    """Teleport a free body at rest to ``pos``/``quat`` and bring derived quantities up to date."""
    joint = _free_joint(sim, body)
    qpos, dof = sim.model.jnt_qposadr[joint], sim.model.jnt_dofadr[joint]
    sim.data.qpos[qpos:qpos + 3] = pos
    sim.data.qpos[qpos + 3:qpos + 7] = quat
    sim.data.qvel[dof:dof + 6] = 0.0
    mujoco.mj_forward(sim.model, sim.data)


def _body_pose(sim: Sim, body: int) -> tuple[np.ndarray, np.ndarray]:
    joint = _free_joint(sim, body)
    qpos = sim.model.jnt_qposadr[joint]
    return sim.data.qpos[qpos:qpos + 3].copy(), sim.data.qpos[qpos + 3:qpos + 7].copy()


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.empty(4)
    mujoco.mju_mulQuat(out, a, b)
    return out


def _room(sim: Sim, xy: np.ndarray, others: list[int]) -> float:
    """Horizontal distance from ``xy`` to the nearest tcp or prop of ``others``."""
    points = [sim.tcp_pose(side)[0][:2] for side in sim.arms] + [sim.data.xpos[b][:2] for b in others]
    return float(min(np.linalg.norm(xy - p) for p in points))


def _pick_spot(draw: Callable[[], np.ndarray | None], room: Callable[[np.ndarray], float], clearance: float,
               attempts: int, fallback: np.ndarray) -> np.ndarray:
    """The first drawn spot with ``clearance`` room, else the roomiest of ``attempts`` draws.

    ``draw`` returns None for a spot it rejects outright (off the table); ``fallback`` serves
    when every draw was rejected.
    """
    best, best_room = fallback, -1.0
    for _ in range(attempts):
        xy = draw()
        if xy is None:
            continue
        gap = room(xy)
        if gap >= clearance:
            return xy
        if gap > best_room:
            best, best_room = xy, gap
    return best


def _on_table(scene: SceneConfig, xy: np.ndarray, margin: float) -> bool:
    if scene.table is None:
        return True
    centre, size = np.asarray(scene.table.centre), np.asarray(scene.table.size)
    return bool(np.all(np.abs(xy - centre) <= size / 2 - margin))


def _rounded(values: np.ndarray) -> list[float]:
    return [round(float(v), 4) for v in values]


# --- distractor ------------------------------------------------------------------------------

@dataclass(frozen=True)
class Distractor:
    """Drop the scene's distractor box into the workspace at control step ``at_step``.

    Attributes:
        at_step: the control step before whose action the box appears (0-based); an episode
            that ends earlier is not disturbed (its record says ``applied: false``).
        region_x, region_y: where the box may land (world frame, m): the tabletop in front
            of both arms by default.
        height: height of the box's bottom above the surface when it is released (m).
        clearance: least horizontal distance from either tcp and from every other prop (m),
            so the box lands among the objects, not on them or in a gripper.
        attempts: spots drawn before settling for the one farthest from everything.
    """

    name: ClassVar[str] = "distractor"
    at_step: int = 100
    region_x: Range = (0.36, 0.56)
    region_y: Range = (-0.32, 0.32)
    height: float = 0.08
    clearance: float = 0.07
    attempts: int = 100

    def __post_init__(self):
        if self.at_step < 0:
            raise ValueError(f"at_step={self.at_step} is invalid: need a control step >= 0")
        if self.height < 0 or self.clearance < 0 or self.attempts < 1:
            raise ValueError(f"invalid distractor settings {self}: need height, clearance >= 0 and attempts >= 1")

    def scene(self, scene: SceneConfig) -> SceneConfig:
        return dataclasses.replace(scene, distractor=True)

    def check(self, env) -> None:
        sim = env.unwrapped.sim
        if mujoco.mj_name2id(sim.model, mujoco.mjtObj.mjOBJ_BODY, DISTRACTOR) < 0:
            raise ValueError(f"task {env.unwrapped.task.name!r}: the distractor disturbance needs the distractor "
                             "prop in the scene (SceneConfig(distractor=True), see Distractor.scene)")

    def start(self, env, rng: np.random.Generator) -> _DistractorRun:
        self.check(env)
        return _DistractorRun(self, env.unwrapped, rng)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.name, **dataclasses.asdict(self)}


class _DistractorRun:
    def __init__(self, config: Distractor, env, rng: np.random.Generator):
        self.config = config
        self.env = env
        self.rng = rng
        self.body = env.sim.model.body(DISTRACTOR).id
        self.step: int | None = None
        self.position: np.ndarray | None = None

    def before_step(self, step: int, info: dict[str, Any]) -> None:
        if self.step is not None or step != self.config.at_step:
            return
        c, sim = self.config, self.env.sim
        others = [b for b in free_props(sim) if b != self.body]
        spot = _pick_spot(lambda: np.array([self.rng.uniform(*c.region_x), self.rng.uniform(*c.region_y)]),
                          lambda xy: _room(sim, xy, others), c.clearance, c.attempts,
                          fallback=np.array([np.mean(c.region_x), np.mean(c.region_y)]))
        z = self.env.scene.surface_height + c.height + DISTRACTOR_HALF
        self.position = np.array([*spot, z])
        _place(sim, self.body, self.position, yaw_quat(self.rng.uniform(-np.pi, np.pi)))
        self.step = step

    def record(self) -> dict[str, Any]:
        return {"kind": self.config.name, "applied": self.step is not None, "step": self.step,
                "position": None if self.position is None else _rounded(self.position)}


# --- snatch ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class Snatch:
    """Pull the grasped object out of the gripper and put it back on the table elsewhere.

    The snatch happens ``delay`` steps after the step at which the task's progress first
    reaches ``grasp_stage`` with a movable prop held between both finger pads of one
    gripper. The object goes back to the table at rest, turned by a random yaw, at a random
    spot ``min_distance``–``max_distance`` from where it started the episode (so near the
    task's workspace), on the table and ``clearance`` away from both tcps and every other prop.

    Attributes:
        grasp_stage: the progress stage meaning "grasped" (2 in the scenarios' progress).
        delay: control steps from the grasp to the snatch.
        min_distance, max_distance: how far from its initial position the object lands (m).
        clearance: least horizontal distance from either tcp and every other prop (m).
        attempts: spots drawn before settling for the one with the most room.
    """

    name: ClassVar[str] = "snatch"
    grasp_stage: int = 2
    delay: int = 0
    min_distance: float = 0.06
    max_distance: float = 0.14
    clearance: float = 0.07
    attempts: int = 200

    def __post_init__(self):
        if not 1 <= self.grasp_stage <= 4:
            raise ValueError(f"grasp_stage={self.grasp_stage} is invalid: progress stages are 1..4")
        if self.delay < 0 or self.attempts < 1 or not 0 <= self.min_distance <= self.max_distance:
            raise ValueError(f"invalid snatch settings {self}: need delay >= 0, attempts >= 1 and "
                             "0 <= min_distance <= max_distance")

    def scene(self, scene: SceneConfig) -> SceneConfig:
        return scene

    def check(self, env) -> None:
        env = env.unwrapped
        if not free_props(env.sim):
            raise ValueError(f"task {env.task.name!r} has no movable object to snatch from the gripper "
                             "(the snatch disturbance needs a prop on a free joint)")

    def start(self, env, rng: np.random.Generator) -> _SnatchRun:
        self.check(env)
        return _SnatchRun(self, env.unwrapped, rng)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.name, **dataclasses.asdict(self)}


class _SnatchRun:
    def __init__(self, config: Snatch, env, rng: np.random.Generator):
        self.config = config
        self.env = env
        self.rng = rng
        self.props = free_props(env.sim)
        # Initial poses: the object returns near where it started, resting as it rested.
        self.initial = {body: _body_pose(env.sim, body) for body in self.props}
        self.grasped_at: int | None = None
        self.held: tuple[str, int] | None = None
        self.step: int | None = None
        self.position: np.ndarray | None = None

    def before_step(self, step: int, info: dict[str, Any]) -> None:
        c, sim = self.config, self.env.sim
        if self.step is not None:
            return
        if self.grasped_at is None:
            if info.get("progress", 0) < c.grasp_stage:
                return
            held = held_prop(sim, self.props)
            if held is None:
                return
            self.grasped_at, self.held = step, held
        if step < self.grasped_at + c.delay:
            return
        body = self.held[1]
        start_pos, start_quat = self.initial[body]
        others = [b for b in self.props if b != body]

        def draw() -> np.ndarray | None:
            radius = self.rng.uniform(c.min_distance, c.max_distance)
            angle = self.rng.uniform(-np.pi, np.pi)
            xy = start_pos[:2] + radius * np.array([np.cos(angle), np.sin(angle)])
            return xy if _on_table(self.env.scene, xy, margin=0.04) else None

        spot = _pick_spot(draw, lambda xy: _room(sim, xy, others), c.clearance, c.attempts, fallback=start_pos[:2])
        # 1 mm above its resting height, so it settles without starting in contact.
        self.position = np.array([*spot, start_pos[2] + 0.001])
        quat = _quat_mul(yaw_quat(self.rng.uniform(-np.pi, np.pi)), start_quat)
        _place(sim, body, self.position, quat / np.linalg.norm(quat))
        self.step = step

    def record(self) -> dict[str, Any]:
        held = self.held
        return {"kind": self.config.name, "applied": self.step is not None, "step": self.step,
                "grasped_at": self.grasped_at, "arm": None if held is None else held[0],
                "object": None if held is None else self.env.sim.model.body(held[1]).name,
                "position": None if self.position is None else _rounded(self.position)}


DISTURBANCES: dict[str, type] = {"distractor": Distractor, "snatch": Snatch}


def make_disturbance(name: str | Disturbance | None, **settings) -> Disturbance | None:
    """A disturbance by name with its default (or given) settings; None and instances pass through."""
    if name is None or not isinstance(name, str):
        return name
    try:
        kind = DISTURBANCES[name]
    except KeyError:
        raise ValueError(f"unknown disturbance {name!r}; known: {', '.join(DISTURBANCES)}") from None
    return kind(**settings)

"""Put Stuff into the Locker (locker-based, 8 tasks): the left arm takes the named object from
its cluster and sets it on the named layer of an open-front locker with collidable shelves;
success is the object's centre inside that layer's space, at rest, released.

The objects are grasped from the front (their grasp metadata) and slid in through the open
front as they lay, fingers closing sideways, so nothing of the gripper is under the object when
it lets go; the fingers open only a little wider than the grasp, clear of the side walls.

Moved for reach (docs/benchmark.md): the spec places the locker at x ∈ [0.55, 0.65],
y ∈ [-0.15, -0.05], across the midline from the left arm, which cannot bring its tool there
(IK probe: 6.7 cm short at (0.55, -0.05) even at table height). The locker stands at
x ∈ [0.58, 0.62] (its front clear of the object row) and y ∈ [-0.03, 0.01], and the expert sets
the object ``set_offset`` to the left of the layer's middle, where the arm reaches.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from foam.sim.expert import Plan
from foam.sim.handles import Sim
from foam.sim.items import BLACK_STAPLER, CAMERA, GREEN_STAPLER, HAMMER, Item
from foam.sim.props import Locker
from foam.sim.sampling import PoseRange
from foam.sim.scenario import Scenario, TaskSpec
from foam.sim.scenarios.containers import (CONTAINER_SCENE, ContainerOptions, build_scene,
                                           container_frame, container_progress, container_success,
                                           put_plan, sample_scene)
from foam.sim.scene import SceneConfig

LOCKER_ITEMS: tuple[Item, ...] = (HAMMER, CAMERA, GREEN_STAPLER, BLACK_STAPLER)
LAYERS = ("top", "middle")


@dataclass(frozen=True)
class LockerOptions(ContainerOptions):
    """The shared container options plus the locker.

    Attributes:
        locker: the locker prop (layers, sizes, colours).
        set_offset: where the expert sets the object's centre, in the locker's frame from the
            middle of the layer's front edge: depth behind the front plane, offset to the left (m).
    """

    items: tuple[Item, ...] = LOCKER_ITEMS
    locker: Locker = field(default_factory=Locker)
    placement: PoseRange = field(default_factory=lambda: PoseRange(x=(0.58, 0.62), y=(-0.03, 0.01),
                                                                    yaw=(-0.05, 0.05)))
    set_offset: tuple[float, float] = (0.10, 0.03)
    carry_pitch: float = -0.15
    carry_yaw: float = 0.4
    clear_ahead: bool = True
    drop_gap: float = 0.006
    release_margin: float | None = 0.04

    @property
    def container(self) -> Locker:
        return self.locker

    def target_volume(self, task: TaskSpec):
        return self.locker.layer_volume(task["layer"])


def _plan(sim: Sim, task: TaskSpec, options: LockerOptions, scene: SceneConfig) -> Plan:
    locker = options.locker
    origin, rot = container_frame(sim, locker.name)
    depth, left = options.set_offset
    target = origin + rot @ np.array([locker.front_x() + depth, left, locker.layer_floor(task["layer"])])
    return put_plan(sim, task, task["object"], target, rot[:, 0], options)


SCENARIOS = (
    Scenario(name="locker", category="locker",
             grid={"layer": LAYERS, "object": tuple(item.name for item in LOCKER_ITEMS)},
             task_name="put_{object}_on_locker_{layer}_layer", instruction="Put the {object} on the locker {layer} layer",
             arms="left", options=LockerOptions(), scene=CONTAINER_SCENE, build=build_scene, sample=sample_scene,
             success=container_success, progress=container_progress, plan=_plan),
)

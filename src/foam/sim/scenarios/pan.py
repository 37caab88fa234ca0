"""Put Stuff into the Pan (others, 4 tasks): the left arm takes the named object from its
cluster and sets it into a frying pan; success is the object's centre inside the rim (up to
``Pan.space_above`` over the floor), at rest, released - an object leaning on the rim from
outside is not in the pan.

The objects are grasped from above (their grasp metadata); the expert sets the object down
with the tool pitched towards the pan (it stands where the arm cannot point straight down near
the midline) and lets go just above the rim.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from foam.sim.expert import Plan
from foam.sim.handles import Sim
from foam.sim.items import APPLE, DUCK, PIG, TEAPOT, Item
from foam.sim.props import Pan
from foam.sim.sampling import PoseRange
from foam.sim.scenario import Scenario, TaskSpec
from foam.sim.scenarios.containers import (CONTAINER_SCENE, ContainerOptions, ItemCluster, build_scene,
                                           container_frame, container_progress, container_success,
                                           put_plan, sample_scene)
from foam.sim.scene import SceneConfig

PAN_ITEMS: tuple[Item, ...] = (DUCK, APPLE, PIG, TEAPOT)
# Grasped from above, so a 2×2 grid (facing the robot): its centre's range is the spec's
# x ∈ [0.40, 0.50], y ∈ [0.15, 0.27] moved 3-8 cm nearer the robot and 5-9 cm to the left, where
# the far inner slot is reached pointing down and every slot is clear of the pan.
PAN_GRID = ItemCluster(centre_x=(0.37, 0.42), centre_y=(0.24, 0.28),
                       slots=((0.075, 0.05), (0.075, -0.05), (-0.075, 0.05), (-0.075, -0.05)),
                       yaw=(np.pi - 0.2, np.pi + 0.2))


@dataclass(frozen=True)
class PanOptions(ContainerOptions):
    """The shared container options plus the pan.

    Attributes:
        pan: the pan prop.
        drop_offset: where the expert sets the object's centre, in the pan's frame (x, y, m).
    """

    items: tuple[Item, ...] = PAN_ITEMS
    cluster: ItemCluster = PAN_GRID
    pan: Pan = field(default_factory=Pan)
    placement: PoseRange = field(default_factory=lambda: PoseRange(x=(0.40, 0.50), y=(-0.05, 0.05),
                                                                    yaw=(-0.3, 0.3)))
    drop_offset: tuple[float, float] = (0.0, 0.02)
    drop_gap: float = 0.01

    @property
    def container(self) -> Pan:
        return self.pan

    def target_volume(self, task: TaskSpec):
        return self.pan.volume()


def _plan(sim: Sim, task: TaskSpec, options: PanOptions, scene: SceneConfig) -> Plan:
    origin, _ = container_frame(sim, options.pan.name)
    # The offset is in the world's x-y (the pan's yaw only turns its handle).
    target = origin + np.array([*options.drop_offset, options.pan.rim_height])
    approach = target - sim.body_pos(f"{task.arms}/base")
    return put_plan(sim, task, task["object"], target, approach[:2], options)


SCENARIOS = (
    Scenario(name="pan", category="others", grid={"object": tuple(item.name for item in PAN_ITEMS)},
             task_name="put_{object}_into_pan", instruction="Put the {object} into the pan", arms="left",
             options=PanOptions(), scene=CONTAINER_SCENE, build=build_scene, sample=sample_scene,
             success=container_success, progress=container_progress, plan=_plan),
)

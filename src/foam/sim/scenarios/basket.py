"""Put Stuff into the Basket (others, 4 tasks): the left arm takes the named object from its
cluster and drops it into an open basket; success is the object's centre inside the basket
(within the walls, below the rim), at rest, released.

The objects are grasped from the front (their grasp metadata) and carried as they lay, in over
the basket's near wall, and let go just above the rim. The basket stands at x ∈ [0.58, 0.63]
of the spec's [0.55, 0.65], where its near wall is clear of the object row, and the expert
drops the object left of the middle, where the arm reaches.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from foam.sim.expert import Plan
from foam.sim.handles import Sim
from foam.sim.items import Item
from foam.sim.props import Basket
from foam.sim.sampling import PoseRange
from foam.sim.scenario import Scenario, TaskSpec
from foam.sim.scenarios.containers import (CONTAINER_SCENE, ContainerOptions, build_scene,
                                           container_frame, container_progress, container_success,
                                           put_plan, sample_scene)
from foam.sim.scenarios.locker import LOCKER_ITEMS
from foam.sim.scene import SceneConfig


@dataclass(frozen=True)
class BasketOptions(ContainerOptions):
    """The shared container options plus the basket.

    Attributes:
        basket: the basket prop.
        drop_offset: where the expert drops the object's centre, in the basket's frame (x, y, m):
            off the middle towards the acting arm, which keeps the reach comfortable.
    """

    items: tuple[Item, ...] = LOCKER_ITEMS
    basket: Basket = field(default_factory=Basket)
    placement: PoseRange = field(default_factory=lambda: PoseRange(x=(0.58, 0.63), y=(-0.05, 0.05),
                                                                    yaw=(-0.1, 0.1)))
    drop_offset: tuple[float, float] = (0.0, 0.06)
    drop_gap: float = 0.03

    @property
    def container(self) -> Basket:
        return self.basket

    def target_volume(self, task: TaskSpec):
        return self.basket.volume()


def _plan(sim: Sim, task: TaskSpec, options: BasketOptions, scene: SceneConfig) -> Plan:
    origin, rot = container_frame(sim, options.basket.name)
    target = origin + rot @ np.array([*options.drop_offset, options.basket.wall_height])
    return put_plan(sim, task, task["object"], target, rot[:, 0], options)


SCENARIOS = (
    Scenario(name="basket", category="others", grid={"object": tuple(item.name for item in LOCKER_ITEMS)},
             task_name="put_{object}_into_basket", instruction="Put the {object} into the basket", arms="left",
             options=BasketOptions(), scene=CONTAINER_SCENE, build=build_scene, sample=sample_scene,
             success=container_success, progress=container_progress, plan=_plan),
)

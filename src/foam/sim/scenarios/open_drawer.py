"""Open Cabinet Drawer (cabinet-based, 3 tasks): the right arm grasps the named drawer's handle
and pulls it open; success is that drawer ≥ 0.10 m out with the others ≤ 0.03 m."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from foam.sim.expert import Plan
from foam.sim.handles import Sim
from foam.sim.scenario import Scenario, TaskSpec
from foam.sim.scenarios.cabinet import (CABINET_SCENE, DRAWERS, CabinetOptions, build_cabinet, drawer_opening,
                                        gripper_touches, place_cabinet, pull_open)
from foam.sim.scene import SceneConfig
from foam.sim.skills import OPEN, go_home


@dataclass(frozen=True)
class OpenDrawerOptions(CabinetOptions):
    """Attributes: open_min / others_max — success thresholds (m); pull — expert pull distance."""

    open_min: float = 0.10
    others_max: float = 0.03
    pull: float = 0.15


def _success(sim: Sim, task: TaskSpec, options: OpenDrawerOptions, scene: SceneConfig) -> bool:
    cabinet, target = options.cabinet, task["drawer"]
    if drawer_opening(sim, cabinet, target) < options.open_min:
        return False
    return all(drawer_opening(sim, cabinet, d) <= options.others_max for d in cabinet.drawers if d != target)


def _progress(sim: Sim, task: TaskSpec, options: OpenDrawerOptions, scene: SceneConfig) -> int:
    cabinet, drawer = options.cabinet, task["drawer"]
    if _success(sim, task, options, scene):
        return 4
    if drawer_opening(sim, cabinet, drawer) > 0.03:
        return 3
    if gripper_touches(sim, "right", f"{cabinet.name}/{drawer}"):
        return 2
    tcp, _ = sim.tcp_pose("right")
    return 1 if np.linalg.norm(tcp - sim.site_pos(cabinet.handle_site(drawer))) < 0.05 else 0


def _plan(sim: Sim, task: TaskSpec, options: OpenDrawerOptions, scene: SceneConfig) -> Plan:
    home_pos, home_rot = sim.tcp_pose("right")
    waypoints = pull_open(sim, options, task["drawer"], options.pull)
    waypoints += go_home(home_pos, home_rot, sim.arms["right"].home, OPEN, options.timing.home)
    return Plan({"right": waypoints})


SCENARIOS = (
    Scenario(name="open_drawer", category="cabinet", grid={"drawer": DRAWERS},
             task_name="open_{drawer}_drawer", instruction="Open the cabinet {drawer} drawer", arms="right",
             options=OpenDrawerOptions(), scene=CABINET_SCENE, build=build_cabinet, sample=place_cabinet, success=_success,
             progress=_progress, plan=_plan),
)

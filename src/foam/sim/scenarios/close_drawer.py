"""Close Cabinet Drawer (cabinet-based, 3 tasks): the named drawer starts 0.12–0.15 m open;
the right arm pushes its front shut with closed fingers; success is that drawer ≤ 0.015 m."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from foam.sim.expert import Plan
from foam.sim.handles import Sim
from foam.sim.sampling import Range, uniform
from foam.sim.scenario import Scenario, TaskSpec
from foam.sim.scenarios.cabinet import (CABINET_SCENE, DRAWERS, CabinetOptions, build_cabinet, drawer_opening,
                                        place_cabinet, pull_direction)
from foam.sim.scene import SceneConfig
from foam.sim.skills import CLOSED, go_home, push, reach_pitch


@dataclass(frozen=True)
class CloseDrawerOptions(CabinetOptions):
    """Attributes: start_open — initial opening range of the target drawer (m);
    closed_max — success threshold (m); push_offset — lateral offset of the push point from
    the handle (m), so the fingers press on the front panel beside it; overpush — how far past
    closed the expert aims (m), so compliance still shuts it."""

    start_open: Range = (0.12, 0.15)
    closed_max: float = 0.015
    push_offset: float = 0.095
    overpush: float = 0.01


def _sample(sim: Sim, task: TaskSpec, options: CloseDrawerOptions, scene: SceneConfig,
            rng: np.random.Generator) -> None:
    place_cabinet(sim, task, options, scene, rng)
    sim.set_joint_value(options.cabinet.drawer_joint(task["drawer"]), uniform(rng, options.start_open))


def _success(sim: Sim, task: TaskSpec, options: CloseDrawerOptions, scene: SceneConfig) -> bool:
    return drawer_opening(sim, options.cabinet, task["drawer"]) <= options.closed_max


def _progress(sim: Sim, task: TaskSpec, options: CloseDrawerOptions, scene: SceneConfig) -> int:
    opening = drawer_opening(sim, options.cabinet, task["drawer"])
    if opening <= options.closed_max:
        return 4
    if opening < 0.06:
        return 3
    if opening < options.start_open[0] - 0.02:
        return 2
    tcp, _ = sim.tcp_pose("right")
    front = sim.site_pos(options.cabinet.front_site(task["drawer"]))
    return 1 if np.linalg.norm(tcp - front) < 0.15 else 0


def _plan(sim: Sim, task: TaskSpec, options: CloseDrawerOptions, scene: SceneConfig) -> Plan:
    cabinet, drawer = options.cabinet, task["drawer"]
    home_pos, home_rot = sim.tcp_pose("right")
    u = pull_direction(sim, cabinet)
    lateral = np.cross([0.0, 0.0, 1.0], u)
    # Press beside the handle on the side nearer the robot's midline, where the arm reaches.
    contact = sim.site_pos(cabinet.front_site(drawer)) + options.push_offset * lateral * np.sign(lateral[1] or 1.0)
    opening = drawer_opening(sim, cabinet, drawer)
    tip = sim.robot.gripper.finger_length * 0.4
    waypoints = push(contact, -u, opening + options.overpush, tip_offset=tip, pitch=reach_pitch(contact[2], sim.robot.shoulder[2], low=options.min_pitch), yaw=options.approach_yaw, timing=options.timing)
    waypoints += go_home(home_pos, home_rot, sim.arms["right"].home, CLOSED, options.timing.home)
    return Plan({"right": waypoints})


SCENARIOS = (
    Scenario(name="close_drawer", category="cabinet", grid={"drawer": DRAWERS},
             task_name="close_{drawer}_drawer", instruction="Close the cabinet {drawer} drawer", arms="right",
             options=CloseDrawerOptions(), scene=CABINET_SCENE, build=build_cabinet, sample=_sample, success=_success,
             progress=_progress, plan=_plan),
)

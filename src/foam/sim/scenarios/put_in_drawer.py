"""Put Stuff into the Cabinet Bottom Drawer (cabinet-based, 8 tasks): the bottom drawer stands
open 0.20 m; the named arm picks the named object (apple, banana, blue or green bottle) from the
floor on its side and lets it down into the drawer; success is the object's centre inside the
drawer box, at rest, released.

The cabinet stands in front of the robot (not to its right, as in Open and Close): the drawer
must be within reach of both arms, so that the left-arm, right-arm and dual-arm tasks for one
object end in the same place — the designed ambiguity of spec §3. Only the named object is in
view; the other three are parked on the floor behind the robot (one compiled model per
scenario holds all four).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from foam.sim.expert import Plan, Waypoint
from foam.sim.handles import Sim
from foam.sim.items import APPLE, BANANA, BLUE_BOTTLE, GREEN_BOTTLE, Item, find_item
from foam.sim.props import yaw_quat
from foam.sim.robot import ARMS, mount_pos
from foam.sim.sampling import PoseRange, Range, uniform
from foam.sim.scenario import Scenario, TaskSpec
from foam.sim.scenarios.cabinet import CABINET_SCENE, CabinetOptions, drawer_opening, place_cabinet, pull_direction
from foam.sim.scene import SceneConfig
from foam.sim.skills import (OPEN, Timing, go_home, grasp_from_above, leaned_down_rotation, nearest_symmetric_yaw,
                             place, tool_yaw)

OBJECTS = ("apple", "banana", "blue_bottle", "green_bottle")
DRAWER = "bottom"


@dataclass(frozen=True)
class PutInDrawerOptions(CabinetOptions):
    """The cabinet, the objects, where they start, and how the expert lets them into the drawer.

    Attributes:
        items: the objects (props with their grasp metadata); a task names one by its name.
        start_open: initial opening of the bottom drawer (m).
        placement: the cabinet's footprint centre and yaw: in front of the robot, near its
            midline, where both arms reach into the open drawer (docs/benchmark.md).
        item_place: where the named object starts on the floor (x, |y| on the acting arm's
            side, yaw about its length pointing away from the robot).
        park: floor point (x, y) behind the robot where the objects not in the task wait,
            ``park_spacing`` apart along x.
        rest_speed: the object's speed below which it is at rest (m/s).
        grip_fraction: a gripper with the object between its fingers holds it once its jaws
            have closed this fraction of the way to the object's grasp width.
        drop_depth: how far behind the drawer front's inner face the object's centre is let go,
            as a fraction of the opening (0.5: the middle of the exposed part). Nearer the
            robot than the middle: farther in, the placing arm's wrist meets the cabinet's
            front (link 5 on the carcass, a finger on the middle drawer's handle) as it lowers.
        drop_gap: height of the object's lowest point above the drawer floor when let go (m).
        carry_margin: how far the carried object's bottom clears the drawer front (m): with the
            placing arm's lag as it reaches across the midline, 3 cm let the leaned blue bottle
            clip the front and push the drawer in (6 of 50 dual episodes).
        lean_gain, max_lean: the placing tcp leans from vertical towards the far side by
            ``lean_gain`` rad per metre that the drop point lies across the arm's shoulder
            towards the other arm (at most ``max_lean``): a sideways-mounted arm reaches across
            the midline that way.
    """

    items: tuple[Item, ...] = (APPLE, BANANA, BLUE_BOTTLE, GREEN_BOTTLE)
    start_open: Range = (0.20, 0.20)
    placement: PoseRange = field(default_factory=lambda: PoseRange(x=(0.76, 0.82), y=(-0.03, 0.03),
                                                                    yaw=(-0.08, 0.08)))
    item_place: PoseRange = field(default_factory=lambda: PoseRange(x=(0.28, 0.36), y=(0.32, 0.37),
                                                                     yaw=(-0.4, 0.4)))
    park: tuple[float, float] = (-1.0, -1.2)
    park_spacing: float = 0.3
    rest_speed: float = 0.05
    grip_fraction: float = 0.5
    drop_depth: float = 0.25
    drop_gap: float = 0.02
    carry_margin: float = 0.05
    lean_gain: float = 8.0
    max_lean: float = 0.8
    timing: Timing = field(default_factory=lambda: Timing(reach=70, descend=35, grip=20, lift=50, transport=70,
                                                          retreat=30, home=70))

    def item(self, name: str) -> Item:
        return find_item(self.items, name)


def build_scene(spec: mujoco.MjSpec, options: PutInDrawerOptions, scene: SceneConfig) -> None:
    """The cabinet and every object (the sampler decides which one is in view)."""
    options.cabinet.build(spec.worldbody)
    for item in options.items:
        item.build(spec.worldbody)


def sample_scene(sim: Sim, task: TaskSpec, options: PutInDrawerOptions, scene: SceneConfig,
                 rng: np.random.Generator) -> None:
    """A random cabinet pose with the bottom drawer ``start_open``; the named object on the
    floor on the placing arm's side (``task["arm"]``), the others parked out of view."""
    place_cabinet(sim, task, options, scene, rng)
    sim.set_joint_value(options.cabinet.drawer_joint(DRAWER), uniform(rng, options.start_open))
    sign = 1.0 if task["arm"] == "left" else -1.0
    xy, yaw = options.item_place.sample(rng)
    for index, item in enumerate(options.items):
        if item.name == task["object"]:
            pos = np.array([xy[0], sign * xy[1], scene.surface_height + item.rest_height])
            sim.set_free_pose(item.joint, pos, yaw_quat(yaw))
        else:
            park = np.array([options.park[0] - index * options.park_spacing, options.park[1], item.rest_height])
            sim.set_free_pose(item.joint, park, yaw_quat(0.0))


def _drawer_frame(sim: Sim, options: PutInDrawerOptions) -> tuple[np.ndarray, np.ndarray]:
    body = f"{options.cabinet.name}/{DRAWER}"
    return sim.body_pos(body), sim.body_mat(body)


def in_drawer(sim: Sim, item: Item, options: PutInDrawerOptions) -> bool:
    """The object's centre lies inside the bottom drawer's box (below its side walls' top)."""
    origin, mat = _drawer_frame(sim, options)
    local = mat.T @ (sim.body_pos(item.name) - origin)
    low, high = options.cabinet.drawer_interior()
    return bool(np.all(local >= low) and np.all(local <= high))


def over_drawer(sim: Sim, item: Item, options: PutInDrawerOptions) -> bool:
    """The object's centre is above the drawer box's footprint, at any height (progress)."""
    origin, mat = _drawer_frame(sim, options)
    local = mat.T @ (sim.body_pos(item.name) - origin)
    low, high = options.cabinet.drawer_interior()
    return bool(np.all(local[:2] >= low[:2]) and np.all(local[:2] <= high[:2]) and local[2] >= low[2])


def holding(sim: Sim, side: str, item: Item, options: PutInDrawerOptions) -> bool:
    """``side``'s jaws are closed on the object: its grasp point between the pads (its grasp
    width across the closing axis, its bounding radius along the others) and the jaws closed
    ``grip_fraction`` of the way to that width."""
    grasp = sim.body_pos(item.name) + sim.body_mat(item.name) @ np.array(item.grasp.point)
    local = sim.in_frame(grasp, side)
    between = abs(local[1]) < item.grasp.width / 2 + 0.015 and abs(local[0]) < item.radius and abs(local[2]) < 0.04
    closed_on = options.grip_fraction * (1.0 - item.grasp.width / sim.robot.arm.stroke)
    return bool(between and sim.gripper_closure(side) > closed_on)


def at_rest(sim: Sim, item: Item, options: PutInDrawerOptions) -> bool:
    joint = sim.model.joint(item.joint)
    return bool(np.linalg.norm(sim.data.qvel[joint.dofadr[0]:joint.dofadr[0] + 3]) <= options.rest_speed)


def put_in(sim: Sim, task: TaskSpec, options: PutInDrawerOptions, scene: SceneConfig) -> bool:
    """Spec §4: the object's centre inside the drawer, at rest, released by both grippers."""
    item = options.item(task["object"])
    released = not any(holding(sim, side, item, options) for side in ARMS)
    return bool(released and in_drawer(sim, item, options) and at_rest(sim, item, options))


def put_in_progress(sim: Sim, task: TaskSpec, options: PutInDrawerOptions, scene: SceneConfig) -> int:
    """1 the placing tcp within 5 cm (xy) of the object's grasp point, 2 the object held, 3 held
    over the drawer or inside it, 4 success."""
    item, side = options.item(task["object"]), task["arm"]
    if put_in(sim, task, options, scene):
        return 4
    held = holding(sim, side, item, options)
    if (held and over_drawer(sim, item, options)) or in_drawer(sim, item, options):
        return 3
    if held:
        return 2
    grasp, _ = item.grasp_target(sim.body_pos(item.name), sim.body_mat(item.name))
    tcp, _ = sim.tcp_pose(side)
    return 1 if np.linalg.norm((tcp - grasp)[:2]) < 0.05 else 0


def drop_point(sim: Sim, item: Item, options: PutInDrawerOptions, opening: float) -> np.ndarray:
    """Where the object's centre is let go once the drawer is open by ``opening`` (it may still
    be shut when the plan is made): laterally centred in the drawer, ``drop_depth`` of the
    exposed part behind the front's inner face, ``drop_gap`` above the floor."""
    origin, mat = _drawer_frame(sim, options)
    cabinet = options.cabinet
    origin = origin + (opening - drawer_opening(sim, cabinet, DRAWER)) * pull_direction(sim, cabinet)
    low, _ = cabinet.drawer_interior()
    local = np.array([low[0] + options.drop_depth * (opening - cabinet.wall), 0.0,
                      low[2] + item.rest_height + options.drop_gap])
    return origin + mat @ local


def place_in_drawer(sim: Sim, side: str, item: Item, options: PutInDrawerOptions, opening: float) -> list[Waypoint]:
    """Grasp the object by its metadata, lift it clear of the drawer front, carry it over the
    drop point, lower it, let go and rise.

    Over the drawer the tcp leans across the midline as far as the drop point requires (a
    sideways-mounted arm reaches farther so), with the fingers closing along the drawer's
    depth, which keeps their closing axis level: let go, the object drops straight down
    instead of sliding off a tilted finger. An elongated object then lies across the drawer,
    pitched by the lean, so it is let go higher by the lean's drop over its length.
    """
    _, home_rot = sim.tcp_pose(side)
    grasp, object_yaw = item.grasp_target(sim.body_pos(item.name), sim.body_mat(item.name))
    yaw = nearest_symmetric_yaw(object_yaw, tool_yaw(home_rot), item.grasp.symmetry)
    u = pull_direction(sim, options.cabinet)
    across_drawer = float(np.arctan2(u[1], u[0])) + np.pi / 2
    place_yaw = nearest_symmetric_yaw(across_drawer, yaw, item.grasp.symmetry)
    shoulder_y = mount_pos(sim.robot, side)[1]
    drop = drop_point(sim, item, options, opening)
    lean = min(options.lean_gain * max(0.0, np.sign(shoulder_y) * (shoulder_y - drop[1])), options.max_lean)
    drop[2] += item.radius * np.sin(lean)
    rotation = leaned_down_rotation(place_yaw, lean, np.array([0.0, -np.sign(shoulder_y), 0.0]))
    front = sim.site_pos(options.cabinet.front_site(DRAWER))
    grasp_height = item.grasp.point[2]
    carry = front[2] + options.cabinet.drawer_half_height + options.carry_margin + item.rest_height + grasp_height
    carry += item.radius * np.sin(lean)
    waypoints = grasp_from_above(grasp, yaw, 0.0, lift=carry - grasp[2], timing=options.timing)
    waypoints += place(drop, place_yaw, grasp_height, clearance=carry - drop[2] - grasp_height,
                       timing=options.timing, rotation=rotation)
    return waypoints


def _plan(sim: Sim, task: TaskSpec, options: PutInDrawerOptions, scene: SceneConfig) -> Plan:
    side = task["arm"]
    home_pos, home_rot = sim.tcp_pose(side)
    opening = drawer_opening(sim, options.cabinet, DRAWER)
    waypoints = place_in_drawer(sim, side, options.item(task["object"]), options, opening)
    waypoints += go_home(home_pos, home_rot, sim.arms[side].home, OPEN, options.timing.home)
    return Plan({side: waypoints})


SCENARIOS = (
    Scenario(name="put_in_drawer", category="cabinet", grid={"arm": ARMS, "object": OBJECTS},
             task_name="put_{object}_in_bottom_drawer_{arm}",
             instruction="Use the {arm} arm to put the {object} into the cabinet bottom drawer", arms="{arm}",
             options=PutInDrawerOptions(), scene=CABINET_SCENE, build=build_scene, sample=sample_scene,
             success=put_in, progress=put_in_progress, plan=_plan),
)

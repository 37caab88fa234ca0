"""Dual Arm: Put Stuff into the Cabinet Bottom Drawer (dual-arm, 4 tasks): the bottom drawer
starts shut; the right arm pulls it open by its handle while the left arm picks the named object
from the floor on its side, and once the right arm has let go the left lets the object down into
the drawer; success is Put Stuff into the Cabinet Bottom Drawer's with the drawer open ≥ 0.10 m.

The scene, objects and sampler are the single-arm scenario's (the placing arm's side is the
task's ``arm``, here always the left), and the drawer ends open as far as the single-arm tasks
start: the left-arm, right-arm and dual-arm tasks for one object end in near-identical goal
images (spec §3), told apart only by the instruction.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from foam.sim.expert import Plan, Waypoint
from foam.sim.handles import Sim
from foam.sim.sampling import Range
from foam.sim.scenario import Scenario, TaskSpec
from foam.sim.scenarios.cabinet import CABINET_SCENE, drawer_opening, pull_open
from foam.sim.scenarios.put_in_drawer import (DRAWER, OBJECTS, PutInDrawerOptions, build_scene, holding, in_drawer,
                                              over_drawer, place_in_drawer, put_in, sample_scene)
from foam.sim.scene import SceneConfig
from foam.sim.skills import OPEN, Timing, go_home, wait_for


@dataclass(frozen=True)
class DualPutInDrawerOptions(PutInDrawerOptions):
    """The single-arm scene with the drawer shut.

    Attributes:
        open_min: how far the drawer must be open for success (m), as in Open Cabinet Drawer.
        pull: how far the opening arm pulls the handle (m); the drawer ends open that far (the
            handle does not slip in the fingers), as the single-arm tasks start.
        approach_yaw, min_pitch: the opening arm's tcp comes at the handle turned 1.1 rad
            towards its own side and tilted 0.7 rad down; straighter and flatter, its wrist
            cannot back off the pulled handle so near the torso, and its fingers push the
            drawer back in as it rises.
        handle_grasp: where the opening arm takes the handle, from its middle towards the
            cabinet's +y side (m): the right arm grasps nearer its own end, away from the midline.
    """

    start_open: Range = (0.0, 0.0)
    open_min: float = 0.10
    pull: float = 0.20
    approach_yaw: float = 1.1
    min_pitch: float = 0.7
    handle_grasp: float = -0.03
    timing: Timing = field(default_factory=lambda: Timing(reach=60, descend=30, grip=20, lift=40, transport=60,
                                                          retreat=30, home=60))


def _opened(sim: Sim, options: DualPutInDrawerOptions) -> bool:
    return drawer_opening(sim, options.cabinet, DRAWER) >= options.open_min


def _success(sim: Sim, task: TaskSpec, options: DualPutInDrawerOptions, scene: SceneConfig) -> bool:
    return _opened(sim, options) and put_in(sim, task, options, scene)


def _progress(sim: Sim, task: TaskSpec, options: DualPutInDrawerOptions, scene: SceneConfig) -> int:
    """1 the drawer open or the object held, 2 both, 3 open with the object over or in the
    drawer, 4 success."""
    if _success(sim, task, options, scene):
        return 4
    item, opened = options.item(task["object"]), _opened(sim, options)
    held = holding(sim, task["arm"], item, options)
    if opened and (in_drawer(sim, item, options) or (held and over_drawer(sim, item, options))):
        return 3
    return int(opened) + int(held)


def _plan(sim: Sim, task: TaskSpec, options: DualPutInDrawerOptions, scene: SceneConfig) -> Plan:
    placer, opener = task["arm"], task["opener"]
    homes = {side: sim.tcp_pose(side) for side in (placer, opener)}
    opener_plan = pull_open(sim, options, DRAWER, options.pull, options.handle_grasp)
    # Back over its home position still turned and tilted as it pulled (a straight tcp path it
    # tracks), then home in joint space. The straight tcp path to the home pose, turning the
    # tool, lags and dips, and a joint-space move from over the drawer sweeps the fingers
    # down: either swept the gripper into the drawer front (pushed back to 0.10 m).
    risen = opener_plan[-1]
    opener_plan += [Waypoint(homes[opener][0], risen.rot, OPEN, options.timing.home // 2, "withdraw"),
                    Waypoint(None, None, OPEN, options.timing.home, "home", joints=sim.arms[opener].home)]
    item = options.item(task["object"])
    placer_plan = place_in_drawer(sim, placer, item, options, options.pull)
    placer_plan += go_home(*homes[placer], sim.arms[placer].home, OPEN, options.timing.home)
    # The object goes over the drawer once it is open and the opening arm has let go of it.
    placer_plan = wait_for(placer_plan, "transport", opener_plan, "release")
    return Plan({placer: placer_plan, opener: opener_plan})


SCENARIOS = (
    Scenario(name="dual_put_in_drawer", category="dual_arm", grid={"object": OBJECTS},
             derived={"arm": lambda point: "left", "opener": lambda point: "right"},
             task_name="open_drawer_put_{object}_in",
             instruction="Open the cabinet bottom drawer and put the {object} into it", arms="both",
             options=DualPutInDrawerOptions(), scene=CABINET_SCENE, build=build_scene, sample=sample_scene,
             success=_success, progress=_progress, plan=_plan),
)

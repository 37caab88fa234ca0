"""Pick Color Blocks (block-based, 8 tasks) and its unseen variant (4 tasks).

Two 2×2 clusters of cubes, one in front of each arm. The side's arm picks the named block,
lifts it and returns home holding it. The unseen scene is the same with the blue blocks made
black and the green blocks made purple (ref), never used for training by default.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from foam.sim.expert import Plan
from foam.sim.handles import Sim
from foam.sim.props import COLOURS, Block, yaw_quat
from foam.sim.robot import ARMS
from foam.sim.sampling import GridCluster, Range, uniform
from foam.sim.scenario import Scenario, TaskSpec
from foam.sim.scene import SceneConfig
from foam.sim.skills import CLOSED, Timing, go_home, grasp_from_above, nearest_symmetric_yaw, tool_yaw

SEEN_LAYOUT = ("red", "yellow", "blue", "green")
UNSEEN_LAYOUT = ("red", "yellow", "black", "purple")


@dataclass(frozen=True)
class PickBlocksOptions:
    """Scene and randomization of the block scenarios.

    Attributes:
        layout: block colour per cluster slot (far-left, far-right, near-left, near-right
            as seen from the robot); the same layout on both sides (ref).
        shuffle_colours: draw a random slot permutation per cluster at reset.
        colours: colour name -> RGBA, so any palette can be used.
        block: size, mass and friction of the cubes (the name and colour are filled in).
        centre_x, centre_abs_y: cluster centre ranges (m); y mirrored per side.
        cluster: slot spacing, jitter and yaw range.
        lift_height: how far above the table the block's bottom must be for success (m).
        grip_closure: gripper closure above which a gripper with the block between its fingers
            counts as holding it.
        timing: expert segment durations.
    """

    layout: tuple[str, ...] = SEEN_LAYOUT
    shuffle_colours: bool = False
    colours: tuple[tuple[str, tuple[float, float, float, float]], ...] = tuple(COLOURS.items())
    block: Block = field(default_factory=lambda: Block(name="", colour=""))
    centre_x: Range = (0.40, 0.47)
    centre_abs_y: Range = (0.23, 0.33)
    cluster: GridCluster = field(default_factory=GridCluster)
    lift_height: float = 0.05
    grip_closure: float = 0.3
    timing: Timing = field(default_factory=Timing)

    def blocks(self) -> list[Block]:
        return [Block(name=block_name(side, colour), colour=colour, size=self.block.size, mass=self.block.mass,
                      friction=self.block.friction) for side in ARMS for colour in self.layout]


def block_name(side: str, colour: str) -> str:
    return f"{side}_{colour}_block"


def build_blocks(spec: mujoco.MjSpec, options: PickBlocksOptions, scene: SceneConfig) -> None:
    for block in options.blocks():
        block.build(spec.worldbody, dict(options.colours))


def sample_blocks(sim: Sim, task: TaskSpec, options: PickBlocksOptions, scene: SceneConfig,
                  rng: np.random.Generator) -> None:
    z = scene.surface_height + options.block.half
    for side in ARMS:
        sign = 1.0 if side == "left" else -1.0
        centre = np.array([uniform(rng, options.centre_x), sign * uniform(rng, options.centre_abs_y)])
        colours = list(options.layout)
        if options.shuffle_colours:
            colours = [colours[i] for i in rng.permutation(len(colours))]
        for colour, (xy, yaw) in zip(colours, options.cluster.sample(rng, centre)):
            sim.set_free_pose(f"{block_name(side, colour)}/free", np.array([*xy, z]), yaw_quat(yaw))


def gripping(sim: Sim, side: str, block: str, options: PickBlocksOptions) -> bool:
    """``side``'s gripper is closed on the block: between its fingers with the jaws closed past
    a third of the stroke (a 4 cm cube stops an 8.5 cm stroke at about half)."""
    return between_fingers(sim, side, block, options) and sim.gripper_closure(side) > options.grip_closure


def near(sim: Sim, side: str, block: str) -> bool:
    """``side``'s tcp is within 5 cm of the block in the table plane (progress stage 1)."""
    tcp, _ = sim.tcp_pose(side)
    return bool(np.linalg.norm((tcp - sim.body_pos(block))[:2]) < 0.05)


def grasp_yaw(sim: Sim, block: str, tool_rotation: np.ndarray) -> float:
    """The top-grasp yaw on the block's faces nearest the tool's current yaw."""
    block_yaw = float(np.arctan2(sim.body_mat(block)[1, 0], sim.body_mat(block)[0, 0]))
    return nearest_symmetric_yaw(block_yaw, tool_yaw(tool_rotation))


def _target(task: TaskSpec) -> str:
    return block_name(task["side"], task["colour"])


def between_fingers(sim: Sim, side: str, block: str, options: PickBlocksOptions) -> bool:
    """The block's centre lies between ``side``'s finger pads (open or closed)."""
    local = sim.in_frame(sim.body_pos(block), side)
    half = options.block.half
    return abs(local[0]) < half + 0.01 and abs(local[1]) < half + 0.015 and abs(local[2]) < 0.04


def _success(sim: Sim, task: TaskSpec, options: PickBlocksOptions, scene: SceneConfig) -> bool:
    block = _target(task)
    bottom = sim.body_pos(block)[2] - options.block.half
    lifted = bottom >= scene.surface_height + options.lift_height
    return bool(lifted and between_fingers(sim, task["side"], block, options))


def _progress(sim: Sim, task: TaskSpec, options: PickBlocksOptions, scene: SceneConfig) -> int:
    block, side = _target(task), task["side"]
    if _success(sim, task, options, scene):
        return 4
    between = between_fingers(sim, side, block, options)
    if between and sim.gripper_closure(side) > options.grip_closure:
        lifted = sim.body_pos(block)[2] - options.block.half > scene.surface_height + 0.01
        return 3 if lifted else 2
    return 1 if near(sim, side, block) else 0


def _plan(sim: Sim, task: TaskSpec, options: PickBlocksOptions, scene: SceneConfig) -> Plan:
    side, block = task["side"], _target(task)
    home_pos, home_rot = sim.tcp_pose(side)
    yaw = grasp_yaw(sim, block, home_rot)
    waypoints = grasp_from_above(sim.body_pos(block), yaw, options.block.grasp_height, timing=options.timing)
    waypoints += go_home(home_pos, home_rot, sim.arms[side].home, CLOSED, options.timing.home)
    return Plan({side: waypoints})


_COMMON = dict(
    task_name="pick_{side}_{colour}_block",
    instruction="Pick the {side} {colour} block",
    arms="{side}",
    build=build_blocks,
    sample=sample_blocks,
    success=_success,
    progress=_progress,
    plan=_plan,
)

SCENARIOS = (
    Scenario(name="pick_blocks", category="block", grid={"side": ARMS, "colour": SEEN_LAYOUT},
             options=PickBlocksOptions(), **_COMMON),
    Scenario(name="pick_blocks_unseen", category="unseen", grid={"side": ARMS, "colour": ("purple", "black")},
             options=PickBlocksOptions(layout=UNSEEN_LAYOUT), **_COMMON),
)

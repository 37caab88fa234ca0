"""Cover Markers (block-based, 32 tasks): the named arm picks the named block from its side's
cluster and sets it down on one of four flat markers in a 2×2 grid between the clusters, on
that arm's side; success is the block resting on the marker, centred within 2 cm, released.

The blocks are Pick Color Blocks' (same sampler); the markers are one mocap body, so their
sampled place is part of the initial state without a recompile.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from foam.sim.expert import Plan
from foam.sim.handles import Sim
from foam.sim.robot import ARMS
from foam.sim.sampling import Range, uniform
from foam.sim.scenario import Scenario, TaskSpec
from foam.sim.scenarios.pick_blocks import (SEEN_LAYOUT, PickBlocksOptions, between_fingers, block_name,
                                            build_blocks, grasp_yaw, gripping, near, sample_blocks)
from foam.sim.scene import SceneConfig
from foam.sim.skills import OPEN, Timing, go_home, grasp_from_above, place

# Marker name -> (x, y) direction in the grid: "upper" is farther from the robot (+x), "left" is +y.
MARKERS: dict[str, tuple[int, int]] = {"upper_left": (1, 1), "upper_right": (1, -1), "lower_left": (-1, 1),
                                       "lower_right": (-1, -1)}
MARKER_BODY = "markers"


@dataclass(frozen=True)
class CoverMarkersOptions(PickBlocksOptions):
    """Pick Color Blocks' scene plus the marker grid.

    Attributes:
        marker_size: side of each flat square marker (m).
        marker_spacing: marker centres sit at ±spacing (x and y) around the grid centre (m).
        marker_thickness: drawn thickness; markers are visual only, the block rests on the table.
        marker_rgba: marker colour.
        marker_centre_x, marker_centre_abs_y: grid centre ranges (m); y on the acting arm's side.
            The spec's starting point is x ∈ [0.42, 0.47], |y| ∈ [0.01, 0.11]; a UR3e-sized arm
            pointing down cannot reach the far inner marker there (a side-mounted shoulder's
            reach narrows towards the midline), so the grid stands 10 cm nearer the robot and
            at least 5 cm off the midline (docs/benchmark.md).
        marker_clearance: minimum gap (m) between any marker and any block at reset; grid
            centres closer than that to a block are redrawn (at most ``max_draws`` times).
        cover_tolerance: block centre to marker centre, horizontally, for success (m).
        rest_height: how far the block's bottom may be from the table and still rest on it (m).
        rest_speed: the block's speed below which it is at rest (m/s).
        place_gap: height of the block's bottom above the table when the expert lets go (m).
    """

    marker_size: float = 0.03
    marker_spacing: float = 0.0375
    marker_thickness: float = 0.001
    marker_rgba: tuple[float, float, float, float] = (0.93, 0.93, 0.90, 1.0)
    marker_centre_x: Range = (0.32, 0.37)
    marker_centre_abs_y: Range = (0.05, 0.11)
    marker_clearance: float = 0.005
    max_draws: int = 100
    cover_tolerance: float = 0.02
    rest_height: float = 0.005
    rest_speed: float = 0.05
    place_gap: float = 0.003
    timing: Timing = field(default_factory=lambda: Timing(reach=75, descend=35, grip=20, lift=35, transport=70,
                                                          retreat=30, home=70))


def marker_site(marker: str) -> str:
    return f"{MARKER_BODY}/{marker}"


def _build(spec: mujoco.MjSpec, options: CoverMarkersOptions, scene: SceneConfig) -> None:
    build_blocks(spec, options, scene)
    body = spec.worldbody.add_body(name=MARKER_BODY, mocap=True)
    half = options.marker_size / 2
    for marker, (sx, sy) in MARKERS.items():
        offset = [sx * options.marker_spacing, sy * options.marker_spacing]
        # Visual only (no contact): a flat print on the table, which the block covers.
        body.add_geom(name=marker_site(marker), type=mujoco.mjtGeom.mjGEOM_BOX,
                      size=[half, half, options.marker_thickness / 2], pos=[*offset, options.marker_thickness / 2],
                      rgba=options.marker_rgba, contype=0, conaffinity=0)
        body.add_site(name=marker_site(marker), pos=[*offset, 0.0], size=[0.004, 0, 0])


def _sample(sim: Sim, task: TaskSpec, options: CoverMarkersOptions, scene: SceneConfig,
            rng: np.random.Generator) -> None:
    sample_blocks(sim, task, options, scene, rng)
    sign = 1.0 if task["arm"] == "left" else -1.0
    blocks = np.array([sim.data.qpos[sim.model.joint(b.joint).qposadr[0]:][:2] for b in options.blocks()])
    offsets = np.array(list(MARKERS.values())) * options.marker_spacing
    # Bounding circles of a marker and a (yawed) block, so no block starts on a marker.
    min_distance = (options.marker_size / 2 + options.block.half) * np.sqrt(2) + options.marker_clearance
    for _ in range(options.max_draws):
        centre = np.array([uniform(rng, options.marker_centre_x), sign * uniform(rng, options.marker_centre_abs_y)])
        gaps = np.linalg.norm((centre + offsets)[:, None, :] - blocks[None, :, :], axis=-1)
        if gaps.min() >= min_distance:
            break
    else:
        raise RuntimeError(f"no marker grid clear of the blocks in {options.max_draws} draws: widen "
                           "marker_centre_x / marker_centre_abs_y or lower marker_clearance")
    sim.set_mocap_pose(MARKER_BODY, np.array([*centre, scene.surface_height]), np.array([1.0, 0.0, 0.0, 0.0]))


def _target(task: TaskSpec) -> str:
    return block_name(task["arm"], task["colour"])


def _over_marker(sim: Sim, task: TaskSpec, options: CoverMarkersOptions) -> bool:
    offset = sim.body_pos(_target(task)) - sim.site_pos(marker_site(task["marker"]))
    return bool(np.linalg.norm(offset[:2]) <= options.cover_tolerance)


def _resting(sim: Sim, block: str, options: CoverMarkersOptions, scene: SceneConfig) -> bool:
    bottom = sim.body_pos(block)[2] - options.block.half
    joint = sim.model.joint(f"{block}/free")
    speed = np.linalg.norm(sim.data.qvel[joint.dofadr[0]:joint.dofadr[0] + 3])
    return bool(abs(bottom - scene.surface_height) <= options.rest_height and speed <= options.rest_speed)


def _success(sim: Sim, task: TaskSpec, options: CoverMarkersOptions, scene: SceneConfig) -> bool:
    block = _target(task)
    released = not any(gripping(sim, side, block, options) for side in ARMS)
    return bool(released and _over_marker(sim, task, options) and _resting(sim, block, options, scene))


def _progress(sim: Sim, task: TaskSpec, options: CoverMarkersOptions, scene: SceneConfig) -> int:
    block, arm = _target(task), task["arm"]
    if _success(sim, task, options, scene):
        return 4
    held = gripping(sim, arm, block, options)
    if _over_marker(sim, task, options) and (held or _resting(sim, block, options, scene)):
        return 3
    if held or between_fingers(sim, arm, block, options):
        return 2
    return 1 if near(sim, arm, block) else 0


def _plan(sim: Sim, task: TaskSpec, options: CoverMarkersOptions, scene: SceneConfig) -> Plan:
    arm, block = task["arm"], _target(task)
    home_pos, home_rot = sim.tcp_pose(arm)
    yaw = grasp_yaw(sim, block, home_rot)
    grasp_height = options.block.grasp_height
    goal = sim.site_pos(marker_site(task["marker"])) + np.array([0.0, 0.0, options.block.half + options.place_gap])
    waypoints = grasp_from_above(sim.body_pos(block), yaw, grasp_height, timing=options.timing)
    waypoints += place(goal, yaw, grasp_height, timing=options.timing)
    waypoints += go_home(home_pos, home_rot, sim.arms[arm].home, OPEN, options.timing.home)
    return Plan({arm: waypoints})


SCENARIOS = (
    Scenario(name="cover_markers", category="block",
             grid={"arm": ARMS, "colour": SEEN_LAYOUT, "marker": tuple(MARKERS)},
             task_name="cover_{marker}_marker_{arm}_{colour}_block",
             instruction="Use the {arm} arm to cover the {marker} marker with the {colour} block",
             arms="{arm}", options=CoverMarkersOptions(), build=_build, sample=_sample, success=_success,
             progress=_progress, plan=_plan),
)

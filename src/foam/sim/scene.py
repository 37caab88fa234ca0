"""The shared scene (floor, table, lights, cameras, robot) and the compiled-model cache.

Structural choices (colours, textures, sizes, which props exist) are settled here before
compiling and cached per (scenario, options, scene); episodes only write qpos and mocap poses.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from functools import lru_cache
from typing import TYPE_CHECKING

import mujoco

from foam.sim.props import ENV_BIT, ROBOT_BIT
from foam.sim.robot import ARMS, RobotParams, add_arm, add_torso

if TYPE_CHECKING:
    from foam.sim.scenario import Scenario

CONTROL_HZ = 50
TIMESTEP = 0.002
SUBSTEPS = round(1 / (CONTROL_HZ * TIMESTEP))


@dataclass(frozen=True)
class TableConfig:
    """A table in front of the robot. ``top`` is the height of its top surface (m)."""

    centre: tuple[float, float] = (0.47, 0.0)
    size: tuple[float, float] = (0.42, 1.10)
    top: float = 0.06
    thickness: float = 0.03
    rgba: tuple[float, float, float, float] = (0.62, 0.52, 0.42, 1.0)
    friction: float = 0.8


@dataclass(frozen=True)
class CameraConfig:
    """The head camera: fixed above the robot, looking forward and down (ref: fovy 78°, 67°)."""

    pos: tuple[float, float, float] = (0.02, 0.0, 0.92)
    pitch_deg: float = 67.0
    fovy: float = 78.0


@dataclass(frozen=True)
class SceneConfig:
    """Everything about the shared scene that a user may want to change without editing code.

    Attributes:
        table: the table, or None for scenes without one (props stand on the floor).
        floor_rgb1, floor_rgb2: the floor's colour (and second checker colour).
        floor_texture: draw the floor as a checker texture; off by default because texture
            sampling doubles the cost of a 480×640 frame on a software renderer.
        shadows: cast shadows; off by default because a software renderer spends most of its
            time on the shadow map (25 frames/s with, 190 without at 480×640).
        wrist_cameras: add a camera on each gripper (``left_wrist``, ``right_wrist``).
        distractor: add a small free box (body ``distractor``) parked on the floor behind the
            robot, out of the head camera's view, for the distractor disturbance
            (``foam.sim.disturbance``) to drop into the workspace mid-episode.
        light_intensity: diffuse intensity of the key light.
        head: the head camera.
        robot: the robot's physical parameters.
    """

    table: TableConfig | None = field(default_factory=TableConfig)
    floor_rgb1: tuple[float, float, float] = (0.32, 0.34, 0.38)
    floor_rgb2: tuple[float, float, float] = (0.27, 0.29, 0.33)
    floor_texture: bool = False
    shadows: bool = False
    wrist_cameras: bool = False
    distractor: bool = False
    light_intensity: float = 0.55
    head: CameraConfig = field(default_factory=CameraConfig)
    robot: RobotParams = field(default_factory=RobotParams)

    @property
    def surface_height(self) -> float:
        """Height on which tabletop props stand."""
        return self.table.top if self.table is not None else 0.0


def _add_environment(spec: mujoco.MjSpec, scene: SceneConfig) -> None:
    world = spec.worldbody
    floor = world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[3, 3, 0.05],
                           rgba=[*scene.floor_rgb1, 1.0], contype=ENV_BIT, conaffinity=ENV_BIT | ROBOT_BIT)
    if scene.floor_texture:
        spec.add_texture(name="floor", type=mujoco.mjtTexture.mjTEXTURE_2D,
                         builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER, rgb1=scene.floor_rgb1, rgb2=scene.floor_rgb2,
                         width=256, height=256)
        spec.add_material(name="floor", textures=["", "floor"], texrepeat=[6, 6])
        floor.material = "floor"
        floor.rgba = [1, 1, 1, 1]
    if scene.table is not None:
        table = scene.table
        x, y = table.centre
        world.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_BOX,
                       size=[table.size[0] / 2, table.size[1] / 2, table.thickness / 2],
                       pos=[x, y, table.top - table.thickness / 2], rgba=table.rgba,
                       friction=[table.friction, 0.005, 0.0001], contype=ENV_BIT, conaffinity=ENV_BIT | ROBOT_BIT)
        leg_height = table.top - table.thickness
        if leg_height > 0.005:
            for sx in (-1, 1):
                for sy in (-1, 1):
                    world.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.02, 0.02, leg_height / 2],
                                   pos=[x + sx * (table.size[0] / 2 - 0.03), y + sy * (table.size[1] / 2 - 0.03),
                                        leg_height / 2], rgba=table.rgba, contype=0, conaffinity=0)
    spec.visual.headlight.ambient = [0.2, 0.2, 0.2]
    spec.visual.headlight.diffuse = [0.15, 0.15, 0.15]
    spec.visual.headlight.specular = [0.0, 0.0, 0.0]
    # Directional lights shade flat surfaces uniformly: cleaner images that compress 2× better.
    key = world.add_light(name="key", pos=[0.6, 0.4, 2.0], dir=[-0.2, -0.2, -1.0], type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
                          diffuse=[scene.light_intensity] * 3, specular=[0.2, 0.2, 0.2])
    key.castshadow = scene.shadows
    fill = world.add_light(name="fill", pos=[-0.5, -0.8, 1.6], dir=[0.6, 0.5, -0.8], diffuse=[0.3, 0.3, 0.3], type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
                           specular=[0.0, 0.0, 0.0])
    fill.castshadow = False
    # Software-renderer costs, measured (ms per 120×160 frame): 4× multisampling 40 → 13,
    # a reflective floor doubles the pass, fine tessellation 7 → 3; the shadow map alone is
    # 38 ms, so it is only allocated when shadows are on.
    spec.visual.quality.shadowsize = 2048 if scene.shadows else 0
    spec.visual.quality.offsamples = 0
    spec.visual.quality.numslices = 12
    spec.visual.quality.numstacks = 6
    head = scene.head
    pitch = math.radians(head.pitch_deg)
    # Camera looks along its -z; image x points to the robot's right (-y world).
    world.add_camera(name="head", pos=list(head.pos), fovy=head.fovy,
                     xyaxes=[0, -1, 0, math.sin(pitch), 0, math.cos(pitch)])


WRIST_CAMERAS = tuple(f"{side}_wrist" for side in ARMS)


def _add_wrist_cameras(spec: mujoco.MjSpec) -> None:
    for side in ARMS:
        gripper = spec.body(f"{side}/gripper")
        gripper.add_camera(name=f"{side}_wrist", pos=[-0.06, 0, 0.02], fovy=75,
                           xyaxes=[0, -1, 0, -0.5, 0, 0.866])


# The optional distractor: a 4 cm orange cube parked behind the robot, out of the head camera's view.
DISTRACTOR = "distractor"
DISTRACTOR_HALF = 0.02
DISTRACTOR_PARK = (-1.5, 1.5, DISTRACTOR_HALF)


def _add_distractor(spec: mujoco.MjSpec) -> None:
    body = spec.worldbody.add_body(name=DISTRACTOR, pos=list(DISTRACTOR_PARK))
    body.add_freejoint(name=f"{DISTRACTOR}/free")
    body.add_geom(name=DISTRACTOR, type=mujoco.mjtGeom.mjGEOM_BOX, size=[DISTRACTOR_HALF] * 3, mass=0.05,
                  rgba=[1.0, 0.5, 0.05, 1.0], friction=[1.0, 0.01, 0.001], condim=4, contype=ENV_BIT,
                  conaffinity=ENV_BIT | ROBOT_BIT)


def build_spec(scenario: Scenario, options: object, scene: SceneConfig) -> mujoco.MjSpec:
    """The editable spec: shared scene + robot + the scenario's props."""
    spec = mujoco.MjSpec()
    spec.modelname = scenario.name
    spec.compiler.degree = False
    spec.option.timestep = TIMESTEP
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.noslip_iterations = 2
    spec.visual.global_.offwidth = 640
    spec.visual.global_.offheight = 480
    _add_environment(spec, scene)
    add_torso(spec.worldbody, scene.robot)
    for side in ARMS:
        add_arm(spec, spec.worldbody, side, scene.robot)
    if scene.wrist_cameras:
        _add_wrist_cameras(spec)
    scenario.build(spec, options, scene)
    if scene.distractor:
        # Last, so every other body keeps its ids and qpos addresses; with the extent of the
        # scene without it (extent sets the cameras' clipping planes), so the parked box
        # changes no pixel.
        reference = build_spec(scenario, options, dataclasses.replace(scene, distractor=False)).compile()
        _add_distractor(spec)
        spec.stat.extent, spec.stat.center = reference.stat.extent, reference.stat.center
    return spec


@lru_cache(maxsize=32)
def compiled_model(scenario: Scenario, options: object, scene: SceneConfig) -> mujoco.MjModel:
    """Compile once per structural configuration; every env of that configuration shares it."""
    return build_spec(scenario, options, scene).compile()

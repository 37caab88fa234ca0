"""What the cabinet scenarios share: the cabinet prop, its randomized placement, drawer
state predicates. Each scenario module (open, close, put-into-drawer...) composes these."""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from foam.sim.expert import Waypoint
from foam.sim.handles import Sim
from foam.sim.props import Cabinet, yaw_quat
from foam.sim.sampling import PoseRange
from foam.sim.scenario import TaskSpec
from foam.sim.scene import SceneConfig
from foam.sim.skills import Timing, pull_handle, reach_pitch

DRAWERS = ("top", "middle", "bottom")
# The cabinet stands on the floor; its scenes have no table in front of it.
CABINET_SCENE = SceneConfig(table=None)


@dataclass(frozen=True)
class CabinetOptions:
    """The cabinet, where it may stand (centre of its footprint, metres, yaw radians), and how
    the right arm's tcp faces it: turned ``approach_yaw`` and tilted at least ``min_pitch``
    (rad) so the arm's wrist stays away from its singularity (joint 5 near zero); expert timing."""

    cabinet: Cabinet = field(default_factory=Cabinet)
    approach_yaw: float = -0.5
    min_pitch: float = 0.3
    timing: Timing = field(default_factory=Timing)
    placement: PoseRange = field(default_factory=lambda: PoseRange(x=(0.82, 0.88), y=(-0.36, -0.26),
                                                                    yaw=(-0.08, 0.08)))


def build_cabinet(spec: mujoco.MjSpec, options: CabinetOptions, scene: SceneConfig) -> None:
    """Scenario ``build`` hook: the cabinet is the only prop."""
    options.cabinet.build(spec.worldbody)


def place_cabinet(sim: Sim, task: TaskSpec, options: CabinetOptions, scene: SceneConfig,
                  rng: np.random.Generator) -> None:
    """Scenario ``sample`` hook: a random cabinet pose, every drawer shut."""
    xy, yaw = options.placement.sample(rng)
    sim.set_mocap_pose(options.cabinet.name, np.array([*xy, 0.0]), yaw_quat(yaw))
    for drawer in options.cabinet.drawers:
        sim.set_joint_value(options.cabinet.drawer_joint(drawer), 0.0)


def drawer_opening(sim: Sim, cabinet: Cabinet, drawer: str) -> float:
    return sim.joint_value(cabinet.drawer_joint(drawer))


def pull_direction(sim: Sim, cabinet: Cabinet) -> np.ndarray:
    """Unit vector along which the drawers open: the cabinet's -x axis, horizontal."""
    mocap = sim.model.body(cabinet.name).mocapid[0]
    rot = np.empty(9)
    mujoco.mju_quat2Mat(rot, sim.data.mocap_quat[mocap])
    u = -rot.reshape(3, 3)[:, 0]
    u[2] = 0.0
    return u / np.linalg.norm(u)


def gripper_touches(sim: Sim, side: str, body: str) -> bool:
    body_id = sim.model.body(body).id
    return any(sim.geoms_touch(pad, body_id) for pad in sim.arms[side].pad_geoms)


def pull_open(sim: Sim, options: CabinetOptions, drawer: str, distance: float,
              along_handle: float = 0.0) -> list[Waypoint]:
    """The right arm's waypoints that open ``drawer`` by ``distance``: grasp its handle from the
    front (turned ``approach_yaw``, tilted down for low handles) ``along_handle`` metres from its
    middle towards the cabinet's +y side, pull, let go, back off and rise clear of the drawer
    front. Going home is the caller's."""
    cabinet = options.cabinet
    u = pull_direction(sim, cabinet)
    handle = sim.site_pos(cabinet.handle_site(drawer)) + along_handle * np.cross([0.0, 0.0, 1.0], -u)
    # Rise until the lower open finger is above the drawer front (top drawer: nothing above).
    rise = cabinet.slot_height / 2 + sim.robot.arm.stroke / 2 + 0.04 if drawer != cabinet.drawers[-1] else 0.10
    pitch = reach_pitch(handle[2], sim.robot.shoulder[2], low=options.min_pitch)
    return pull_handle(handle, u, distance, rise=rise, pitch=pitch,
                       yaw=options.approach_yaw, timing=options.timing)

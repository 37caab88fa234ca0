"""What the put-into-a-container scenarios (locker, basket, pan) share: a cluster of objects on
the acting arm's side, a container on a mocap body, the predicate "the object's centre inside
the target volume, at rest, released", its progress stages, and the expert that grasps from
above, turns the tool towards the container and sets the object down inside it.

Each scenario module only names its objects, its container, where the container stands and
which volume the task means; everything here reads the objects' grasp metadata and the
containers' geometry, nothing repeats a size.

Reach (docs/benchmark.md): the UR3e-sized arms, mounted sideways at |y| 0.08 m with their
second joint at |y| ≈ 0.23, cannot point the gripper straight down beyond about x 0.45 near the
midline (IK probe: at tcp height 0.20 m, (0.55, 0.0) is missed by 10 cm). The expert therefore
carries the object with the tool pitched towards the container (``pitch``: 0 is horizontal, a
frontal insertion into a locker layer), which reaches about 10 cm farther.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from foam.sim.expert import Plan, Waypoint
from foam.sim.handles import Sim
from foam.sim.ik import ArmIK, IKConfig, forward_tcp
from foam.sim.items import Item, find_item
from foam.sim.props import yaw_quat
from foam.sim.robot import mount_pos
from foam.sim.sampling import PoseRange, Range, uniform
from foam.sim.scenario import TaskSpec
from foam.sim.scene import SceneConfig, TableConfig
from foam.sim.skills import (CLOSED, OPEN, Timing, approach_rotation, down_rotation, nearest_symmetric_yaw,
                             side_rotation)

# A deeper table than the shared default (x 0.26-0.72 instead of 0.26-0.68), so the
# containers at the spec's x stand on it entirely.
CONTAINER_SCENE = SceneConfig(table=TableConfig(centre=(0.49, 0.0), size=(0.46, 1.10)))


@dataclass(frozen=True)
class ItemCluster:
    """Objects in fixed slots (offsets from a random centre, metres), each jittered and turned
    to ``yaw`` (the object's x from world x); the slots are shuffled per episode, so every
    object appears in every slot."""

    centre_x: Range
    centre_y: Range
    slots: tuple[tuple[float, float], ...]
    jitter: float = 0.005
    yaw: Range = (-0.1, 0.1)

    def sample(self, rng: np.random.Generator, count: int) -> list[tuple[np.ndarray, float]]:
        if count > len(self.slots):
            raise ValueError(f"{count} objects need {count} slots; the cluster has {len(self.slots)}")
        centre = np.array([uniform(rng, self.centre_x), uniform(rng, self.centre_y)])
        slots = [self.slots[i] for i in rng.permutation(len(self.slots))[:count]]
        return [(centre + np.array(slot) + rng.uniform(-self.jitter, self.jitter, 2), uniform(rng, self.yaw))
                for slot in slots]


# Objects grasped from the front lie in one row across the robot's view, pointing away from
# it, so the gripper reaches each one past no other. The spec's x ∈ [0.40, 0.50],
# y ∈ [0.15, 0.27] (read as the cluster's centre) stands 8-15 cm nearer the robot and 2-4 cm
# to the left here, so a 20 cm hammer ends clear of the containers.
FRONT_ROW = ItemCluster(centre_x=(0.32, 0.35), centre_y=(0.19, 0.25),
                        slots=((0.0, -0.12), (0.0, -0.04), (0.0, 0.04), (0.0, 0.12)))


@dataclass(frozen=True)
class ContainerOptions:
    """Objects, their cluster, the container's placement, the predicate's tolerances, the expert.

    Attributes:
        items: the objects in the scene (the task names one of them).
        cluster: where they lie.
        placement: the container's pose range (origin on the table, metres, yaw radians).
        rest_speed: the object's speed below which it is at rest (m/s).
        rest_spin: its angular speed below which it is at rest (rad/s).
        near: tcp to grasp point for progress stage 1 (m).
        front_pitch: downward tilt of the tool (rad) in a front grasp: it lifts the wrist
            off the table.
        carry_pitch: downward tilt of the tool (rad) while it sets a front-grasped object down
            (a high layer near the torso is reached with the tool horizontal).
        carry_yaw: how far the tool turns (rad) from the approach towards the other arm's side
            while it carries a front-grasped object in: pointing straight along the approach
            with the wrist near the torso, the arm passes a wrist singularity (joint 5 near 0)
            on the straight move in, where the differential IK stalls.
        over: where a front grasp's first pose is, from its line-up (m along the object,
            m up), and ``over_pitch`` the tool's tilt there: that pose is solved in one jump
            (``solve_posture``), and this one is the one reached most reliably from home
            (development probe: 2 of 24 sampled scenes missed by over 1 cm, 3 to 13 for the
            others tried).
        top_pitch: downward tilt of the tool (rad, 0 horizontal) while it sets a top-grasped
            object down.
        grasp_standoff: how far behind a front grasp the tool lines up (m); short, because
            line-ups nearer the torso than x ≈ 0.21 are out of the arm's reach.
        standoff: how far back, horizontally, the tool lines up before moving in to the
            set-down pose (m).
        grasp_margin: how much wider than the grasp width the fingers open to approach (m).
        drop_gap: height of the object's (and the fingers') lowest point above the surface to
            clear when the expert lets go (m).
        release_margin: how much wider than the grasp width the fingers open to let go (m);
            ``None`` opens fully (a narrow opening keeps the fingers off a locker's walls).
        clear_ahead: line up (and back out) with the whole object ``standoff`` short of its
            set-down pose, so a long object does not sweep into a locker's walls; off, only the
            tool lines up ``standoff`` back (a basket or pan, entered over its rim).
        lift: how high the object is lifted off the table before the carry (m).
        timing: expert segment durations.
    """

    items: tuple[Item, ...] = ()
    cluster: ItemCluster = FRONT_ROW
    placement: PoseRange = field(default_factory=lambda: PoseRange(x=(0.55, 0.65), y=(-0.05, 0.05)))
    rest_speed: float = 0.05
    rest_spin: float = 1.0
    near: float = 0.05
    front_pitch: float = 0.15
    carry_pitch: float = 0.15
    carry_yaw: float = 0.0
    over_pitch: float = 0.15
    over: tuple[float, float] = (0.0, 0.15)
    top_pitch: float = 0.7
    grasp_standoff: float = 0.045
    standoff: float = 0.07
    grasp_margin: float = 0.02
    drop_gap: float = 0.01
    release_margin: float | None = None
    clear_ahead: bool = False
    lift: float = 0.10
    timing: Timing = field(default_factory=lambda: Timing(reach=60, descend=30, grip=20, lift=35, transport=80,
                                                          retreat=30, home=70))

    def item(self, name: str) -> Item:
        return find_item(self.items, name)

    @property
    def container(self):
        """The container prop (``name``, ``build``); each scenario's options name their own."""
        raise NotImplementedError

    def target_volume(self, task: TaskSpec):
        """The volume, in the container's frame, the task's object must end in."""
        raise NotImplementedError


def build_scene(spec: mujoco.MjSpec, options: ContainerOptions, scene: SceneConfig) -> None:
    """The objects and the container: the ``build`` of every container scenario."""
    for item in options.items:
        item.build(spec.worldbody)
    options.container.build(spec.worldbody)


def sample_scene(sim: Sim, task: TaskSpec, options: ContainerOptions, scene: SceneConfig,
                 rng: np.random.Generator) -> None:
    """The objects in their cluster, the container at a sampled pose."""
    for item, (xy, yaw) in zip(options.items, options.cluster.sample(rng, len(options.items))):
        sim.set_free_pose(item.joint, np.array([*xy, scene.surface_height + item.rest_height]), yaw_quat(yaw))
    xy, yaw = options.placement.sample(rng)
    sim.set_mocap_pose(options.container.name, np.array([*xy, scene.surface_height]), yaw_quat(yaw))


def _inside(sim: Sim, task: TaskSpec, options: ContainerOptions) -> bool:
    return options.target_volume(task).contains(in_container(sim, task["object"], options.container.name))


def container_success(sim: Sim, task: TaskSpec, options: ContainerOptions, scene: SceneConfig) -> bool:
    return put_success(sim, task["object"], _inside(sim, task, options), options)


def container_progress(sim: Sim, task: TaskSpec, options: ContainerOptions, scene: SceneConfig) -> int:
    return put_progress(sim, task, task["object"], _inside(sim, task, options), options)


def container_frame(sim: Sim, name: str) -> tuple[np.ndarray, np.ndarray]:
    """(position, rotation matrix) of a mocap container."""
    mocap = sim.model.body(name).mocapid[0]
    rot = np.empty(9)
    mujoco.mju_quat2Mat(rot, sim.data.mocap_quat[mocap])
    return sim.data.mocap_pos[mocap].copy(), rot.reshape(3, 3)


def in_container(sim: Sim, item: str, container: str) -> np.ndarray:
    """The object's centre in the container's frame."""
    pos, rot = container_frame(sim, container)
    return rot.T @ (sim.body_pos(item) - pos)


def touched_by_gripper(sim: Sim, item: str) -> bool:
    """Any finger pad of either arm touches the object."""
    body = sim.model.body(item).id
    return any(sim.geoms_touch(pad, body) for arm in sim.arms.values() for pad in arm.pad_geoms)


def gripped(sim: Sim, side: str, item: str) -> bool:
    """Both of ``side``'s pads touch the object: it is held."""
    body = sim.model.body(item).id
    return all(sim.geoms_touch(pad, body) for pad in sim.arms[side].pad_geoms)


def at_rest(sim: Sim, item: str, options: ContainerOptions) -> bool:
    joint = sim.model.joint(f"{item}/free")
    velocity = sim.data.qvel[joint.dofadr[0]:joint.dofadr[0] + 6]
    return bool(np.linalg.norm(velocity[:3]) <= options.rest_speed and np.linalg.norm(velocity[3:]) <= options.rest_spin)


def put_success(sim: Sim, item: str, inside: bool, options: ContainerOptions) -> bool:
    """Spec §4: the centre inside the target volume (``inside``), at rest, released."""
    return bool(inside and at_rest(sim, item, options) and not touched_by_gripper(sim, item))


def put_progress(sim: Sim, task: TaskSpec, item: str, inside: bool, options: ContainerOptions) -> int:
    """0 nothing, 1 tcp near the grasp point, 2 object gripped, 3 its centre in the target
    volume (held or not), 4 success."""
    if put_success(sim, item, inside, options):
        return 4
    if inside:
        return 3
    if gripped(sim, task.arms, item):
        return 2
    grasp, _ = options.item(item).grasp_target(sim.body_pos(item), sim.body_mat(item))
    tcp, _ = sim.tcp_pose(task.arms)
    return 1 if np.linalg.norm(tcp - grasp) < options.near else 0


def _bounding_points(sim: Sim, body: str) -> np.ndarray:
    """World corners of the bounding boxes of the body's colliding geoms."""
    model, data = sim.model, sim.data
    points = []
    for geom in range(model.ngeom):
        if model.geom_bodyid[geom] != model.body(body).id or model.geom_contype[geom] == 0:
            continue
        centre, half = model.geom_aabb[geom][:3], model.geom_aabb[geom][3:]
        corners = centre + half * np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        points.append(data.geom_xpos[geom] + corners @ data.geom_xmat[geom].reshape(3, 3).T)
    return np.concatenate(points)


def _finger_points(sim: Sim, opening: float) -> np.ndarray:
    """Tool-frame corners of the two fingers at ``opening`` (gap between the pads, m)."""
    geo = sim.robot.gripper
    tip = geo.palm_length + geo.finger_length - geo.tcp_offset
    outer = opening / 2 + geo.pad_thickness + geo.finger_thickness
    return np.array([[sx * geo.finger_depth / 2, sy * outer, z] for sx in (-1, 1) for sy in (-1, 1)
                     for z in (tip - geo.finger_length, tip)])


def _opening_command(sim: Sim, opening: float) -> float:
    """The gripper command that leaves ``opening`` (m) between the pads."""
    return float(np.clip(1.0 - opening / sim.robot.arm.stroke, 0.0, 1.0))


# Postures the frontal-pose solve starts from (offsets from home of the six joints, rad):
# from home alone it lands on a wrong branch in about one scene in eight.
_STARTS = tuple(np.array(offset) for offset in ((0, 0, 0, 0, 0, 0), (0, 0, 0, 0, 0.8, 0), (0, 0, 0, 0, -0.8, 0),
                                                (0, 0.4, -0.6, 0, 0, 0), (0.5, 0, 0, 0, 0, 0), (0, 0, 0, 1.0, 0, 0)))


def move_is_clear(sim: Sim, side: str, start: np.ndarray, end: np.ndarray, samples: int = 24) -> bool:
    """No part of the arm from its forearm on (wrist, gripper, fingers) penetrates anything
    along the joint-space line from ``start`` to ``end`` (a kinematic check on a copy of the
    state: the objects and containers stay where they are now)."""
    model, arm = sim.model, sim.arms[side]
    data = mujoco.MjData(model)
    data.qpos[:] = sim.data.qpos
    fixed = {model.body(f"{side}/{name}").id for name in ("base", "link1", "link2")}
    own = {body for body in range(model.nbody) if model.body(body).name.startswith(f"{side}/")}
    for s in np.linspace(0.0, 1.0, samples):
        data.qpos[arm.qpos] = start + s * (end - start)
        mujoco.mj_fwdPosition(model, data)
        for contact in data.contact[:data.ncon]:
            bodies = {int(model.geom_bodyid[contact.geom1]), int(model.geom_bodyid[contact.geom2])}
            if len(bodies & own) == 1 and not bodies & fixed and contact.dist < 0:
                return False
    return True


def solve_posture(sim: Sim, side: str, pos: np.ndarray, rot: np.ndarray, tolerance: float = 0.003,
                  clear: bool = False) -> np.ndarray:
    """Arm joints putting the tcp at ``pos``/``rot``, for a joint-space move from home:
    differential IK from home and the other ``_STARTS``; of the postures found within
    ``tolerance`` (m), brought ``mid_range``, the one nearest home in joint space (the least
    sweeping move), with ``clear`` the nearest whose move from home touches nothing
    (``move_is_clear``); the closest miss if none is within. Deterministic, so the expert
    stays a function of the state."""
    arm = sim.arms[side]
    found = []
    for offset in _STARTS:
        solver = ArmIK(sim, (side,), IKConfig(iterations=1, max_joint_speed=20.0))
        q = sim.data.qpos.copy()
        q[arm.qpos] = arm.home + offset
        solver.reset(q)
        for _ in range(150):
            joints = solver.solve({side: (pos, rot)}, 0.05)[side]
        q[arm.qpos] = joints
        found.append((float(np.linalg.norm(forward_tcp(sim.model, q, arm.tcp_site)[0] - pos)),
                      mid_range(sim, joints)))
    within = sorted((item for item in found if item[0] <= tolerance),
                    key=lambda item: float(np.linalg.norm(item[1] - arm.home)))
    for _, joints in within:
        if not clear or move_is_clear(sim, side, arm.home, joints):
            return joints
    return within[0][1] if within else min(found, key=lambda item: item[0])[1]


def mid_range(sim: Sim, joints: np.ndarray) -> np.ndarray:
    """``joints`` with each joint that turns a full turn either way brought into [-pi, pi]
    (the same posture): a joint left near its limit cannot turn on that way while the
    differential IK tracks the next segments (a wrist at 2 pi stalled a straight move)."""
    wrapped = np.mod(joints + np.pi, 2 * np.pi) - np.pi
    return np.where(np.array(sim.robot.arm.joint_range) >= 2 * np.pi, wrapped, joints)


def grasp_waypoints(sim: Sim, side: str, item: Item, carry_yaw: float, options: ContainerOptions) -> list[Waypoint]:
    """Take the object as its grasp metadata says and lift it ``options.lift``.

    "top": tool straight down (``skills.down_rotation``) at the grasp yaw nearest
    ``carry_yaw`` + 90° (the tool x of the carry pose, so the tool turns little in between).
    "front": tool along the object's x turned by the grasp yaw, pitched ``front_pitch``,
    fingers closing horizontally across it, lined up ``grasp_standoff`` behind the grasp point.
    """
    timing = options.timing
    grasp, yaw = item.grasp_target(sim.body_pos(item.name), sim.body_mat(item.name))
    ready = _opening_command(sim, item.grasp.width + options.grasp_margin)
    up = np.array([0.0, 0.0, options.lift])
    if item.grasp.approach == "top":
        rot = down_rotation(nearest_symmetric_yaw(yaw, carry_yaw + np.pi / 2, item.grasp.symmetry))
        start = [Waypoint(grasp + np.array([0.0, 0.0, options.standoff]), rot, ready, timing.reach, "above")]
    elif item.grasp.approach == "front":
        along = np.array([np.cos(yaw), np.sin(yaw)])
        rot = side_rotation(along, np.array([-along[1], along[0]]), options.front_pitch)
        line_up = grasp - options.grasp_standoff * np.array([*along, 0.0])
        # Through a pose above and ahead of the line-up, solved at the start and reached in
        # joint space: straight to a low horizontal tool next to the torso, or tracked there
        # from home, the differential IK falls into a wrong posture.
        over = line_up + options.over[0] * np.array([*along, 0.0]) + np.array([0.0, 0.0, options.over[1]])
        over_rot = side_rotation(along, np.array([-along[1], along[0]]), options.over_pitch)
        start = [Waypoint(None, None, ready, timing.reach, "over", joints=solve_posture(sim, side, over, over_rot, clear=True)),
                 Waypoint(line_up, rot, ready, timing.descend, "line up")]
    else:
        raise ValueError(f"{item.name}: grasp approach {item.grasp.approach!r} is not 'top' or 'front'")
    return [*start,
            Waypoint(grasp, rot, ready, timing.descend, "move in"),
            Waypoint(grasp, rot, CLOSED, timing.grip, "grip"),
            Waypoint(grasp + up, rot, CLOSED, timing.lift, "lift")]


def put_plan(sim: Sim, task: TaskSpec, item_name: str, target: np.ndarray, approach: np.ndarray,
             options: ContainerOptions) -> Plan:
    """Grasp the object (``grasp_waypoints``), line it up short of the set-down pose along the
    horizontal ``approach`` (``clear_ahead``), move in until the object's centre is over
    ``target`` (x, y) with its lowest point - or the fingers' - ``drop_gap`` above ``target``'s
    z (the surface to clear), let go, back out the same way, go home.

    A front-grasped object is carried lengthwise (tool along ``approach``, pitched
    ``carry_pitch``); a top-grasped one is set down with the tool pitched ``top_pitch``
    towards it. The held object keeps its pose in the tool frame, so its corners at the
    set-down pose follow from its corners now; the plan reads no object dimension itself.
    """
    side, item, timing = task.arms, options.item(item_name), options.timing
    along = np.array([approach[0], approach[1], 0.0]) / np.linalg.norm(approach[:2])
    waypoints = grasp_waypoints(sim, side, item, float(np.arctan2(along[1], along[0])), options)
    grasp_pos, grasp_rot = waypoints[-2].pos, waypoints[-2].rot
    offset = grasp_rot.T @ (sim.body_pos(item_name) - grasp_pos)
    held = (_bounding_points(sim, item_name) - grasp_pos) @ grasp_rot

    if item.grasp.approach == "front":
        # Turned ``carry_yaw`` away from the arm's own side (see ContainerOptions).
        turn = -np.sign(mount_pos(sim.robot, side)[1]) * options.carry_yaw
        tool = np.array([np.cos(turn) * along[0] - np.sin(turn) * along[1],
                         np.sin(turn) * along[0] + np.cos(turn) * along[1]])
        rot = side_rotation(tool, np.array([-tool[1], tool[0]]), options.carry_pitch)
    else:
        rot = approach_rotation(along[:2], options.top_pitch)
    stroke = sim.robot.arm.stroke
    opening = stroke if options.release_margin is None else min(item.grasp.width + options.release_margin, stroke)
    tcp = np.array([target[0], target[1], 0.0]) - rot @ offset
    lowest = min((held @ rot.T)[:, 2].min(), (_finger_points(sim, opening) @ rot.T)[:, 2].min())
    tcp[2] = target[2] + options.drop_gap - lowest
    ahead = max(float((held @ rot.T @ along).max()), 0.0) if options.clear_ahead else 0.0
    back = -(options.standoff + ahead) * along
    release = _opening_command(sim, opening)
    waypoints += [
        Waypoint(tcp + back, rot, CLOSED, timing.transport, "carry"),
        Waypoint(tcp, rot, CLOSED, timing.descend, "set down"),
        Waypoint(tcp, rot, release, timing.grip, "release"),
        Waypoint(tcp + back, rot, release, timing.retreat, "back out"),
    ]
    # Home in joint space: a straight tcp path from a horizontal tool to the downward home
    # pose passes postures the IK tracks badly.
    waypoints.append(Waypoint(None, None, OPEN, timing.home, "home", joints=sim.arms[side].home))
    return Plan({side: waypoints})

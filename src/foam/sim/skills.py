"""Parametrised expert skills, one per task family. Each returns tcp waypoints computed from
object poses and the props' grasp metadata; scenarios only choose and chain them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from foam.sim.expert import Waypoint

OPEN, CLOSED = 0.0, 1.0


def down_rotation(yaw: float) -> np.ndarray:
    """tcp pointing straight down, fingers closing along the horizontal direction yaw + 90°."""
    x = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    z = np.array([0.0, 0.0, -1.0])
    return np.column_stack([x, np.cross(z, x), z])


def leaned_down_rotation(yaw: float, lean: float, toward: np.ndarray) -> np.ndarray:
    """``down_rotation(yaw)`` with the tool axis leaned ``lean`` rad from vertical towards the
    horizontal direction ``toward``, the tool x axis kept as near the ``yaw`` direction as that
    allows (leaning along it pitches what the fingers hold; across it, tilts the fingers' closing
    axis). A sideways-mounted arm reaches farther across the robot's midline leaning."""
    d = np.array([toward[0], toward[1], 0.0]) / np.linalg.norm(toward[:2])
    z = np.sin(lean) * d - np.cos(lean) * np.array([0.0, 0.0, 1.0])
    x = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    x -= x.dot(z) * z
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def approach_rotation(approach: np.ndarray, pitch: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    """tcp pointing along the horizontal ``approach`` turned ``yaw`` rad about the vertical and
    tilted ``pitch`` rad downward, fingers closing in the vertical plane through it (around a
    horizontal bar across the approach)."""
    c, s = np.cos(yaw), np.sin(yaw)
    u = np.array([c * approach[0] - s * approach[1], s * approach[0] + c * approach[1], 0.0])
    u /= np.linalg.norm(u)
    x = np.cross([0.0, 0.0, 1.0], u)
    z = np.cos(pitch) * u - np.sin(pitch) * np.array([0.0, 0.0, 1.0])
    return np.column_stack([x, np.cross(z, x), z])


def reach_pitch(target_height: float, shoulder_height: float, gain: float = 1.6, low: float = 0.0,
                high: float = 0.7) -> float:
    """Tilt a frontal approach down for targets below the shoulder, keeping the elbow up."""
    return float(np.clip(gain * (shoulder_height - target_height), low, high))


def tool_yaw(rotation: np.ndarray) -> float:
    return float(np.arctan2(rotation[1, 0], rotation[0, 0]))


def nearest_symmetric_yaw(object_yaw: float, reference_yaw: float, symmetry: float = np.pi / 2) -> float:
    """The grasp yaw equivalent to ``object_yaw`` under the object's symmetry closest to the reference."""
    k = np.round((reference_yaw - object_yaw) / symmetry)
    return float(object_yaw + k * symmetry)


@dataclass(frozen=True)
class Timing:
    """Segment durations in control steps (50 Hz)."""

    reach: int = 80
    descend: int = 40
    grip: int = 25
    lift: int = 50
    transport: int = 80
    retreat: int = 40
    home: int = 80


def grasp_from_above(position: np.ndarray, yaw: float, grasp_height: float, clearance: float = 0.10,
                     lift: float = 0.15, timing: Timing = Timing()) -> list[Waypoint]:
    """Reach above, descend, close, lift. ``grasp_height`` is the tcp height above ``position``."""
    rot = down_rotation(yaw)
    grasp = position + np.array([0.0, 0.0, grasp_height])
    above = grasp + np.array([0.0, 0.0, clearance])
    return [
        Waypoint(above, rot, OPEN, timing.reach, "above"),
        Waypoint(grasp, rot, OPEN, timing.descend, "descend"),
        Waypoint(grasp, rot, CLOSED, timing.grip, "grip"),
        Waypoint(grasp + np.array([0.0, 0.0, lift]), rot, CLOSED, timing.lift, "lift"),
    ]


def pull_handle(handle: np.ndarray, pull_direction: np.ndarray, distance: float, pitch: float = 0.0,
                yaw: float = 0.0, rise: float = 0.10, standoff: float = 0.10, timing: Timing = Timing()) -> list[Waypoint]:
    """Grasp a bar handle from the front, pull it ``distance`` along ``pull_direction``, let go,
    back off and rise by ``rise`` (enough for the open fingers to clear what was pulled)."""
    u = pull_direction / np.linalg.norm(pull_direction)
    rot = approach_rotation(-u, pitch, yaw)
    back = -rot[:, 2]
    pulled = handle + distance * u
    return [
        Waypoint(handle + standoff * back, rot, OPEN, timing.reach + 10, "pre-grasp", via_joints=True),
        Waypoint(handle, rot, OPEN, timing.descend, "approach"),
        Waypoint(handle, rot, CLOSED, timing.grip, "grip"),
        Waypoint(pulled, rot, CLOSED, timing.transport, "pull"),
        Waypoint(pulled, rot, OPEN, timing.grip, "release"),
        # Slide the fingers off the bar, then rise clear of the open drawer before going home.
        Waypoint(pulled + 0.6 * standoff * back, rot, OPEN, timing.retreat // 2, "retreat"),
        Waypoint(pulled + 0.6 * standoff * back + np.array([0.0, 0.0, rise]), rot, OPEN, timing.retreat // 2, "rise"),
    ]


def push(contact: np.ndarray, push_direction: np.ndarray, distance: float, tip_offset: float, pitch: float = 0.0,
         yaw: float = 0.0, standoff: float = 0.08, timing: Timing = Timing()) -> list[Waypoint]:
    """Push a surface point ``distance`` along ``push_direction`` with the closed fingertips."""
    u = push_direction / np.linalg.norm(push_direction)
    rot = approach_rotation(u, pitch, yaw)
    tool = rot[:, 2]
    touch = contact - tip_offset * tool
    return [
        Waypoint(touch - standoff * tool, rot, CLOSED, timing.reach + 10, "pre-push", via_joints=True),
        Waypoint(touch, rot, CLOSED, timing.descend, "touch"),
        Waypoint(touch + distance * u, rot, CLOSED, timing.transport, "push"),
        Waypoint(touch + distance * u - standoff * tool, rot, CLOSED, timing.retreat, "retreat"),
    ]


def go_home(home_pos: np.ndarray, home_rot: np.ndarray, home_joints: np.ndarray, gripper: float,
            steps: int = Timing.home) -> list[Waypoint]:
    """Back along a straight tcp path to the home pose (away from what the arm worked on), then
    settle exactly on the home joints (a no-op when IK stayed on the home branch)."""
    return [Waypoint(home_pos, home_rot, gripper, steps * 5 // 8, "home"),
            Waypoint(None, None, gripper, steps // 2, "settle", joints=np.asarray(home_joints))]


def hold(previous: Waypoint, steps: int, label: str = "wait") -> Waypoint:
    """Stay where ``previous`` ends (pose or joints, and gripper) for ``steps``: one arm waiting."""
    return Waypoint(previous.pos, previous.rot, previous.gripper, steps, label, joints=previous.joints)


def _index(waypoints: list[Waypoint], label: str) -> int:
    for index, waypoint in enumerate(waypoints):
        if waypoint.label == label:
            return index
    raise ValueError(f"no waypoint labelled {label!r} in this plan (labels: {[w.label for w in waypoints]})")


def wait_for(waiting: list[Waypoint], label: str, other: list[Waypoint], other_label: str) -> list[Waypoint]:
    """Synchronise two arms: delay ``waiting``'s waypoint ``label`` (with a hold before it) until
    ``other``'s waypoint ``other_label`` has ended. Both lists share one clock from step 0."""
    index = _index(waiting, label)
    if index == 0:
        raise ValueError(f"waypoint {label!r} is first; put a hold before it to give it something to wait at")
    start = sum(w.steps for w in waiting[:index])
    end = sum(w.steps for w in other[:_index(other, other_label) + 1])
    if start >= end:
        return list(waiting)
    return [*waiting[:index], hold(waiting[index - 1], end - start), *waiting[index:]]


def place(position: np.ndarray, yaw: float, grasp_height: float, clearance: float = 0.08,
          timing: Timing = Timing(), rotation: np.ndarray | None = None) -> list[Waypoint]:
    """Carry a held object above ``position`` (where its centre goes), lower it, open, rise.

    ``grasp_height`` is the tcp height above the object's centre that it was grasped at, so the
    object arrives with its centre on ``position``. ``rotation`` replaces the tool pointing
    straight down at ``yaw`` (e.g. a ``leaned_down_rotation``).
    """
    rot = down_rotation(yaw) if rotation is None else rotation
    down = position + np.array([0.0, 0.0, grasp_height])
    above = down + np.array([0.0, 0.0, clearance])
    return [
        Waypoint(above, rot, CLOSED, timing.transport, "transport"),
        Waypoint(down, rot, CLOSED, timing.descend, "lower"),
        Waypoint(down, rot, OPEN, timing.grip, "release"),
        Waypoint(above, rot, OPEN, timing.retreat, "retreat"),
    ]


def present(position: np.ndarray, yaw: float, grasp_height: float, timing: Timing = Timing()) -> list[Waypoint]:
    """Bring a held object's centre to ``position`` in the air (a handover's giver side; a hold
    from ``wait_for`` keeps it there): tcp down at ``yaw``, the faces across the tool x axis free."""
    return [Waypoint(position + np.array([0.0, 0.0, grasp_height]), down_rotation(yaw), CLOSED, timing.transport,
                     "present")]


def give(position: np.ndarray, yaw: float, grasp_height: float, rise: float = 0.08,
         timing: Timing = Timing()) -> list[Waypoint]:
    """The giver lets go of a presented object and rises straight up, clear of the receiver."""
    rot = down_rotation(yaw)
    tcp = position + np.array([0.0, 0.0, grasp_height])
    return [Waypoint(tcp, rot, OPEN, timing.grip, "release"),
            Waypoint(tcp + np.array([0.0, 0.0, rise]), rot, OPEN, timing.retreat, "retreat")]


def side_rotation(approach: np.ndarray, clamp: np.ndarray, pitch: float = 0.0) -> np.ndarray:
    """tcp pointing along the horizontal ``approach`` tilted ``pitch`` rad downward, fingers
    closing along the horizontal ``clamp`` (perpendicular to ``approach``)."""
    u = np.array([approach[0], approach[1], 0.0]) / np.linalg.norm(approach[:2])
    y = np.array([clamp[0], clamp[1], 0.0]) / np.linalg.norm(clamp[:2])
    z = np.cos(pitch) * u - np.sin(pitch) * np.array([0.0, 0.0, 1.0])
    return np.column_stack([np.cross(y, z), y, z])


def receive(position: np.ndarray, approach: np.ndarray, clamp: np.ndarray, pitch: float = 0.0, depth: float = 0.0,
            standoff: float = 0.10, timing: Timing = Timing()) -> list[Waypoint]:
    """Take an object held in the air at ``position`` from the side: stand off along
    ``approach``, move in until the tcp is ``depth`` short of the object's centre, close.

    The first waypoint is reached in joint space (a large reorientation from home).
    """
    rot = side_rotation(approach, clamp, pitch)
    tool = rot[:, 2]
    grasp = position - depth * tool
    return [Waypoint(grasp - standoff * tool, rot, OPEN, timing.reach, "pre-receive", via_joints=True),
            Waypoint(grasp, rot, OPEN, timing.descend, "receive"),
            Waypoint(grasp, rot, CLOSED, timing.grip, "grip")]


def withdraw(waypoint: Waypoint, distance: float, steps: int, label: str = "withdraw") -> Waypoint:
    """Back ``distance`` out along the tool axis from ``waypoint`` (keeping its rotation and gripper)."""
    return Waypoint(waypoint.pos - distance * waypoint.rot[:, 2], waypoint.rot, waypoint.gripper, steps, label)

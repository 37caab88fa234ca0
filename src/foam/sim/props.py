"""Props built from primitives, each carrying the geometry and grasp metadata that the
sampler, the success predicates and the experts read (so no other code repeats numbers)."""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from foam.sim.robot import ENV_BIT, ROBOT_BIT

# Props collide with the robot and with each other.
PROP_CONTACT = {"contype": ENV_BIT, "conaffinity": ENV_BIT | ROBOT_BIT}

COLOURS: dict[str, tuple[float, float, float, float]] = {
    "red": (0.85, 0.12, 0.10, 1.0),
    "yellow": (0.95, 0.82, 0.10, 1.0),
    "blue": (0.12, 0.30, 0.90, 1.0),
    "green": (0.10, 0.70, 0.20, 1.0),
    "purple": (0.55, 0.15, 0.75, 1.0),
    "black": (0.06, 0.06, 0.06, 1.0),
}


def yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


@dataclass(frozen=True)
class Block:
    """A cube on a free joint. ``grasp_width`` is what the fingers close on."""

    name: str
    colour: str
    size: float = 0.04
    mass: float = 0.08
    friction: float = 1.0

    @property
    def half(self) -> float:
        return self.size / 2

    @property
    def grasp_width(self) -> float:
        return self.size

    @property
    def grasp_height(self) -> float:
        """Where the pads close, above the centre, so the fingertips clear the table."""
        return 0.3 * self.half

    @property
    def joint(self) -> str:
        return f"{self.name}/free"

    def build(self, parent: mujoco.MjsBody, colours: dict[str, tuple[float, ...]]) -> None:
        body = parent.add_body(name=self.name, pos=[0, 0, self.half])
        body.add_freejoint(name=self.joint)
        body.add_geom(name=self.name, type=mujoco.mjtGeom.mjGEOM_BOX, size=[self.half] * 3, mass=self.mass,
                      rgba=colours[self.colour], friction=[self.friction, 0.01, 0.001], condim=4, **PROP_CONTACT)


@dataclass(frozen=True)
class Cabinet:
    """A floor-standing cabinet with three drawers on slide joints and bar handles.

    The cabinet frame has its front face on local -x (towards the robot at yaw 0) and its
    origin on the floor at the centre of its footprint. It is a mocap body: its pose is part of
    the sampled initial state without a recompile, and the robot cannot shove it.
    """

    name: str = "cabinet"
    depth: float = 0.50
    width: float = 0.33
    height: float = 0.63
    wall: float = 0.015
    plinth: float = 0.07
    drawers: tuple[str, ...] = ("bottom", "middle", "top")
    travel: float = 0.30
    handle_length: float = 0.10
    handle_radius: float = 0.008
    handle_standoff: float = 0.045
    drawer_mass: float = 0.6
    drawer_damping: float = 8.0
    drawer_friction: float = 0.5
    rgba: tuple[float, float, float, float] = (0.62, 0.45, 0.30, 1.0)
    front_rgba: tuple[float, float, float, float] = (0.78, 0.62, 0.44, 1.0)
    handle_rgba: tuple[float, float, float, float] = (0.75, 0.75, 0.78, 1.0)

    @property
    def slot_height(self) -> float:
        """Height of one drawer's slot inside the carcass."""
        return (self.height - self.plinth - self.wall * (len(self.drawers) + 1)) / len(self.drawers)

    def drawer_centre_z(self, drawer: str) -> float:
        index = self.drawers.index(drawer)
        return self.plinth + self.wall + index * (self.slot_height + self.wall) + self.slot_height / 2

    def drawer_joint(self, drawer: str) -> str:
        return f"{self.name}/{drawer}_drawer"

    def handle_site(self, drawer: str) -> str:
        return f"{self.name}/{drawer}_handle"

    def front_site(self, drawer: str) -> str:
        return f"{self.name}/{drawer}_front"

    def inside_site(self, drawer: str) -> str:
        return f"{self.name}/{drawer}_inside"

    def build(self, parent: mujoco.MjsBody) -> None:
        body = parent.add_body(name=self.name, mocap=True)
        d, w, h, t = self.depth / 2, self.width / 2, self.height, self.wall
        panels = {
            "plinth": ([d - 0.03, w - 0.01, self.plinth / 2], [0.03, 0, self.plinth / 2]),
            "back": ([t / 2, w, h / 2], [d - t / 2, 0, h / 2]),
            "left": ([d, t / 2, (h - self.plinth) / 2], [0, w - t / 2, (h + self.plinth) / 2]),
            "right": ([d, t / 2, (h - self.plinth) / 2], [0, -w + t / 2, (h + self.plinth) / 2]),
        }
        for index in range(len(self.drawers) + 1):
            z = self.plinth + index * (self.slot_height + t) + t / 2
            panels[f"shelf{index}"] = ([d, w, t / 2], [0, 0, z])
        for panel, (size, pos) in panels.items():
            body.add_geom(name=f"{self.name}/{panel}", type=mujoco.mjtGeom.mjGEOM_BOX, size=size, pos=pos,
                          rgba=self.rgba, **PROP_CONTACT)
        for drawer in self.drawers:
            self._build_drawer(body, drawer)

    def _build_drawer(self, cabinet: mujoco.MjsBody, drawer: str) -> None:
        t = self.wall
        inner_w = self.width / 2 - t - 0.004
        inner_h = self.slot_height / 2 - 0.004
        box_depth = self.depth / 2 - t
        zc = self.drawer_centre_z(drawer)
        body = cabinet.add_body(name=f"{self.name}/{drawer}", pos=[-self.depth / 2 + t / 2, 0, zc])
        body.add_joint(name=self.drawer_joint(drawer), type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[-1, 0, 0],
                       range=[0, self.travel], damping=self.drawer_damping, frictionloss=self.drawer_friction,
                       armature=0.05)
        body.explicitinertial = True
        body.mass = self.drawer_mass
        body.ipos = [box_depth, 0, 0]
        body.inertia = [0.02, 0.02, 0.02]
        side_h = inner_h * 0.7
        parts = {
            "front": ([t / 2, self.width / 2 - 0.003, inner_h], [0, 0, 0], self.front_rgba),
            "floor": ([box_depth, inner_w, t / 3], [box_depth, 0, -inner_h + t / 3], self.rgba),
            "back": ([t / 3, inner_w, side_h], [2 * box_depth, 0, -inner_h + side_h], self.rgba),
            "wall_l": ([box_depth, t / 3, side_h], [box_depth, inner_w - t / 3, -inner_h + side_h], self.rgba),
            "wall_r": ([box_depth, t / 3, side_h], [box_depth, -inner_w + t / 3, -inner_h + side_h], self.rgba),
        }
        for part, (size, pos, rgba) in parts.items():
            body.add_geom(name=f"{self.name}/{drawer}_{part}", type=mujoco.mjtGeom.mjGEOM_BOX, size=size, pos=pos,
                          rgba=rgba, **PROP_CONTACT)
        bar_x = -t / 2 - self.handle_standoff
        for post_y in (-self.handle_length / 2, self.handle_length / 2):
            body.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.006, 0, 0],
                          fromto=[-t / 2, post_y, 0, bar_x, post_y, 0], rgba=self.handle_rgba, **PROP_CONTACT)
        body.add_geom(name=f"{self.name}/{drawer}_handle", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                      size=[self.handle_radius, 0, 0],
                      fromto=[bar_x, -self.handle_length / 2, 0, bar_x, self.handle_length / 2, 0],
                      rgba=self.handle_rgba, friction=[1.0, 0.01, 0.001], **PROP_CONTACT)
        body.add_site(name=self.handle_site(drawer), pos=[bar_x, 0, 0], size=[0.005, 0, 0])
        body.add_site(name=self.front_site(drawer), pos=[-t / 2, 0, 0], size=[0.005, 0, 0])
        body.add_site(name=self.inside_site(drawer), pos=[box_depth, 0, -inner_h / 2], size=[0.005, 0, 0])

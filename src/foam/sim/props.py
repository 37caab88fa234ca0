"""Blocks and fixtures (cabinet, locker, basket, pan) built from primitives, each carrying the
geometry and grasp metadata that the sampler, the success predicates and the experts read (so no
other code repeats numbers). The free objects (fruit, bottles, tools, toys) are in
``foam.sim.items``."""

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

    @property
    def drawer_half_width(self) -> float:
        """Half the drawer box's outer width (its side walls' outer faces)."""
        return self.width / 2 - self.wall - 0.004

    @property
    def drawer_half_height(self) -> float:
        """Half the drawer front's height; the box hangs this far below the drawer's origin."""
        return self.slot_height / 2 - 0.004

    @property
    def drawer_box_depth(self) -> float:
        """Half the depth of the drawer box behind its front."""
        return self.depth / 2 - self.wall

    @property
    def drawer_side_height(self) -> float:
        """Half the height of the drawer box's side and back walls."""
        return self.drawer_half_height * 0.7

    def drawer_interior(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) corners of the space inside a drawer box, in the drawer body's frame
        (x into the cabinet from the front's inner face, z from the floor's top to the side
        walls' top): what "inside the drawer" means for the put-into-drawer predicates."""
        t, half_h = self.wall, self.drawer_half_height
        low = np.array([t / 2, -(self.drawer_half_width - 2 * t / 3), -half_h + 2 * t / 3])
        high = np.array([2 * self.drawer_box_depth - t / 3, self.drawer_half_width - 2 * t / 3,
                         -half_h + 2 * self.drawer_side_height])
        return low, high

    def _build_drawer(self, cabinet: mujoco.MjsBody, drawer: str) -> None:
        t = self.wall
        inner_w = self.drawer_half_width
        inner_h = self.drawer_half_height
        box_depth = self.drawer_box_depth
        zc = self.drawer_centre_z(drawer)
        body = cabinet.add_body(name=f"{self.name}/{drawer}", pos=[-self.depth / 2 + t / 2, 0, zc])
        body.add_joint(name=self.drawer_joint(drawer), type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[-1, 0, 0],
                       range=[0, self.travel], damping=self.drawer_damping, frictionloss=self.drawer_friction,
                       armature=0.05)
        body.explicitinertial = True
        body.mass = self.drawer_mass
        body.ipos = [box_depth, 0, 0]
        body.inertia = [0.02, 0.02, 0.02]
        side_h = self.drawer_side_height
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


@dataclass(frozen=True)
class BoxVolume:
    """An axis-aligned box in a container's frame: what "inside" means for its predicate."""

    low: tuple[float, float, float]
    high: tuple[float, float, float]

    def contains(self, point: np.ndarray) -> bool:
        return bool(np.all(point >= np.array(self.low)) and np.all(point <= np.array(self.high)))


@dataclass(frozen=True)
class CylinderVolume:
    """A vertical cylinder about a container's z axis, from ``low`` to ``high`` (m)."""

    radius: float
    low: float
    high: float

    def contains(self, point: np.ndarray) -> bool:
        return bool(np.hypot(point[0], point[1]) <= self.radius and self.low <= point[2] <= self.high)


def _box(body: mujoco.MjsBody, name: str, half: tuple[float, float, float], pos: tuple[float, float, float],
         rgba: tuple[float, float, float, float], collide: bool = True) -> None:
    contact = PROP_CONTACT if collide else {"contype": 0, "conaffinity": 0}
    body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, size=list(half), pos=list(pos), rgba=rgba,
                  friction=[0.8, 0.01, 0.001], **contact)


@dataclass(frozen=True)
class Locker:
    """An open-front box standing on the table with collidable shelves: ``layers`` from the
    bottom up, each ``layer_height`` clear inside. A mocap body (its pose is sampled state and
    the robot cannot shove it); origin on the surface at the footprint's centre, the open front
    towards local -x."""

    name: str = "locker"
    layers: tuple[str, ...] = ("bottom", "middle", "top")
    inner_width: float = 0.22
    inner_depth: float = 0.22
    layer_height: float = 0.10
    wall: float = 0.012
    rgba: tuple[float, float, float, float] = (0.38, 0.50, 0.62, 1.0)
    edge_rgba: tuple[float, float, float, float] = (0.85, 0.87, 0.90, 1.0)

    @property
    def depth(self) -> float:
        return self.inner_depth + self.wall

    @property
    def height(self) -> float:
        return len(self.layers) * (self.layer_height + self.wall) + self.wall

    def layer_floor(self, layer: str) -> float:
        """Height of a layer's floor (its shelf's top) above the locker's origin."""
        return self.wall + self.layers.index(layer) * (self.layer_height + self.wall)

    def front_x(self) -> float:
        return -self.depth / 2

    def layer_volume(self, layer: str) -> BoxVolume:
        """The space of one layer: front plane to back wall, side to side, shelf to shelf."""
        floor, x0 = self.layer_floor(layer), self.front_x()
        half_w = self.inner_width / 2
        return BoxVolume((x0, -half_w, floor), (x0 + self.inner_depth, half_w, floor + self.layer_height))

    def build(self, parent: mujoco.MjsBody) -> None:
        body = parent.add_body(name=self.name, mocap=True)
        t, d, w, h = self.wall, self.depth / 2, self.inner_width / 2 + self.wall, self.height
        _box(body, f"{self.name}/back", (t / 2, w, h / 2), (d - t / 2, 0, h / 2), self.rgba)
        for side, sign in (("left", 1), ("right", -1)):
            _box(body, f"{self.name}/{side}", (d, t / 2, h / 2), (0, sign * (w - t / 2), h / 2), self.rgba)
        for index in range(len(self.layers) + 1):
            z = index * (self.layer_height + t) + t / 2
            _box(body, f"{self.name}/shelf{index}", (d, w - t, t / 2), (0, 0, z), self.rgba)
            # A light front edge on every shelf, so the layers read at 120×160.
            _box(body, f"{self.name}/edge{index}", (0.002, w - t, t / 2 + 0.001), (-d - 0.002, 0, z),
                 self.edge_rgba, collide=False)


@dataclass(frozen=True)
class Basket:
    """An open wicker basket (floor, four walls, a darker rim) as a mocap body, origin on the
    surface at its centre; ``inner`` is the clear floor (x, y)."""

    name: str = "basket"
    inner: tuple[float, float] = (0.22, 0.26)
    wall_height: float = 0.07
    wall: float = 0.008
    rgba: tuple[float, float, float, float] = (0.80, 0.62, 0.34, 1.0)
    rim_rgba: tuple[float, float, float, float] = (0.48, 0.30, 0.14, 1.0)

    def volume(self) -> BoxVolume:
        """Inside the walls, from the floor's top to the rim: an object on the rim is outside."""
        hx, hy = self.inner[0] / 2, self.inner[1] / 2
        return BoxVolume((-hx, -hy, self.wall), (hx, hy, self.wall_height))

    def build(self, parent: mujoco.MjsBody) -> None:
        body = parent.add_body(name=self.name, mocap=True)
        hx, hy, t, h = self.inner[0] / 2, self.inner[1] / 2, self.wall, self.wall_height
        _box(body, f"{self.name}/floor", (hx + t, hy + t, t / 2), (0, 0, t / 2), self.rgba)
        walls = {"front": ((t / 2, hy + t, h / 2), (-hx - t / 2, 0, h / 2)),
                 "back": ((t / 2, hy + t, h / 2), (hx + t / 2, 0, h / 2)),
                 "left": ((hx, t / 2, h / 2), (0, hy + t / 2, h / 2)),
                 "right": ((hx, t / 2, h / 2), (0, -hy - t / 2, h / 2))}
        for wall, (half, pos) in walls.items():
            _box(body, f"{self.name}/{wall}", half, pos, self.rgba)
            rim = (half[0] + 0.002, half[1] + 0.002, 0.006)
            _box(body, f"{self.name}/{wall}_rim", rim, (pos[0], pos[1], h - 0.005), self.rim_rgba, collide=False)
        # Woven look: two darker bands round the walls (drawn only).
        for z in (0.025, 0.045):
            for wall, (half, pos) in walls.items():
                _box(body, f"{self.name}/{wall}_band{z}", (half[0] + 0.001, half[1] + 0.001, 0.003),
                     (pos[0], pos[1], z), self.rim_rgba, collide=False)


@dataclass(frozen=True)
class Pan:
    """A dark frying pan: a round floor, a low rim of ``segments`` boxes and a long handle
    towards local -y; a mocap body, origin on the surface at the pan's centre."""

    name: str = "pan"
    radius: float = 0.088
    rim_height: float = 0.035
    floor: float = 0.006
    rim_thickness: float = 0.006
    segments: int = 20
    handle_length: float = 0.12
    space_above: float = 0.08
    rgba: tuple[float, float, float, float] = (0.16, 0.16, 0.18, 1.0)
    handle_rgba: tuple[float, float, float, float] = (0.35, 0.20, 0.10, 1.0)

    def volume(self) -> CylinderVolume:
        """Inside the rim, from the floor's top to ``space_above`` over it (a pan holds what
        sits in it, however tall)."""
        return CylinderVolume(self.radius - self.rim_thickness, self.floor, self.floor + self.space_above)

    def build(self, parent: mujoco.MjsBody) -> None:
        body = parent.add_body(name=self.name, mocap=True)
        body.add_geom(name=f"{self.name}/floor", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                      size=[self.radius, self.floor / 2, 0], pos=[0, 0, self.floor / 2], rgba=self.rgba,
                      friction=[0.8, 0.01, 0.001], **PROP_CONTACT)
        r = self.radius - self.rim_thickness / 2
        half_chord = r * np.tan(np.pi / self.segments) + 0.001
        for index in range(self.segments):
            angle = 2 * np.pi * index / self.segments
            body.add_geom(name=f"{self.name}/rim{index}", type=mujoco.mjtGeom.mjGEOM_BOX,
                          size=[self.rim_thickness / 2, half_chord, self.rim_height / 2],
                          pos=[r * np.cos(angle), r * np.sin(angle), self.rim_height / 2],
                          quat=list(yaw_quat(angle)), rgba=self.rgba, friction=[0.8, 0.01, 0.001], **PROP_CONTACT)
        body.add_geom(name=f"{self.name}/handle", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.012, 0, 0],
                      fromto=[0, -self.radius, self.rim_height * 0.8, 0, -self.radius - self.handle_length,
                              self.rim_height * 1.1], rgba=self.handle_rgba, **PROP_CONTACT)
# --- end of the locker, basket and pan props ---------------------------------------------------

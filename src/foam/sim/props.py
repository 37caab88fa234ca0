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


# --- Everyday objects: apple, banana, blue and green bottle (drawer filling, issue 11) -------

_GEOM_TYPES = {"sphere": mujoco.mjtGeom.mjGEOM_SPHERE, "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE,
               "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER, "box": mujoco.mjtGeom.mjGEOM_BOX,
               "ellipsoid": mujoco.mjtGeom.mjGEOM_ELLIPSOID}


@dataclass(frozen=True)
class Part:
    """One primitive of an object, in the object's frame: a MuJoCo geom type name and size,
    either a pose (``pos``, ``quat``) or a capsule/cylinder axis (``fromto``). A part that does
    not ``collide`` is drawn only (a stem, a label), but its mass still counts."""

    type: str
    size: tuple[float, ...]
    rgba: tuple[float, float, float, float]
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    fromto: tuple[float, float, float, float, float, float] | None = None
    collide: bool = True

    def volume(self) -> float:
        """Approximate volume (m³), to share the object's mass among its parts."""
        if self.fromto is not None:
            half = float(np.linalg.norm(np.subtract(self.fromto[3:], self.fromto[:3]))) / 2
        else:
            half = self.size[1] if len(self.size) > 1 else 0.0
        r = self.size[0]
        if self.type == "sphere":
            return 4 / 3 * np.pi * r**3
        if self.type == "capsule":
            return np.pi * r**2 * 2 * half + 4 / 3 * np.pi * r**3
        if self.type == "cylinder":
            return np.pi * r**2 * 2 * half
        if self.type == "ellipsoid":
            return 4 / 3 * np.pi * float(np.prod(self.size))
        return 8 * float(np.prod(self.size))


@dataclass(frozen=True)
class Grasp:
    """How a gripper takes an object (read by the experts; nothing else knows its shape).

    Attributes:
        approach: direction the tool comes from; "top" is tool pointing straight down.
        point: where the tcp goes, in the object's frame (m).
        width: the object's width across the closing fingers there (m).
        yaw: the tool x axis' yaw in the object's frame at that grasp (rad); the fingers close
            along the axis 90° from it.
        symmetry: the object's rotational symmetry about the vertical for that grasp (rad):
            any grasp yaw plus a multiple of it is as good (pi for an elongated object).
    """

    point: tuple[float, float, float]
    width: float
    approach: str = "top"
    yaw: float = 0.0
    symmetry: float = np.pi


@dataclass(frozen=True)
class Item:
    """A free object built from primitive parts, with its grasp metadata.

    Attributes:
        name: body name (also the first geom's); the free joint is ``{name}/free``.
        parts: the primitives, in the object's frame (origin at its middle, x along its length).
        mass: total mass (kg), shared among the parts by volume.
        friction: sliding friction of the colliding parts.
        rolling: rolling friction (m) of the colliding parts; a round object with some stops
            rolling once dropped, as a real one does on a wooden floor (0: MuJoCo's default
            contacts, which let it roll on).
        rest_height: height of the origin above the surface it lies on in its resting pose (m).
        radius: horizontal bounding radius around the origin (m), for clearances.
        grasp: where and how a gripper takes it.
    """

    name: str
    parts: tuple[Part, ...]
    mass: float
    friction: float
    rest_height: float
    radius: float
    grasp: Grasp
    rolling: float = 0.0

    @property
    def joint(self) -> str:
        return f"{self.name}/free"

    def build(self, parent: mujoco.MjsBody) -> None:
        body = parent.add_body(name=self.name, pos=[0, 0, self.rest_height])
        body.add_freejoint(name=self.joint)
        total = sum(part.volume() for part in self.parts)
        for index, part in enumerate(self.parts):
            contact = PROP_CONTACT if part.collide else {"contype": 0, "conaffinity": 0}
            placement = {"fromto": list(part.fromto)} if part.fromto is not None else {"pos": list(part.pos),
                                                                                       "quat": list(part.quat)}
            size = list(part.size) + [0.0] * (3 - len(part.size))
            body.add_geom(name=self.name if index == 0 else f"{self.name}/{index}", type=_GEOM_TYPES[part.type],
                          size=size, rgba=part.rgba, mass=self.mass * part.volume() / total,
                          friction=[self.friction, 0.01, self.rolling or 0.001], condim=6 if self.rolling else 4,
                          **placement, **contact)

    def grasp_target(self, pos: np.ndarray, mat: np.ndarray) -> tuple[np.ndarray, float]:
        """(tcp position, tool yaw) of the object's grasp given its world pose; the yaw is
        defined up to ``grasp.symmetry``."""
        object_yaw = float(np.arctan2(mat[1, 0], mat[0, 0]))
        return pos + mat @ np.array(self.grasp.point), object_yaw + self.grasp.yaw


def _bottle(name: str, body_rgba: tuple[float, float, float, float], cap_rgba: tuple[float, float, float, float],
            radius: float, length: float, mass: float) -> Item:
    """A bottle ``length`` long lying on its side along x, neck and cap towards +x: a capsule
    body with a white label band, grasped from the top around the middle of its body."""
    neck, cap = 0.022, 0.012
    tail, shoulder = -length / 2, length / 2 - neck - cap
    middle = (tail + shoulder) / 2
    along_x = (0.7071068, 0.0, 0.7071068, 0.0)
    parts = (
        Part("capsule", (radius,), body_rgba, fromto=(tail + radius, 0, 0, shoulder - radius, 0, 0)),
        Part("cylinder", (radius + 0.001, 0.2 * (shoulder - tail) / 2), (0.95, 0.95, 0.92, 1.0), pos=(middle, 0, 0),
             quat=along_x, collide=False),
        Part("cylinder", (0.42 * radius, neck / 2 + 0.004), body_rgba, pos=(shoulder + neck / 2 - 0.004, 0, 0),
             quat=along_x),
        Part("cylinder", (0.52 * radius, cap / 2), cap_rgba, pos=(length / 2 - cap / 2, 0, 0), quat=along_x),
    )
    return Item(name=name, parts=parts, mass=mass, friction=1.0, rest_height=radius, radius=length / 2,
                grasp=Grasp(point=(middle, 0.0, 0.2 * radius), width=2 * radius), rolling=0.005)


def _banana() -> Item:
    """Three yellow capsules bent into an arc in the horizontal plane, brown tips."""
    yellow, brown = (0.95, 0.80, 0.12, 1.0), (0.35, 0.22, 0.08, 1.0)
    half, arm, bend, r = 0.028, 0.042, 0.45, 0.018
    ends = [(sx * (half + arm * np.cos(bend)), arm * np.sin(bend)) for sx in (1, -1)]
    parts = (
        Part("capsule", (r,), yellow, fromto=(-half, 0, 0, half, 0, 0)),
        Part("capsule", (0.9 * r,), yellow, fromto=(half, 0, 0, ends[0][0], ends[0][1], 0)),
        Part("capsule", (0.9 * r,), yellow, fromto=(-half, 0, 0, ends[1][0], ends[1][1], 0)),
        *(Part("sphere", (0.008,), brown, pos=(x * 1.08, y * 1.08, 0.0), collide=False) for x, y in ends),
    )
    return Item(name="banana", parts=parts, mass=0.12, friction=1.0, rest_height=r, radius=0.085,
                grasp=Grasp(point=(0.0, 0.0, 0.6 * r), width=2 * r))


def _apple() -> Item:
    """A red, slightly flattened ball on a flat base (so it does not roll), stem and leaf."""
    red, brown, green = (0.80, 0.07, 0.07, 1.0), (0.35, 0.22, 0.08, 1.0), (0.20, 0.60, 0.15, 1.0)
    parts = (
        Part("ellipsoid", (0.036, 0.036, 0.032), red),
        Part("cylinder", (0.028, 0.004), red, pos=(0, 0, -0.028)),
        Part("capsule", (0.003,), brown, fromto=(0, 0, 0.028, 0.002, 0, 0.044), collide=False),
        Part("ellipsoid", (0.013, 0.006, 0.002), green, pos=(0.010, 0, 0.040), quat=(0.966, 0, -0.259, 0),
             collide=False),
    )
    return Item(name="apple", parts=parts, mass=0.15, friction=1.0, rest_height=0.032, radius=0.04,
                grasp=Grasp(point=(0.0, 0.0, 0.004), width=0.072, symmetry=np.pi / 2), rolling=0.005)


APPLE = _apple()
BANANA = _banana()
BLUE_BOTTLE = _bottle("blue_bottle", (0.15, 0.35, 0.90, 1.0), (0.95, 0.95, 0.95, 1.0), radius=0.031,
                      length=0.15, mass=0.30)
GREEN_BOTTLE = _bottle("green_bottle", (0.08, 0.50, 0.18, 1.0), (0.85, 0.70, 0.15, 1.0), radius=0.025,
                       length=0.16, mass=0.25)
# --- end of the drawer-filling objects ---------------------------------------------------------


"""Free objects built from primitives (fruit, bottles, tools, toys): each ``Item`` carries its
parts, mass and grasp metadata, which the samplers, the success predicates and the experts read
(so no other code repeats numbers). Blocks and fixtures (cabinet, locker, basket, pan) live in
``foam.sim.props``."""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from foam.sim.props import PROP_CONTACT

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


def find_item(items: tuple[Item, ...], name: str) -> Item:
    """The item called ``name``; ValueError listing the names there are."""
    for item in items:
        if item.name == name:
            return item
    raise ValueError(f"no object {name!r} in this scene; it has {[item.name for item in items]}")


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


# --- Locker, basket and pan scenarios: their objects and containers (issue 11) ----------------

_WOOD, _STEEL, _DARK = (0.66, 0.42, 0.20, 1.0), (0.42, 0.44, 0.48, 1.0), (0.10, 0.10, 0.11, 1.0)
_SILVER = (0.72, 0.73, 0.76, 1.0)
# A part's axis along the object's x (capsules and cylinders run along their local z).
_ALONG_X = (0.7071068, 0.0, 0.7071068, 0.0)
_ALONG_Y = (0.7071068, -0.7071068, 0.0, 0.0)


def _hammer() -> Item:
    """A wooden handle along x with a red rubber grip and a steel head across its +x end;
    grasped from the front (tool along +x) round the handle's grip end."""
    parts = (
        Part("box", (0.085, 0.011, 0.011), _WOOD, pos=(-0.015, 0, -0.003)),
        Part("box", (0.016, 0.038, 0.014), _STEEL, pos=(0.085, 0, 0)),
        Part("box", (0.030, 0.0125, 0.0125), (0.75, 0.10, 0.08, 1.0), pos=(-0.072, 0, -0.003), collide=False),
        Part("box", (0.017, 0.008, 0.006), _DARK, pos=(0.085, -0.040, 0.004), collide=False),
    )
    return Item(name="hammer", parts=parts, mass=0.25, friction=1.0, rest_height=0.014, radius=0.11,
                grasp=Grasp(point=(-0.068, 0.0, 0.008), width=0.022, approach="front"))


def _camera() -> Item:
    """A dark body with a silver lens barrel on its +y face, a viewfinder hump and a red
    shutter button; grasped from the front across the body's -x end, clear of the lens."""
    parts = (
        Part("box", (0.050, 0.020, 0.030), (0.16, 0.16, 0.18, 1.0)),
        Part("cylinder", (0.019, 0.012), _SILVER, pos=(0.020, 0.032, 0.0), quat=_ALONG_Y),
        Part("cylinder", (0.014, 0.002), (0.05, 0.10, 0.25, 1.0), pos=(0.020, 0.044, 0.0), quat=_ALONG_Y,
             collide=False),
        Part("box", (0.015, 0.015, 0.007), _SILVER, pos=(0.020, 0.0, 0.037), collide=False),
        Part("cylinder", (0.006, 0.003), (0.85, 0.10, 0.08, 1.0), pos=(-0.032, 0.004, 0.033), collide=False),
    )
    return Item(name="camera", parts=parts, mass=0.30, friction=1.0, rest_height=0.030, radius=0.07,
                grasp=Grasp(point=(-0.033, 0.0, 0.0), width=0.040, approach="front"))


def _stapler(name: str, arm_rgba: tuple[float, float, float, float],
             base_rgba: tuple[float, float, float, float]) -> Item:
    """A base plate, a hinge block at -x and the top arm in the stapler's colour; grasped from
    the front across the hinge end."""
    parts = (
        Part("box", (0.075, 0.018, 0.006), base_rgba, pos=(0, 0, -0.017)),
        Part("box", (0.068, 0.016, 0.011), arm_rgba, pos=(0.004, 0, 0)),
        Part("box", (0.010, 0.017, 0.013), arm_rgba, pos=(-0.064, 0, -0.002)),
        Part("box", (0.008, 0.012, 0.002), _SILVER, pos=(0.064, 0, 0.012), collide=False),
    )
    return Item(name=name, parts=parts, mass=0.18, friction=1.0, rest_height=0.023, radius=0.08,
                grasp=Grasp(point=(-0.052, 0.0, 0.0), width=0.036, approach="front"))


def _duck() -> Item:
    """A yellow rubber duck facing +x: body, head, orange beak, raised tail, black eyes."""
    yellow, orange = (0.98, 0.84, 0.10, 1.0), (0.95, 0.45, 0.05, 1.0)
    parts = (
        Part("ellipsoid", (0.045, 0.033, 0.026), yellow),
        Part("cylinder", (0.022, 0.003), yellow, pos=(0, 0, -0.023)),
        Part("sphere", (0.019,), yellow, pos=(0.035, 0, 0.032)),
        Part("ellipsoid", (0.012, 0.009, 0.004), orange, pos=(0.057, 0, 0.029)),
        Part("ellipsoid", (0.012, 0.010, 0.006), yellow, pos=(-0.043, 0, 0.016), quat=(0.940, 0, -0.342, 0),
             collide=False),
        *(Part("sphere", (0.004,), _DARK, pos=(0.045, sy * 0.013, 0.040), collide=False) for sy in (1, -1)),
    )
    return Item(name="duck", parts=parts, mass=0.08, friction=1.0, rest_height=0.026, radius=0.07,
                grasp=Grasp(point=(-0.014, 0.0, 0.006), width=0.066))


def _pig() -> Item:
    """A pink pig facing +x: body on four legs, head with a snout and ears, a curly tail."""
    pink, dark_pink = (0.96, 0.62, 0.70, 1.0), (0.85, 0.42, 0.52, 1.0)
    parts = (
        Part("ellipsoid", (0.048, 0.033, 0.029), pink),
        Part("sphere", (0.022,), pink, pos=(0.048, 0, 0.010)),
        Part("cylinder", (0.011, 0.005), dark_pink, pos=(0.071, 0, 0.006), quat=_ALONG_X),
        *(Part("cylinder", (0.008, 0.006), pink, pos=(sx * 0.027, sy * 0.017, -0.031))
          for sx in (1, -1) for sy in (1, -1)),
        *(Part("ellipsoid", (0.006, 0.008, 0.003), dark_pink, pos=(0.042, sy * 0.013, 0.031), collide=False)
          for sy in (1, -1)),
        Part("sphere", (0.006,), dark_pink, pos=(-0.050, 0, 0.012), collide=False),
    )
    return Item(name="pig", parts=parts, mass=0.12, friction=1.0, rest_height=0.037, radius=0.08,
                grasp=Grasp(point=(-0.018, 0.0, 0.005), width=0.066))


def _teapot() -> Item:
    """A light-blue teapot: round body on a flat foot, a lid with a knob, a spout towards +x and
    a loop handle at -x; grasped across the body."""
    blue, navy = (0.55, 0.75, 0.92, 1.0), (0.12, 0.22, 0.50, 1.0)
    handle = ((-0.033, 0, 0.018), (-0.060, 0, 0.016), (-0.060, 0, -0.010), (-0.033, 0, -0.014))
    parts = (
        Part("ellipsoid", (0.040, 0.034, 0.030), blue),
        Part("cylinder", (0.026, 0.003), blue, pos=(0, 0, -0.028)),
        Part("cylinder", (0.020, 0.003), navy, pos=(0, 0, 0.029), collide=False),
        Part("sphere", (0.007,), navy, pos=(0, 0, 0.036), collide=False),
        Part("capsule", (0.007,), blue, fromto=(0.030, 0, 0.000, 0.064, 0, 0.026)),
        *(Part("capsule", (0.005,), navy, fromto=(*a, *b)) for a, b in zip(handle, handle[1:])),
    )
    return Item(name="teapot", parts=parts, mass=0.30, friction=1.0, rest_height=0.031, radius=0.08,
                grasp=Grasp(point=(0.0, 0.0, 0.006), width=0.068))


HAMMER = _hammer()
CAMERA = _camera()
GREEN_STAPLER = _stapler("green_stapler", (0.10, 0.62, 0.25, 1.0), _DARK)
BLACK_STAPLER = _stapler("black_stapler", (0.07, 0.07, 0.08, 1.0), _SILVER)
DUCK = _duck()
PIG = _pig()
TEAPOT = _teapot()

"""The arm's forward kinematics is UR3e's published DH chain; the dynamics are plausible."""

import math

import mujoco
import numpy as np
import pytest

import foam
from foam.sim.robot import ARMS, RobotParams, home_joints, mirror_joints, mount_pos, mount_quat

# Universal Robots' published UR3e DH parameters, written out here independently of the model.
UR3E = {"d": [0.15185, 0, 0, 0.13105, 0.08535, 0.0921],
        "a": [0, -0.24355, -0.2132, 0, 0, 0],
        "alpha": [math.pi / 2, 0, 0, math.pi / 2, -math.pi / 2, 0]}


def dh_forward(q: np.ndarray) -> np.ndarray:
    """Base-to-flange transform by the standard DH product Rz(q) Tz(d) Tx(a) Rx(alpha)."""
    T = np.eye(4)
    for theta, d, a, alpha in zip(q, UR3E["d"], UR3E["a"], UR3E["alpha"]):
        ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
        T = T @ np.array([[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [0, sa, ca, d], [0, 0, 0, 1]])
    return T


@pytest.fixture(scope="module")
def env():
    return foam.make("pick_left_red_block", cameras=())


@pytest.mark.parametrize("side", ARMS)
def test_forward_kinematics_matches_ur3e_dh(env, side):
    sim = env.unwrapped.sim
    rng = np.random.default_rng(0)
    base = np.eye(4)
    rot = np.empty(9)
    mujoco.mju_quat2Mat(rot, mount_quat(side))
    base[:3, :3] = rot.reshape(3, 3)
    base[:3, 3] = mount_pos(RobotParams(), side)
    for _ in range(50):
        q = rng.uniform(-math.pi, math.pi, 6)
        q[2] = rng.uniform(-2.7, 2.7)
        sim.data.qpos[sim.arms[side].qpos] = q
        mujoco.mj_kinematics(sim.model, sim.data)
        expected = base @ dh_forward(q)
        site = sim.data.site(f"{side}/flange")
        np.testing.assert_allclose(site.xpos, expected[:3, 3], atol=1e-3)
        np.testing.assert_allclose(site.xmat.reshape(3, 3), expected[:3, :3], atol=1e-6)


def test_wrong_link_length_is_detected():
    """The check above is sharp: a 2 mm change of one link moves the flange by more than 1 mm."""
    q = np.array([0.3, -1.0, 1.2, 0.4, 0.5, 0.0])
    nominal = dh_forward(q)[:3, 3]
    saved = UR3E["a"][2]
    try:
        UR3E["a"][2] = saved - 0.002
        assert np.linalg.norm(dh_forward(q)[:3, 3] - nominal) > 1e-3
    finally:
        UR3E["a"][2] = saved


def test_link_masses_are_ur3e(env):
    model = env.unwrapped.sim.model
    for side in ARMS:
        masses = [model.body(f"{side}/link{i + 1}").mass[0] for i in range(6)]
        np.testing.assert_allclose(masses, [2.0, 3.42, 1.26, 0.8, 0.8, 0.35])


def test_gripper_stroke_and_mirrored_home(env):
    sim = env.unwrapped.sim
    for side in ARMS:
        fingers = sim.model.jnt_range[[sim.model.joint(f"{side}/finger_{f}").id for f in "ab"]]
        np.testing.assert_allclose(fingers.sum(axis=0)[1], 0.085)
    params = RobotParams()
    np.testing.assert_allclose(mirror_joints(mirror_joints(np.array(params.home))) % (2 * math.pi),
                               np.array(params.home) % (2 * math.pi), atol=1e-12)
    env.reset(seed=0)
    left, _ = sim.tcp_pose("left")
    right, _ = sim.tcp_pose("right")
    np.testing.assert_allclose(left * [1, -1, 1], right, atol=1e-6)
    np.testing.assert_allclose(home_joints(params, "left"), params.home)

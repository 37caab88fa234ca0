"""Success predicates on constructed states: one that satisfies each, and nearby ones that do not."""

import mujoco
import numpy as np
import pytest

import foam


def _predicate(env):
    env = env.unwrapped
    return env.scenario.success(env.sim, env.task, env.options, env.scene)


def _settle_kinematics(env):
    mujoco.mj_forward(env.unwrapped.sim.model, env.unwrapped.sim.data)


def _place_block_in_gripper(env, block, offset=(0.0, 0.0, 0.0)):
    """Put ``block`` at the home tcp (plus an offset in the tcp frame): a predicate test, not physics."""
    sim = env.unwrapped.sim
    side = env.unwrapped.task["side"]
    _settle_kinematics(env)
    pos, rot = sim.tcp_pose(side)
    sim.set_free_pose(f"{block}/free", pos + rot @ np.array(offset), np.array([1.0, 0, 0, 0]))
    _settle_kinematics(env)
    return pos


@pytest.fixture
def pick_env():
    env = foam.make("pick_left_yellow_block", cameras=())
    env.reset(seed=2)
    return env


def test_pick_true_when_block_lifted_between_fingers(pick_env):
    tcp = _place_block_in_gripper(pick_env, "left_yellow_block")
    table = pick_env.unwrapped.scene.surface_height
    assert tcp[2] - 0.02 > table + 0.05, "home tcp must be high enough for this constructed state"
    assert _predicate(pick_env)


def test_pick_false_when_block_beside_fingers_or_wrong_block(pick_env):
    _place_block_in_gripper(pick_env, "left_yellow_block", offset=(0.0, 0.06, 0.0))
    assert not _predicate(pick_env)
    _place_block_in_gripper(pick_env, "left_yellow_block", offset=(0.0, 0.0, 0.06))
    assert not _predicate(pick_env)
    pick_env.reset(seed=2)
    _place_block_in_gripper(pick_env, "left_red_block")  # the other block is held
    assert not _predicate(pick_env)


def test_pick_false_when_block_between_fingers_but_low(pick_env):
    sim = pick_env.unwrapped.sim
    _place_block_in_gripper(pick_env, "left_yellow_block")
    table = pick_env.unwrapped.scene.surface_height
    # Lower the block to 4 cm above the table (bottom), keeping x/y: not lifted enough.
    pos = sim.body_pos("left_yellow_block")
    sim.set_free_pose("left_yellow_block/free", np.array([pos[0], pos[1], table + 0.02 + 0.04]), np.array([1.0, 0, 0, 0]))
    _settle_kinematics(pick_env)
    assert not _predicate(pick_env)


@pytest.mark.parametrize("drawer", ["top", "middle", "bottom"])
def test_open_drawer_thresholds(drawer):
    env = foam.make(f"open_{drawer}_drawer", cameras=())
    env.reset(seed=0)
    sim = env.unwrapped.sim
    others = [d for d in ("top", "middle", "bottom") if d != drawer]
    assert not _predicate(env)
    sim.set_joint_value(f"cabinet/{drawer}_drawer", 0.11)
    assert _predicate(env)
    sim.set_joint_value(f"cabinet/{drawer}_drawer", 0.09)
    assert not _predicate(env)
    sim.set_joint_value(f"cabinet/{drawer}_drawer", 0.2)
    sim.set_joint_value(f"cabinet/{others[0]}_drawer", 0.04)
    assert not _predicate(env), "another drawer open more than 3 cm must fail the open task"
    sim.set_joint_value(f"cabinet/{others[0]}_drawer", 0.02)
    assert _predicate(env)


@pytest.mark.parametrize("drawer", ["top", "middle", "bottom"])
def test_close_drawer_thresholds(drawer):
    env = foam.make(f"close_{drawer}_drawer", cameras=())
    env.reset(seed=0)
    sim = env.unwrapped.sim
    opening = sim.joint_value(f"cabinet/{drawer}_drawer")
    assert 0.12 <= opening <= 0.15 and not _predicate(env)
    sim.set_joint_value(f"cabinet/{drawer}_drawer", 0.014)
    assert _predicate(env)
    sim.set_joint_value(f"cabinet/{drawer}_drawer", 0.02)
    assert not _predicate(env)


def test_success_needs_the_hold_time():
    """A drawer that is open for fewer than hold_steps control steps is not a success."""
    env = foam.make("open_top_drawer", cameras=(), hold_steps=10)
    env.reset(seed=0)
    sim = env.unwrapped.sim
    hold = sim.home_action()
    joint = sim.model.joint("cabinet/top_drawer")
    for step in range(12):
        sim.data.qpos[joint.qposadr[0]] = 0.2
        sim.data.qvel[joint.dofadr[0]] = 0.0
        _, reward, terminated, _, info = env.step(hold)
        assert info["success"] == (step + 1 >= 10), f"step {step + 1}"
        assert terminated == info["success"]
    env.reset(seed=0)
    for step in range(5):
        sim.data.qpos[joint.qposadr[0]] = 0.2 if step != 3 else 0.0  # a bounce breaks the hold
        env.step(hold)
    assert env.unwrapped._held < 2

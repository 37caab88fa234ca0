"""Put Stuff into the Cabinet Bottom Drawer (single- and dual-arm): tasks, the sampler, the
objects, success predicates on constructed states and their near misses, designed ambiguity."""

import mujoco
import numpy as np
import pytest

import foam
from foam.sim.ik import ArmIK, IKConfig
from foam.sim.registry import get_task, select_tasks
from foam.sim.render import CameraRenderer
from foam.sim.rollout import run_expert_episode
from foam.sim.scenarios.put_in_drawer import DRAWER, OBJECTS, drop_point


def _env(task, seed=5):
    env = foam.make(task, cameras=())
    env.reset(seed=seed)
    return env.unwrapped


def _predicate(env):
    return bool(env.scenario.success(env.sim, env.task, env.options, env.scene))


def _progress(env):
    return int(env.scenario.progress(env.sim, env.task, env.options, env.scene))


def _forward(env):
    mujoco.mj_forward(env.sim.model, env.sim.data)


def _put_item(env, pos, yaw=0.0, speed=0.0):
    item = env.options.item(env.task["object"])
    env.sim.set_free_pose(item.joint, np.asarray(pos, float), np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]))
    dof = env.sim.model.joint(item.joint).dofadr[0]
    env.sim.data.qvel[dof:dof + 6] = 0.0
    env.sim.data.qvel[dof] = speed
    _forward(env)
    return item


def _drawer_point(env, local):
    """A point given in the bottom drawer's frame, in world coordinates."""
    body = f"{env.options.cabinet.name}/{DRAWER}"
    return env.sim.body_pos(body) + env.sim.body_mat(body) @ np.asarray(local, float)


def _in_drawer_state(env):
    """The object resting where the expert lets it go, the drawer open 0.20 m, arms at home."""
    env.sim.set_joint_value(env.options.cabinet.drawer_joint(DRAWER), 0.20)
    _forward(env)
    item = env.options.item(env.task["object"])
    drop = drop_point(env.sim, item, env.options, 0.20)
    floor = _drawer_point(env, env.options.cabinet.drawer_interior()[0])[2]
    return _put_item(env, [drop[0], drop[1], floor + item.rest_height], yaw=_drawer_yaw(env))


def _drawer_yaw(env):
    mat = env.sim.body_mat(f"{env.options.cabinet.name}/{DRAWER}")
    return float(np.arctan2(mat[1, 0], mat[0, 0]))


# --- tasks, objects, sampler ---------------------------------------------------------------

def test_task_grids_and_instructions():
    single, dual = select_tasks(["put_in_drawer"]), select_tasks(["dual_put_in_drawer"])
    assert len(single) == 8 and len(dual) == 4
    task = get_task("put_blue_bottle_in_bottom_drawer_left")
    assert task.instruction == "Use the left arm to put the blue bottle into the cabinet bottom drawer"
    assert (task.category, task.arms) == ("cabinet", "left")
    task = get_task("open_drawer_put_green_bottle_in")
    assert task.instruction == "Open the cabinet bottom drawer and put the green bottle into it"
    assert (task.category, task.arms, task["arm"], task["opener"]) == ("dual_arm", "both", "left", "right")
    assert {t["object"] for t in single} == {t["object"] for t in dual} == set(OBJECTS)


def test_objects_have_plausible_masses_and_grasps():
    env = _env("put_apple_in_bottom_drawer_left")
    stroke = env.sim.robot.arm.stroke
    for item in env.options.items:
        mass = env.sim.model.body(item.name).mass[0]
        assert 0.05 <= mass <= 0.4 and abs(mass - item.mass) < 1e-6, (item.name, mass)
        assert item.grasp.approach == "top" and 0.02 < item.grasp.width < stroke - 0.01, item.name
        assert item.friction >= 0.5


def test_sampler_randomizes_the_cabinet_and_places_only_the_named_object_in_view():
    poses = []
    for task, opening, sign in (("put_banana_in_bottom_drawer_right", 0.20, -1), ("open_drawer_put_apple_in", 0.0, 1)):
        for seed in range(6):
            env = _env(task, seed)
            cabinet = env.sim.body_pos(env.options.cabinet.name)
            poses.append(cabinet)
            (x0, x1), (y0, y1) = env.options.placement.x, env.options.placement.y
            assert x0 <= cabinet[0] <= x1 and y0 <= cabinet[1] <= y1
            assert env.sim.joint_value(env.options.cabinet.drawer_joint(DRAWER)) == pytest.approx(opening)
            for item in env.options.items:
                pos = env.sim.body_pos(item.name)
                if item.name == env.task["object"]:
                    assert 0.2 < sign * pos[1] < 0.4 and pos[2] == pytest.approx(item.rest_height, abs=1e-6)
                else:
                    assert pos[0] < -0.5, "parked behind the robot, out of the head camera's view"
            # Nothing starts touching the cabinet (the object clears the open drawer).
            cabinet_bodies = {env.sim.model.body(name).id for name in ("cabinet", f"cabinet/{DRAWER}")}
            item_body = env.sim.model.body(env.task["object"]).id
            for contact in env.sim.data.contact[:env.sim.data.ncon]:
                bodies = {int(env.sim.model.geom_bodyid[contact.geom1]), int(env.sim.model.geom_bodyid[contact.geom2])}
                assert not (item_body in bodies and bodies & cabinet_bodies), (task, seed)
    assert np.ptp(np.array(poses)[:, :2], axis=0).min() > 0.01, "the cabinet moves between seeds"


# --- success predicates --------------------------------------------------------------------

@pytest.fixture
def single():
    return _env("put_banana_in_bottom_drawer_left")


def test_put_in_true_when_resting_inside_released(single):
    _in_drawer_state(single)
    assert _predicate(single) and _progress(single) == 4


def test_put_in_false_while_still_in_the_gripper(single):
    _in_drawer_state(single)
    item = single.options.item("banana")
    plan = single.scenario.plan(single.sim, single.task, single.options, single.scene)
    lower = next(w for w in plan.arms["left"] if w.label == "lower")
    # The arm posed where the expert lowers the banana into the drawer, the banana in its jaws.
    solver = ArmIK(single.sim, ("left",), IKConfig(iterations=1, max_joint_speed=20.0))
    solver.reset(single.sim.data.qpos)
    for _ in range(300):
        joints = solver.solve({"left": (lower.pos, lower.rot)}, 0.05)["left"]
    assert solver.tracking_error("left") < 2e-3, "the expert's release pose is reachable"
    single.sim.data.qpos[single.sim.arms["left"].qpos] = joints
    # The banana where the expert's waypoint carries it: its centre on the drop point, 2 cm up.
    _put_item(single, lower.pos - np.array([0, 0, item.grasp.point[2]]), yaw=_drawer_yaw(single))
    arm = single.sim.arms["left"]
    single.sim.data.qpos[arm.finger_qpos] = arm.half_stroke - item.grasp.width / 2
    _forward(single)
    assert not _predicate(single), "in the drawer but not let go"
    assert _progress(single) == 3
    single.sim.data.qpos[arm.finger_qpos] = 0.0
    _forward(single)
    assert _predicate(single), "the same state with the jaws open is released"


def test_put_in_false_on_the_rim_or_outside(single):
    _in_drawer_state(single)
    item = single.options.item("banana")
    low, high = single.options.cabinet.drawer_interior()
    wall_top = _drawer_point(single, [0.09, high[1] + single.options.cabinet.wall / 3, high[2]])
    _put_item(single, wall_top + [0, 0, item.rest_height], yaw=np.pi / 2)
    assert not _predicate(single), "lying along the drawer's side wall, on its rim"
    front_top = _drawer_point(single, [0.0, 0.0, single.options.cabinet.drawer_half_height])
    _put_item(single, front_top + [0, 0, item.rest_height], yaw=np.pi / 2)
    assert not _predicate(single), "lying on the drawer front's top edge"
    before = _drawer_point(single, [-0.08, 0.0, 0.0])
    _put_item(single, [before[0], before[1], item.rest_height], yaw=np.pi / 2)
    assert not _predicate(single) and _progress(single) < 3, "on the floor in front of the drawer"


def test_put_in_false_while_moving(single):
    item = _in_drawer_state(single)
    _put_item(single, single.sim.body_pos(item.name), speed=0.2)
    assert not _predicate(single)


def test_dual_needs_the_drawer_open():
    env = _env("open_drawer_put_apple_in")
    _in_drawer_state(env)
    assert _predicate(env)
    for opening, expected in ((0.06, False), (0.09, False), (0.11, True)):
        # The drawer moved with the apple in it (the apple rides in the drawer's frame).
        apple = env.sim.body_pos("apple") - env.sim.body_pos(f"cabinet/{DRAWER}")
        env.sim.set_joint_value(env.options.cabinet.drawer_joint(DRAWER), opening)
        _forward(env)
        _put_item(env, env.sim.body_pos(f"cabinet/{DRAWER}") + apple)
        assert _predicate(env) == expected, opening
    assert _progress(env) == 4


def test_success_needs_the_hold_time():
    env = foam.make("put_apple_in_bottom_drawer_right", cameras=(), hold_steps=10)
    env.reset(seed=3)
    _in_drawer_state(env.unwrapped)
    hold = env.unwrapped.sim.home_action()
    for step in range(12):
        _, _, terminated, _, info = env.step(hold)
        assert info["success"] == (step + 1 >= 10), step
    assert terminated


def test_opener_goes_home_without_pushing_the_drawer_back():
    """Seed 1004: going home along a straight tcp path, the opening arm lagged, dipped and swept
    its gripper into the drawer front (pushed back to 0.11 m, the bottle on the floor). Backing
    off as it pulled, then home in joint space, the drawer stays as pulled and the bottle goes in."""
    env = foam.make("open_drawer_put_blue_bottle_in", cameras=())
    episode = run_expert_episode(env, 1004)
    opening = env.unwrapped.sim.joint_value(env.unwrapped.options.cabinet.drawer_joint(DRAWER))
    assert opening > 0.18 and episode.success, (opening, episode.reason)


def test_right_arm_lowers_a_bottle_without_pressing_on_the_cabinet():
    """Seed 8: letting the bottle go in the middle of the exposed drawer, the right arm's wrist
    pressed on the carcass and a finger on the middle drawer's handle while it lowered (servo
    rms 0.052 rad over the episode); a quarter of the way in from the front, it does not."""
    env = foam.make("put_blue_bottle_in_bottom_drawer_right", cameras=())
    episode = run_expert_episode(env, 8)
    assert episode.success and episode.rms_tracking_error < 0.025, episode


# --- designed ambiguity ----------------------------------------------------------------------

def _goal_image(task, seed):
    """The goal image as recorded: the head camera at 120×160 after the expert's full
    450-step episode (rendered once, at the end)."""
    env = foam.make(task, cameras=())
    episode = run_expert_episode(env, seed)
    assert episode.success, (task, episode.reason)
    renderer = CameraRenderer(env.unwrapped.sim.model, 120, 160)
    image = renderer.render(env.unwrapped.sim.data, "head").astype(np.float64)
    renderer.close()
    return image


def test_left_right_and_dual_goal_images_look_alike():
    """Metric: mean absolute RGB difference per pixel (0-255 scale) between goal images at
    120×160, all from one seed (the scenarios' samplers draw the same cabinet and object pose).

    The left-arm and right-arm goals for the apple differ by less than a third of what separates
    the apple's goal from the banana's (measured: 0.03 against 0.60 on seed 11). The dual-arm
    goal is not as close: the pulled drawer ends a centimetre or so off the single-arm tasks'
    0.20 m, which the drawer front shows (0.13 and 0.14 on seed 11); it is still nearer the
    single-arm apple goals than the banana's (0.53) is."""
    seed = 11
    left = _goal_image("put_apple_in_bottom_drawer_left", seed)
    right = _goal_image("put_apple_in_bottom_drawer_right", seed)
    dual = _goal_image("open_drawer_put_apple_in", seed)
    banana = _goal_image("put_banana_in_bottom_drawer_left", seed)
    distance = lambda a, b: float(np.abs(a - b).mean())  # noqa: E731
    apart = distance(left, banana)
    assert distance(left, right) < apart / 3, (distance(left, right), apart)
    assert max(distance(dual, left), distance(dual, right)) < distance(dual, banana), \
        (distance(dual, left), distance(dual, right), distance(dual, banana))

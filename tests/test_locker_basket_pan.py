"""Put Stuff into the Locker / Basket / Pan: tasks, the sampled scene, and the success predicate
on constructed states - the state that satisfies it and its near misses (wrong locker layer,
on the basket rim, still in the gripper, outside the pan but touching it)."""

import mujoco
import numpy as np
import pytest

import foam
from foam.sim.props import yaw_quat
from foam.sim.registry import get_task, select_tasks
from foam.sim.scenarios.containers import container_frame, in_container, mid_range, move_is_clear, solve_posture, touched_by_gripper


def _env(task, seed=3):
    env = foam.make(task, cameras=())
    env.reset(seed=seed)
    return env.unwrapped


def _success(env):
    return bool(env.scenario.success(env.sim, env.task, env.options, env.scene))


def _progress(env):
    return int(env.scenario.progress(env.sim, env.task, env.options, env.scene))


def _put(env, item, local, container, yaw=0.0):
    """Put the object's centre at ``local`` in the container's frame, at rest."""
    origin, rot = container_frame(env.sim, container)
    env.sim.set_free_pose(f"{item}/free", origin + rot @ np.asarray(local, float), yaw_quat(yaw))
    joint = env.sim.model.joint(f"{item}/free")
    env.sim.data.qvel[joint.dofadr[0]:joint.dofadr[0] + 6] = 0.0
    mujoco.mj_forward(env.sim.model, env.sim.data)


def _yaw_rot(yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _resting_on(env, item, container, xy, floor):
    """The object lying flat at ``xy`` on a surface ``floor`` high in the container's frame."""
    rest = env.options.item(item).rest_height
    _put(env, item, (*xy, floor + rest), container)


def test_task_grids_and_instructions():
    assert len(select_tasks(["locker"])) == 8 and len(select_tasks(["basket"])) == 4
    assert len(select_tasks(["pan"])) == 4
    task = get_task("put_green_stapler_on_locker_middle_layer")
    assert (task.instruction, task.category, task.arms) == ("Put the green stapler on the locker middle layer",
                                                           "locker", "left")
    assert get_task("put_camera_into_basket").instruction == "Put the camera into the basket"
    assert get_task("put_apple_into_pan").category == "others"


@pytest.mark.parametrize("task, container", [("put_hammer_on_locker_top_layer", "locker"),
                                             ("put_camera_into_basket", "basket"),
                                             ("put_teapot_into_pan", "pan")])
def test_scene_starts_apart_on_the_left_and_not_solved(task, container):
    env = foam.make(task, cameras=()).unwrapped
    placement = env.options.placement
    for seed in range(8):
        env.reset(seed=seed)
        origin, _ = container_frame(env.sim, container)
        assert placement.x[0] <= origin[0] <= placement.x[1] and placement.y[0] <= origin[1] <= placement.y[1]
        for item in env.options.items:
            assert env.sim.body_pos(item.name)[1] > 0.05, "the objects lie on the left arm's side"
        mujoco.mj_forward(env.sim.model, env.sim.data)
        container_id = env.sim.model.body(container).id
        item_ids = {env.sim.model.body(item.name).id for item in env.options.items}
        for contact in env.sim.data.contact[:env.sim.data.ncon]:
            bodies = {env.sim.model.geom_bodyid[contact.geom1], env.sim.model.geom_bodyid[contact.geom2]}
            assert not (container_id in bodies and bodies & item_ids), f"seed {seed}: an object starts on the {container}"
            assert len(bodies & item_ids) < 2, f"seed {seed}: two objects start touching"
        assert _progress(env) == 0


def test_locker_layer_is_checked():
    env = _env("put_camera_on_locker_middle_layer")
    locker = env.options.locker
    middle, top = locker.layer_floor("middle"), locker.layer_floor("top")
    inside_x = locker.front_x() + 0.10
    _resting_on(env, "camera", "locker", (inside_x, 0.0), middle)
    assert _success(env) and _progress(env) == 4
    _resting_on(env, "camera", "locker", (inside_x, 0.0), top)
    assert not _success(env), "on the top layer, not the middle one"
    _resting_on(env, "camera", "locker", (inside_x, 0.0), locker.layer_floor("bottom"))
    assert not _success(env), "on the bottom layer"
    _resting_on(env, "camera", "locker", (locker.front_x() - 0.03, 0.0), middle)
    assert not _success(env), "centre in front of the locker's open front"
    top_task = get_task("put_camera_on_locker_top_layer")
    _resting_on(env, "camera", "locker", (inside_x, 0.0), top)
    assert env.scenario.success(env.sim, top_task, env.options, env.scene)


def test_basket_rim_and_motion_are_not_success():
    env = _env("put_black_stapler_into_basket")
    basket = env.options.basket
    _resting_on(env, "black_stapler", "basket", (0.0, 0.0), basket.wall)
    assert _success(env)
    # Lying across the near wall's rim: above the walls' top, the centre over the wall.
    _resting_on(env, "black_stapler", "basket", (-basket.inner[0] / 2 - basket.wall / 2, 0.0), basket.wall_height)
    assert not _success(env) and _progress(env) < 3, "on the rim is not in the basket"
    _resting_on(env, "black_stapler", "basket", (0.0, 0.0), basket.wall)
    joint = env.sim.model.joint("black_stapler/free")
    env.sim.data.qvel[joint.dofadr[0] + 2] = -0.3
    assert not _success(env) and _progress(env) == 3, "still falling is not at rest"


def test_object_held_in_the_gripper_is_not_released():
    """The pan moved under the left gripper at home, the duck in it between the fingers: in the
    pan and at rest, but held until the fingers open."""
    env = _env("put_duck_into_pan")
    sim, arm = env.sim, env.sim.arms["left"]
    tcp, rot = sim.tcp_pose("left")
    sim.set_mocap_pose("pan", tcp - np.array([0.0, 0.0, 0.03]), np.array([1.0, 0.0, 0.0, 0.0]))
    mujoco.mj_forward(sim.model, sim.data)
    # Tool x along the duck's length, so the fingers close across its body.
    yaw = float(np.arctan2(rot[1, 0], rot[0, 0]))
    grasp = np.array(env.options.item("duck").grasp.point)
    _put(env, "duck", (0.0, 0.0, 0.03) - _yaw_rot(yaw) @ grasp, "pan", yaw=yaw)
    sim.data.qpos[arm.finger_qpos] = arm.half_stroke - env.options.item("duck").grasp.width / 2 + 0.001
    mujoco.mj_forward(sim.model, sim.data)
    assert touched_by_gripper(sim, "duck")
    assert not _success(env) and _progress(env) == 3
    sim.data.qpos[arm.finger_qpos] = 0.0
    mujoco.mj_forward(sim.model, sim.data)
    assert not touched_by_gripper(sim, "duck") and _success(env)


def test_outside_the_pan_but_touching_it_is_not_success():
    env = _env("put_pig_into_pan")
    pan = env.options.pan
    _resting_on(env, "pig", "pan", (0.0, 0.0), pan.floor)
    assert _success(env)
    # On the table against the rim's outside (the pig's half width across its body).
    half_width = env.options.item("pig").grasp.width / 2
    _resting_on(env, "pig", "pan", (0.0, pan.radius + half_width - 0.002), 0.0)
    pan_id, pig_id = env.sim.model.body("pan").id, env.sim.model.body("pig").id
    touching = any({env.sim.model.geom_bodyid[c.geom1], env.sim.model.geom_bodyid[c.geom2]} == {pan_id, pig_id}
                   for c in env.sim.data.contact[:env.sim.data.ncon])
    assert touching, "the constructed near miss must touch the pan"
    assert not _success(env) and _progress(env) < 3


def test_options_find_their_items_by_name_and_name_the_ones_there_are():
    from foam.sim.scenarios.locker import LockerOptions
    from foam.sim.scenarios.put_in_drawer import PutInDrawerOptions

    for options in (LockerOptions(), PutInDrawerOptions()):
        names = [item.name for item in options.items]
        assert [options.item(name).name for name in names] == names
        with pytest.raises(ValueError, match=f"no object 'anvil'.*{names[0]}"):
            options.item("anvil")


def _run_until(env, policy, label, side="left"):
    """Step the expert to the end of its waypoint ``label``; that waypoint."""
    waypoints = policy.plan.arms[side]
    index = next(i for i, w in enumerate(waypoints) if w.label == label)
    for _ in range(sum(w.steps for w in waypoints[:index + 1])):
        env.step(policy.act())
    return waypoints[index]


def test_front_grasp_first_posture_is_reached_clear_of_the_objects():
    """Seed 1005: the first posture the solve found from home swept a finger through the camera
    on the way there. The one chosen now moves clear (``move_is_clear``, which does flag a move
    through the camera), and the camera is where it lay when the fingers close on it."""
    env = foam.make("put_camera_into_basket", cameras=())
    env.reset(seed=1005)
    sim = env.unwrapped.sim
    arm = sim.arms["left"]
    policy = foam.expert(env)
    over = policy.plan.arms["left"][0]
    assert over.label == "over" and move_is_clear(sim, "left", arm.home, over.joints)
    through = solve_posture(sim, "left", sim.body_pos("camera"), sim.tcp_pose("left")[1])
    assert not move_is_clear(sim, "left", arm.home, through)
    start = sim.body_pos("camera").copy()
    _run_until(env, policy, "move in")
    assert np.linalg.norm(sim.body_pos("camera") - start) < 0.005


def test_solved_postures_keep_full_turn_joints_mid_range():
    env = _env("put_hammer_on_locker_top_layer")
    q = np.array([7.0, -4.0, 2.5, 6.2, -6.0, 3.5])
    wrapped = mid_range(env.sim, q)
    assert np.all(np.abs(wrapped[[0, 1, 3, 4, 5]]) <= np.pi) and wrapped[2] == 2.5
    np.testing.assert_allclose(np.cos(wrapped), np.cos(q), atol=1e-12)


def test_camera_goes_all_the_way_into_the_top_layer():
    """Seed 1001: pointing straight along the locker's depth, the arm met a wrist singularity on
    the straight move in and stopped 13 cm short, the camera in front of the locker; turned
    ``carry_yaw`` it gets there (to within the servos' lag) with the camera inside the layer."""
    env = foam.make("put_camera_on_locker_top_layer", cameras=())
    env.reset(seed=1001)
    policy = foam.expert(env)
    set_down = _run_until(env, policy, "set down")
    sim, locker = env.unwrapped.sim, env.unwrapped.options.locker
    assert np.linalg.norm(sim.tcp_pose("left")[0] - set_down.pos) < 0.05
    assert locker.layer_volume("top").contains(in_container(sim, "camera", "locker"))

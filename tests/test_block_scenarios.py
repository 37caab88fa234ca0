"""Transfer Color Blocks and Cover Markers: tasks, success predicates on constructed states (the
state that satisfies each and its near misses), two-arm synchronisation, designed ambiguity."""

import mujoco
import numpy as np
import pytest

import foam
from foam.sim.expert import Waypoint
from foam.sim.ik import ArmIK, IKConfig
from foam.sim.registry import get_task, select_tasks
from foam.sim.scenarios.cover_markers import MARKERS, marker_site
from foam.sim.scenarios.transfer_blocks import handover_point, receiver_frame
from foam.sim.skills import down_rotation, hold, side_rotation, wait_for


def _env(task, seed=5, **kwargs):
    env = foam.make(task, cameras=(), **kwargs)
    env.reset(seed=seed)
    return env.unwrapped


def _predicate(env):
    return bool(env.scenario.success(env.sim, env.task, env.options, env.scene))


def _forward(env):
    mujoco.mj_forward(env.sim.model, env.sim.data)


def _put_tcp(env, side, pos, rot):
    """Move ``side``'s arm (joints set directly) so its tcp is at ``pos``/``rot``."""
    sim = env.sim
    solver = ArmIK(sim, (side,), IKConfig(iterations=1, max_joint_speed=20.0))
    solver.reset(sim.data.qpos)
    for _ in range(300):
        joints = solver.solve({side: (pos, rot)}, 0.05)[side]
    assert solver.tracking_error(side) < 2e-3, "constructed pose must be reachable"
    sim.data.qpos[sim.arms[side].qpos] = joints
    _forward(env)


def _set_fingers(env, side, closed):
    """Jaws on the 4 cm cube (closed) or fully open."""
    arm = env.sim.arms[side]
    env.sim.data.qpos[arm.finger_qpos] = arm.half_stroke - env.options.block.half if closed else 0.0
    _forward(env)


def _put_block(env, block, pos, yaw=0.0):
    env.sim.set_free_pose(f"{block}/free", np.asarray(pos, float), np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]))
    joint = env.sim.model.joint(f"{block}/free")
    env.sim.data.qvel[joint.dofadr[0]:joint.dofadr[0] + 6] = 0.0
    _forward(env)


# --- tasks ---------------------------------------------------------------------------------

def test_task_grids_and_instructions():
    assert len(select_tasks(["transfer_blocks"])) == 8
    assert len(select_tasks(["cover_markers"])) == 32
    assert len(select_tasks(["block"])) == 40 and len(select_tasks(["dual_arm"])) == 12
    transfer = get_task("transfer_right_yellow_block")
    assert transfer.instruction == "Transfer the right yellow block to the left arm"
    assert (transfer.category, transfer.arms, transfer["receiver"]) == ("dual_arm", "both", "left")
    cover = get_task("cover_upper_left_marker_right_blue_block")
    assert cover.instruction == "Use the right arm to cover the upper left marker with the blue block"
    assert (cover.category, cover.arms) == ("block", "right")


def test_markers_sit_on_the_acting_side_in_a_grid_clear_of_the_blocks():
    for arm, sign in (("left", 1), ("right", -1)):
        for seed in range(20):
            env = _env(f"cover_upper_left_marker_{arm}_red_block", seed=seed)
            sites = {m: env.sim.site_pos(marker_site(m)) for m in MARKERS}
            centre = np.mean(list(sites.values()), axis=0)
            low, high = env.options.marker_centre_abs_y
            assert low - 1e-9 <= sign * centre[1] <= high + 1e-9
            assert sites["upper_left"][0] > sites["lower_left"][0], "upper is farther from the robot"
            assert sites["upper_left"][1] > sites["upper_right"][1], "left is +y"
            blocks = [env.sim.body_pos(b.name)[:2] for b in env.options.blocks()]
            gap = min(np.linalg.norm(s[:2] - b) for s in sites.values() for b in blocks)
            assert gap > (env.options.marker_size / 2 + env.options.block.half) * np.sqrt(2)


# --- Cover Markers ---------------------------------------------------------------------------

@pytest.fixture
def cover():
    """Left arm, red block, lower right marker: the block put flat on its marker, arms at home."""
    env = _env("cover_lower_right_marker_left_red_block")
    marker = env.sim.site_pos(marker_site("lower_right"))
    _put_block(env, "left_red_block", marker + [0, 0, env.options.block.half], yaw=0.2)
    return env, marker


def test_cover_true_when_block_rests_on_marker_released(cover):
    env, marker = cover
    assert _predicate(env)
    _put_block(env, "left_red_block", marker + [0.012, -0.012, env.options.block.half])  # 1.7 cm off
    assert _predicate(env)


def test_cover_false_when_block_3cm_off_its_marker(cover):
    env, marker = cover
    _put_block(env, "left_red_block", marker + [0.03, 0.0, env.options.block.half])
    assert not _predicate(env)


def test_cover_false_on_a_neighbouring_marker(cover):
    env, _ = cover
    for neighbour in ("lower_left", "upper_right"):
        _put_block(env, "left_red_block", env.sim.site_pos(marker_site(neighbour)) + [0, 0, env.options.block.half])
        assert not _predicate(env), neighbour


def test_cover_false_while_the_block_is_still_in_the_gripper(cover):
    env, marker = cover
    centre = marker + [0, 0, env.options.block.half]
    _put_tcp(env, "left", centre + [0, 0, 0.3 * env.options.block.half], down_rotation(0.2))
    _set_fingers(env, "left", closed=True)
    assert env.sim.gripper_closure("left") > 0.3
    assert not _predicate(env), "on the right marker but not let go"
    _set_fingers(env, "left", closed=False)
    assert _predicate(env), "the same state with the jaws open is released"


def test_cover_false_when_block_hovers_or_moves(cover):
    env, marker = cover
    _put_block(env, "left_red_block", marker + [0, 0, env.options.block.half + 0.02])
    assert not _predicate(env), "held 2 cm above the marker is not resting on it"
    _put_block(env, "left_red_block", marker + [0, 0, env.options.block.half])
    joint = env.sim.model.joint("left_red_block/free")
    env.sim.data.qvel[joint.dofadr[0]] = 0.2
    assert not _predicate(env), "sliding across the marker is not at rest"


def test_cover_wrong_block_on_marker_fails(cover):
    env, marker = cover
    _put_block(env, "left_red_block", marker + [0.1, 0.1, env.options.block.half])
    _put_block(env, "left_yellow_block", marker + [0, 0, env.options.block.half])
    assert not _predicate(env)


# --- Transfer Color Blocks -------------------------------------------------------------------

@pytest.fixture
def handover():
    """Right arm gives the right yellow block to the left arm: both grippers posed around the
    block at the handover point, jaws open."""
    env = _env("transfer_right_yellow_block")
    point = handover_point(env.task, env.options)
    grasp_height = 0.3 * env.options.block.half
    _put_block(env, "right_yellow_block", point)
    _put_tcp(env, "right", point + [0, 0, grasp_height], down_rotation(0.0))
    approach, clamp = receiver_frame(env.task)
    rot = side_rotation(approach, clamp, env.options.receive_pitch)
    grasp = point - env.options.receive_depth * rot[:, 2]
    _put_tcp(env, "left", grasp - 0.10 * rot[:, 2], rot)  # via the stand-off, as the expert goes
    _put_tcp(env, "left", grasp, rot)
    _put_block(env, "right_yellow_block", point)
    return env


def test_transfer_true_when_held_by_the_receiver_only(handover):
    _set_fingers(handover, "left", closed=True)
    _set_fingers(handover, "right", closed=False)
    assert _predicate(handover)


def test_transfer_false_when_held_by_both_grippers(handover):
    _set_fingers(handover, "left", closed=True)
    _set_fingers(handover, "right", closed=True)
    assert not _predicate(handover)


def test_transfer_false_when_held_by_the_giver_only(handover):
    _set_fingers(handover, "left", closed=False)
    _set_fingers(handover, "right", closed=True)
    assert not _predicate(handover)


def test_transfer_false_when_the_block_is_on_the_table():
    env = _env("transfer_left_red_block")
    # The receiver (right arm) at home, jaws closed on the block, the block lowered to the table.
    tcp, _ = env.sim.tcp_pose("right")
    _set_fingers(env, "right", closed=True)
    _put_block(env, "left_red_block", tcp)
    assert _predicate(env), "held at home by the receiver"
    _put_block(env, "left_red_block", [tcp[0], tcp[1], env.scene.surface_height + env.options.block.half])
    assert not _predicate(env), "the block on the table, not between the receiver's fingers"


# --- two-arm plans ---------------------------------------------------------------------------

def test_wait_for_inserts_the_hold_that_orders_two_arms():
    pose = (np.zeros(3), np.eye(3))
    a = [Waypoint(*pose, 0.0, 30, "go"), Waypoint(*pose, 1.0, 20, "grip")]
    b = [Waypoint(*pose, 0.0, 10, "near"), Waypoint(*pose, 0.0, 10, "in")]
    synced = wait_for(b, "in", a, "grip")
    assert [w.label for w in synced] == ["near", "wait", "in"]
    assert sum(w.steps for w in synced[:2]) == 50, "b enters only once a's grip has ended"
    assert synced[1].gripper == b[0].gripper and synced[1].pos is b[0].pos
    assert wait_for(a, "grip", b, "near") == a, "already late enough: unchanged"
    joint_hold = hold(Waypoint(None, None, 1.0, 5, "settle", joints=np.ones(6)), 7)
    assert joint_hold.joints is not None and joint_hold.steps == 7
    with pytest.raises(ValueError, match="no waypoint labelled 'nope'"):
        wait_for(a, "nope", b, "in")


def _timeline(waypoints):
    out, t = {}, 0
    for w in waypoints:
        out.setdefault(w.label, (t, t + w.steps))
        t += w.steps
    return out, t


@pytest.mark.parametrize("task", ["transfer_left_blue_block", "transfer_right_green_block"])
def test_handover_plan_is_time_synchronised(task):
    env = _env(task)
    plan = env.scenario.plan(env.sim, env.task, env.options, env.scene)
    giver, receiver = (_timeline(plan.arms[side]) for side in (env.task["side"], env.task["receiver"]))
    (g, g_end), (r, r_end) = giver, receiver
    assert r["receive"][0] >= g["present"][1], "the receiver moves in once the block is presented"
    assert g["release"][0] >= r["grip"][1], "the giver opens once the receiver has closed"
    assert r["withdraw"][0] >= g["retreat"][1], "the receiver leaves once the giver is clear"
    assert max(g_end, r_end) <= env.max_steps, "both arms are home before the episode ends"


# --- designed ambiguity ----------------------------------------------------------------------

def _goal_image(task, seed):
    """The recorded goal image: the last head frame of the expert's full episode at 120×160."""
    env = foam.make(task, image_size=(120, 160))
    observation, _ = env.reset(seed=seed)
    expert = foam.expert(env)
    for _ in range(env.unwrapped.max_steps):
        observation, _, _, _, info = env.step(expert.act(observation))
    env.close()
    assert info["success"] or info["progress"] == 4, task
    return observation["images"]["head"].astype(np.float64)


def test_pick_and_transfer_goal_images_look_alike():
    """Image metric: mean absolute RGB difference per pixel (0-255) of the goal images at
    120×160, all three from the same seed (the scenarios share one sampler)."""
    seed = 11
    pick = _goal_image("pick_right_yellow_block", seed)
    transfer = _goal_image("transfer_right_yellow_block", seed)
    other = _goal_image("pick_right_red_block", seed)
    distance = lambda a, b: float(np.abs(a - b).mean())  # noqa: E731
    alike = distance(pick, transfer)
    assert alike < distance(pick, other) and alike < distance(transfer, other), \
        (alike, distance(pick, other), distance(transfer, other))

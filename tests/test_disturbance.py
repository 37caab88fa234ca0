"""Disturbances: the parked distractor changes nothing, the drop and the snatch do what they say."""

import dataclasses

import numpy as np
import pytest

import foam
from foam.sim.disturbance import Distractor, Snatch, free_props, make_disturbance
from foam.sim.registry import get_scenario, get_task
from foam.sim.scene import DISTRACTOR, DISTRACTOR_HALF, DISTRACTOR_PARK

TASK = "pick_left_red_block"
SIZE = (48, 64)


def scene_of(task: str, **changes):
    return dataclasses.replace(get_scenario(get_task(task).scenario).scene, **changes)


@pytest.mark.parametrize("task", [TASK, "open_top_drawer"])
def test_parked_distractor_changes_no_pixel_and_no_trajectory(task):
    # One more contact in the solver may move other bodies by rounding (1e-10 rad), no more.
    plain = foam.make(task, image_size=SIZE)
    with_box = foam.make(task, image_size=SIZE, scene=scene_of(task, distractor=True))
    a, _ = plain.reset(seed=3)
    b, _ = with_box.reset(seed=3)
    np.testing.assert_array_equal(a["images"]["head"], b["images"]["head"])
    action = plain.unwrapped.sim.home_action()
    for _ in range(10):
        a, *_ = plain.step(action)
        b, *_ = with_box.step(action)
    np.testing.assert_allclose(a["qpos"], b["qpos"], rtol=0, atol=1e-7)
    np.testing.assert_array_equal(a["images"]["head"], b["images"]["head"])
    np.testing.assert_allclose(with_box.unwrapped.sim.body_pos(DISTRACTOR), DISTRACTOR_PARK, atol=1e-3)


def test_distractor_drops_into_the_workspace_at_its_step():
    disturbance = Distractor(at_step=4)
    env = foam.make(TASK, image_size=SIZE, scene=disturbance.scene(scene_of(TASK)))
    sim = env.unwrapped.sim
    observation, info = env.reset(seed=0)
    run = disturbance.start(env, np.random.default_rng(0))
    action = sim.home_action()
    for step in range(40):
        run.before_step(step, info)
        if step < 4:
            np.testing.assert_allclose(sim.body_pos(DISTRACTOR), DISTRACTOR_PARK, atol=1e-3)
        if step == 4:
            x, y, z = sim.body_pos(DISTRACTOR)
            assert disturbance.region_x[0] <= x <= disturbance.region_x[1]
            assert disturbance.region_y[0] <= y <= disturbance.region_y[1]
            assert z > env.unwrapped.scene.surface_height + DISTRACTOR_HALF
            blocks = [sim.data.xpos[b][:2] for b in free_props(sim)]
            assert min(np.linalg.norm(np.array([x, y]) - p) for p in blocks) >= disturbance.clearance
        observation, _, _, _, info = env.step(action)
        assert not info["unstable"]
    # It fell and came to rest on the table, where the head camera sees it.
    rest = sim.body_pos(DISTRACTOR)
    assert rest[2] == pytest.approx(env.unwrapped.scene.surface_height + DISTRACTOR_HALF, abs=2e-3)
    assert run.record() == {"kind": "distractor", "applied": True, "step": 4,
                            "position": run.record()["position"]}
    assert run.record()["position"][:2] == pytest.approx(rest[:2], abs=0.02)


def test_distractor_spot_depends_only_on_the_generator():
    disturbance = Distractor(at_step=0)
    env = foam.make(TASK, cameras=(), scene=disturbance.scene(scene_of(TASK)))
    spots = []
    for _ in range(2):
        _, info = env.reset(seed=5)
        run = disturbance.start(env, np.random.default_rng(9))
        run.before_step(0, info)
        spots.append(run.record()["position"])
    assert spots[0] == spots[1]


def test_distractor_needs_the_prop():
    with pytest.raises(ValueError, match="distractor=True"):
        Distractor().check(foam.make(TASK, cameras=()))


def test_snatch_pulls_the_grasped_block_out_of_the_gripper():
    env = foam.make(TASK, cameras=())
    sim = env.unwrapped.sim
    observation, info = env.reset(seed=5)
    expert = foam.expert(env)
    snatch = Snatch()
    run = snatch.start(env, np.random.default_rng(1))
    block = sim.model.body("left_red_block").id
    start = sim.body_pos("left_red_block")
    for step in range(env.unwrapped.max_steps):
        run.before_step(step, info)
        if run.step == step:
            # Right after the snatch: out of the gripper, back on the table near its start.
            assert info["progress"] >= snatch.grasp_stage
            moved = np.linalg.norm(sim.body_pos("left_red_block")[:2] - start[:2])
            assert snatch.min_distance - 1e-9 <= moved <= snatch.max_distance + 1e-9
            tcp = sim.tcp_pose("left")[0]
            assert np.linalg.norm(sim.body_pos("left_red_block")[:2] - tcp[:2]) >= snatch.clearance
            assert not any(sim.geoms_touch(pad, block) for pad in sim.arms["left"].pad_geoms)
        observation, _, terminated, _, info = env.step(expert.act(observation))
        if terminated:
            break
    record = run.record()
    assert record["applied"] and record["object"] == "left_red_block" and record["arm"] == "left"
    assert record["step"] == record["grasped_at"]
    # The open-loop expert does not notice: it goes home empty-handed, and the block rests.
    assert not info["success"]
    assert sim.body_pos("left_red_block")[2] == pytest.approx(start[2], abs=2e-3)


def test_snatch_waits_for_a_grasp():
    env = foam.make(TASK, cameras=())
    _, info = env.reset(seed=0)
    run = Snatch().start(env, np.random.default_rng(0))
    run.before_step(0, {**info, "progress": 3})  # a stage without a held block is not a grasp
    assert run.record()["applied"] is False and run.record()["step"] is None


def test_snatch_needs_a_movable_object():
    with pytest.raises(ValueError, match="open_top_drawer.*no movable object"):
        Snatch().check(foam.make("open_top_drawer", cameras=()))


def test_make_disturbance():
    assert make_disturbance(None) is None
    assert make_disturbance("snatch") == Snatch()
    assert make_disturbance("distractor", at_step=7).at_step == 7
    assert make_disturbance("distractor").to_dict()["kind"] == "distractor"
    with pytest.raises(ValueError, match="known: distractor, snatch"):
        make_disturbance("earthquake")
    with pytest.raises(ValueError, match="at_step"):
        Distractor(at_step=-1)

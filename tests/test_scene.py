"""Scene options (colours, table, randomization ranges) are configuration, not code edits."""

import dataclasses

import numpy as np

import foam
from foam.sim.registry import get_scenario
from foam.sim.scene import TableConfig


def test_colours_and_table_are_configurable():
    base = get_scenario("pick_blocks").scene
    scene = dataclasses.replace(base, table=TableConfig(rgba=(0.1, 0.2, 0.3, 1.0), top=0.08))
    colours = dict(get_scenario("pick_blocks").options.colours)
    colours["red"] = (1.0, 0.0, 1.0, 1.0)
    env = foam.make("pick_left_red_block", cameras=(), scene=scene, options={"colours": tuple(colours.items())})
    model = env.unwrapped.sim.model
    np.testing.assert_allclose(model.geom("left_red_block").rgba, [1, 0, 1, 1])
    np.testing.assert_allclose(model.geom("table").rgba, [0.1, 0.2, 0.3, 1.0])
    env.reset(seed=0)
    # Blocks stand on the configured table top.
    assert abs(env.unwrapped.sim.body_pos("left_red_block")[2] - (0.08 + 0.02)) < 1e-9


def test_randomization_ranges_are_configurable():
    env = foam.make("pick_right_blue_block", cameras=(),
                    options={"centre_x": (0.45, 0.45), "centre_abs_y": (0.3, 0.3)})
    sim = env.unwrapped.sim
    positions = []
    for seed in range(3):
        env.reset(seed=seed)
        positions.append(sim.body_pos("right_blue_block")[:2])
    spread = np.ptp(np.array(positions), axis=0)
    assert spread.max() < 0.013, "with the centre pinned only the slot jitter remains"
    default = foam.make("pick_right_blue_block", cameras=())
    default_positions = []
    for seed in range(6):
        default.reset(seed=seed)
        default_positions.append(default.unwrapped.sim.body_pos("right_blue_block")[:2])
    spread_default = np.ptp(np.array(default_positions), axis=0)
    assert spread_default.max() > 0.02


def test_unseen_scene_recolours_blue_and_green():
    seen = foam.make("pick_left_red_block", cameras=()).unwrapped.sim.model
    unseen = foam.make("pick_left_purple_block", cameras=()).unwrapped.sim.model
    names = lambda m: {m.body(i).name for i in range(m.nbody) if m.body(i).name.endswith("_block")}
    assert "left_blue_block" in names(seen) and "left_green_block" in names(seen)
    assert names(unseen) == {f"{s}_{c}_block" for s in ("left", "right") for c in ("red", "yellow", "black", "purple")}


def test_cabinet_pose_is_randomized_and_shuffle_option_works():
    env = foam.make("open_middle_drawer", cameras=())
    sim = env.unwrapped.sim
    poses = []
    for seed in range(4):
        env.reset(seed=seed)
        poses.append(sim.data.mocap_pos[0].copy())
    assert np.ptp(np.array(poses)[:, 1]) > 0.01
    env = foam.make("pick_left_red_block", cameras=(), options={"shuffle_colours": True})
    layouts = set()
    for seed in range(6):
        env.reset(seed=seed)
        order = sorted(("red", "yellow", "blue", "green"),
                       key=lambda c: tuple(np.round(env.unwrapped.sim.body_pos(f"left_{c}_block")[:2], 1)))
        layouts.add(tuple(order))
    assert len(layouts) > 1

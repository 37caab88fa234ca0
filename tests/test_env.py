import os

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import foam
from foam.sim.robot import ACTION_DIM

ALL_TASKS = [t.name for t in foam.tasks()]


@pytest.mark.parametrize("task", ALL_TASKS)
def test_check_env_passes(task):
    env = foam.make(task, image_size=(48, 64))
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


def test_spaces_and_observation_layout():
    env = foam.make("pick_right_red_block", image_size=(60, 80))
    obs, info = env.reset(seed=3)
    assert env.action_space.shape == (ACTION_DIM,) and env.action_space.dtype == np.float32
    assert obs["qpos"].shape == (14,) and obs["qvel"].shape == (14,)
    assert obs["images"]["head"].shape == (60, 80, 3) and obs["images"]["head"].dtype == np.uint8
    assert obs["images"]["head"].std() > 5, "the head camera should see a scene, not a blank image"
    assert {"task", "instruction", "seed", "initial_state"} <= set(info)
    assert info["instruction"] == "Pick the right red block" and info["seed"] == 3
    # Grippers start open; the gripper entries are in [0, 1].
    assert obs["qpos"][6] == pytest.approx(0.0, abs=1e-6) and obs["qpos"][13] == pytest.approx(0.0, abs=1e-6)
    env.close()


def test_no_cameras_renders_nothing():
    env = foam.make("open_top_drawer", cameras=())
    obs, _ = env.reset(seed=0)
    assert "images" not in obs and "images" not in env.observation_space.spaces
    assert env.unwrapped._renderer is None
    obs, *_ = env.step(env.unwrapped.sim.home_action())
    assert env.unwrapped._renderer is None


def test_reset_is_deterministic_in_seed():
    env = foam.make("pick_left_green_block", cameras=())
    _, a = env.reset(seed=11)
    _, b = env.reset(seed=11)
    _, c = env.reset(seed=12)
    np.testing.assert_array_equal(a["initial_state"], b["initial_state"])
    assert not np.allclose(a["initial_state"], c["initial_state"])


def test_initial_state_restores_the_scene_exactly():
    env = foam.make("close_middle_drawer", image_size=(48, 64))
    obs_a, info = env.reset(seed=5)
    state = info["initial_state"].copy()
    expert = foam.expert(env)
    trajectory_a = []
    for _ in range(30):
        obs_a, *_ = env.step(expert.act())
        trajectory_a.append(obs_a["qpos"])
    env.reset(seed=99)
    obs_b, info_b = env.reset(options={"initial_state": state})
    np.testing.assert_array_equal(info_b["initial_state"], state)
    expert = foam.expert(env)
    for expected in trajectory_a:
        obs_b, *_ = env.step(expert.act())
        np.testing.assert_array_equal(obs_b["qpos"], expected)


def test_restoring_a_state_of_another_task_fails_clearly():
    state = foam.make("open_top_drawer", cameras=()).reset(seed=0)[1]["initial_state"]
    env = foam.make("pick_left_red_block", cameras=())
    with pytest.raises(ValueError, match="initial_state has shape"):
        env.reset(options={"initial_state": state})


def test_bad_inputs_fail_with_clear_messages():
    env = foam.make("pick_left_red_block", cameras=())
    env.reset(seed=0)
    with pytest.raises(ValueError, match="14 finite floats"):
        env.step(np.zeros(12))
    with pytest.raises(ValueError, match="unknown camera 'wrist'"):
        foam.make("pick_left_red_block", cameras=("wrist",))
    with pytest.raises(ValueError, match="known options"):
        foam.make("pick_left_red_block", options={"no_such_option": 1})


def test_truncation_at_max_steps_and_progress_reward():
    env = foam.make("open_bottom_drawer", cameras=(), max_steps=5)
    env.reset(seed=0)
    home = env.unwrapped.sim.home_action()
    for step in range(5):
        _, reward, terminated, truncated, info = env.step(home)
        assert reward == info["progress"] == 0
    assert truncated and not terminated


def test_wrist_cameras_are_a_scene_option():
    import dataclasses

    from foam.sim.registry import get_scenario

    scene = dataclasses.replace(get_scenario("pick_blocks").scene, wrist_cameras=True)
    env = foam.make("pick_left_red_block", image_size=(32, 40), cameras=("head", "left_wrist"), scene=scene)
    obs, _ = env.reset(seed=0)
    assert set(obs["images"]) == {"head", "left_wrist"}


def test_egl_is_chosen_without_a_display(monkeypatch):
    from foam.sim.render import ensure_gl_backend

    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    ensure_gl_backend()
    assert os.environ["MUJOCO_GL"] == "egl"


def test_torch_compile_stack_loads_after_rendering():
    """Mesa's llvmpipe and triton each carry an LLVM; triton loaded second used to segfault."""
    import subprocess
    import sys

    code = ("import foam; env = foam.make('open_top_drawer', image_size=(24, 32)); env.reset(seed=0); "
            "import torch._dynamo; print('ok')")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0 and run.stdout.strip() == "ok", run.stderr[-500:]

"""foam deploy: a trained checkpoint on SimRobot acts exactly as foam eval does; the safety
layer clamps or stops what a bad policy outputs and never forwards it; a stalled camera, an
overrunning loop and SIGINT/SIGTERM stop the arm and leave a complete episode file."""

from __future__ import annotations

import json
import os
import signal
import time

import numpy as np
import pytest
import torch
from robot_fakes import FakeArm, StallingSource, StaticCamera
from test_train import tiny_overrides

import foam
from foam.cli import main
from foam.data.episode import Episode, read_episode, write_episode
from foam.evaluate import EVAL_SEED_BASE, evaluate
from foam.goal.providers import OracleGoal
from foam.policy.language import EMBEDDING_DIM, InstructionTable
from foam.robot import SafetyConfig, SafetyFilter, SafetyStop
from foam.robot.cameras import ThreadedCamera
from foam.robot.deploy import DeployConfig, run_loop
from foam.sim.env import FoamEnv
from foam.train import TrainConfig, train

torch.set_num_threads(1)

TASK = "pick_left_red_block"
SIZE = (48, 64)
STEPS = 10
# Tests not about overruns never stop for one, however busy the machine (ticks at 100-200 Hz).
PATIENT = 10_000


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A cpu-preset policy trained 4 steps on tiny episodes that hover around the home posture."""
    folder = tmp_path_factory.mktemp("episodes")
    instruction = foam.get_task(TASK).instruction
    home = foam.make(TASK, cameras=()).unwrapped.sim.home_action()
    rng = np.random.default_rng(0)
    for index in range(3):
        wiggle = 0.01 * np.sin(np.linspace(0, 3, 12)[:, None] + rng.uniform(0, 6, 14))
        action = (home + wiggle).astype(np.float32)
        action[:, [6, 13]] = 0.5  # mid-stroke: the policy never leaves [0, 1] there either
        images = {"head": rng.integers(0, 255, (12, *SIZE, 3), dtype=np.uint8)}
        write_episode(folder / f"ep{index}.hdf5", Episode(
            task=TASK, instruction=instruction, scenario="pick_blocks", category="block", seed=index, fps=50,
            qpos=action, qvel=np.zeros_like(action), action=action, initial_state=np.zeros(5), images=images))
    vector = rng.normal(size=EMBEDDING_DIM).astype(np.float32)
    table = InstructionTable({instruction: vector / np.linalg.norm(vector)})
    out = tmp_path_factory.mktemp("run") / "run"
    train(TrainConfig(policy="foam", data=str(folder), out=str(out), preset="cpu", steps=4, batch_size=4,
                      log_every=2, save_every=4, eval_every=4, val_fraction=0.0, num_workers=0,
                      policy_overrides=tiny_overrides("foam")), instruction_table=table)
    return out


def test_deploy_on_sim_gives_the_actions_of_eval_from_the_same_state(checkpoint, tmp_path, actions, capsys):
    import imageio.v3 as iio

    goal_provider = OracleGoal(steps=30)
    evaluate(checkpoint, [TASK], 1, tmp_path / "eval", max_steps=STEPS, videos=0, goal=goal_provider)
    evaluated = actions[-STEPS:]  # the oracle's expert steps its own env first
    assert len(actions) == 29 + STEPS
    assert not np.allclose(evaluated[0], evaluated[-1])  # the policy moves: a real comparison
    # The goal eval used: the oracle's frame for trial 0's initial state, at the render size.
    env = FoamEnv(TASK, image_size=SIZE, cameras=("head",))
    env.reset(seed=EVAL_SEED_BASE)
    iio.imwrite(tmp_path / "goal.png", OracleGoal(steps=30).goal_for(env, EVAL_SEED_BASE))
    env.close()
    actions.clear()
    code = main(["deploy", str(checkpoint), "--robot", f"sim:{TASK}", "--instruction", foam.get_task(TASK).instruction,
                 "--goal-image", str(tmp_path / "goal.png"), "--seed", str(EVAL_SEED_BASE), "--hz", "50",
                 "--max-steps", str(STEPS), "--max-overruns", "1000", "--record", str(tmp_path / "deployed"),
                 "--json"])
    report = json.loads(capsys.readouterr().out)
    assert code == 0 and report["ending"] == "max_steps" and report["events"] == []
    assert len(actions) == STEPS
    for deployed, evaluated_action in zip(actions, evaluated):
        np.testing.assert_array_equal(deployed, evaluated_action)
    episode = read_episode(report["episode"])
    np.testing.assert_array_equal(episode.action, np.stack(evaluated).astype(np.float32))
    assert (episode.sim, episode.seed, episode.task, episode.fps) == (True, EVAL_SEED_BASE, TASK, 50)
    assert json.loads(episode.extras["safety_events"]) == []


def test_deploy_refuses_a_robot_of_another_shape_and_a_missing_goal(checkpoint, tmp_path, capsys):
    assert main(["deploy", str(checkpoint), "--robot", f"sim:{TASK}", "--instruction", "x"]) == 2
    assert "goal-conditioned: give --goal-image" in capsys.readouterr().err
    (tmp_path / "goal.png").write_bytes(b"not a png")
    assert main(["deploy", str(checkpoint), "--robot", f"sim:{TASK}", "--instruction", "x",
                 "--goal-image", str(tmp_path / "goal.png")]) == 2
    assert "goal.png: cannot be read" in capsys.readouterr().err
    assert main(["deploy", str(checkpoint), "--robot", "kuka:1.2.3.4", "--instruction", "x"]) == 2
    assert "is not sim:TASK, ur:HOST or xarm:HOST" in capsys.readouterr().err


# --- the safety filter ----------------------------------------------------------------------

def _scripted(actions_by_step):
    return lambda observation, step: np.asarray(actions_by_step(step), np.float64)


def test_out_of_limit_actions_are_clipped_never_forwarded(tmp_path):
    arm = FakeArm()
    result = run_loop(arm, _scripted(lambda step: [5.0, -7.0, 3.0]),
                      DeployConfig(hz=200, max_steps=50, record=tmp_path,
                                   safety=SafetyConfig(max_joint_speed=None, max_overruns=PATIENT)),
                      instruction="go")
    sent = np.stack(arm.commands)
    assert np.all(sent <= [1.0, 1.0, 1.0]) and np.all(sent >= [-1.0, -1.0, 0.0])
    np.testing.assert_allclose(sent[-1], [1.0, -1.0, 1.0])  # reached the limits, never beyond
    assert {event["kind"] for event in result.events} == {"joint_limit", "joint_step"}
    episode = read_episode(result.episode)
    assert json.loads(episode.extras["safety_event_counts"])["joint_limit"] == 50


def test_a_huge_jump_is_limited_to_the_speed_per_tick():
    arm = FakeArm()
    result = run_loop(arm, _scripted(lambda step: [0.9, 0.0, 1.0]),
                      DeployConfig(hz=100, max_steps=5, safety=SafetyConfig(max_joint_speed=0.5, max_overruns=PATIENT)),
                      instruction="go")
    sent = np.stack(arm.commands)
    np.testing.assert_allclose(sent[:, 0], 0.005 * np.arange(1, 6))  # 0.5 rad/s at 100 Hz
    assert np.all(sent[:, 2] == 1.0)  # the gripper may snap shut
    assert result.events[0] == {"step": 0, "kind": "joint_step",
                                "detail": "a 0.900 rad jump of column 0 limited to 0.005 rad per tick"}


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_a_non_finite_action_stops_the_arm_and_is_never_sent(bad, tmp_path):
    arm = FakeArm()
    result = run_loop(arm, _scripted(lambda step: [0.01 * step, bad if step == 3 else 0.0, 0.0]),
                      DeployConfig(hz=200, max_steps=20, record=tmp_path, safety=SafetyConfig(max_overruns=PATIENT)),
                      instruction="go")
    assert len(arm.commands) == 3 and np.all(np.isfinite(np.stack(arm.commands)))
    assert arm.stopped and result.ending == "safety" and "NaN/inf in columns [1] at step 3" in result.stop_reason
    episode = read_episode(result.episode)
    assert episode.length == 3 and "non_finite" in episode.extras["safety_events"]


def test_the_workspace_box_holds_the_last_safe_command():
    arm = FakeArm()
    result = run_loop(arm, _scripted(lambda step: [0.02 * (step + 1), 0.0, 0.0]),
                      DeployConfig(hz=200, max_steps=10,
                                   safety=SafetyConfig(max_joint_speed=None, workspace=((-0.1, -1, 0), (0.05, 1, 1)),
                                                       max_overruns=PATIENT)),
                      instruction="go")
    sent = np.stack(arm.commands)[:, 0]
    np.testing.assert_allclose(sent, [0.02, 0.04] + [0.04] * 8)  # 0.06 would leave the box
    assert [event["kind"] for event in result.events] == ["workspace"] * 8


def test_the_filter_refuses_a_wrongly_shaped_action():
    arm = FakeArm()
    safety = SafetyFilter(arm.limits, 50, SafetyConfig())
    safety.reset(np.zeros(3))
    with pytest.raises(SafetyStop, match=r"shape \(2,\)"):
        safety(np.zeros(2), 0)


# --- stops from the loop --------------------------------------------------------------------

def test_a_stalled_camera_stops_the_loop_within_the_stated_time(tmp_path):
    source = StallingSource(frames=8, period=0.01)
    arm = FakeArm(cameras={"head": ThreadedCamera("head", source)})
    stale_after, hz = 0.1, 50.0
    result = run_loop(arm, _scripted(lambda step: [0.0, 0.0, 0.0]),
                      DeployConfig(hz=hz, max_steps=500, record=tmp_path,
                                   safety=SafetyConfig(stale_after_s=stale_after, max_overruns=PATIENT)),
                      instruction="go")
    stopped_at = time.monotonic()
    _, last_frame = arm.camera_sources["head"].read()
    arm.close()
    assert result.ending == "safety" and result.stop_reason.startswith("stale observation")
    assert arm.stopped and result.events[-1]["kind"] == "stale_observation"
    # Never before the limit; after it, at the next tick: at most stale_after * hz + 1 ticks ran
    # on the last frame (a starved process runs fewer, never more). The wall-clock bound allows
    # for scheduling on a busy machine.
    assert stale_after < stopped_at - last_frame < stale_after + 1 / hz + 0.5
    episode = read_episode(result.episode)
    assert episode.length == result.steps
    on_last_frame = int(np.sum(episode.images["head"][:, 0, 0, 0] == source.delivered))
    assert 1 <= on_last_frame <= stale_after * hz + 1


def test_ticks_that_overrun_more_than_k_times_in_a_row_stop_the_loop():
    arm = FakeArm()

    def slow(observation, step):
        time.sleep(0.03)  # 30 ms of a 20 ms budget
        return np.zeros(3)

    result = run_loop(arm, slow, DeployConfig(hz=50, max_steps=50, safety=SafetyConfig(max_overruns=3)),
                      instruction="go")
    assert result.steps == 4 and result.ending == "safety" and arm.stopped
    assert "4 ticks in a row overran the 20.0 ms budget (limit 3)" in result.stop_reason


@pytest.mark.parametrize("number", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_mid_episode_stops_the_arm_and_leaves_a_complete_episode(number, tmp_path):
    arm = FakeArm(cameras={"head": StaticCamera(), "wrist": StaticCamera("wrist")})
    previous = signal.getsignal(number)

    def policy(observation, step):
        if step == 5:
            os.kill(os.getpid(), number)
        return np.array([0.01 * step, 0.0, 0.0])

    result = run_loop(arm, policy, DeployConfig(hz=100, max_steps=1000, record=tmp_path,
                                                safety=SafetyConfig(max_overruns=PATIENT)), instruction="wave")
    assert arm.stopped and result.ending == "signal" and result.steps == 6
    assert signal.getsignal(number) is previous
    episode = read_episode(result.episode)
    assert episode.length == 6 and episode.cameras == ("head", "wrist") and episode.instruction == "wave"
    np.testing.assert_allclose(episode.action[:, 0], 0.01 * np.arange(6), atol=1e-7)
    assert episode.extras["deploy_stop_reason"] == f"signal {signal.Signals(number).name}"
    assert list(tmp_path.iterdir()) == [result.episode]  # no temporary file left beside it


def test_a_failing_robot_is_still_stopped_and_its_episode_kept(tmp_path):
    arm = FakeArm()
    command = arm.command

    def failing(action):
        if len(arm.commands) == 4:
            raise ConnectionError("link lost")
        command(action)

    arm.command = failing
    with pytest.raises(ConnectionError, match="link lost"):
        run_loop(arm, _scripted(lambda step: [0.0, 0.0, 0.0]), DeployConfig(hz=200, max_steps=20, record=tmp_path,
                                                                         safety=SafetyConfig(max_overruns=PATIENT)),
                 instruction="go")
    assert arm.stopped
    [path] = tmp_path.glob("*.hdf5")
    episode = read_episode(path)
    assert episode.length == 4 and episode.extras["deploy_stop_reason"] == "error: ConnectionError: link lost"


def test_the_sim_workspace_check_uses_the_env_kinematics():
    from foam.robot.sim import SimRobot

    robot = SimRobot(TASK, seed=0, image_size=(32, 40))
    home = robot.observe().qpos.astype(np.float64)
    tools = robot.tool_positions(home)
    box = (tuple(tools.min(axis=0) - 0.01), tuple(tools.max(axis=0) + 0.01))  # 1 cm around both tools

    def reach(observation, step):
        target = home.copy()
        target[0] += 0.015 * (step + 1)  # the left base joint swings the tool down and back
        return target

    safety = SafetyConfig(max_joint_speed=None, workspace=box, max_overruns=PATIENT)
    result = run_loop(robot, reach, DeployConfig(hz=200, max_steps=8, safety=safety), instruction="reach")
    robot.close()
    held = [event["step"] for event in result.events if event["kind"] == "workspace"]
    assert result.ending == "max_steps" and held == [3, 4, 5, 6, 7]  # once outside, every later tick is held
    assert "tool at [0.253, 0.36, 0.309] m would leave the box" in result.events[-1]["detail"]


def test_bad_safety_settings_are_refused_by_name(capsys):
    with pytest.raises(ValueError, match="each low below its high"):
        SafetyConfig(workspace=((0, 0, 0), (1, -1, 1)))
    with pytest.raises(ValueError, match="max_joint_speed must be > 0"):
        SafetyConfig(max_joint_speed=0.0)
    with pytest.raises(SystemExit):
        main(["deploy", "ckpt", "--robot", "sim:x", "--instruction", "x", "--workspace", "1,2,3"])
    assert "is not x0,y0,z0,x1,y1,z1" in capsys.readouterr().err

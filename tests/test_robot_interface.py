"""foam.robot: the protocol, SimRobot, URRobot and XArmRobot against recording SDK fakes, the
camera sources, and a deployed episode of a 7+1-DoF arm in our episode format."""

from __future__ import annotations

import math
import sys
import time
import types

import numpy as np
import pytest
from robot_fakes import StallingSource, StaticCamera, install_cv2, install_ur, install_xarm

from foam.data.episode import read_episode
from foam.robot import Robot, RobotError, SafetyConfig
from foam.robot.cameras import OpenCVSource, RealSenseSource, ThreadedCamera, make_camera
from foam.robot.deploy import DeployConfig, run_loop


def test_importing_foam_robot_loads_neither_torch_nor_any_sdk():
    import subprocess

    code = ("import sys, foam.robot, foam.robot.deploy, foam.robot.cameras; "
            "print(sorted(m for m in ('torch', 'rtde_control', 'xarm', 'cv2', 'pyrealsense2') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


# --- SimRobot -------------------------------------------------------------------------------

def test_sim_robot_follows_the_protocol_and_its_kinematics():
    from foam.robot.sim import SimRobot

    robot = SimRobot("pick_left_red_block", seed=3, image_size=(32, 40))
    try:
        assert isinstance(robot, Robot)
        assert robot.limits.dim == 14 and robot.limits.grippers == (6, 13)
        observation = robot.observe()
        assert observation.qpos.shape == (14,) and observation.images["head"].shape == (32, 40, 3)
        # FK of the measured posture is where the env's tool sites are now.
        sim = robot.env.sim
        expected = np.stack([sim.tcp_pose(side)[0] for side in ("left", "right")])
        np.testing.assert_allclose(robot.tool_positions(observation.qpos), expected, atol=1e-9)
        # FK of another target moves the tool but never the episode's state.
        before = robot.env.get_state()
        moved = observation.qpos.copy()
        moved[1] += 0.3
        assert np.linalg.norm(robot.tool_positions(moved)[0] - expected[0]) > 0.02
        np.testing.assert_array_equal(robot.env.get_state(), before)
        robot.command(moved)
        time.sleep(0.01)
        assert robot.observe().stamp > observation.stamp + 0.01  # the sim's view is always current
        robot.home()
        np.testing.assert_array_equal(robot.env.get_state(), robot.env.initial_state)
        info = robot.episode_info()
        assert (info["task"], info["seed"], info["sim"]) == ("pick_left_red_block", 3, True)
    finally:
        robot.close()


# --- URRobot --------------------------------------------------------------------------------

def test_ur_robot_servoes_in_radians_at_the_tick_period_and_stops(monkeypatch):
    from foam.robot.ur import SERVO_GAIN, SERVO_LOOKAHEAD, UR_HOME, URRobot

    log = install_ur(monkeypatch)
    camera = StaticCamera()
    robot = URRobot("10.0.0.2", cameras={"head": camera}, hz=25.0)
    observation = robot.observe()
    np.testing.assert_allclose(observation.qpos[:6], [0.1, -1.5, 1.4, -1.4, -1.6, 0.2], atol=1e-6)
    assert observation.qpos.shape == (7,) and observation.images["head"] is camera.frame
    target = np.array([0.2, -1.4, 1.3, -1.5, -1.5, 0.1, 0.7])
    robot.command(target)
    assert log[-1] == ("servoJ", list(target[:6]), 0.5, 0.5, 1 / 25.0, SERVO_LOOKAHEAD, SERVO_GAIN)
    # Without a gripper the gripper column observed is the last command.
    assert robot.observe().qpos[6] == pytest.approx(0.7)
    np.testing.assert_allclose(robot.tool_positions(target), [[0.5, 0.1, -1.2]])
    assert log[-1] == ("getForwardKinematics", list(target[:6]))
    robot.home()
    assert log[-2:] == [("servoStop", 2.0), ("moveJ", list(UR_HOME), 0.5, 0.5)]
    robot.stop()
    robot.close()
    assert log[-4:] == [("servoStop", 2.0), ("stopScript",), ("control.disconnect",), ("receive.disconnect",)]
    assert camera.closed


def test_ur_robot_without_its_sdk_names_the_extra(monkeypatch):
    from foam.robot.ur import URRobot

    monkeypatch.setitem(sys.modules, "rtde_control", None)
    with pytest.raises(RobotError, match=r"pip install 'foam\[ur\]'"):
        URRobot("10.0.0.2", cameras={})


# --- XArmRobot ------------------------------------------------------------------------------

def test_xarm_robot_enables_servo_mode_and_speaks_radians_mm_and_gripper_units(monkeypatch):
    from foam.robot.xarm import XARM7_HOME, XArmRobot

    api = install_xarm(monkeypatch)
    robot = XArmRobot("10.0.0.3", cameras={"head": StaticCamera()})
    arm = api.instances[0]
    assert arm.log == [("XArmAPI", "10.0.0.3", True), ("clean_error",), ("clean_warn",),
                       ("motion_enable", "enable=True"), ("set_gripper_mode", 0), ("set_gripper_enable", True),
                       ("set_mode", 1), ("set_state", 0)]
    observation = robot.observe()
    assert observation.qpos.shape == (8,) and observation.qpos[7] == 0.0  # 850 = open = closure 0
    assert ("get_servo_angle", "is_radian=True") in arm.log
    target = np.array([0.1, 0.2, 0.0, 1.1, 0.0, 1.0, 0.0, 0.25])
    del arm.log[:]
    robot.command(target)
    robot.command(target + np.r_[[0.01] * 7, 0.001])  # a gripper change below 0.01 is not sent
    assert arm.log == [("set_servo_angle_j", [0.1, 0.2, 0.0, 1.1, 0.0, 1.0, 0.0], "is_radian=True"),
                       ("set_gripper_position", 637.5, "wait=False"),
                       ("set_servo_angle_j", [0.11, 0.21, 0.01, 1.11, 0.01, 1.01, 0.01], "is_radian=True")]
    assert robot.observe().qpos[7] == pytest.approx(0.25)
    np.testing.assert_allclose(robot.tool_positions(target), [[0.41, 0.0, 0.32]])  # mm -> m
    del arm.log[:]
    robot.home()
    assert arm.log == [("set_mode", 0), ("set_state", 0),
                       ("set_servo_angle", [round(a, 6) for a in XARM7_HOME], "is_radian=True", "speed=0.35",
                        "wait=True"),
                       ("set_mode", 1), ("set_state", 0)]
    robot.stop()
    robot.close()
    assert arm.log[-2:] == [("set_state", 4), ("disconnect",)]


def test_xarm_error_code_names_the_call(monkeypatch):
    from foam.robot.xarm import XArmRobot

    api = install_xarm(monkeypatch)
    robot = XArmRobot("10.0.0.3", cameras={"head": StaticCamera()}, gripper=False)
    api.instances[0].failing = "set_servo_angle_j"
    with pytest.raises(RobotError, match="set_servo_angle_j returned code 1"):
        robot.command(np.zeros(8))


def test_xarm_deployed_episode_is_a_7_plus_1_dof_real_episode(monkeypatch, tmp_path):
    from foam.robot.xarm import XArmRobot

    install_xarm(monkeypatch)
    robot = XArmRobot("10.0.0.3", cameras={"head": StaticCamera(), "wrist": StaticCamera("wrist", value=7)})
    start = robot.observe().qpos.astype(np.float64)
    result = run_loop(robot, lambda observation, step: start + 0.001 * (step + 1),
                      DeployConfig(hz=200, max_steps=6, record=tmp_path,
                                   safety=SafetyConfig(max_joint_speed=1.0, max_overruns=10_000)),
                      instruction="put the cup on the plate")
    episode = read_episode(result.episode)
    assert (episode.length, episode.qpos.shape[1], episode.action.shape[1]) == (6, 8, 8)
    assert episode.sim is False and episode.cameras == ("head", "wrist")
    assert episode.instruction == "put the cup on the plate" and episode.extras["deploy_robot"] == "xarm:10.0.0.3"
    np.testing.assert_allclose(episode.action[-1], start + 0.006, atol=1e-6)
    assert episode.images["wrist"][0, 0, 0, 0] == 7


# --- cameras --------------------------------------------------------------------------------

def test_threaded_camera_never_blocks_and_a_stalled_device_ages():
    source = StallingSource(frames=3)
    camera = ThreadedCamera("head", source)
    time.sleep(0.1)
    started = time.monotonic()
    frame, stamp = camera.read()
    assert time.monotonic() - started < 0.01  # the device is blocked; read is not
    assert frame[0, 0, 0] == 3 and source.delivered == 3
    assert time.monotonic() - stamp > 0.05
    camera.close()


def test_threaded_camera_without_a_first_frame_is_an_error():
    with pytest.raises(RobotError, match="gave no frame in 0 s"):
        ThreadedCamera("wrist", StallingSource(frames=0), first_frame_timeout=0.05)


def test_opencv_source_opens_the_device_and_returns_rgb(monkeypatch):
    calls = install_cv2(monkeypatch)
    source = OpenCVSource(2, size=(480, 640), fps=30)
    assert source.grab()[0, 0].tolist() == [0, 0, 255]  # blue, now in RGB order
    source.close()
    assert calls == [("VideoCapture", 2), ("set", 4, 480), ("set", 3, 640), ("set", 5, 30), ("release",)]


def test_realsense_source_streams_rgb8_colour(monkeypatch):
    calls = []
    frame = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)

    class Config:
        def enable_device(self, serial):
            calls.append(("enable_device", serial))

        def enable_stream(self, stream, width, height, fmt, fps):
            calls.append(("enable_stream", stream, width, height, fmt, fps))

    class Pipeline:
        def start(self, config):
            calls.append(("start",))

        def wait_for_frames(self, timeout_ms):
            calls.append(("wait_for_frames", timeout_ms))
            color = types.SimpleNamespace(get_data=lambda: frame, __bool__=lambda: True)
            return types.SimpleNamespace(get_color_frame=lambda: color)

        def stop(self):
            calls.append(("stop",))

    rs = types.SimpleNamespace(pipeline=Pipeline, config=Config, stream=types.SimpleNamespace(color="color"),
                               format=types.SimpleNamespace(rgb8="rgb8"))
    monkeypatch.setitem(sys.modules, "pyrealsense2", rs)
    source = RealSenseSource("123", size=(480, 640), fps=30)
    grabbed = source.grab()
    np.testing.assert_array_equal(grabbed, frame)
    assert grabbed is not frame  # copied out of the SDK's reused buffer
    source.close()
    assert calls == [("enable_device", "123"), ("enable_stream", "color", 640, 480, "rgb8", 30), ("start",),
                     ("wait_for_frames", 1000), ("stop",)]


def test_camera_specs_are_checked():
    with pytest.raises(ValueError, match="NAME=opencv:DEVICE"):
        make_camera("head:opencv0")


def test_joint_limits_refuse_inconsistent_fields():
    from foam.robot import JointLimits

    with pytest.raises(ValueError, match="differ in length"):
        JointLimits(names=("a", "b"), low=(0.0,), high=(1.0, 1.0), max_speed=(1.0, 1.0))
    assert JointLimits(names=("a",), low=(-math.pi,), high=(math.pi,), max_speed=(1.0,)).dim == 1

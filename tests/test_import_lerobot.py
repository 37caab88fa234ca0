"""foam data import-lerobot: LeRobot v3 folders in. The export -> import round trip gives the
arrays back (frames within H.264's loss), foreign datasets (no velocity, other camera names, any
fps) import, and a 7+1-DoF two-camera dataset trains through the unchanged train path."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from test_train import tiny_overrides

from foam.cli import main
from foam.data.episode import Episode, episode_files, read_episode, write_episode
from foam.data.export import export_lerobot
from foam.data.import_lerobot import import_lerobot, parse_cameras
from foam.data.synthetic import synthetic_frames
from foam.policy.language import EMBEDDING_DIM, InstructionTable
from foam.policy.policy import FoamPolicy
from foam.train import TrainConfig, train

torch.set_num_threads(1)

SIZE = (48, 64)
INSTRUCTIONS = ("put the cup on the plate", "open the drawer")
# H.264 (crf 23, yuv420p) on these small 48x64 sharp-edged frames, measured: mean |error| 4.4-4.7
# grey levels, 99th percentile 29-36 (colour subsampling blurs the 2-pixel edges); the bounds
# leave a margin. A frame off by one would give a mean above 6 (measured 6.1-7.0).
MEAN_ERROR_BOUND, P99_ERROR_BOUND = 5.5, 45.0


def arm_episode(rng, index: int, length: int = 16, fps: int = 30) -> Episode:
    """A 7-joint arm with a gripper (8 columns), a head and a wrist camera, from real hardware."""
    t = np.linspace(0, 1, length)[:, None]
    action = (0.5 * np.sin(2 * np.pi * t + rng.uniform(0, 6, 8))).astype(np.float32)
    action[:, 7] = (t[:, 0] > 0.5).astype(np.float32)
    qpos = np.concatenate([action[:1], action[:-1]])
    return Episode(task=f"task{index % 2}", instruction=INSTRUCTIONS[index % 2], scenario="xarm", category="others",
                   seed=index, fps=fps, qpos=qpos, qvel=np.gradient(qpos, axis=0) * fps, action=action,
                   initial_state=qpos[0].astype(np.float64),
                   images={"head": synthetic_frames(rng, length, SIZE), "wrist": synthetic_frames(rng, length, SIZE)},
                   sim=False)


@pytest.fixture(scope="module")
def arm_data(tmp_path_factory):
    folder = tmp_path_factory.mktemp("arm")
    rng = np.random.default_rng(0)
    episodes = [arm_episode(rng, index) for index in range(4)]
    for index, episode in enumerate(episodes):
        write_episode(folder / f"ep{index}.hdf5", episode)
    lerobot = tmp_path_factory.mktemp("lerobot") / "arm"
    export_lerobot(folder, lerobot)
    return episodes, lerobot


def test_export_then_import_gives_the_arrays_back(arm_data, tmp_path):
    episodes, lerobot = arm_data
    result = import_lerobot(lerobot, tmp_path / "back")
    assert (result.episodes, result.frames, result.state_dim, result.action_dim) == (4, 64, 8, 8)
    assert result.cameras == ("head", "wrist") and result.fps == 30
    files = episode_files(tmp_path / "back")
    for original, path in zip(episodes, files):
        back = read_episode(path)
        for name in ("qpos", "qvel", "action", "initial_state"):
            np.testing.assert_array_equal(getattr(back, name), getattr(original, name))
        assert (back.task, back.instruction, back.scenario, back.category, back.seed, back.fps, back.sim) == (
            original.task, original.instruction, original.scenario, original.category, original.seed, 30, False)
        for camera in ("head", "wrist"):
            error = np.abs(back.images[camera].astype(int) - original.images[camera].astype(int))
            assert back.images[camera].shape == original.images[camera].shape
            assert error.mean() < MEAN_ERROR_BOUND and np.percentile(error, 99) < P99_ERROR_BOUND
            shifted = np.abs(back.images[camera][1:].astype(int) - original.images[camera][:-1].astype(int))
            assert error.mean() < shifted.mean()  # each frame is its own, not its neighbour


def test_an_imported_arm_episode_views(arm_data, tmp_path):
    from foam.data.view import view_episode

    _, lerobot = arm_data
    path = episode_files(import_lerobot(lerobot, tmp_path / "back").root)[0]
    view = view_episode(path, tmp_path / "view")
    assert view.plot.read_bytes().startswith(b"\x89PNG") and view.video.stat().st_size > 0


def test_a_foreign_dataset_without_velocity_with_other_camera_names_and_fps(arm_data, tmp_path):
    _, lerobot = arm_data
    foreign = tmp_path / "foreign"
    import shutil

    shutil.copytree(lerobot, foreign)
    info = json.loads((foreign / "meta/info.json").read_text())
    del info["features"]["observation.velocity"]
    info["robot_type"], info["fps"] = "xarm7", 15  # as another recorder would say
    (foreign / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match="no camera is named 'head'.*--cameras wrist=head"):
        import_lerobot(foreign, tmp_path / "a", cameras=parse_cameras("wrist"))
    with pytest.raises(ValueError, match="no numeric feature 'observation.joints'"):
        import_lerobot(foreign, tmp_path / "a", state_key="observation.joints")
    result = import_lerobot(foreign, tmp_path / "b", cameras=parse_cameras("wrist=head"))
    episode = read_episode(episode_files(tmp_path / "b")[0])
    assert episode.cameras == ("head",) and episode.fps == 15 and result.fps == 15
    np.testing.assert_allclose(episode.qvel[1:], np.diff(episode.qpos, axis=0) * 15, rtol=1e-5)
    assert not episode.qvel[0].any()


def test_the_cli_imports_and_refuses_to_overwrite(arm_data, tmp_path, capsys):
    _, lerobot = arm_data
    assert main(["data", "import-lerobot", str(lerobot), str(tmp_path / "out"), "--cameras", "head,wrist"]) == 0
    assert "wrote 4 episodes (64 frames at 30 fps, state 8, action 8, cameras head, wrist)" in capsys.readouterr().out
    assert main(["data", "import-lerobot", str(lerobot), str(tmp_path / "out")]) == 2
    assert "exists; pass --overwrite" in capsys.readouterr().err
    assert main(["data", "import-lerobot", str(tmp_path), str(tmp_path / "x")]) == 2
    assert "meta/info.json: is missing" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


@pytest.fixture(scope="module")
def arm_run(arm_data, tmp_path_factory):
    """The imported 7+1-DoF two-camera dataset trained 3 steps at the cpu preset, unchanged path."""
    _, lerobot = arm_data
    folder = tmp_path_factory.mktemp("arm_run")
    data = import_lerobot(lerobot, folder / "data").root
    rng = np.random.default_rng(1)
    table = InstructionTable({text: v / np.linalg.norm(v) for text, v in
                              zip(INSTRUCTIONS, rng.normal(size=(2, EMBEDDING_DIM)).astype(np.float32))})
    overrides = tiny_overrides("foam")
    overrides["features"] = {**overrides["features"], "cameras": ["head", "wrist"]}
    result = train(TrainConfig(policy="foam", data=str(data), out=str(folder / "run"), preset="cpu", steps=3,
                               batch_size=4, log_every=1, save_every=3, eval_every=3, val_fraction=0.0,
                               num_workers=0, policy_overrides=overrides), instruction_table=table)
    return result, table


def test_a_7_plus_1_dof_two_camera_dataset_trains_unchanged(arm_run):
    result, table = arm_run
    assert np.isfinite(result.train["loss"])
    policy = FoamPolicy.from_pretrained(result.checkpoint)
    features = policy.config.features
    assert (features.state_dim, features.action_dim, features.cameras) == (8, 8, ("head", "wrist"))
    batch = {"images": torch.rand(1, 2, 3, *features.image_size), "qpos": torch.zeros(1, 8),
             "goal_image": torch.rand(1, 3, *features.image_size),
             "instruction_embedding": torch.from_numpy(table[INSTRUCTIONS[0]])[None]}
    assert policy.eval().predict_chunk(batch).shape == (1, features.chunk_size, 8)


def test_the_trained_policy_deploys_on_a_fake_xarm_with_two_opencv_cameras(arm_run, monkeypatch, tmp_path, capsys):
    """From a LeRobot dataset to a deployed policy: the SDK and the cameras are fakes."""
    import imageio.v3 as iio
    from robot_fakes import install_cv2, install_xarm

    result, _ = arm_run
    api = install_xarm(monkeypatch)
    install_cv2(monkeypatch, size=SIZE)
    iio.imwrite(tmp_path / "goal.png", np.full((*SIZE, 3), 90, np.uint8))
    code = main(["deploy", result.out, "--robot", "xarm:10.0.0.9", "--instruction", INSTRUCTIONS[0],
                 "--goal-image", str(tmp_path / "goal.png"), "--camera", "head=opencv:0", "--camera", "wrist=opencv:1",
                 "--hz", "20", "--max-steps", "6", "--max-overruns", "100", "--record", str(tmp_path / "out"),
                 "--json"])
    report = json.loads(capsys.readouterr().out)
    assert code == 0 and report["ending"] == "max_steps" and report["steps"] == 6
    sent = np.array([call[1] for call in api.instances[0].log if call[0] == "set_servo_angle_j"])
    assert sent.shape == (6, 7)
    start = np.array([0.0, 0.1, 0.0, 1.0, 0.0, 1.0, 0.0])  # the fake arm's posture
    steps = np.abs(np.diff(np.vstack([start, sent]), axis=0))
    assert steps.max() <= 1.0 / 20 + 1e-6  # 1 rad/s at 20 Hz, whatever the policy asked
    episode = read_episode(report["episode"])
    assert (episode.qpos.shape, episode.cameras, episode.sim) == ((6, 8), ("head", "wrist"), False)
    assert episode.images["head"][0, 0, 0].tolist() == [0, 0, 255]  # the fake camera's blue, as RGB
    assert ("disconnect",) in api.instances[0].log and ("set_state", 4) in api.instances[0].log

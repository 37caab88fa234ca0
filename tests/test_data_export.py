"""LeRobotDataset v3.0 export, read back with pyarrow and ffmpeg only."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import h5py
import imageio_ffmpeg
import numpy as np
import pyarrow.parquet as pq
import pytest

from foam.data.episode import EpisodeError, read_episode, write_episode
from foam.data.export import export_lerobot
from foam.data.synthetic import synthetic_episode

LENGTHS = (30, 20, 25)


def decode_video(path: Path, height: int, width: int) -> np.ndarray:
    """All frames as (N, height, width, 3) uint8, via one ffmpeg run (no pipes left open)."""
    ffmpeg = imageio_ffmpeg.get_ffmpeg_exe()
    command = [ffmpeg, "-v", "error", "-i", str(path), "-f", "rawvideo", "-pix_fmt", "rgb24", "-"]
    raw = subprocess.run(command, capture_output=True, check=True).stdout
    return np.frombuffer(raw, np.uint8).reshape(-1, height, width, 3)
INSTRUCTIONS = ("Pick the left red block", "Open the cabinet top drawer", "Pick the left red block")


@pytest.fixture
def data_dir(tmp_path: Path) -> Path:
    rng = np.random.default_rng(2)
    folder = tmp_path / "episodes"
    for index, (length, instruction) in enumerate(zip(LENGTHS, INSTRUCTIONS, strict=True)):
        task = instruction.lower().replace(" ", "_")
        episode = synthetic_episode(rng, length=length, image_size=(48, 64), task=task, instruction=instruction,
                                    seed=100 + index)
        write_episode(folder / f"episode_{index:03d}.hdf5", episode)
    return folder


@pytest.fixture
def exported(data_dir: Path, tmp_path: Path) -> Path:
    result = export_lerobot(data_dir, tmp_path / "lerobot")
    assert (result.episodes, result.frames, result.tasks) == (3, sum(LENGTHS), 2)
    return result.root


def test_layout_and_info(exported: Path) -> None:
    info = json.loads((exported / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"], info["fps"]) == (3, 75, 2, 50)
    assert info["splits"] == {"train": "0:3"}
    assert info["data_path"].format(chunk_index=0, file_index=0) == "data/chunk-000/file-000.parquet"
    features = info["features"]
    assert features["observation.state"]["shape"] == [14] and features["action"]["dtype"] == "float32"
    assert features["action"]["names"][6] == "left_gripper"
    video = features["observation.images.head"]
    assert video["dtype"] == "video" and video["shape"] == [48, 64, 3]
    assert video["info"]["video.codec"] == "h264" and video["info"]["video.fps"] == 50
    for name in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert features[name]["shape"] == [1]
    assert (exported / "videos/observation.images.head/chunk-000/file-000.mp4").exists()
    assert not any(path.name.startswith(".") for path in exported.parent.iterdir())  # staging removed


def test_frames_read_back(exported: Path, data_dir: Path) -> None:
    frames = pq.read_table(exported / "data/chunk-000/file-000.parquet")
    assert frames.num_rows == 75
    assert frames["index"].to_pylist() == list(range(75))
    assert frames["episode_index"].to_pylist() == [0] * 30 + [1] * 20 + [2] * 25
    assert frames["frame_index"].to_pylist()[30:33] == [0, 1, 2]
    assert frames["task_index"].to_pylist() == [0] * 30 + [1] * 20 + [0] * 25
    np.testing.assert_allclose(frames["timestamp"].to_numpy()[31], 1 / 50, rtol=1e-6)
    second = read_episode(data_dir / "episode_001.hdf5", load_images=False)
    state = np.array(frames["observation.state"].to_pylist()[30:50], np.float32)
    action = np.array(frames["action"].to_pylist()[30:50], np.float32)
    np.testing.assert_array_equal(state, second.qpos)
    np.testing.assert_array_equal(action, second.action)


def test_tasks_and_episodes_tables(exported: Path) -> None:
    tasks = pq.read_table(exported / "meta/tasks.parquet")
    assert dict(zip(tasks["task"].to_pylist(), tasks["task_index"].to_pylist(), strict=True)) == {
        "Pick the left red block": 0, "Open the cabinet top drawer": 1,
    }
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]

    episodes = pq.read_table(exported / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [row["length"] for row in episodes] == list(LENGTHS)
    assert [row["tasks"] for row in episodes] == [[text] for text in INSTRUCTIONS]
    assert [(row["dataset_from_index"], row["dataset_to_index"]) for row in episodes] == [(0, 30), (30, 50), (50, 75)]
    key = "videos/observation.images.head"
    assert [row[f"{key}/from_timestamp"] for row in episodes] == pytest.approx([0.0, 0.6, 1.0])
    assert [row[f"{key}/to_timestamp"] for row in episodes] == pytest.approx([0.6, 1.0, 1.5])
    assert [row["foam/seed"] for row in episodes] == [100, 101, 102]
    assert len(episodes[0]["foam/initial_state"]) == 40
    assert episodes[1]["stats/action/count"] == [20]
    assert np.array(episodes[0]["stats/observation.images.head/mean"]).shape == (3, 1, 1)


def test_stats_match_the_frames(exported: Path) -> None:
    stats = json.loads((exported / "meta/stats.json").read_text())
    frames = pq.read_table(exported / "data/chunk-000/file-000.parquet")
    for feature in ("observation.state", "action"):
        values = np.array(frames[feature].to_pylist(), np.float64)
        np.testing.assert_allclose(stats[feature]["mean"], values.mean(axis=0), rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(stats[feature]["std"], values.std(axis=0), rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(stats[feature]["min"], values.min(axis=0))
        assert stats[feature]["count"] == [75]
    assert stats["index"]["max"] == [74] and stats["episode_index"]["mean"] == pytest.approx([(20 + 2 * 25) / 75])
    image = stats["observation.images.head"]
    assert np.array(image["mean"]).shape == (3, 1, 1)
    assert all(0.0 <= value <= 1.0 for value in np.ravel(image["mean"]))


def test_video_holds_every_frame_in_order(exported: Path, data_dir: Path) -> None:
    path = exported / "videos/observation.images.head/chunk-000/file-000.mp4"
    frames, seconds = imageio_ffmpeg.count_frames_and_secs(str(path))
    assert frames == 75 and seconds == pytest.approx(1.5, abs=0.05)
    decoded = decode_video(path, 48, 64)
    original = np.concatenate([read_episode(data_dir / f"episode_{i:03d}.hdf5").images["head"] for i in range(3)])
    # Lossy video: close to the recording, and frame 30 is episode 1's first frame, not a neighbour's.
    error = np.abs(decoded.astype(int) - original.astype(int)).mean(axis=(1, 2, 3))
    assert error.max() < 8
    assert np.abs(decoded[30].astype(int) - original[29].astype(int)).mean() > error[30]


def test_refuses_bad_episodes_and_existing_output(data_dir: Path, exported: Path) -> None:
    with pytest.raises(FileExistsError):
        export_lerobot(data_dir, exported)
    with h5py.File(data_dir / "episode_001.hdf5", "r+") as file:
        file["action"][3, 0] = np.nan
    with pytest.raises(EpisodeError, match="episode_001.hdf5: /action has 1 NaN"):
        export_lerobot(data_dir, exported, overwrite=True)
    assert (exported / "meta/info.json").exists()  # the earlier export is untouched

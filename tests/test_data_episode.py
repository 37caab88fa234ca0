"""Episode files: round trip, atomic writes, and every kind of broken file rejected by name."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import h5py
import numpy as np
import pytest

from foam.data import episode as episode_module
from foam.data.episode import (
    ACTION_KEY,
    FORMAT_VERSION,
    QPOS_KEY,
    STATE_DIM,
    STATE_NAMES,
    Episode,
    EpisodeError,
    check_dir,
    describe_episodes,
    episode_files,
    read_episode,
    read_info,
    validate_episode,
    write_episode,
)
from foam.data.synthetic import synthetic_episode


@pytest.fixture
def episode() -> Episode:
    return synthetic_episode(np.random.default_rng(7), length=30, image_size=(48, 64), seed=11)


@pytest.fixture
def written(tmp_path: Path, episode: Episode) -> Path:
    return write_episode(tmp_path / "episode_000.hdf5", episode)


def test_round_trip_keeps_arrays_and_metadata(tmp_path: Path, episode: Episode) -> None:
    episode.extras = {"expert_tracking_error": 0.004, "recorder": "test"}
    path = write_episode(tmp_path / "ep.hdf5", episode)
    back = read_episode(path)
    for name in ("qpos", "qvel", "action", "initial_state", "goal_image"):
        np.testing.assert_array_equal(getattr(back, name), getattr(episode, name))
    np.testing.assert_array_equal(back.images["head"], episode.images["head"])
    assert (back.task, back.instruction, back.scenario, back.category, back.seed, back.fps) == (
        episode.task, episode.instruction, episode.scenario, episode.category, 11, 50,
    )
    assert back.extras == {"expert_tracking_error": 0.004, "recorder": "test"}
    assert back.initial_state.dtype == np.float64
    assert validate_episode(path) == []
    assert validate_episode(path, deep=True) == []


def test_layout_is_act_compatible(written: Path) -> None:
    with h5py.File(written) as file:
        assert file.attrs["sim"]
        assert file.attrs["format_version"] == FORMAT_VERSION
        assert file["observations/qpos"].shape == (30, STATE_DIM)
        assert file["observations/qvel"].dtype == np.float32
        assert file["action"].shape == (30, STATE_DIM)
        images = file["observations/images/head"]
        assert images.shape == (30, 48, 64, 3) and images.dtype == np.uint8
        assert images.chunks == (1, 48, 64, 3)
        assert images.compression == "gzip"
        assert json.loads(file["action"].attrs["names"]) == list(STATE_NAMES)


def test_plain_h5py_reads_default_files_without_plugins(written: Path) -> None:
    # A fresh interpreter that imports only h5py, as an ACT-style loader does.
    script = f"import h5py; f = h5py.File({str(written)!r}); print(f['observations/images/head'][-1].sum())"
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    assert int(result.stdout) == int(read_episode(written).images["head"][-1].sum())


def test_zstd_codec_round_trips(tmp_path: Path, episode: Episode) -> None:
    path = write_episode(tmp_path / "ep.hdf5", episode, codec="zstd")
    np.testing.assert_array_equal(read_episode(path).images["head"], episode.images["head"])
    assert validate_episode(path, deep=True) == []


def test_read_info_reads_metadata(written: Path) -> None:
    info = read_info(written)
    assert (info.length, info.cameras, info.image_size, info.seed) == (30, ("head",), (48, 64), 11)


def test_describe_episodes_summarises_a_set_of_files(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    for index, (length, task) in enumerate(((30, "b_task"), (24, "a_task"))):
        episode = synthetic_episode(rng, length=length, cameras=("head", "wrist_left"), task=task)
        write_episode(tmp_path / f"ep{index}.hdf5", episode)
    info = describe_episodes(episode_files(tmp_path))
    assert info.cameras == ("head", "wrist_left") and info.image_size == (48, 64)
    assert (info.max_length, info.episodes, info.steps, info.fps, info.state_dim) == (30, 2, 54, 50, 14)
    assert info.tasks == ("a_task", "b_task")


def test_describe_episodes_names_a_file_recorded_differently(written: Path) -> None:
    odd = write_episode(written.parent / "odd.hdf5", synthetic_episode(np.random.default_rng(1), image_size=(32, 32)))
    with pytest.raises(ValueError, match="odd.hdf5 has image_size=\\(32, 32\\) but episode_000.hdf5 has \\(48, 64\\)"):
        describe_episodes([written, odd])


def test_read_without_images_still_has_goal(written: Path, episode: Episode) -> None:
    back = read_episode(written, load_images=False)
    assert back.images == {}
    np.testing.assert_array_equal(back.goal_image, episode.images["head"][-1])


def test_write_refuses_invalid_episode_and_leaves_nothing(tmp_path: Path, episode: Episode) -> None:
    episode.action[5, 3] = np.nan
    episode.category = "kitchen"
    with pytest.raises(EpisodeError) as raised:
        write_episode(tmp_path / "bad.hdf5", episode)
    message = str(raised.value)
    assert "bad.hdf5" in message and "/action has 1 NaN/inf values, first at step 5" in message
    assert "category 'kitchen'" in message
    assert list(tmp_path.iterdir()) == []


def test_write_refuses_to_overwrite_by_default(written: Path, episode: Episode) -> None:
    with pytest.raises(FileExistsError):
        write_episode(written, episode)
    write_episode(written, episode, overwrite=True)


def test_exception_mid_write_leaves_no_file(tmp_path: Path, episode: Episode, monkeypatch: pytest.MonkeyPatch) -> None:
    def fail_after_arrays(file: h5py.File, *args: object) -> None:
        file.create_dataset("action", data=episode.action)
        raise OSError("disk full")

    monkeypatch.setattr(episode_module, "_write_contents", fail_after_arrays)
    with pytest.raises(OSError, match="disk full"):
        write_episode(tmp_path / "ep.hdf5", episode)
    assert list(tmp_path.iterdir()) == []


CRASH_SCRIPT = """
import os, sys
from pathlib import Path
import numpy as np
import h5py
from foam.data import episode as module
from foam.data.synthetic import synthetic_episode

where = sys.argv[2]
if where == "mid-write":
    original = h5py.Group.create_dataset
    def create_dataset(self, name, *args, **kwargs):
        if name == "goal_image":  # qpos, action and the video are in the file already
            os._exit(9)
        return original(self, name, *args, **kwargs)
    h5py.Group.create_dataset = create_dataset
else:  # the file is complete and closed, but the process dies before the rename
    module.os.replace = lambda *args: os._exit(9)
module.write_episode(Path(sys.argv[1]), synthetic_episode(np.random.default_rng(0)))
"""


@pytest.mark.parametrize("where", ["mid-write", "before-rename"])
def test_crash_never_leaves_a_file_that_passes(tmp_path: Path, where: str) -> None:
    target = tmp_path / "ep.hdf5"
    result = subprocess.run([sys.executable, "-c", textwrap.dedent(CRASH_SCRIPT), str(target), where])
    assert result.returncode == 9
    assert not target.exists()
    leftovers = list(tmp_path.iterdir())
    assert len(leftovers) == 1 and leftovers[0].name.startswith(".ep.hdf5.")
    assert episode_files(tmp_path) == []
    assert "unfinished write" in validate_episode(leftovers[0])[0]
    report = check_dir(tmp_path)
    assert not report.ok
    assert report.stale_temp_files == [leftovers[0].name]
    assert "no episode files" in report.errors[0]


def _rewrite(path: Path, change) -> None:
    with h5py.File(path, "r+") as file:
        change(file)


def _replace_dataset(file: h5py.File, key: str, data: np.ndarray) -> None:
    del file[key]
    file.create_dataset(key, data=data)


CORRUPTIONS = {
    "wrong_shape": (
        lambda f: _replace_dataset(f, QPOS_KEY, np.zeros((30, 13), np.float32)),
        "/observations/qvel is (30, 14), expected the width of /observations/qpos (30, 13)",
    ),
    "missing_key": (lambda f: f.__delitem__(ACTION_KEY), "missing /action"),
    "nan_action": (
        lambda f: f[ACTION_KEY].__setitem__((12, 0), np.nan),
        "/action has 1 NaN/inf values, first at step 12",
    ),
    "inf_qpos": (lambda f: f[QPOS_KEY].__setitem__((3, 2), np.inf), "/observations/qpos has 1 NaN/inf"),
    "length_mismatch": (
        lambda f: _replace_dataset(f, ACTION_KEY, np.zeros((29, 14), np.float32)),
        "lengths differ: /observations/qpos has 30, /observations/qvel has 30, /action has 29",
    ),
    "wrong_dtype": (
        lambda f: _replace_dataset(f, ACTION_KEY, np.zeros((30, 14), np.float64)),
        "/action is (30, 14) float64, expected (T, D) float32",
    ),
    "future_version": (
        lambda f: f.attrs.__setitem__("format_version", FORMAT_VERSION + 1),
        "written by a newer foam",
    ),
    "missing_instruction": (lambda f: f.attrs.__delitem__("instruction"), "root attribute 'instruction' is None"),
    "goal_not_last_frame": (
        lambda f: f["goal_image"].__setitem__((0, 0), [1, 2, 3]),
        "/goal_image differs from the last head frame",
    ),
}


@pytest.mark.parametrize("kind", sorted(CORRUPTIONS))
def test_corrupted_file_is_rejected_with_its_name_and_problem(written: Path, kind: str) -> None:
    change, expected = CORRUPTIONS[kind]
    _rewrite(written, change)
    problems = validate_episode(written)
    assert problems, f"{kind} passed validation"
    assert all(problem.startswith(str(written)) for problem in problems)
    assert any(expected in problem for problem in problems), problems
    assert all("\n" not in problem for problem in problems)


def test_read_refuses_a_broken_layout(written: Path) -> None:
    _rewrite(written, lambda f: f.__delitem__(ACTION_KEY))
    with pytest.raises(EpisodeError, match="episode_000.hdf5: missing /action"):
        read_episode(written)


def test_truncated_file_is_rejected(written: Path) -> None:
    size = written.stat().st_size
    with open(written, "r+b") as file:
        file.truncate(size // 2)
    (problem,) = validate_episode(written)
    assert str(written) in problem and "truncated" in problem


def test_not_hdf5_is_rejected(tmp_path: Path) -> None:
    path = tmp_path / "notes.hdf5"
    path.write_text("not an episode")
    (problem,) = validate_episode(path)
    assert "notes.hdf5" in problem and "unreadable HDF5 file" in problem


def test_deep_check_finds_a_corrupted_frame(written: Path) -> None:
    with h5py.File(written) as file:
        chunk = file["observations/images/head"].id.get_chunk_info(17)
    with open(written, "r+b") as file:
        file.seek(chunk.byte_offset + chunk.size // 2)
        file.write(b"\xff\x00\xff\x00")
    assert validate_episode(written) == []  # the shallow check reads no frame in the middle
    (problem,) = validate_episode(written, deep=True)
    assert "/observations/images/head frame 17 is unreadable" in problem


def test_check_dir_names_every_bad_file(tmp_path: Path, episode: Episode) -> None:
    for index in range(3):
        write_episode(tmp_path / f"episode_{index:03d}.hdf5", episode)
    _rewrite(tmp_path / "episode_001.hdf5", lambda f: f[ACTION_KEY].__setitem__((0, 0), np.nan))
    _rewrite(tmp_path / "episode_002.hdf5", lambda f: f.__delitem__(QPOS_KEY))
    report = check_dir(tmp_path)
    assert not report.ok
    assert report.checked == ["episode_000.hdf5", "episode_001.hdf5", "episode_002.hdf5"]
    assert sorted(report.bad_files) == ["episode_001.hdf5", "episode_002.hdf5"]
    summary = report.summary()
    assert "3 episode files, 2 bad" in summary and "episode_002.hdf5: missing /observations/qpos" in summary
    assert json.loads(json.dumps(report.to_dict()))["bad"] == 2


def test_check_dir_of_good_files_is_ok(tmp_path: Path, episode: Episode) -> None:
    write_episode(tmp_path / "a.hdf5", episode)
    report = check_dir(tmp_path)
    assert report.ok and report.checked == ["a.hdf5"] and report.bad_files == {}


def test_check_dir_of_missing_directory(tmp_path: Path) -> None:
    report = check_dir(tmp_path / "nowhere")
    assert not report.ok and "is not a directory" in report.errors[0]


def test_state_names_match_the_simulator_layout() -> None:
    robot = pytest.importorskip("foam.sim.robot")
    assert STATE_DIM == robot.ACTION_DIM
    assert STATE_NAMES[: robot.PER_ARM][-1] == f"{robot.ARMS[0]}_gripper"
    assert tuple(name.split("_")[0] for name in STATE_NAMES[:: robot.PER_ARM]) == robot.ARMS

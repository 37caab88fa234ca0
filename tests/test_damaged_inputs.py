"""Damaged or wrong input files: every command gives one line naming the file and what to do,
exits != 0 and writes nothing. Covers checkpoints (foam eval), training data and training state
(foam train, --resume), goal episodes (foam eval --goal recorded) and the caches training keeps."""

from __future__ import annotations

import dataclasses
import errno
import json
import os
import pickle
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from foam.cli import main
from foam.data.dataset import load_or_build_frame_cache
from foam.data.episode import ACTION_KEY, GOAL_IMAGE_KEY, write_episode
from foam.data.stats import load_or_compute_stats
from foam.data.synthetic import synthetic_episode
from foam.errors import InputFileError
from foam.evaluate import INSTRUCTIONS_FILE, checkpoint_step
from foam.policy.config import PolicyConfig, PolicyFeatures
from foam.policy.language import EMBEDDING_DIM, InstructionTable
from foam.policy.policy import FoamPolicy, NormalizationStats
from foam.report import build_results, results_markdown, run_label

torch.set_num_threads(1)

TASK = "pick_left_red_block"
INSTRUCTION = "pick the left red block"
SIZE = (32, 40)
TINY = dict(backbone_width=8, token_dim=32, d_model=32, n_heads=4, ffn_dim=64, n_encoder_layers=1,
            n_decoder_layers=1, latent_dim=8, n_posterior_layers=1)


def _table() -> InstructionTable:
    vector = np.random.default_rng(0).normal(size=EMBEDDING_DIM).astype(np.float32)
    return InstructionTable({INSTRUCTION: vector / np.linalg.norm(vector)})


def _error_line(capsys) -> str:
    """The one line a failed command printed on stderr."""
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    return lines[0]


def _truncate(path: Path) -> None:
    with open(path, "r+b") as file:
        file.truncate(path.stat().st_size // 2)


def _write_episodes(folder: Path, count: int, length: int = 12) -> list[Path]:
    rng = np.random.default_rng(0)
    return [write_episode(folder / f"{TASK}_ep{i:05d}.hdf5",
                          synthetic_episode(rng, length=length, image_size=(48, 64), task=TASK,
                                            instruction=INSTRUCTION, seed=i))
            for i in range(count)]


# --- foam eval on a damaged checkpoint ---------------------------------------------------------

@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    """A tiny untrained foam checkpoint in a folder named like the trainer's (step 25)."""
    torch.manual_seed(0)
    folder = tmp_path_factory.mktemp("run") / "checkpoints" / "000025"
    config = dataclasses.replace(PolicyConfig.preset("foam", "cpu"),
                                 features=PolicyFeatures(image_size=SIZE, chunk_size=8), **TINY)
    stats = NormalizationStats((0.0,) * 14, (1.0,) * 14, (0.0,) * 14, (1.0,) * 14)
    FoamPolicy(config, stats, load_backbone_weights=False).save_pretrained(folder)
    _table().save(folder / INSTRUCTIONS_FILE)
    (folder / "dataset.json").write_text(json.dumps({"image_size": list(SIZE)}))
    return folder


@pytest.fixture(scope="module")
def goal_episodes(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("goals")
    _write_episodes(folder, 1, length=4)
    return folder


def _eval_argv(checkpoint: Path, out: Path, *extra: str) -> list[str]:
    return ["eval", str(checkpoint), "--tasks", TASK, "--trials", "1", "--out", str(out),
            "--max-steps", "2", "--videos", "0", *extra]


DAMAGES = {
    "model.safetensors": _truncate,
    "config.json": _truncate,
    "stats.json": lambda path: path.write_text('{"qpos": {"mean": [0.0]'),
    INSTRUCTIONS_FILE: _truncate,
    "dataset.json": lambda path: path.write_text("{}"),
}


@pytest.mark.parametrize("workers", ["1", "2"])
@pytest.mark.parametrize("name", sorted(DAMAGES))
def test_eval_names_the_damaged_checkpoint_file(checkpoint, tmp_path, capsys, name, workers):
    copy = tmp_path / "000025"
    shutil.copytree(checkpoint, copy)
    DAMAGES[name](copy / name)
    out = tmp_path / "eval"
    assert main(_eval_argv(copy, out, "--workers", workers)) == 2
    line = _error_line(capsys)
    assert str(copy / name) in line and "re-copy the checkpoint folder, or pick another" in line
    assert "Traceback" not in line and not out.exists()


def test_eval_of_a_run_whose_last_link_is_dangling(checkpoint, tmp_path, capsys):
    checkpoints = tmp_path / "run" / "checkpoints"
    checkpoints.mkdir(parents=True)
    (checkpoints / "last").symlink_to("000030", target_is_directory=True)
    assert main(_eval_argv(tmp_path / "run", tmp_path / "eval")) == 2
    line = _error_line(capsys)
    assert str(checkpoints / "last") in line and "points to 000030, which does not exist" in line
    assert "ln -sfn" in line and not (tmp_path / "eval").exists()
    (checkpoints / "last").unlink()
    (checkpoints / "last").write_text("000030\n")  # where links were refused
    assert main(_eval_argv(tmp_path / "run", tmp_path / "eval")) == 2
    line = _error_line(capsys)
    assert "000030, which is not a checkpoint folder" in line and "pick a checkpoint folder" in line


# --- foam eval --goal recorded with a wrong or damaged goal source -----------------------------

def _damage_goal_image(path: Path) -> None:
    with h5py.File(path) as file:
        chunk = file[GOAL_IMAGE_KEY].id.get_chunk_info(0)
    with open(path, "r+b") as file:
        file.seek(chunk.byte_offset + chunk.size // 2)
        file.write(b"\xff\x00\xff\x00")


@pytest.mark.parametrize("damage, expected", [
    (_truncate, "unreadable HDF5 file (truncated or not HDF5)"),
    (_damage_goal_image, "cannot be read"),
])
def test_eval_names_a_damaged_goal_episode(checkpoint, goal_episodes, tmp_path, capsys, damage, expected):
    source = tmp_path / "goal.hdf5"
    shutil.copy(next(goal_episodes.iterdir()), source)
    damage(source)
    out = tmp_path / "eval"
    assert main(_eval_argv(checkpoint, out, "--goal", "recorded", "--goal-source", str(source))) == 2
    line = _error_line(capsys)
    assert str(source) in line and expected in line and "re-record it or move it out" in line
    assert not out.exists()


def test_eval_refuses_an_image_as_goal_source(checkpoint, tmp_path, capsys):
    import imageio.v3 as iio

    image = tmp_path / "goal.png"
    iio.imwrite(image, np.zeros((8, 8, 3), np.uint8))
    assert main(_eval_argv(checkpoint, tmp_path / "eval", "--goal", "recorded",
                           "--goal-source", str(image))) == 2
    line = _error_line(capsys)
    assert str(image) in line and "is not an episode file (.hdf5)" in line and "--goal-source" in line


# --- the evaluated policy's name and step ------------------------------------------------------

def test_results_name_the_policy_and_step_and_keep_the_path(checkpoint, goal_episodes, tmp_path, capsys):
    out = tmp_path / "eval"
    argv = _eval_argv(checkpoint, out, "--goal", "recorded", "--goal-source", str(goal_episodes))
    assert main(argv) == 0
    assert capsys.readouterr().out.splitlines()[0] == "foam @ 25:"
    config = json.loads((out / "results.json").read_text())["config"]
    assert (config["policy"], config["step"], config["checkpoint"]) == ("foam", 25, str(checkpoint))
    markdown = (out / "results.md").read_text()
    row = next(line for line in markdown.splitlines() if line.startswith("| foam @ 25 |"))
    assert str(checkpoint) not in row and f'"checkpoint": "{checkpoint}"' in markdown


def test_run_label_falls_back_to_the_policy_then_the_checkpoint():
    assert run_label({"policy": "mt_act", "step": 2500, "checkpoint": "/r/002500"}) == "mt_act @ 2500"
    assert run_label({"policy": "mt_act", "step": None}) == "mt_act"
    assert run_label({"checkpoint": "/r/002500"}) == "/r/002500"
    assert checkpoint_step(Path("/r/checkpoints/002500")) == 2500
    assert checkpoint_step(Path("/r/exported")) is None
    results = build_results([{"task": TASK, "seed": 1, "success": True}], {TASK: "block"},
                            {"policy": "baku", "step": 40, "checkpoint": "/r/000040"})
    assert "| baku @ 40 |" in results_markdown(results)


# --- foam train on bad data --------------------------------------------------------------------

@pytest.fixture
def no_minilm(monkeypatch):
    """Training's instruction embeddings without loading the sentence model."""
    monkeypatch.setattr(InstructionTable, "build", classmethod(lambda cls, texts: _table()))


def _train_argv(data: Path, out: Path, steps: int, *extra: str) -> list[str]:
    overrides = {"features.image_size": list(SIZE), "features.chunk_size": 8, **TINY}
    sets = [item for key, value in overrides.items() for item in ("--set", f"{key}={json.dumps(value)}")]
    return ["train", "--policy", "foam", "--preset", "cpu", "--data", str(data), "--out", str(out),
            "--steps", str(steps), "--batch-size", "2", "--val-fraction", "0", "--num-workers", "0",
            "--save-every", "1", "--log-every", "1", "--eval-every", "0", *sets, *extra]


def test_train_names_the_episode_and_step_of_a_nan_action(tmp_path, capsys, no_minilm):
    files = _write_episodes(tmp_path / "data", 2)
    with h5py.File(files[1], "r+") as file:
        file[ACTION_KEY][5, 3] = np.nan
    out = tmp_path / "run"
    assert main(_train_argv(tmp_path / "data", out, 2)) == 2
    line = _error_line(capsys)
    assert str(files[1]) in line and "/action has 1 NaN/inf values, first at step 5" in line
    assert f"foam data check {tmp_path / 'data'}" in line and not out.exists()


def test_train_names_a_truncated_episode(tmp_path, capsys, no_minilm):
    files = _write_episodes(tmp_path / "data", 2)
    _truncate(files[0])
    assert main(_train_argv(tmp_path / "data", tmp_path / "run", 2)) == 2
    line = _error_line(capsys)
    assert str(files[0]) in line and "truncated" in line and "re-record it" in line
    assert not (tmp_path / "run").exists()


# --- foam train --resume on a damaged training state -------------------------------------------

@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> tuple[Path, Path]:
    """(data folder, run folder) of a 2-step tiny run with checkpoints at steps 1 and 2."""
    root = tmp_path_factory.mktemp("trained")
    _write_episodes(root / "data", 1)
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(InstructionTable, "build", classmethod(lambda cls, texts: _table()))
        assert main(_train_argv(root / "data", root / "run", 2)) == 0
    return root / "data", root / "run"


STATE_DAMAGES = {
    "training_state/optimizer.safetensors": _truncate,
    "training_state/optimizer.json": lambda path: path.write_text('{"param_groups": []}'),
    "training_state/state.json": _truncate,
    "training_state/scheduler.json": lambda path: path.write_text("not json"),
    "training_state/rng_state_0.json": lambda path: path.write_text('{"python": [3]}'),
    "model.safetensors": _truncate,
    "instructions.safetensors": _truncate,
    "stats.json": lambda path: path.write_text("{}"),
    "train_config.json": _truncate,
}


@pytest.mark.parametrize("name", sorted(STATE_DAMAGES))
def test_resume_names_the_damaged_state_file_and_writes_nothing(trained, tmp_path, capsys, name):
    data, run = trained
    copy = tmp_path / "run"
    shutil.copytree(run, copy, symlinks=True)
    damaged = copy / "checkpoints" / "000002" / name
    STATE_DAMAGES[name](damaged)
    log = (copy / "train_log.jsonl").read_text()
    assert main(_train_argv(data, copy, 3, "--resume")) == 2
    line = _error_line(capsys)
    assert str(damaged) in line and "point checkpoints/last at an earlier step folder" in line
    assert (copy / "train_log.jsonl").read_text() == log
    assert sorted(p.name for p in (copy / "checkpoints").iterdir()) == ["000001", "000002", "last"]


def test_resume_with_a_dangling_last_link(trained, tmp_path, capsys):
    data, run = trained
    copy = tmp_path / "run"
    shutil.copytree(run, copy, symlinks=True)
    shutil.rmtree(copy / "checkpoints" / "000002")
    assert main(_train_argv(data, copy, 3, "--resume")) == 2
    line = _error_line(capsys)
    assert str(copy / "checkpoints" / "last") in line and "points to 000002" in line


def test_resume_after_a_crash_mid_log_line(trained, tmp_path, capsys):
    data, run = trained
    copy = tmp_path / "run"
    shutil.copytree(run, copy, symlinks=True)
    with open(copy / "train_log.jsonl", "a") as log:
        log.write('{"step": 3, "loss": 0.')  # the crash came while writing step 3
    assert main(_train_argv(data, copy, 3, "--resume")) == 0
    steps = [json.loads(line)["step"] for line in (copy / "train_log.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3]


# --- caches training keeps beside the data: rebuilt, not fatal ---------------------------------

def test_damaged_caches_are_rebuilt(tmp_path):
    files = _write_episodes(tmp_path, 1, length=6)
    cache = tmp_path / ".foam_cache"
    stats, stats_path = load_or_compute_stats(files, cache)
    stats_path.write_text('{"format_version": 1, "qpos": ')
    again, _ = load_or_compute_stats(files, cache)
    assert np.array_equal(again.action.mean, stats.action.mean)
    frames = load_or_build_frame_cache(files, ("head",), SIZE, cache, in_memory=True)
    _truncate(frames.frames_path)
    rebuilt = load_or_build_frame_cache(files, ("head",), SIZE, cache, in_memory=True)
    assert np.array_equal(rebuilt.frames, frames.frames)
    frames.goals_path.write_bytes(b"")
    assert np.array_equal(load_or_build_frame_cache(files, ("head",), SIZE, cache).goals, frames.goals)


def test_a_frame_cache_that_would_not_fit_on_the_disk_is_refused_before_writing(tmp_path, monkeypatch):
    from foam.data import dataset

    files = _write_episodes(tmp_path, 2, length=6)
    cache = tmp_path / ".foam_cache"
    needed = (2 * 6 + 2) * SIZE[0] * SIZE[1] * 3  # every step's frame and each episode's goal
    usage = shutil.disk_usage(tmp_path)
    monkeypatch.setattr(dataset.shutil, "disk_usage", lambda path: usage._replace(free=needed - 1))
    with pytest.raises(OSError, match=r"needs 0\.0 GB in .* and 0\.0 GB are free; free disk space there") as info:
        load_or_build_frame_cache(files, ("head",), SIZE, cache, in_memory=True)
    assert info.value.errno == errno.ENOSPC and "\n" not in str(info.value)
    assert not list(cache.iterdir())  # nothing half-written
    monkeypatch.setattr(dataset.shutil, "disk_usage", lambda path: usage._replace(free=needed))
    assert load_or_build_frame_cache(files, ("head",), SIZE, cache, in_memory=True).frames.shape[0] == 12


def test_a_build_deletes_the_temps_of_killed_builders_and_keeps_those_of_live_ones(tmp_path):
    import subprocess
    import sys

    files = _write_episodes(tmp_path, 1, length=6)
    cache = tmp_path / ".foam_cache"
    cache.mkdir()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    killed = cache / f".frames-{SIZE[0]}x{SIZE[1]}-0123456789abcdef.npy.{dead.pid}.tmp"
    live = cache / f".frames-{SIZE[0]}x{SIZE[1]}-fedcba9876543210.npy.{os.getpid()}.tmp"
    unrelated = cache / "notes.tmp"
    for path in (killed, live, unrelated):
        path.write_bytes(b"x" * 64)
    load_or_build_frame_cache(files, ("head",), SIZE, cache, in_memory=True)
    assert not killed.exists() and live.exists() and unrelated.exists()


def test_the_error_names_file_problem_and_fix_and_survives_pickling():
    error = InputFileError(Path("/x/model.safetensors"), "cannot be read (truncated)", "re-copy it")
    assert str(error) == "/x/model.safetensors: cannot be read (truncated); re-copy it"
    clone = pickle.loads(pickle.dumps(error))
    assert str(clone) == str(error) and clone.path == error.path
    assert isinstance(error, ValueError) and "\n" not in str(error)
    assert os.fspath(clone.path) == "/x/model.safetensors"


def test_data_view_names_a_truncated_episode(tmp_path, capsys):
    (episode,) = _write_episodes(tmp_path / "data", 1, length=4)
    _truncate(episode)
    out = tmp_path / "view"
    assert main(["data", "view", str(episode), "--out", str(out)]) == 2
    line = _error_line(capsys)
    assert str(episode) in line and "truncated" in line and "re-record it" in line
    assert not out.exists() or not list(out.iterdir())


def test_a_message_over_several_lines_is_printed_as_one(monkeypatch, capsys):
    import foam.data.episode

    def check_dir(directory, deep=False):
        raise ValueError("invalid results:\n  tasks.x: missing\n  tasks.y: missing")

    monkeypatch.setattr(foam.data.episode, "check_dir", check_dir)
    assert main(["data", "check", "anywhere"]) == 2
    assert _error_line(capsys) == ("foam data: error: invalid results: tasks.x: missing; "
                                   "tasks.y: missing")

"""Training dataset: the batch contract, chunk padding and goal index, the frame cache, the
per-task split and the resumable sampler."""

from __future__ import annotations

import os
import pickle
import shutil
from itertools import islice
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from foam.data import dataset as dataset_module
from foam.data.dataset import (
    EpisodeDataset,
    ResumableSampler,
    resize_frames,
    split_episodes,
)
from foam.data.episode import read_episode, write_episode
from foam.data.synthetic import synthetic_episode

LENGTHS = (30, 24, 30)
TASKS = ("pick_left_red_block", "open_top_drawer", "pick_left_red_block")
SIZE = (24, 32)


def fake_embedding(instruction: str) -> np.ndarray:
    vector = np.random.default_rng(sum(instruction.encode())).normal(size=384).astype(np.float32)
    return vector / np.linalg.norm(vector)


class FakeTable(dict):
    """Stands in for an InstructionTable without loading the language model."""

    def __missing__(self, instruction: str) -> np.ndarray:
        return fake_embedding(instruction)


@pytest.fixture
def files(tmp_path: Path) -> list[Path]:
    rng = np.random.default_rng(0)
    paths = []
    for index, (length, task) in enumerate(zip(LENGTHS, TASKS, strict=True)):
        episode = synthetic_episode(
            rng, length=length, image_size=(48, 64), cameras=("head", "wrist_left"), task=task,
            instruction=task.replace("_", " "), category="block" if "pick" in task else "cabinet",
        )
        paths.append(write_episode(tmp_path / "data" / f"ep{index}.hdf5", episode))
    return paths


def make_dataset(files: list[Path], chunk_size: int = 10, **options) -> EpisodeDataset:
    options.setdefault("cache_dir", files[0].parent / "cache")
    return EpisodeDataset(files, chunk_size=chunk_size, image_size=SIZE, instruction_embeddings=FakeTable(), **options)


def test_batch_matches_the_contract(files: list[Path]) -> None:
    dataset = make_dataset(files, cameras=("head", "wrist_left"))
    assert len(dataset) == sum(LENGTHS)
    batch = next(iter(DataLoader(dataset, batch_size=4)))
    expected = {
        "images": ((4, 2, 3, *SIZE), torch.float32),
        "qpos": ((4, 14), torch.float32),
        "goal_image": ((4, 3, *SIZE), torch.float32),
        "instruction_embedding": ((4, 384), torch.float32),
        "action": ((4, 10, 14), torch.float32),
        "action_pad": ((4, 10), torch.bool),
        "goal_index": ((4,), torch.int64),
        "task_id": ((4,), torch.int64),
    }
    assert set(batch) == set(expected)
    for key, (shape, dtype) in expected.items():
        assert tuple(batch[key].shape) == shape and batch[key].dtype == dtype, key
    for key in ("images", "goal_image"):
        assert 0.0 <= batch[key].min() and batch[key].max() <= 1.0


def test_values_come_from_the_right_episode_and_step(files: list[Path]) -> None:
    dataset = make_dataset(files)
    episode = read_episode(files[1])
    sample = dataset[LENGTHS[0] + 7]  # episode 1, step 7
    np.testing.assert_array_equal(sample["qpos"].numpy(), episode.qpos[7])
    expected_image = resize_frames(episode.images["head"][7:8], SIZE)[0]
    np.testing.assert_allclose(sample["images"][0].permute(1, 2, 0).numpy(), expected_image / 255.0, atol=1e-6)
    expected_goal = resize_frames(episode.images["head"][-1:], SIZE)[0]
    np.testing.assert_allclose(sample["goal_image"].permute(1, 2, 0).numpy(), expected_goal / 255.0, atol=1e-6)
    np.testing.assert_array_equal(sample["instruction_embedding"].numpy(), fake_embedding(episode.instruction))
    assert dataset.task_names == ("open_top_drawer", "pick_left_red_block")
    assert int(sample["task_id"]) == 0 and int(dataset[0]["task_id"]) == 1


def test_chunk_is_padded_with_the_last_action_and_goal_index_marks_the_last_valid_step(files: list[Path]) -> None:
    dataset = make_dataset(files, chunk_size=10)
    actions = read_episode(files[0], load_images=False).action
    full = dataset[3]
    np.testing.assert_array_equal(full["action"].numpy(), actions[3:13])
    assert not full["action_pad"].any() and int(full["goal_index"]) == 9

    tail = dataset[25]  # 5 steps left in a 30-step episode
    np.testing.assert_array_equal(tail["action"][:5].numpy(), actions[25:30])
    np.testing.assert_array_equal(tail["action"][5:].numpy(), np.repeat(actions[29:30], 5, axis=0))
    assert tail["action_pad"].tolist() == [False] * 5 + [True] * 5
    assert int(tail["goal_index"]) == 4

    last = dataset[29]
    assert int(last["goal_index"]) == 0 and int(last["action_pad"].sum()) == 9


def test_with_chunk_as_long_as_the_episode_goal_index_is_the_episodes_last_step(files: list[Path]) -> None:
    dataset = make_dataset(files, chunk_size=30)
    for step in (0, 11, 29):
        assert step + int(dataset[step]["goal_index"]) == LENGTHS[0] - 1
    # Chunks never run into the next episode.
    second = dataset[LENGTHS[0] + LENGTHS[1] - 2]
    assert int(second["goal_index"]) == 1
    np.testing.assert_array_equal(second["action"][2:].numpy(), np.repeat(second["action"][1:2].numpy(), 28, axis=0))


def test_frames_are_resized_once_and_then_read_from_the_cache(
    files: list[Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    first = make_dataset(files)
    cache_files = sorted(path.name for path in (files[0].parent / "cache").iterdir())
    assert len(cache_files) == 2 and all(name.endswith(".npy") for name in cache_files)

    def no_decoding(*args: object, **kwargs: object):
        raise AssertionError("frames were decoded again although cached")

    monkeypatch.setattr(dataset_module, "iter_frames", no_decoding)
    again = make_dataset(files)
    torch.testing.assert_close(again[40]["images"], first[40]["images"])
    with pytest.raises(AssertionError, match="decoded again"):
        EpisodeDataset(files, chunk_size=10, image_size=(12, 16), instruction_embeddings=FakeTable(),
                       cache_dir=files[0].parent / "cache")


def test_a_moved_or_linked_dataset_keeps_its_frame_cache_and_a_changed_one_does_not(
    files: list[Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    first = make_dataset(files)
    # A study seeded from another one's recording: hard links (cp -al) in another folder.
    linked = tmp_path / "elsewhere" / "data"
    linked.mkdir(parents=True)
    for path in files:
        os.link(path, linked / path.name)
    shutil.copytree(files[0].parent / "cache", linked / "cache")
    linked_files = [linked / path.name for path in files]

    def no_decoding(*args: object, **kwargs: object):
        raise AssertionError("frames were decoded again although cached")

    monkeypatch.setattr(dataset_module, "iter_frames", no_decoding)
    torch.testing.assert_close(make_dataset(linked_files)[40]["images"], first[40]["images"])
    # Rewriting an episode changes its size or time: the cache is built again.
    write_episode(linked_files[1], synthetic_episode(np.random.default_rng(5), length=24, image_size=(48, 64),
                                                     cameras=("head", "wrist_left")), overwrite=True)
    with pytest.raises(AssertionError, match="decoded again"):
        make_dataset(linked_files)


def test_every_split_of_a_folder_shares_one_frame_cache(
    files: list[Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # As training builds them: each split over the folder's every episode, so a second
    # --seed (another split) finds its frames cached instead of resizing the folder again.
    train = make_dataset(files[:2], cache_files=files)
    names = sorted(path.name for path in (files[0].parent / "cache").iterdir())
    assert len(names) == 2 and train._cache.frames.shape[0] == sum(LENGTHS)

    def no_decoding(*args: object, **kwargs: object):
        raise AssertionError("frames were decoded again although cached")

    with monkeypatch.context() as patch:
        patch.setattr(dataset_module, "iter_frames", no_decoding)
        val = make_dataset([files[2]], cache_files=files)
        other_split = make_dataset([files[2], files[0]], cache_files=files)
    assert sorted(path.name for path in (files[0].parent / "cache").iterdir()) == names
    # The same samples as datasets that cache only their own episodes; goal_difference reads
    # the episode's first frame, which checks the frame offsets once more.
    for shared, episodes in ((train, files[:2]), (val, [files[2]]), (other_split, [files[2], files[0]])):
        alone = make_dataset(episodes, cache_dir=tmp_path / f"alone{len(episodes)}{episodes[0].stem}")
        for index in (0, len(alone) // 2, len(alone) - 1):
            for key, value in alone[index].items():
                torch.testing.assert_close(shared[index][key], value)
    shared = make_dataset([files[1]], cache_files=files, goal_difference=True)
    alone = make_dataset([files[1]], cache_dir=tmp_path / "alone_difference", goal_difference=True)
    torch.testing.assert_close(shared[5]["goal_image"], alone[5]["goal_image"])
    with pytest.raises(ValueError, match="ep2.hdf5 is not among cache_files"):
        make_dataset([files[2]], cache_files=files[:2])


def test_memory_mapped_and_pickled_datasets_give_the_same_samples(files: list[Path]) -> None:
    in_memory = make_dataset(files, in_memory=True)
    mapped = make_dataset(files, in_memory=False)
    assert isinstance(mapped._cache.frames, np.memmap) and not isinstance(in_memory._cache.frames, np.memmap)
    restored = pickle.loads(pickle.dumps(in_memory))  # what a spawned DataLoader worker receives
    for index in (0, 31, 83):
        for other in (mapped, restored):
            for key, value in in_memory[index].items():
                torch.testing.assert_close(other[index][key], value)


def test_goal_difference_is_the_goal_minus_its_episodes_first_head_frame(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    files = []
    for index, corner in enumerate(((0, 0), (24, 32))):
        episode = synthetic_episode(rng, length=20, image_size=(48, 64), cameras=("wrist_left", "head"))
        last = episode.images["head"][-1]
        last[corner[0]:corner[0] + 24, corner[1]:corner[1] + 32] = 255  # the "task" whitens a quarter
        episode.goal_image = last
        files.append(write_episode(tmp_path / f"ep{index}.hdf5", episode))
    plain = make_dataset(files, cameras=("wrist_left", "head"))
    difference = make_dataset(files, cameras=("wrist_left", "head"), goal_difference=True)
    for index in (0, 7, 20, 39):
        start = 0 if index < 20 else 20
        first = plain[start]["images"][1]  # the head camera is second here
        expected = (plain[index]["goal_image"] - first) / 2 + 0.5
        assert torch.allclose(difference[index]["goal_image"], expected, atol=1e-6)
        assert torch.equal(difference[index]["images"], plain[index]["images"])
    # Each episode's difference is gray (up to the video codec's error in the frames) except in
    # the quarter its task changed.
    top_left, bottom_right = difference[0]["goal_image"], difference[20]["goal_image"]
    gray = torch.tensor(0.5)
    assert (top_left[:, :11, :15] > 0.55).all() and torch.allclose(top_left[:, 13:, 17:], gray, atol=0.03)
    assert (bottom_right[:, 13:, 17:] > 0.55).all() and torch.allclose(bottom_right[:, :11, :15], gray, atol=0.03)
    with pytest.raises(ValueError, match="add 'head' to cameras"):
        make_dataset(files, cameras=("wrist_left",), goal_difference=True)


def test_unknown_camera_or_task_is_refused(files: list[Path]) -> None:
    with pytest.raises(ValueError, match=r"cameras \['wrist_right'\] are not recorded"):
        make_dataset(files, cameras=("wrist_right",))
    with pytest.raises(ValueError, match="missing from task_names"):
        make_dataset(files, task_names=["pick_left_red_block"])


def test_resize_frames_keeps_flat_colours_and_dtype() -> None:
    frames = np.full((2, 48, 64, 3), (10, 200, 30), np.uint8)
    resized = resize_frames(frames, (24, 32))
    assert resized.shape == (2, 24, 32, 3) and resized.dtype == np.uint8
    assert (resized == np.array([10, 200, 30], np.uint8)).all()


# ------------------------------------------------------------------------------ split


@pytest.fixture
def many_files(tmp_path: Path) -> list[Path]:
    rng = np.random.default_rng(5)
    paths = []
    for task, count in (("task_a", 5), ("task_b", 10), ("task_c", 2), ("task_d", 1)):
        for index in range(count):
            episode = synthetic_episode(rng, length=2, image_size=(8, 8), task=task, instruction=task)
            paths.append(write_episode(tmp_path / f"{task}_{index}.hdf5", episode))
    return paths


def _task(path: Path) -> str:
    return path.name.rsplit("_", 1)[0]


def test_split_is_stratified_per_task(many_files: list[Path]) -> None:
    train, val = split_episodes(many_files, val_fraction=0.2, seed=0)
    assert sorted(train + val) == sorted(many_files) and not set(train) & set(val)
    for task in ("task_a", "task_b", "task_c"):
        assert any(_task(path) == task for path in train), task
        assert any(_task(path) == task for path in val), task
    assert [_task(path) for path in val].count("task_b") == 2
    assert [_task(path) for path in train].count("task_d") == 1  # too few episodes to hold one out


def test_split_is_deterministic_in_the_seed(many_files: list[Path]) -> None:
    assert split_episodes(many_files, 0.2, seed=3) == split_episodes(list(reversed(many_files)), 0.2, seed=3)
    seeds = {tuple(split_episodes(many_files, 0.2, seed=seed)[1]) for seed in range(6)}
    assert len(seeds) > 1


# ------------------------------------------------------------------------------ sampler


def test_sampler_order_is_reproducible_and_each_epoch_is_a_permutation() -> None:
    first = list(islice(ResumableSampler(50, seed=4), 150))
    assert first == list(islice(ResumableSampler(50, seed=4), 150))
    assert first != list(islice(ResumableSampler(50, seed=5), 150))
    for epoch in range(3):
        assert sorted(first[epoch * 50 : (epoch + 1) * 50]) == list(range(50))
    assert first[:50] != first[50:100]


def test_sampler_resumes_with_the_same_continuation() -> None:
    stream = list(islice(ResumableSampler(50, seed=4), 200))
    sampler = ResumableSampler(50, seed=4)
    consumed = list(islice(sampler, 73))
    state = sampler.state_dict(samples_consumed=len(consumed))
    assert (state["epoch"], state["position"]) == (1, 23)

    resumed = ResumableSampler(50, seed=4)
    resumed.load_state_dict(state)
    assert consumed + list(islice(resumed, 127)) == stream
    # Chained resumes add up.
    again = ResumableSampler(50, seed=4)
    again.load_state_dict(resumed.state_dict(samples_consumed=50))
    assert next(iter(again)) == stream[123]


def test_dataloader_resumes_from_a_step(files: list[Path]) -> None:
    dataset = make_dataset(files)

    def batches(sampler: ResumableSampler, count: int) -> list[torch.Tensor]:
        loader = DataLoader(dataset, batch_size=8, sampler=sampler)
        return [batch["qpos"] for batch in islice(loader, count)]

    straight = batches(ResumableSampler(len(dataset), seed=1), 20)  # crosses three epochs of 84
    sampler = ResumableSampler(len(dataset), seed=1)
    head = batches(sampler, 9)
    resumed = ResumableSampler(len(dataset), seed=1)
    resumed.load_state_dict(sampler.state_dict(samples_consumed=9 * 8))
    for expected, got in zip(straight, head + batches(resumed, 11), strict=True):
        torch.testing.assert_close(got, expected)


def test_sampler_refuses_a_state_from_other_data() -> None:
    with pytest.raises(ValueError, match="resume with the same data and seed"):
        ResumableSampler(40, seed=1).load_state_dict(ResumableSampler(50, seed=1).state_dict())

"""Torch training data: one sample per step of every episode, with its action chunk and goal.

A sample (after default collate each value gains a leading batch dimension)::

    images                 (n_cam, 3, h, w) float32 in [0, 1]   frames at step t
    qpos                   (14,) float32, raw (the policy normalizes with the saved stats)
    goal_image             (3, h, w) float32 in [0, 1]           the episode's last head frame
                           (with ``goal_difference``: its difference from the first one)
    instruction_embedding  (384,) float32
    action                 (k, 14) float32, raw: steps t..t+k-1, past the episode end the last
                           action repeated
    action_pad             (k,) bool, True where padded
    goal_index             () int64 = n_valid - 1, the last unpadded chunk position: the episode's
                           last step whenever the chunk reaches the end (always when k >= T);
                           the decoder query the foresight head reads
    task_id                () int64, index into ``task_names``

Decoding and resizing 480x640 frames is far slower than training on them, so frames are resized
once per (episodes, cameras, size) into a uint8 ``.npy`` cache next to the data (training caches
the folder's every episode, so all splits and seeds share one) and served from
memory (or a memory map when the cache is larger than half the free RAM). Evaluation must resize
live frames with the same :func:`resize_frames` so the policy sees the same pixels.
"""

from __future__ import annotations

import errno
import hashlib
import json
import logging
import math
import os
import shutil
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset, Sampler

from foam.data.episode import (
    CACHE_DIRNAME,
    FRAME_CACHE_NAMES,
    GOAL_CAMERA,
    check_consistent,
    files_fingerprint,
    iter_frames,
    read_episode,
    read_info,
)
from foam.files import TEMP_SUFFIX, process_temp_path, temp_owner

logger = logging.getLogger(__name__)

# Bump when resize_frames changes: the version is part of every cache key.
RESIZE_VERSION = 1
# Crops apply to this camera's frames and to the goal image (a frame of it); wrist views are
# whole frames.
CROPPED_CAMERA = GOAL_CAMERA
_RESIZE_BATCH = 32


class GoalSource(Protocol):
    """Goal images other than the recorded ones: ``source(episode_path)`` is the (H, W, 3)
    uint8 goal of that episode (any size); ``key`` names the source in cache file names."""

    key: str

    def __call__(self, episode: Path) -> np.ndarray: ...


class InstructionEmbeddings(Protocol):
    """Anything that maps an instruction to its (384,) embedding, e.g. an InstructionTable."""

    def __getitem__(self, instruction: str) -> np.ndarray: ...


def split_episodes(
    files: Sequence[str | Path], val_fraction: float = 0.1, seed: int = 0
) -> tuple[list[Path], list[Path]]:
    """Per-task stratified (train, val) split, deterministic in ``seed``.

    Every task with at least two episodes gets at least one of each; a task with one episode
    goes to train. Each task's shuffle is seeded by (seed, task name), so adding episodes of
    one task never moves another task's episodes between the splits.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction is {val_fraction}, expected a value in [0, 1)")
    by_task: dict[str, list[Path]] = {}
    for path in sorted(Path(p) for p in files):
        by_task.setdefault(read_info(path).task, []).append(path)
    train: list[Path] = []
    val: list[Path] = []
    for task, paths in sorted(by_task.items()):
        order = np.random.default_rng([seed, zlib.crc32(task.encode())]).permutation(len(paths))
        n_val = 0
        if val_fraction > 0 and len(paths) >= 2:
            n_val = min(max(round(val_fraction * len(paths)), 1), len(paths) - 1)
        val += [paths[i] for i in sorted(order[:n_val])]
        train += [paths[i] for i in sorted(order[n_val:])]
    return sorted(train), sorted(val)


Crop = tuple[float, float, float, float]


def crop_box(frame_size: tuple[int, int], crop: Crop) -> tuple[int, int, int, int]:
    """Pixel rows and columns ``(top, bottom, left, right)`` of ``crop`` in a frame of
    ``frame_size``. ``crop`` is ``(top, left, height, width)`` as fractions of the frame, so one
    crop serves every render size; edges round to the nearest pixel."""
    height, width = frame_size
    top, left, crop_height, crop_width = crop
    box = (round(top * height), round((top + crop_height) * height),
           round(left * width), round((left + crop_width) * width))
    if box[1] - box[0] < 1 or box[3] - box[2] < 1:
        raise ValueError(f"crop {crop} of a {height}x{width} frame is empty")
    return box


def camera_view(frames: np.ndarray, camera: str, size: tuple[int, int], crop: Crop | None) -> np.ndarray:
    """What the policy sees of ``camera``'s frames: cropped (head camera and goal image only,
    see ``CROPPED_CAMERA``) and resized. Training's cache and evaluation both call this."""
    return resize_frames(frames, size, crop if camera == CROPPED_CAMERA else None)


def goal_difference(goal: torch.Tensor, first_frame: torch.Tensor) -> torch.Tensor:
    """The goal as what changed since the episode's first head frame: ``(goal - first) / 2 +
    1/2``, both (..., 3, h, w) float in [0, 1] as the policy sees them (cropped, resized), so
    the result stays in [0, 1] with unchanged pixels at 1/2. Training's samples and the
    evaluator's goal both go through here."""
    return (goal - first_frame).mul_(0.5).add_(0.5)


def resize_frames(frames: np.ndarray, size: tuple[int, int], crop: Crop | None = None) -> np.ndarray:
    """(N, H, W, 3) uint8 -> (N, h, w, 3) uint8 with antialiased bilinear filtering.

    ``crop`` (see :func:`crop_box`) cuts the region first, so a workspace that fills a fraction
    of the frame fills the policy's input. Antialiasing averages over the source footprint
    when shrinking (480x640 -> 96x128 is 5x), so thin objects do not flicker in and out as they
    would with plain subsampling.
    """
    frames = np.asarray(frames)
    if crop is not None:
        top, bottom, left, right = crop_box(frames.shape[1:3], crop)
        frames = frames[:, top:bottom, left:right]
    if frames.shape[1:3] == tuple(size):
        return frames.copy()
    pixels = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float()
    resized = F.interpolate(pixels, size=tuple(size), mode="bilinear", antialias=True, align_corners=False)
    return resized.round_().clamp_(0, 255).to(torch.uint8).permute(0, 2, 3, 1).contiguous().numpy()


@dataclass(frozen=True)
class FrameCache:
    """Resized frames: ``frames`` (steps, n_cam, h, w, 3) and ``goals`` (episodes, h, w, 3), uint8."""

    frames: np.ndarray
    goals: np.ndarray
    frames_path: Path
    goals_path: Path


def default_cache_dir(files: Sequence[str | Path]) -> Path:
    """``<folder of the first episode>/.foam_cache``."""
    return Path(files[0]).parent / CACHE_DIRNAME


def load_or_build_frame_cache(
    files: Sequence[str | Path],
    cameras: Sequence[str],
    image_size: tuple[int, int],
    cache_dir: str | Path,
    in_memory: bool | None = None,
    crop: Crop | None = None,
    goal_source: GoalSource | None = None,
) -> FrameCache:
    """The resized (and cropped, see :func:`resize_frames`) frames of ``files``, built on first
    use; ``in_memory=None`` decides by free RAM. ``goal_source`` replaces the recorded goal
    images (e.g. imagined ones, ``foam.goal.imagine.ImaginedGoals``)."""
    cache_dir = Path(cache_dir)
    key = _cache_key(files, cameras, image_size, crop, goal_source)
    height, width = image_size
    frames_path, goals_path = (cache_dir / name.format(size=f"{height}x{width}", key=key)
                               for name in FRAME_CACHE_NAMES)
    if not (frames_path.exists() and goals_path.exists()):
        _build_frame_cache(files, cameras, image_size, frames_path, goals_path, crop, goal_source)
    try:
        frames = np.load(frames_path, mmap_mode="r")
        goals = np.load(goals_path, mmap_mode="r")
    except (OSError, ValueError, EOFError) as error:  # a cache cut short (full disk, copy): rebuild
        logger.warning("frame cache %s is damaged (%s); rebuilding it", frames_path.parent, error)
        _build_frame_cache(files, cameras, image_size, frames_path, goals_path, crop, goal_source)
        frames = np.load(frames_path, mmap_mode="r")
        goals = np.load(goals_path, mmap_mode="r")
    if in_memory is None:
        in_memory = frames.nbytes + goals.nbytes <= _available_memory() // 2
    if in_memory:
        frames, goals = np.array(frames), np.array(goals)
    return FrameCache(frames=frames, goals=goals, frames_path=frames_path, goals_path=goals_path)


def _cache_key(files: Sequence[str | Path], cameras: Sequence[str], image_size: tuple[int, int],
               crop: Crop | None = None, goal_source: GoalSource | None = None) -> str:
    spec = [files_fingerprint(files), list(cameras), list(image_size), RESIZE_VERSION]
    if crop is not None:  # uncropped caches keep the keys they had before crops existed
        spec.append(list(crop))
    if goal_source is not None:
        spec.append(["goals", goal_source.key])
    spec = json.dumps(spec)
    return hashlib.sha256(spec.encode()).hexdigest()[:16]


def _build_frame_cache(
    files: Sequence[str | Path],
    cameras: Sequence[str],
    image_size: tuple[int, int],
    frames_path: Path,
    goals_path: Path,
    crop: Crop | None = None,
    goal_source: GoalSource | None = None,
) -> None:
    from tqdm import tqdm

    infos = [read_info(path) for path in files]
    steps = sum(info.length for info in infos)
    frames_path.parent.mkdir(parents=True, exist_ok=True)
    _remove_dead_builders_temps(frames_path.parent)
    # Temp names + rename: an interrupted build never leaves a cache that looks complete, and
    # concurrent builders (one per training process) each finish with a whole file.
    frames_temp, goals_temp = process_temp_path(frames_path), process_temp_path(goals_path)
    # The frames are written through a memory map: a disk that fills up half-way kills the
    # process with SIGBUS, so refuse up front with a line that says how much room it takes.
    frames_shape, goals_shape = (steps, len(cameras), *image_size, 3), (len(infos), *image_size, 3)
    needed = math.prod(frames_shape) + math.prod(goals_shape)
    free = shutil.disk_usage(frames_path.parent).free
    if needed > free:
        raise OSError(errno.ENOSPC, f"the {image_size[0]}x{image_size[1]} frame cache of {len(infos)} episodes "
                      f"needs {needed / 1e9:.1f} GB in {frames_path.parent} and {free / 1e9:.1f} GB are free; "
                      f"free disk space there (old {CACHE_DIRNAME} folders are safe to delete: they are "
                      "rebuilt when needed) and run again")
    try:
        frames = np.lib.format.open_memmap(
            frames_temp, mode="w+", dtype=np.uint8, shape=frames_shape
        )
        goals = np.empty(goals_shape, np.uint8)
        start = 0
        for episode_index, info in enumerate(tqdm(infos, desc=f"resizing frames to {image_size}", disable=None)):
            for camera_index, camera in enumerate(cameras):
                position = start
                for batch in iter_frames(info.path, camera, _RESIZE_BATCH):
                    frames[position : position + len(batch), camera_index] = camera_view(
                        batch, camera, image_size, crop)
                    position += len(batch)
            goal = (goal_source(info.path) if goal_source is not None
                    else read_episode(info.path, load_images=False).goal_image)
            goals[episode_index] = camera_view(goal[None], GOAL_CAMERA, image_size, crop)[0]
            start += info.length
        frames.flush()
        del frames
        with open(goals_temp, "wb") as file:
            np.save(file, goals)
        os.replace(goals_temp, goals_path)
        os.replace(frames_temp, frames_path)
    finally:
        frames_temp.unlink(missing_ok=True)
        goals_temp.unlink(missing_ok=True)


def _remove_dead_builders_temps(cache_dir: Path) -> None:
    """Deletes the temp files of builds whose process is gone: a build killed by a signal Python
    does not turn into an exception (SIGTERM, SIGKILL) skips its cleanup and would leave a temp
    as large as the cache. Temps of live processes (concurrent builders) are left alone."""
    for temp in cache_dir.glob(f".*{TEMP_SUFFIX}"):
        pid = temp_owner(temp)
        if pid is None or _process_alive(pid):
            continue
        logger.info("removing %s, left by a cache build that did not finish", temp)
        temp.unlink(missing_ok=True)


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def _available_memory() -> int:
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return 0


class EpisodeDataset(Dataset):
    """Every step of every episode in ``files`` as one training sample (see the module docstring).

    ``task_names`` fixes the task ids; pass the same list to every dataset and to evaluation
    (default: the sorted task names found in ``files``). ``cache_dir`` defaults to
    :func:`default_cache_dir`. ``cache_files`` (default ``files``) are the episodes the frame
    cache holds, a superset of ``files``: training passes every episode of the folder to both
    its train and val sets, so one cache serves every split (and every ``--seed``) of it.
    """

    def __init__(
        self,
        files: Sequence[str | Path],
        *,
        chunk_size: int,
        image_size: tuple[int, int],
        instruction_embeddings: InstructionEmbeddings,
        cameras: Sequence[str] = (GOAL_CAMERA,),
        task_names: Sequence[str] | None = None,
        cache_dir: str | Path | None = None,
        in_memory: bool | None = None,
        crop: Crop | None = None,
        start_tolerance: float = 0.0,
        goal_source: GoalSource | None = None,
        goal_difference: bool = False,
        cache_files: Sequence[str | Path] | None = None,
    ) -> None:
        if chunk_size < 1:
            raise ValueError(f"chunk_size is {chunk_size}, expected >= 1")
        if not files:
            raise ValueError("EpisodeDataset needs at least one episode file")
        self.files = [Path(path) for path in files]
        self.chunk_size = chunk_size
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.cameras = tuple(cameras)
        self.crop = None if crop is None else tuple(float(v) for v in crop)
        self.episodes = [read_info(path) for path in self.files]
        check_consistent(self.episodes)
        absent = [camera for camera in self.cameras if camera not in self.episodes[0].cameras]
        if absent:
            raise ValueError(f"cameras {absent} are not recorded; the episodes have {list(self.episodes[0].cameras)}")
        if goal_difference and GOAL_CAMERA not in self.cameras:
            raise ValueError(f"goal_difference needs the first {GOAL_CAMERA!r} frame: add {GOAL_CAMERA!r} to "
                             f"cameras (have {list(self.cameras)})")
        self.goal_difference = goal_difference
        recorded_tasks = {episode.task for episode in self.episodes}
        self.task_names = tuple(task_names) if task_names is not None else tuple(sorted(recorded_tasks))
        unknown = sorted({e.task for e in self.episodes} - set(self.task_names))
        if unknown:
            raise ValueError(f"tasks {unknown} are missing from task_names")

        lengths = np.array([episode.length for episode in self.episodes], dtype=np.int64)
        self._starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        self._lengths = lengths
        self._episode_of_sample = np.repeat(np.arange(len(lengths)), lengths)
        arrays = [read_episode(path, load_images=False) for path in self.files]
        self._qpos = np.concatenate([episode.qpos for episode in arrays])
        self._actions = np.concatenate([episode.action for episode in arrays])
        # Where each episode's robot starts to move: the first action farther than
        # start_tolerance from the first one (0 = no alignment).
        if start_tolerance < 0:
            raise ValueError(f"start_tolerance is {start_tolerance}, expected >= 0")
        self._onsets = np.array([_motion_onset(e.action, start_tolerance) if start_tolerance else 0
                                 for e in arrays], dtype=np.int64)
        self._task_ids = np.array([self.task_names.index(e.task) for e in self.episodes], dtype=np.int64)
        self._embeddings = np.stack(
            [np.asarray(instruction_embeddings[e.instruction], dtype=np.float32) for e in self.episodes]
        )
        cached = self.files if cache_files is None else [Path(path) for path in cache_files]
        row = {path: index for index, path in enumerate(cached)}
        outside = [path for path in self.files if path not in row]
        if outside:
            raise ValueError(f"{outside[0]} is not among cache_files; pass every episode of the dataset there")
        known = dict(zip(self.files, self.episodes, strict=True))  # read above: not opened again
        cached_lengths = np.array([(known.get(path) or read_info(path)).length for path in cached], dtype=np.int64)
        cached_starts = np.concatenate([[0], np.cumsum(cached_lengths)[:-1]])
        # Where each episode of this dataset sits in the cache: its goal row and first frame.
        self._goal_rows = np.array([row[path] for path in self.files], dtype=np.int64)
        self._frame_starts = cached_starts[self._goal_rows]
        self._cache = load_or_build_frame_cache(
            cached, self.cameras, self.image_size, cache_dir or default_cache_dir(self.files), in_memory,
            self.crop, goal_source,
        )

    def __len__(self) -> int:
        return len(self._episode_of_sample)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        index = int(index)
        episode = int(self._episode_of_sample[index])
        start, length = int(self._starts[episode]), int(self._lengths[episode])
        step = index - start
        # Before the robot moves, the frame cannot tell how long it has rested, so targets
        # would be the median of chunks starting 0..onset steps early: nearly at rest, a
        # fixed point once re-queried every step. Such samples learn to start right away.
        first = start + max(step, int(self._onsets[episode]))
        n_valid = min(self.chunk_size, start + length - first)
        action = np.empty((self.chunk_size, self._actions.shape[1]), np.float32)
        action[:n_valid] = self._actions[first : first + n_valid]
        action[n_valid:] = self._actions[start + length - 1]
        frame = int(self._frame_starts[episode])
        goal = _to_float_image(self._cache.goals[self._goal_rows[episode]])
        if self.goal_difference:
            first_frame = self._cache.frames[frame, self.cameras.index(GOAL_CAMERA)]
            goal = goal_difference(goal, _to_float_image(first_frame))
        return {
            "images": _to_float_image(self._cache.frames[frame + step]),
            "qpos": torch.from_numpy(self._qpos[index].copy()),
            "goal_image": goal,
            "instruction_embedding": torch.from_numpy(self._embeddings[episode].copy()),
            "action": torch.from_numpy(action),
            "action_pad": torch.arange(self.chunk_size) >= n_valid,
            "goal_index": torch.tensor(n_valid - 1, dtype=torch.int64),
            "task_id": torch.tensor(self._task_ids[episode], dtype=torch.int64),
        }

    def __getstate__(self) -> dict[str, Any]:
        # Workers started with spawn/forkserver reopen the cache as a memory map (shared page
        # cache) instead of receiving a pickled copy of every frame.
        state = self.__dict__.copy()
        state["_cache"] = None
        state["_cache_paths"] = (self._cache.frames_path, self._cache.goals_path)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        frames_path, goals_path = state.pop("_cache_paths")
        self.__dict__.update(state)
        self._cache = FrameCache(
            frames=np.load(frames_path, mmap_mode="r"),
            goals=np.load(goals_path, mmap_mode="r"),
            frames_path=frames_path,
            goals_path=goals_path,
        )


def _motion_onset(actions: np.ndarray, tolerance: float) -> int:
    """The first step whose action differs from the first action by more than ``tolerance``
    in some coordinate (the last step if none does)."""
    moved = np.abs(actions - actions[0]).max(axis=1) > tolerance
    return int(np.argmax(moved)) if moved.any() else len(actions) - 1


def _to_float_image(pixels: np.ndarray) -> torch.Tensor:
    """(..., h, w, 3) uint8 -> (..., 3, h, w) float32 in [0, 1]."""
    # A copy, because the cache may be a read-only memory map that torch must not alias.
    tensor = torch.from_numpy(np.array(pixels, copy=True))
    return tensor.movedim(-1, -3).float().div_(255.0)


class ResumableSampler(Sampler[int]):
    """An endless stream of dataset indices: epoch e is a permutation drawn from (seed, e).

    The stream never ends, so batches run across epoch boundaries and the data position after
    ``n`` optimizer steps is exactly ``n * batch_size`` samples: iterate the DataLoader once
    (``it = iter(loader)``; ``next(it)`` per step) and save ``state_dict(samples_consumed)``.
    Pass what the training loop consumed, not what the DataLoader fetched: its workers read
    ahead, and counting prefetched samples would skip them on resume.
    """

    def __init__(self, num_samples: int, seed: int = 0, shuffle: bool = True) -> None:
        if num_samples < 1:
            raise ValueError(f"num_samples is {num_samples}, expected >= 1")
        self.num_samples = num_samples
        self.seed = seed
        self.shuffle = shuffle
        self.epoch = 0
        self.position = 0

    def _order(self, epoch: int) -> np.ndarray:
        if not self.shuffle:
            return np.arange(self.num_samples)
        return np.random.default_rng([self.seed, epoch]).permutation(self.num_samples)

    def __iter__(self) -> Iterator[int]:
        epoch, position = self.epoch, self.position
        while True:
            order = self._order(epoch)
            for index in order[position:]:
                yield int(index)
            epoch, position = epoch + 1, 0

    def state_dict(self, samples_consumed: int = 0) -> dict[str, int]:
        """Where the stream stands after ``samples_consumed`` samples from the current start."""
        absolute = self.epoch * self.num_samples + self.position + samples_consumed
        return {
            "seed": self.seed,
            "num_samples": self.num_samples,
            "epoch": absolute // self.num_samples,
            "position": absolute % self.num_samples,
        }

    def load_state_dict(self, state: dict[str, int]) -> None:
        if state["num_samples"] != self.num_samples or state["seed"] != self.seed:
            raise ValueError(
                f"sampler state is for {state['num_samples']} samples with seed {state['seed']}, but this "
                f"sampler has {self.num_samples} with seed {self.seed}; resume with the same data and seed"
            )
        self.epoch = int(state["epoch"])
        self.position = int(state["position"])

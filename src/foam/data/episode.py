"""HDF5 episode files: the one module that knows their layout.

One file per episode, ACT/FoAM-compatible so existing ACT-style loaders read it unchanged::

    /observations/qpos              (T, 14) float32   measured joints + gripper openings
    /observations/qvel              (T, 14) float32
    /observations/images/<camera>   (T, H, W, 3) uint8, one frame per chunk, compressed losslessly
    /action                         (T, 14) float32   absolute joint targets + gripper commands
    /initial_state                  (S,) float64      restores the scene exactly (env reset option)
    /goal_image                     (H, W, 3) uint8   the last head frame, readable without the video
    root attributes: sim, task, instruction, scenario, category, seed, fps, format_version,
                     plus any recorder extras (plain scalars or strings)

The simulator's 14 columns follow :data:`STATE_NAMES`: [left j1..j6, left gripper, right j1..j6,
right gripper]. Other robots (a 7-joint arm and a gripper, imported or deployed) store their own
widths D (qpos, qvel) and A (action); ``sim`` is False for episodes from real hardware.

Image codec. Measured on one 450-frame 480x640 episode (2 shared CPU cores, synthetic sim-like frames
and a MuJoCo render gave the same ranking): raw 415 MB; gzip level 4 47-60 MB in 3.2-3.9 s;
gzip 1 69-76 MB in 2.1-2.9 s; hdf5plugin Zstd level 1 50-66 MB in 0.8-0.9 s; LZ4 92-107 MB in
0.7 s; lzf 111 MB in 2.0 s. gzip 4 is the default because it is built into every HDF5 build: a
plain ``h5py`` reader needs no plugin, and rendering the episode costs ~30 s, so 3-4 s of writing
is minor. ``codec="zstd"`` writes ~4x faster and reads ~3x faster; such files need ``import
hdf5plugin`` before h5py can read them (this module imports it, so foam reads both).
The recorder defaults to zstd level 3 since rendering got fast: on a recorded 480x640 episode
with the default scene it gives 25.6 MB in 1.3 s against gzip 4's 25.9 MB in 4.9 s (loaded
machine); ``foam record --codec gzip`` keeps files readable by a stock h5py.

Writes are atomic: the file is written as ``.<name>.<pid>.tmp`` in the destination folder, fsynced
and renamed, so a crash never leaves a file that looks like a finished episode. Such leftovers
never match ``*.hdf5`` and fail :func:`validate_episode` by name.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterator, Mapping, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import h5py
import hdf5plugin  # noqa: F401  (registers the Zstd filter so codec="zstd" files read)
import numpy as np

from foam.errors import InputFileError, first_line, reading
from foam.files import TEMP_SUFFIX, process_temp_path

FORMAT_VERSION = 1

ARMS = ("left", "right")
ARM_COLUMNS = ("j1", "j2", "j3", "j4", "j5", "j6", "gripper")
STATE_NAMES = tuple(f"{arm}_{column}" for arm in ARMS for column in ARM_COLUMNS)
STATE_DIM = len(STATE_NAMES)

# The task categories of the registry, as listed in the interfaces contract.
CATEGORIES = ("dual_arm", "block", "cabinet", "locker", "others", "unseen")
GOAL_CAMERA = "head"

EPISODE_SUFFIX = ".hdf5"
# Beside the data: what training derives from it (stats, resized frames, imagined goals).
CACHE_DIRNAME = ".foam_cache"
# The resized frames and goal images training reads, in CACHE_DIRNAME (see foam.data.dataset).
FRAME_CACHE_NAMES = ("frames-{size}-{key}.npy", "goals-{size}-{key}.npy")

QPOS_KEY = "observations/qpos"
QVEL_KEY = "observations/qvel"
IMAGES_GROUP = "observations/images"
ACTION_KEY = "action"
INITIAL_STATE_KEY = "initial_state"
GOAL_IMAGE_KEY = "goal_image"

_STRING_ATTRS = ("task", "instruction", "scenario", "category")
_INT_ATTRS = ("seed", "fps")
_CORE_ATTRS = frozenset({"sim", "format_version", *_STRING_ATTRS, *_INT_ATTRS})

Codec = Literal["gzip", "zstd"]
_GZIP_LEVEL = 4
_ZSTD_LEVEL = 3


class EpisodeError(ValueError):
    """An episode file or in-memory episode that does not follow the schema."""


class EpisodeFileError(InputFileError, EpisodeError):
    """An episode file that cannot be read or breaks the schema; the fix names its folder."""

    def __init__(self, path: str | Path, problem: str, fix: str | None = None):
        super().__init__(path, problem, fix or _episode_fix(Path(path)))


def frame_cache_files(data_dir: str | Path) -> list[Path]:
    """The frame cache training built beside ``data_dir``'s episodes (FRAME_CACHE_NAMES)."""
    folder = Path(data_dir) / CACHE_DIRNAME
    return sorted(f for name in FRAME_CACHE_NAMES for f in folder.glob(name.format(size="*", key="*")))


def column_names(width: int) -> tuple[str, ...]:
    """Names of a state/action array's columns: the simulator's for 14, else ``dim0``.."""
    return STATE_NAMES if width == STATE_DIM else tuple(f"dim{i}" for i in range(width))


def _episode_fix(path: Path) -> str:
    folder = path.parent
    return f"re-record it or move it out of {folder} (`foam data check {folder}` lists every bad file)"


def _reading(path: Path) -> AbstractContextManager[None]:
    """Any failure to read ``path`` inside the block becomes an EpisodeFileError naming it."""
    return reading(path, _episode_fix(path), EpisodeFileError)


@dataclass
class Episode:
    """One recorded demonstration: the arrays of the file plus the metadata to reproduce it.

    Float arrays are converted to the stored dtypes on construction (the simulator hands out
    float64). ``goal_image`` defaults to the last ``head`` frame. ``images`` is empty when the
    episode was read with ``load_images=False``; ``goal_image`` is always present.
    """

    task: str
    instruction: str
    scenario: str
    category: str
    seed: int
    fps: int
    qpos: np.ndarray
    qvel: np.ndarray
    action: np.ndarray
    initial_state: np.ndarray
    images: dict[str, np.ndarray] = field(default_factory=dict)
    goal_image: np.ndarray | None = None
    extras: dict[str, str | int | float | bool] = field(default_factory=dict)
    sim: bool = True

    def __post_init__(self) -> None:
        self.qpos = np.asarray(self.qpos, dtype=np.float32)
        self.qvel = np.asarray(self.qvel, dtype=np.float32)
        self.action = np.asarray(self.action, dtype=np.float32)
        self.initial_state = np.asarray(self.initial_state, dtype=np.float64)
        if self.goal_image is None and GOAL_CAMERA in self.images and len(self.images[GOAL_CAMERA]):
            self.goal_image = self.images[GOAL_CAMERA][-1]

    @property
    def length(self) -> int:
        return len(self.action)

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self.images)


@dataclass(frozen=True)
class EpisodeInfo:
    """What a file holds, read from its metadata without loading any array."""

    path: Path
    task: str
    instruction: str
    scenario: str
    category: str
    seed: int
    fps: int
    length: int
    cameras: tuple[str, ...]
    image_size: tuple[int, int]
    state_dim: int = STATE_DIM
    action_dim: int = STATE_DIM


@dataclass
class DirReport:
    """Result of :func:`check_dir`: every bad episode file by name, with its problems."""

    directory: Path
    checked: list[str] = field(default_factory=list)
    bad_files: dict[str, list[str]] = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)
    stale_temp_files: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.errors and not self.bad_files

    def to_dict(self) -> dict[str, Any]:
        return {
            "directory": str(self.directory),
            "ok": self.ok,
            "checked": len(self.checked),
            "bad": len(self.bad_files),
            "bad_files": self.bad_files,
            "errors": self.errors,
            "stale_temp_files": self.stale_temp_files,
        }

    def summary(self) -> str:
        lines = [f"{self.directory}: {len(self.checked)} episode files, {len(self.bad_files)} bad"]
        lines += [f"error: {message}" for message in self.errors]
        for problems in self.bad_files.values():
            lines += [f"bad: {problem}" for problem in problems]
        lines += [
            f"note: {name} is an unfinished write (a crashed or running recorder); delete it if no "
            "recorder is running"
            for name in self.stale_temp_files
        ]
        return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# Writing


def write_episode(
    path: str | Path, episode: Episode, *, codec: Codec = "gzip", overwrite: bool = False
) -> Path:
    """Write ``episode`` to ``path`` (``.hdf5``) atomically and return the path.

    Raises :class:`EpisodeError` listing every problem if the episode breaks the schema, so a
    bad demonstration is refused at the source rather than found at training time.
    """
    path = Path(path)
    if path.suffix != EPISODE_SUFFIX:
        raise EpisodeError(f"{path}: episode files must end in {EPISODE_SUFFIX}")
    problems = episode_problems(episode)
    if problems:
        raise EpisodeError(f"refusing to write {path}: " + "; ".join(problems))
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
    image_filters = _image_filters(codec)
    path.parent.mkdir(parents=True, exist_ok=True)
    temp = process_temp_path(path)  # hidden, and without the .hdf5 suffix
    try:
        with h5py.File(temp, "w") as file:
            _write_contents(file, episode, image_filters)
        _fsync_path(temp)
        os.replace(temp, path)
    except BaseException:
        temp.unlink(missing_ok=True)
        raise
    _fsync_path(path.parent)
    return path


def _image_filters(codec: Codec) -> dict[str, Any]:
    # fletcher32 checksums every chunk, so corrupted frames fail loudly on read instead of
    # silently feeding garbage to training.
    if codec == "gzip":
        return {"compression": "gzip", "compression_opts": _GZIP_LEVEL, "fletcher32": True}
    if codec == "zstd":
        return {**hdf5plugin.Zstd(clevel=_ZSTD_LEVEL), "fletcher32": True}
    raise ValueError(f"unknown codec {codec!r}; use 'gzip' (portable) or 'zstd' (faster)")


def _write_contents(file: h5py.File, episode: Episode, image_filters: dict[str, Any]) -> None:
    file.attrs["sim"] = bool(episode.sim)
    file.attrs["format_version"] = FORMAT_VERSION
    for name in _STRING_ATTRS:
        file.attrs[name] = getattr(episode, name)
    for name in _INT_ATTRS:
        file.attrs[name] = int(getattr(episode, name))
    for name, value in episode.extras.items():
        file.attrs[name] = value
    for key, values in ((QPOS_KEY, episode.qpos), (QVEL_KEY, episode.qvel), (ACTION_KEY, episode.action)):
        file.create_dataset(key, data=values).attrs["names"] = json.dumps(column_names(values.shape[1]))
    file.create_dataset(INITIAL_STATE_KEY, data=episode.initial_state)
    images = file.create_group(IMAGES_GROUP)
    for camera, frames in episode.images.items():
        images.create_dataset(camera, data=frames, chunks=(1, *frames.shape[1:]), **image_filters)
    goal = episode.goal_image
    assert goal is not None  # episode_problems() guarantees it
    file.create_dataset(GOAL_IMAGE_KEY, data=goal, chunks=goal.shape, **image_filters)


def _fsync_path(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


# --------------------------------------------------------------------------------------------
# Checks shared by writing (in memory) and validation (on disk)


@dataclass(frozen=True)
class _ArrayLayout:
    """Shape and dtype of one stored array, from memory or from the file's metadata."""

    shape: tuple[int, ...]
    dtype: np.dtype


def episode_problems(episode: Episode) -> list[str]:
    """Every way the in-memory ``episode`` breaks the schema (empty when it is valid)."""
    attrs: dict[str, Any] = {name: getattr(episode, name) for name in (*_STRING_ATTRS, *_INT_ATTRS)}
    attrs.update(sim=episode.sim, format_version=FORMAT_VERSION)
    arrays = {
        QPOS_KEY: episode.qpos,
        QVEL_KEY: episode.qvel,
        ACTION_KEY: episode.action,
        INITIAL_STATE_KEY: episode.initial_state,
    }
    layouts = {key: _layout_of(values) for key, values in arrays.items()}
    if episode.goal_image is not None:
        layouts[GOAL_IMAGE_KEY] = _layout_of(episode.goal_image)
    cameras = {camera: _layout_of(frames) for camera, frames in episode.images.items()}
    layout_problems = _layout_problems(layouts, cameras)
    problems = _attribute_problems(attrs) + layout_problems
    if not layout_problems:  # values can only be checked in arrays of the right shape
        problems += _value_problems(arrays)
        if not np.array_equal(episode.images[GOAL_CAMERA][-1], episode.goal_image):
            problems.append(f"/{GOAL_IMAGE_KEY} differs from the last {GOAL_CAMERA} frame")
    clash = sorted(_CORE_ATTRS & set(episode.extras))
    if clash:
        problems.append(f"extras {clash} would overwrite core attributes")
    for name, value in episode.extras.items():
        if not isinstance(value, (str, int, float, bool, np.number)):
            problems.append(f"extras[{name!r}] is a {type(value).__name__}; use a string or a number")
    return problems


def _layout_of(array: np.ndarray) -> _ArrayLayout:
    array = np.asarray(array)
    return _ArrayLayout(array.shape, array.dtype)


def _attribute_problems(attrs: Mapping[str, Any]) -> list[str]:
    problems = []
    version = attrs.get("format_version")
    if version is None:
        problems.append("missing root attribute 'format_version' (not a foam episode file?)")
    elif version != FORMAT_VERSION:
        newer = isinstance(version, int) and version > FORMAT_VERSION
        hint = "written by a newer foam; upgrade foam" if newer else "unsupported; re-record it"
        problems.append(f"format_version {version} is not {FORMAT_VERSION} ({hint})")
    if not isinstance(attrs.get("sim"), (bool, np.bool_)):
        problems.append(f"root attribute 'sim' is {attrs.get('sim')!r}, expected True or False")
    for name in _STRING_ATTRS:
        value = attrs.get(name)
        if not isinstance(value, str) or not value:
            problems.append(f"root attribute {name!r} is {value!r}, expected a non-empty string")
    category = attrs.get("category")
    if isinstance(category, str) and category and category not in CATEGORIES:
        problems.append(f"category {category!r} is not one of {list(CATEGORIES)}")
    for name, minimum in (("seed", 0), ("fps", 1)):
        value = attrs.get(name)
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
            problems.append(f"root attribute {name!r} is {value!r}, expected an integer")
        elif value < minimum:
            problems.append(f"root attribute {name!r} is {value}, expected at least {minimum}")
    return problems


def _layout_problems(layouts: Mapping[str, _ArrayLayout], cameras: Mapping[str, _ArrayLayout]) -> list[str]:
    return (
        _state_layout_problems(layouts)
        + _image_layout_problems(layouts.get(GOAL_IMAGE_KEY), cameras)
        + _length_problems(layouts, cameras)
    )


def _state_layout_problems(layouts: Mapping[str, _ArrayLayout]) -> list[str]:
    problems = []
    for key in (QPOS_KEY, QVEL_KEY, ACTION_KEY):
        layout = layouts.get(key)
        if layout is None:
            problems.append(f"missing /{key}")
        elif len(layout.shape) != 2 or layout.shape[1] < 1 or layout.dtype != np.float32:
            problems.append(f"/{key} is {layout.shape} {layout.dtype}, expected (T, D) float32 "
                            f"(D = {STATE_DIM} for the simulator)")
    qpos, qvel = layouts.get(QPOS_KEY), layouts.get(QVEL_KEY)
    if qpos is not None and qvel is not None and qpos.shape[1:] != qvel.shape[1:]:
        problems.append(f"/{QVEL_KEY} is {qvel.shape}, expected the width of /{QPOS_KEY} {qpos.shape}")
    state = layouts.get(INITIAL_STATE_KEY)
    if state is None:
        problems.append(f"missing /{INITIAL_STATE_KEY}")
    elif len(state.shape) != 1 or state.shape[0] == 0 or state.dtype != np.float64:
        problems.append(
            f"/{INITIAL_STATE_KEY} is {state.shape} {state.dtype}, expected (S,) float64 with S > 0"
        )
    return problems


def _image_layout_problems(goal: _ArrayLayout | None, cameras: Mapping[str, _ArrayLayout]) -> list[str]:
    problems = []
    for camera, layout in cameras.items():
        if len(layout.shape) != 4 or layout.shape[3] != 3 or layout.dtype != np.uint8:
            problems.append(
                f"/{IMAGES_GROUP}/{camera} is {layout.shape} {layout.dtype}, expected (T, H, W, 3) uint8"
            )
    head = cameras.get(GOAL_CAMERA)
    if head is None:
        problems.append(f"missing /{IMAGES_GROUP}/{GOAL_CAMERA} (the goal image comes from it)")
    if goal is None:
        problems.append(f"missing /{GOAL_IMAGE_KEY}")
    elif head is not None and len(head.shape) == 4 and (goal.shape, goal.dtype) != (head.shape[1:], np.uint8):
        problems.append(
            f"/{GOAL_IMAGE_KEY} is {goal.shape} {goal.dtype}, expected {head.shape[1:]} uint8 like the "
            "head frames"
        )
    return problems


def _length_problems(layouts: Mapping[str, _ArrayLayout], cameras: Mapping[str, _ArrayLayout]) -> list[str]:
    named = [(f"/{key}", layouts.get(key)) for key in (QPOS_KEY, QVEL_KEY, ACTION_KEY)]
    named += [(f"/{IMAGES_GROUP}/{camera}", layout) for camera, layout in cameras.items()]
    lengths = {name: layout.shape[0] for name, layout in named if layout is not None and layout.shape}
    if len(set(lengths.values())) > 1:
        return ["lengths differ: " + ", ".join(f"{name} has {n}" for name, n in lengths.items())]
    if lengths and next(iter(lengths.values())) == 0:
        return ["the episode has no steps"]
    return []


def _value_problems(arrays: Mapping[str, np.ndarray]) -> list[str]:
    problems = []
    for key, values in arrays.items():
        bad = ~np.isfinite(values)
        if bad.any():
            first_step = int(np.argwhere(bad)[0][0])
            problems.append(f"/{key} has {int(bad.sum())} NaN/inf values, first at step {first_step}")
    return problems


# --------------------------------------------------------------------------------------------
# Reading and validation


def episode_files(directory: str | Path) -> list[Path]:
    """The finished episode files in ``directory``, sorted by name (temporary files never match)."""
    return sorted(path for path in Path(directory).glob(f"*{EPISODE_SUFFIX}") if path.is_file())


def files_fingerprint(files: Sequence[str | Path]) -> str:
    """A short key that changes when the set of files, or any file's content, changes.

    Files are named relative to their common folder, so a dataset that is moved, or copied
    with its times kept (``cp -al``, ``cp -a``, ``rsync -a``), keeps its key and the caches
    built for it (a frame cache is tens of GB and minutes to build)."""
    paths = sorted(Path(p).resolve() for p in files)
    root = Path(os.path.commonpath([path.parent for path in paths])) if paths else Path()
    digest = hashlib.sha256()
    for path in paths:
        status = path.stat()
        digest.update(f"{path.relative_to(root).as_posix()}\0{status.st_size}\0{status.st_mtime_ns}\n".encode())
    return digest.hexdigest()[:16]


def read_episode(path: str | Path, load_images: bool = True, cameras: Sequence[str] | None = None) -> Episode:
    """Read one episode; ``load_images=False`` skips the videos (the goal image is still read).

    Raises :class:`EpisodeFileError` naming the file and the fix when it cannot be read, its
    layout breaks the schema, or qpos, qvel, action or the initial state hold NaN/inf.
    """
    path = Path(path)
    with _open(path) as file, _reading(path):
        _raise_on_layout_problems(path, file)
        attrs = _read_attrs(file)
        images = file[IMAGES_GROUP]
        selected = list(images) if cameras is None else list(cameras)
        missing = [camera for camera in selected if camera not in images]
        if missing:
            raise EpisodeFileError(path, f"no cameras {missing}; it has {list(images)}",
                                   "record the episodes with those cameras (foam record --cameras) "
                                   "or use the ones it has")
        episode = Episode(
            task=attrs["task"],
            instruction=attrs["instruction"],
            scenario=attrs["scenario"],
            category=attrs["category"],
            seed=int(attrs["seed"]),
            fps=int(attrs["fps"]),
            qpos=file[QPOS_KEY][()],
            qvel=file[QVEL_KEY][()],
            action=file[ACTION_KEY][()],
            initial_state=file[INITIAL_STATE_KEY][()],
            images={camera: images[camera][()] for camera in selected} if load_images else {},
            goal_image=file[GOAL_IMAGE_KEY][()],
            extras={name: value for name, value in attrs.items() if name not in _CORE_ATTRS},
            sim=bool(attrs["sim"]),
        )
    # A NaN here would surface only as non-finite normalisation stats or a NaN loss, far from
    # the file that holds it.
    problems = _value_problems({QPOS_KEY: episode.qpos, QVEL_KEY: episode.qvel,
                                ACTION_KEY: episode.action, INITIAL_STATE_KEY: episode.initial_state})
    if problems:
        raise EpisodeFileError(path, "; ".join(problems))
    return episode


def read_info(path: str | Path) -> EpisodeInfo:
    """Metadata of one episode file without reading its arrays."""
    path = Path(path)
    with _open(path) as file, _reading(path):
        _raise_on_layout_problems(path, file)
        attrs = _read_attrs(file)
        images = file[IMAGES_GROUP]
        head = images[GOAL_CAMERA]
        return EpisodeInfo(
            path=path,
            task=attrs["task"],
            instruction=attrs["instruction"],
            scenario=attrs["scenario"],
            category=attrs["category"],
            seed=int(attrs["seed"]),
            fps=int(attrs["fps"]),
            length=int(file[ACTION_KEY].shape[0]),
            cameras=tuple(images),
            image_size=(int(head.shape[1]), int(head.shape[2])),
            state_dim=int(file[QPOS_KEY].shape[1]),
            action_dim=int(file[ACTION_KEY].shape[1]),
        )


@dataclass(frozen=True)
class DatasetInfo:
    """What a set of episode files holds, as the policy and evaluator need to know it."""

    cameras: tuple[str, ...]
    image_size: tuple[int, int]  # as recorded (H, W)
    state_dim: int
    action_dim: int
    fps: int
    max_length: int
    tasks: tuple[str, ...]
    episodes: int
    steps: int


def describe_episodes(files: Sequence[str | Path]) -> DatasetInfo:
    """Shapes and tasks of ``files``; raises naming the first file that disagrees with the first."""
    infos = [read_info(path) for path in files]
    if not infos:
        raise ValueError("no episode files given")
    check_consistent(infos)
    first = infos[0]
    return DatasetInfo(
        cameras=first.cameras,
        image_size=first.image_size,
        state_dim=first.state_dim,
        action_dim=first.action_dim,
        fps=first.fps,
        max_length=max(info.length for info in infos),
        tasks=tuple(sorted({info.task for info in infos})),
        episodes=len(infos),
        steps=sum(info.length for info in infos),
    )


def check_consistent(infos: Sequence[EpisodeInfo]) -> None:
    """Raise naming the first file whose cameras, image size, fps or widths differ from the first's."""
    first = infos[0]
    for info in infos[1:]:
        for name in ("cameras", "image_size", "fps", "state_dim", "action_dim"):
            if getattr(info, name) != getattr(first, name):
                raise ValueError(
                    f"{info.path.name} has {name}={getattr(info, name)} but {first.path.name} has "
                    f"{getattr(first, name)}; train on episodes recorded with the same settings"
                )


def iter_frames(path: str | Path, camera: str, batch_size: int = 32) -> Iterator[np.ndarray]:
    """Frames of one camera in order, ``batch_size`` at a time, so a whole video never sits in memory."""
    path = Path(path)
    with _open(path) as file, _reading(path):
        frames = file[f"{IMAGES_GROUP}/{camera}"]
        for start in range(0, frames.shape[0], batch_size):
            yield frames[start : start + batch_size]


def validate_episode(path: str | Path, deep: bool = False) -> list[str]:
    """Every problem of the episode file at ``path``, one line each starting with the path.

    Checks the name, that the file opens (catches truncation), keys, shapes, dtypes, equal
    lengths, metadata, format_version, NaN/inf in qpos/qvel/action/initial_state, and that the
    goal image is the last head frame. ``deep=True`` also decompresses every frame, which
    verifies each chunk's checksum (slow: about a second per 450-frame episode).
    """
    path = Path(path)
    if path.name.endswith(TEMP_SUFFIX):
        return [f"{path}: an unfinished write (temporary file), not an episode"]
    if path.suffix != EPISODE_SUFFIX:
        return [f"{path}: not an episode file (expected the {EPISODE_SUFFIX} suffix)"]
    try:
        with _open(path) as file:
            problems = _file_problems(file, deep)
    except EpisodeFileError as error:
        return [f"{path}: {error.problem}"]
    except (OSError, KeyError, ValueError, RuntimeError) as error:
        # h5py raises these for damaged chunks, headers or checksums past the superblock.
        problems = [f"unreadable: {first_line(error)}"]
    return [f"{path}: {problem}" for problem in problems]


def check_dir(directory: str | Path, deep: bool = False) -> DirReport:
    """Validate every episode file in ``directory``; ``report.ok`` is False if any is bad."""
    directory = Path(directory)
    report = DirReport(directory=directory)
    if not directory.is_dir():
        report.errors.append(f"{directory} is not a directory")
        return report
    for path in episode_files(directory):
        report.checked.append(path.name)
        problems = validate_episode(path, deep=deep)
        if problems:
            report.bad_files[path.name] = problems
    report.stale_temp_files = sorted(p.name for p in directory.glob(f".*{TEMP_SUFFIX}"))
    if not report.checked:
        report.errors.append(f"no episode files (*{EPISODE_SUFFIX}) in {directory}")
    return report


def _open(path: Path) -> h5py.File:
    if not path.is_file():
        raise EpisodeFileError(path, "no such file", "check the path (`foam data check FOLDER` "
                                                     "lists a folder's episodes)")
    try:
        return h5py.File(path, "r")
    except OSError as error:
        reason = first_line(error)
        raise EpisodeFileError(path, f"unreadable HDF5 file (truncated or not HDF5): {reason}") from None


def _read_attrs(file: h5py.File) -> dict[str, Any]:
    # Numpy scalars become Python values so that checks and Episode fields see plain types.
    return {name: value.item() if isinstance(value, np.generic) else value for name, value in file.attrs.items()}


def _file_layouts(file: h5py.File) -> tuple[dict[str, _ArrayLayout], dict[str, _ArrayLayout]]:
    layouts = {}
    for key in (QPOS_KEY, QVEL_KEY, ACTION_KEY, INITIAL_STATE_KEY, GOAL_IMAGE_KEY):
        item = file.get(key)
        if isinstance(item, h5py.Dataset):
            layouts[key] = _ArrayLayout(item.shape, item.dtype)
    images = file.get(IMAGES_GROUP)
    cameras = {}
    if isinstance(images, h5py.Group):
        cameras = {
            name: _ArrayLayout(item.shape, item.dtype)
            for name, item in images.items()
            if isinstance(item, h5py.Dataset)
        }
    return layouts, cameras


def _raise_on_layout_problems(path: Path, file: h5py.File) -> None:
    problems = _attribute_problems(_read_attrs(file)) + _layout_problems(*_file_layouts(file))
    if problems:
        raise EpisodeFileError(path, "; ".join(problems))


def _file_problems(file: h5py.File, deep: bool) -> list[str]:
    layout_problems = _layout_problems(*_file_layouts(file))
    problems = _attribute_problems(_read_attrs(file)) + layout_problems
    if layout_problems:  # values can only be checked in arrays of the right shape
        return problems
    problems += _value_problems({key: file[key][()] for key in (QPOS_KEY, QVEL_KEY, ACTION_KEY, INITIAL_STATE_KEY)})
    head = file[f"{IMAGES_GROUP}/{GOAL_CAMERA}"]
    if not np.array_equal(head[-1], file[GOAL_IMAGE_KEY][()]):
        problems.append(f"/{GOAL_IMAGE_KEY} differs from the last {GOAL_CAMERA} frame")
    if deep:
        problems += _frame_read_problems(file)
    return problems


def _frame_read_problems(file: h5py.File) -> list[str]:
    problems = []
    for camera, frames in file[IMAGES_GROUP].items():
        frame = np.empty(frames.shape[1:], frames.dtype)
        for start in range(frames.shape[0]):
            try:
                frames.read_direct(frame, np.s_[start])
            except OSError as error:
                problems.append(f"/{IMAGES_GROUP}/{camera} frame {start} is unreadable: {first_line(error)}")
                break
    return problems

"""Import a LeRobotDataset v3.0 folder into episode files: real demonstrations in.

The inverse of :mod:`foam.data.export` and the layout huggingface/lerobot writes (v3.0)::

    meta/info.json                 fps, features (keys, dtypes, shapes), data_path, video_path
    meta/episodes/*/*.parquet      per episode: length, tasks, its data file, each camera's
                                   video file and [from_timestamp, to_timestamp) segment
    data/*/*.parquet               per frame: the state, action (any widths), episode_index, ...
    videos/<key>/*/*.mp4           each camera's episodes back to back

Which columns become what is chosen by key: ``state_key`` -> qpos, ``action_key`` -> action,
``velocity_key`` -> qvel (by default ``observation.velocity`` where the dataset has it, else the
state's finite differences times fps). ``cameras`` picks video features by key or short name and
may rename them (``top=head,wrist``); one camera must end up named ``head`` (the episodes' goal
image comes from it). The instruction is the episode's first task string. Any fps works; episode
files store it rounded to an integer. Episodes our exporter wrote come back with their task,
scenario, category, seed, initial state and ``sim`` flag (its ``foam/...`` columns); others get the
task name from the instruction, scenario ``lerobot``, category ``others``, their episode index as
seed, the first state as initial state and ``sim=False``.

Frames are decoded by ffmpeg (imageio-ffmpeg) one camera file at a time, as a stream. Video is
lossy: imported frames differ from the ones encoded by the codec's loss (H.264 at LeRobot's
settings: a few grey levels on average, see the round-trip test). The output folder is written
beside ``out`` under a temporary name and renamed when every episode is written.
"""

from __future__ import annotations

import json
import re
import shutil
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from foam.data.episode import GOAL_CAMERA, Codec, Episode, write_episode
from foam.errors import InputFileError, reading
from foam.files import process_temp_path

__all__ = ["LeRobotImport", "import_lerobot", "parse_cameras"]

INFO_PATH = "meta/info.json"
EPISODES_GLOB = "meta/episodes/*/*.parquet"
VELOCITY_KEY = "observation.velocity"
IMAGE_PREFIX = "observation.images."
FOAM_ROBOT_TYPE = "foam_dual_ur3e"  # what our exporter writes: episodes from the simulator
_FIX = "give a LeRobot v3.0 dataset folder (meta/info.json, meta/episodes/, data/, videos/)"


@dataclass(frozen=True)
class LeRobotImport:
    """What :func:`import_lerobot` wrote."""

    root: Path
    episodes: int
    frames: int
    cameras: tuple[str, ...]
    state_dim: int
    action_dim: int
    fps: float

    def summary(self) -> str:
        return (f"wrote {self.episodes} episodes ({self.frames} frames at {self.fps:g} fps, state {self.state_dim}, "
                f"action {self.action_dim}, cameras {', '.join(self.cameras)}) to {self.root}")


def parse_cameras(text: str) -> list[tuple[str, str]]:
    """``"top=head,wrist"`` -> [("top", "head"), ("wrist", "wrist")] (source key, episode name)."""
    pairs = []
    for item in filter(None, (part.strip() for part in text.split(","))):
        key, _, name = item.partition("=")
        pairs.append((key, name or key.removeprefix(IMAGE_PREFIX)))
    return pairs


def import_lerobot(src: str | Path, out: str | Path, *, state_key: str = "observation.state",
                   action_key: str = "action", velocity_key: str | None = None,
                   cameras: Sequence[tuple[str, str]] | None = None, codec: Codec = "zstd",
                   overwrite: bool = False) -> LeRobotImport:
    """Convert the LeRobot v3.0 dataset at ``src`` into episode files in ``out`` (see the module
    docstring); ``cameras`` holds (source key or short name, episode camera name) pairs, None
    takes every video feature under its short name."""
    src, out = Path(src), Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists; pass --overwrite to replace it")
    dataset = _Dataset(src, state_key, action_key, velocity_key, cameras)
    from foam.data.export import _move_into_place  # the exporter's swap of a finished folder
    from tqdm import tqdm

    out.parent.mkdir(parents=True, exist_ok=True)
    staging = process_temp_path(out)
    shutil.rmtree(staging, ignore_errors=True)
    frames = 0
    try:
        staging.mkdir()
        for row in tqdm(dataset.episodes, desc="importing episodes", unit="ep", disable=None):
            episode = dataset.episode(row)
            write_episode(staging / f"episode_{int(row['episode_index']):06d}.hdf5", episode, codec=codec)
            frames += episode.length
        _move_into_place(staging, out)
    finally:
        dataset.close()
        shutil.rmtree(staging, ignore_errors=True)
    return LeRobotImport(root=out, episodes=len(dataset.episodes), frames=frames,
                         cameras=tuple(name for _, name in dataset.cameras), state_dim=dataset.widths[state_key],
                         action_dim=dataset.widths[action_key], fps=dataset.fps)


class _Dataset:
    """The parts of one LeRobot folder an import reads, checked up front."""

    def __init__(self, root: Path, state_key: str, action_key: str, velocity_key: str | None,
                 cameras: Sequence[tuple[str, str]] | None):
        import pyarrow as pa
        import pyarrow.parquet as pq

        self.root = root
        info_path = root / INFO_PATH
        with reading(info_path, _FIX):
            self.info = json.loads(info_path.read_text())
            self.fps = float(self.info["fps"])
            features: dict[str, Any] = self.info["features"]
            self.data_path, self.video_path = self.info["data_path"], self.info["video_path"]
        version = str(self.info.get("codebase_version", ""))
        if not version.startswith("v3."):
            raise InputFileError(info_path, f"is codebase_version {version!r}, not v3.x",
                                 "convert the dataset to v3.0 with LeRobot's converter first")
        if velocity_key is None and VELOCITY_KEY in features:
            velocity_key = VELOCITY_KEY
        vectors = {key: key for key in (state_key, action_key, velocity_key) if key is not None}
        numeric = sorted(k for k, f in features.items() if f.get("dtype") not in ("video", "image", "string"))
        for key in vectors:
            if key not in features or key not in numeric:
                raise ValueError(f"{root} has no numeric feature {key!r}; its features are {numeric} "
                                 "(choose with --state-key/--action-key/--velocity-key)")
        self.keys = {"qpos": state_key, "action": action_key, "qvel": velocity_key}
        self.widths = {key: int(np.prod(features[key]["shape"])) for key in vectors}
        if velocity_key is not None and self.widths[velocity_key] != self.widths[state_key]:
            raise ValueError(f"{velocity_key!r} has {self.widths[velocity_key]} values, {state_key!r} "
                             f"{self.widths[state_key]}; pick a velocity of the state's width")
        self.cameras = self._pick_cameras(features, cameras)
        self.sim_dataset = self.info.get("robot_type") == FOAM_ROBOT_TYPE
        files = sorted(root.glob(EPISODES_GLOB))
        if not files:
            raise InputFileError(root / "meta/episodes", "holds no episode tables", _FIX)
        tables = []
        for path in files:
            with reading(path, _FIX):
                tables.append(pq.read_table(path))
        rows = pa.concat_tables(tables, promote_options="default").to_pylist()
        self.episodes = sorted(rows, key=lambda row: int(row["episode_index"]))
        self._data: tuple[Path, dict[str, np.ndarray]] | None = None
        self._videos = {key: _VideoStream() for key, _ in self.cameras}

    def _pick_cameras(self, features: dict[str, Any], cameras) -> list[tuple[str, str]]:
        videos = [key for key, feature in features.items() if feature.get("dtype") == "video"]
        if cameras is None:
            cameras = [(key, key.removeprefix(IMAGE_PREFIX)) for key in videos]
        picked = []
        for key, name in cameras:
            full = key if key in videos else IMAGE_PREFIX + key
            if full not in videos:
                raise ValueError(f"{self.root} has no video feature {key!r}; it has "
                                 f"{[v.removeprefix(IMAGE_PREFIX) for v in videos]}")
            picked.append((full, name))
        names = [name for _, name in picked]
        if GOAL_CAMERA not in names:
            raise ValueError(f"no camera is named {GOAL_CAMERA!r} (episodes take their goal image from it); "
                             f"name one: --cameras {names[0] if names else 'top'}={GOAL_CAMERA}"
                             + "".join(f",{name}" for name in names[1:]))
        if len(set(names)) != len(names):
            raise ValueError(f"camera names {names} repeat; give each a distinct name")
        return picked

    def _columns(self, row: dict[str, Any]) -> dict[str, np.ndarray]:
        """The chosen columns of the episode's data file (read once per file)."""
        import pyarrow.parquet as pq

        path = self.root / self.data_path.format(chunk_index=int(row["data/chunk_index"]),
                                                 file_index=int(row["data/file_index"]))
        if self._data is None or self._data[0] != path:
            keys = sorted({key for key in self.keys.values() if key is not None})
            with reading(path, _FIX):
                table = pq.read_table(path, columns=[*keys, "episode_index", "frame_index"])
                columns = {key: _matrix(table.column(key), self.widths[key]) for key in keys}
                for name in ("episode_index", "frame_index"):
                    columns[name] = table.column(name).to_numpy()
            self._data = (path, columns)
        return self._data[1]

    def episode(self, row: dict[str, Any]) -> Episode:
        index = int(row["episode_index"])
        columns = self._columns(row)
        where = np.flatnonzero(columns["episode_index"] == index)
        where = where[np.argsort(columns["frame_index"][where], kind="stable")]
        length = int(row["length"])
        if len(where) != length:
            raise InputFileError(self.root / self.data_path, f"has {len(where)} rows of episode {index}, its "
                                 f"episodes table says {length}", _FIX)
        qpos = columns[self.keys["qpos"]][where]
        action = columns[self.keys["action"]][where]
        if self.keys["qvel"] is not None:
            qvel = columns[self.keys["qvel"]][where]
        else:  # finite differences, zero at the first step
            qvel = np.diff(qpos, axis=0, prepend=qpos[:1]) * self.fps
        images = {name: self._frames(row, key, length) for key, name in self.cameras}
        seed = row.get("foam/seed")
        tasks = row.get("tasks") or []
        instruction = str(tasks[0]) if tasks else "do the task"
        return Episode(
            task=row.get("foam/task") or _slug(instruction), instruction=instruction,
            scenario=row.get("foam/scenario") or "lerobot", category=row.get("foam/category") or "others",
            seed=index if seed is None else int(seed), fps=max(1, round(self.fps)), qpos=qpos, qvel=qvel,
            action=action, initial_state=np.asarray(row.get("foam/initial_state") or qpos[0], np.float64),
            images=images, sim=bool(row.get("foam/sim", self.sim_dataset)))

    def _frames(self, row: dict[str, Any], key: str, length: int) -> np.ndarray:
        path = self.root / self.video_path.format(video_key=key, chunk_index=int(row[f"videos/{key}/chunk_index"]),
                                                  file_index=int(row[f"videos/{key}/file_index"]))
        start = round(float(row[f"videos/{key}/from_timestamp"]) * self.fps)
        return self._videos[key].read(path, start, length)

    def close(self) -> None:
        for stream in self._videos.values():
            stream.close()


class _VideoStream:
    """One camera's frames decoded in order; reopens its file only to go back or switch files."""

    def __init__(self) -> None:
        self.path: Path | None = None
        self.frames: Iterator[bytes] | None = None
        self.size = (0, 0)
        self.position = 0

    def read(self, path: Path, start: int, count: int) -> np.ndarray:
        import imageio_ffmpeg

        if self.frames is None or path != self.path or start < self.position:
            self.close()
            if not path.is_file():
                raise InputFileError(path, "is missing", _FIX)
            self.frames = imageio_ffmpeg.read_frames(str(path), pix_fmt="rgb24")
            self.size = tuple(next(self.frames)["size"])  # (width, height)
            self.path, self.position = path, 0
        width, height = self.size
        out = np.empty((count, height, width, 3), np.uint8)
        for _ in range(start + count - self.position):
            frame = next(self.frames, None)
            if frame is None:
                raise InputFileError(path, f"ends at frame {self.position}; frames {start}..{start + count - 1} "
                                     "were expected (a truncated video)", _FIX)
            if self.position >= start:
                out[self.position - start] = np.frombuffer(frame, np.uint8).reshape(height, width, 3)
            self.position += 1
        return out

    def close(self) -> None:
        if self.frames is not None:
            self.frames.close()
            self.frames = None


def _matrix(column: Any, width: int) -> np.ndarray:
    """A (fixed-size) list column as an (N, width) float32 array; scalars become (N, 1)."""
    column = column.combine_chunks()
    values = column.flatten().to_numpy() if hasattr(column, "flatten") else column.to_numpy()
    return np.asarray(values, np.float32).reshape(len(column), width)


def _slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", text.lower()).strip("_")[:64] or "task"

"""Export a folder of episode files to a LeRobotDataset v3.0 folder.

The layout follows huggingface/lerobot (``src/lerobot/datasets/utils.py`` and
``lerobot_dataset.py`` at codebase version v3.0)::

    meta/info.json                             codebase_version, fps, features, paths, totals
    meta/stats.json                            min/max/mean/std/count per feature (images per channel in [0, 1])
    meta/tasks.parquet                         task_index, indexed by the task string (our instruction)
    meta/episodes/chunk-000/file-000.parquet   one row per episode: length, tasks, where its rows and
                                               video segments are, per-episode stats
    data/chunk-000/file-000.parquet            one row per frame: observation.state, observation.velocity,
                                               action, timestamp, frame_index, episode_index, index, task_index
    videos/observation.images.<camera>/chunk-000/file-000.mp4   all episodes back to back

Data and video files roll over to the next file at LeRobot's sizes (100 MB / 500 MB) and to the next
chunk after 1,000 files. Videos use a keyframe every 2 frames as LeRobot does, so random frame access
while training stays cheap. Our per-episode metadata (task name, scenario, category, seed, initial
state) goes into extra ``foam/...`` columns of the episodes table, so an exported episode can still
be replayed in the simulator.

The export is written to a temporary folder beside ``out_dir`` and renamed when complete.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from foam.data.episode import (
    EpisodeError,
    check_consistent,
    column_names,
    episode_files,
    iter_frames,
    read_episode,
    read_info,
    validate_episode,
)
from foam.files import process_temp_path

CODEBASE_VERSION = "v3.0"
ROBOT_TYPE = "foam_dual_ur3e"
CHUNKS_SIZE = 1000
DATA_FILES_SIZE_IN_MB = 100
VIDEO_FILES_SIZE_IN_MB = 500
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
TASKS_PATH = "meta/tasks.parquet"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"

VideoCodec = Literal["h264", "libsvtav1"]
# ffmpeg encoder, the codec name LeRobot records in info.json, and its constant rate factor.
_ENCODERS = {"h264": ("libx264", "h264", 23), "libsvtav1": ("libsvtav1", "av1", 30)}
_KEYFRAME_INTERVAL = 2
_MAX_IMAGE_STAT_FRAMES = 100  # LeRobot's stats also sample ~100 frames per episode
_IMAGE_STAT_SIDE = 150  # ... and subsample them to about 150 px

# Per-frame columns: LeRobot's feature names -> our episode arrays.
_VECTOR_FEATURES = {"observation.state": "qpos", "observation.velocity": "qvel", "action": "action"}
_INDEX_FEATURES = {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64", "index": "int64",
                   "task_index": "int64"}


@dataclass(frozen=True)
class LeRobotExport:
    """What :func:`export_lerobot` wrote."""

    root: Path
    episodes: int
    frames: int
    tasks: int


def export_lerobot(
    data_dir: str | Path, out_dir: str | Path, *, vcodec: VideoCodec = "h264", overwrite: bool = False
) -> LeRobotExport:
    """Convert every episode in ``data_dir`` into a LeRobotDataset v3.0 folder at ``out_dir``.

    Refuses (naming them) if any episode fails validation, so a broken file is never exported.
    ``vcodec="libsvtav1"`` is LeRobot's default codec: smaller files, about 6x slower to encode here.
    """
    if vcodec not in _ENCODERS:
        raise ValueError(f"vcodec {vcodec!r} is not one of {sorted(_ENCODERS)}")
    out_dir = Path(out_dir)
    if out_dir.exists() and not overwrite:
        raise FileExistsError(f"{out_dir} exists; pass overwrite=True to replace it")
    files = episode_files(data_dir)
    if not files:
        raise EpisodeError(f"no episode files (*.hdf5) in {data_dir}")
    problems = [problem for path in files for problem in validate_episode(path)]
    if problems:
        raise EpisodeError("not exporting, fix or remove these episodes first: " + "; ".join(problems))
    infos = [read_info(path) for path in files]
    check_consistent(infos)

    out_dir.parent.mkdir(parents=True, exist_ok=True)
    staging = process_temp_path(out_dir)
    shutil.rmtree(staging, ignore_errors=True)
    try:
        result = _Exporter(staging, files, vcodec).run()
        _move_into_place(staging, out_dir)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return LeRobotExport(root=out_dir, episodes=result.episodes, frames=result.frames, tasks=result.tasks)


def _move_into_place(staging: Path, out_dir: Path) -> None:
    if out_dir.exists():
        trash = out_dir.with_name(f".{out_dir.name}.{os.getpid()}.old")
        os.replace(out_dir, trash)
        os.replace(staging, out_dir)
        shutil.rmtree(trash)
    else:
        os.replace(staging, out_dir)


class _FileNumbering:
    """LeRobot's (chunk, file) numbering: files count up, a new chunk every CHUNKS_SIZE files."""

    def __init__(self) -> None:
        self.chunk_index = 0
        self.file_index = 0

    def advance(self) -> None:
        self.file_index += 1
        if self.file_index == CHUNKS_SIZE:
            self.chunk_index, self.file_index = self.chunk_index + 1, 0

    def path(self, root: Path, pattern: str, **fields: str) -> Path:
        path = root / pattern.format(chunk_index=self.chunk_index, file_index=self.file_index, **fields)
        path.parent.mkdir(parents=True, exist_ok=True)
        return path


class _Exporter:
    def __init__(self, root: Path, files: Sequence[Path], vcodec: VideoCodec) -> None:
        self.root = root
        self.files = list(files)
        self.vcodec = vcodec
        first = read_info(self.files[0])
        self.fps = first.fps
        self.image_size = first.image_size
        self.widths = {"observation.state": first.state_dim, "observation.velocity": first.state_dim,
                       "action": first.action_dim}
        self.video_keys = {camera: f"observation.images.{camera}" for camera in first.cameras}
        self.tasks: dict[str, int] = {}
        self.frames = 0
        self._data = _FrameFiles(root)

    def run(self) -> LeRobotExport:
        videos = {camera: _VideoFiles(self, key) for camera, key in self.video_keys.items()}
        rows: list[dict[str, Any]] = []
        episode_stats: list[dict[str, dict[str, np.ndarray]]] = []
        try:
            for episode_index, path in enumerate(self.files):
                episode = read_episode(path, load_images=False)
                task_index = self.tasks.setdefault(episode.instruction, len(self.tasks))
                table = self._frame_table(episode, episode_index, task_index)
                row = {
                    "episode_index": episode_index,
                    "tasks": [episode.instruction],
                    "length": episode.length,
                    **self._data.append(table),
                    "dataset_from_index": self.frames,
                    "dataset_to_index": self.frames + episode.length,
                }
                stats = _table_stats(table)
                for camera, video in videos.items():
                    segment, stats[self.video_keys[camera]] = video.append(path, camera, episode.length)
                    row.update(segment)
                row.update(
                    {
                        # All episode rows fit one file: each is a few kB against LeRobot's 100 MB.
                        "meta/episodes/chunk_index": 0,
                        "meta/episodes/file_index": 0,
                        "foam/task": episode.task,
                        "foam/scenario": episode.scenario,
                        "foam/category": episode.category,
                        "foam/seed": episode.seed,
                        "foam/sim": episode.sim,
                        "foam/initial_state": episode.initial_state.tolist(),
                    }
                )
                for feature, values in stats.items():
                    row.update({f"stats/{feature}/{name}": value.tolist() for name, value in values.items()})
                rows.append(row)
                episode_stats.append(stats)
                self.frames += episode.length
        finally:
            self._data.close()
            for video in videos.values():
                video.close()
        self._write_meta(rows, _aggregate_stats(episode_stats))
        return LeRobotExport(root=self.root, episodes=len(rows), frames=self.frames, tasks=len(self.tasks))

    def _frame_table(self, episode: Any, episode_index: int, task_index: int) -> Any:
        import pyarrow as pa

        steps = np.arange(episode.length, dtype=np.int64)
        columns: dict[str, Any] = {
            feature: pa.FixedSizeListArray.from_arrays(getattr(episode, name).reshape(-1), self.widths[feature])
            for feature, name in _VECTOR_FEATURES.items()
        }
        columns.update(
            {
                "timestamp": pa.array((steps / self.fps).astype(np.float32)),
                "frame_index": pa.array(steps),
                "episode_index": pa.array(np.full(episode.length, episode_index, np.int64)),
                "index": pa.array(steps + self.frames),
                "task_index": pa.array(np.full(episode.length, task_index, np.int64)),
            }
        )
        return pa.table(columns)

    def _features(self) -> dict[str, Any]:
        height, width = self.image_size
        _, codec_name, _ = _ENCODERS[self.vcodec]
        features: dict[str, Any] = {
            feature: {"dtype": "float32", "shape": [size], "names": list(column_names(size))}
            for feature, size in self.widths.items()
        }
        video_info = {
            "video.height": height,
            "video.width": width,
            "video.codec": codec_name,
            "video.pix_fmt": "yuv420p",
            "video.is_depth_map": False,
            "video.fps": self.fps,
            "video.channels": 3,
            "has_audio": False,
        }
        for key in self.video_keys.values():
            features[key] = {
                "dtype": "video",
                "shape": [height, width, 3],
                "names": ["height", "width", "channels"],
                "info": dict(video_info),
            }
        for name, dtype in _INDEX_FEATURES.items():
            features[name] = {"dtype": dtype, "shape": [1], "names": None}
        return features

    def _write_meta(self, rows: list[dict[str, Any]], stats: dict[str, dict[str, np.ndarray]]) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": ROBOT_TYPE,
            "total_episodes": len(rows),
            "total_frames": self.frames,
            "total_tasks": len(self.tasks),
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": DATA_FILES_SIZE_IN_MB,
            "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB,
            "fps": self.fps,
            "splits": {"train": f"0:{len(rows)}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH,
            "features": self._features(),
        }
        (self.root / "meta").mkdir(parents=True, exist_ok=True)
        (self.root / INFO_PATH).write_text(json.dumps(info, indent=4))
        serialised = {
            feature: {name: value.tolist() for name, value in values.items()} for feature, values in stats.items()
        }
        (self.root / STATS_PATH).write_text(json.dumps(serialised, indent=4))
        episodes_path = _FileNumbering().path(self.root, EPISODES_PATH)
        pq.write_table(pa.Table.from_pylist(rows), episodes_path, compression="snappy")
        pq.write_table(_tasks_table(self.tasks), self.root / TASKS_PATH)


class _FrameFiles:
    """The per-frame parquet files: episodes appended whole, a new file past the size limit."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.numbering = _FileNumbering()
        self.writer: Any = None
        self.bytes_in_file = 0

    def append(self, table: Any) -> dict[str, int]:
        """Write one episode's rows; returns the episodes-table columns saying where they went."""
        import pyarrow.parquet as pq

        # In-memory (uncompressed) size, so files stay under the limit LeRobot states.
        if self.writer is not None and self.bytes_in_file + table.nbytes > DATA_FILES_SIZE_IN_MB * 1024**2:
            self.close()
            self.numbering.advance()
        if self.writer is None:
            path = self.numbering.path(self.root, DATA_PATH)
            self.writer = pq.ParquetWriter(path, table.schema, compression="snappy")
            self.bytes_in_file = 0
        self.writer.write_table(table)
        self.bytes_in_file += table.nbytes
        return {"data/chunk_index": self.numbering.chunk_index, "data/file_index": self.numbering.file_index}

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


def _tasks_table(tasks: dict[str, int]) -> Any:
    """task_index per task; pandas metadata makes ``pd.read_parquet`` index it by the task string,
    as LeRobot's ``load_tasks`` expects (``tasks.loc[task].task_index``)."""
    import pyarrow as pa

    table = pa.table(
        {"task_index": pa.array(list(tasks.values()), pa.int64()), "task": pa.array(list(tasks), pa.string())}
    )
    pandas_metadata = {
        "index_columns": ["task"],
        "column_indexes": [
            {"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
             "metadata": {"encoding": "UTF-8"}}
        ],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
             "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_metadata).encode()})


class _VideoFiles:
    """One camera's mp4 files: episodes encoded back to back, a new file past the size limit."""

    def __init__(self, exporter: _Exporter, video_key: str) -> None:
        self.exporter = exporter
        self.video_key = video_key
        self.numbering = _FileNumbering()
        self.path: Path | None = None
        self.encoder: Any = None
        self.frames_in_file = 0

    def append(self, episode_path: Path, camera: str, length: int) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """Encode one episode's frames; returns its video segment columns and its image stats."""
        if self.encoder is not None and self._would_overflow(length):
            self.close()
            self.numbering.advance()
        if self.encoder is None:
            self._open()
        from_timestamp = self.frames_in_file / self.exporter.fps
        stat_steps = set(np.linspace(0, length - 1, min(length, _MAX_IMAGE_STAT_FRAMES)).round().astype(int).tolist())
        stat_frames = []
        step = 0
        for batch in iter_frames(episode_path, camera):
            for frame in batch:
                self.encoder.send(np.ascontiguousarray(frame))
                if step in stat_steps:
                    stride = max(1, max(frame.shape[:2]) // _IMAGE_STAT_SIDE)
                    stat_frames.append(frame[::stride, ::stride])
                step += 1
        self.frames_in_file += length
        segment = {
            f"videos/{self.video_key}/chunk_index": self.numbering.chunk_index,
            f"videos/{self.video_key}/file_index": self.numbering.file_index,
            f"videos/{self.video_key}/from_timestamp": from_timestamp,
            f"videos/{self.video_key}/to_timestamp": from_timestamp + length / self.exporter.fps,
        }
        return segment, _image_stats(np.stack(stat_frames))

    def _would_overflow(self, length: int) -> bool:
        # ffmpeg buffers a little, so the size on disk slightly lags: the limit is approximate.
        size = self.path.stat().st_size
        expected = size + size / max(self.frames_in_file, 1) * length
        return self.frames_in_file > 0 and expected > VIDEO_FILES_SIZE_IN_MB * 1024**2

    def _open(self) -> None:
        import imageio_ffmpeg

        height, width = self.exporter.image_size
        encoder, _, crf = _ENCODERS[self.exporter.vcodec]
        self.path = self.numbering.path(self.exporter.root, VIDEO_PATH, video_key=self.video_key)
        self.frames_in_file = 0
        self.encoder = imageio_ffmpeg.write_frames(
            str(self.path),
            size=(width, height),
            fps=self.exporter.fps,
            codec=encoder,
            pix_fmt_in="rgb24",
            pix_fmt_out="yuv420p",
            quality=None,
            macro_block_size=1,
            ffmpeg_log_level="error",
            output_params=["-g", str(_KEYFRAME_INTERVAL), "-crf", str(crf)],
        )
        self.encoder.send(None)  # starts ffmpeg

    def close(self) -> None:
        if self.encoder is not None:
            self.encoder.close()
            self.encoder = None


def _table_stats(table: Any) -> dict[str, dict[str, np.ndarray]]:
    """LeRobot's per-episode stats of every numeric column: vectors per dimension, scalars as (1,)."""
    stats = {}
    for name in table.column_names:
        column = table.column(name).combine_chunks()
        if name in _VECTOR_FEATURES:
            values = column.flatten().to_numpy().reshape(len(column), -1)
        else:
            values = column.to_numpy()[:, None]
        stats[name] = _feature_stats(values.astype(np.float64), axis=0)
    return stats


def _image_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel stats of (N, h, w, 3) uint8 frames, scaled to [0, 1], shaped (3, 1, 1) like LeRobot's."""
    pixels = frames.astype(np.float64).transpose(3, 0, 1, 2).reshape(3, -1) / 255.0
    stats = _feature_stats(pixels, axis=1)
    stats = {name: value.reshape(3, 1, 1) for name, value in stats.items() if name != "count"}
    return {**stats, "count": np.array([len(frames)])}


def _feature_stats(values: np.ndarray, axis: int) -> dict[str, np.ndarray]:
    return {
        "min": values.min(axis=axis),
        "max": values.max(axis=axis),
        "mean": values.mean(axis=axis),
        "std": values.std(axis=axis),
        "count": np.array([values.shape[axis]]),
    }


def _aggregate_stats(per_episode: Sequence[dict[str, dict[str, np.ndarray]]]) -> dict[str, dict[str, np.ndarray]]:
    """Dataset stats from episode stats: count-weighted mean and the pooled variance (as LeRobot aggregates)."""
    aggregated = {}
    for feature in per_episode[0]:
        items = [stats[feature] for stats in per_episode]
        counts = np.array([item["count"][0] for item in items], np.float64)
        means = np.stack([item["mean"] for item in items])
        variances = np.stack([item["std"] ** 2 for item in items])
        weights = counts.reshape(-1, *([1] * (means.ndim - 1)))
        total = counts.sum()
        mean = (means * weights).sum(axis=0) / total
        variance = ((variances + (means - mean) ** 2) * weights).sum(axis=0) / total
        aggregated[feature] = {
            "min": np.min(np.stack([item["min"] for item in items]), axis=0),
            "max": np.max(np.stack([item["max"] for item in items]), axis=0),
            "mean": mean,
            "std": np.sqrt(variance),
            "count": np.array([int(total)]),
        }
    return aggregated

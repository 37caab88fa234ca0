"""Normalization statistics of qpos and action, computed once per set of episodes and cached.

The policy z-scores qpos and actions with these; they are saved with every checkpoint. The std
is clipped from below (``MIN_STD``) so a joint that never moves in the data (a gripper in a
one-arm task) does not blow up to huge normalized values at inference.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from foam.data.episode import column_names, files_fingerprint, read_episode
from foam.errors import InputFileError, reading
from foam.files import process_temp_path

logger = logging.getLogger(__name__)

MIN_STD = 1e-2
STATS_FORMAT_VERSION = 1


@dataclass(frozen=True, eq=False)
class FeatureStats:
    """Per-column statistics of one (T, 14) feature over all steps of all episodes."""

    mean: np.ndarray
    std: np.ndarray  # clipped to at least min_std
    min: np.ndarray
    max: np.ndarray
    count: int

    def to_dict(self) -> dict[str, Any]:
        return {
            "mean": self.mean.tolist(),
            "std": self.std.tolist(),
            "min": self.min.tolist(),
            "max": self.max.tolist(),
            "count": self.count,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> FeatureStats:
        arrays = {key: np.asarray(data[key], dtype=np.float32) for key in ("mean", "std", "min", "max")}
        return cls(**arrays, count=int(data["count"]))


@dataclass(frozen=True, eq=False)
class NormStats:
    """Statistics the policy normalizes with: ``(x - mean) / std`` for qpos and action."""

    qpos: FeatureStats
    action: FeatureStats
    min_std: float = MIN_STD

    def to_dict(self) -> dict[str, Any]:
        return {
            "format_version": STATS_FORMAT_VERSION,
            "names": list(column_names(len(self.qpos.mean))),
            "min_std": self.min_std,
            "qpos": self.qpos.to_dict(),
            "action": self.action.to_dict(),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> NormStats:
        if data.get("format_version") != STATS_FORMAT_VERSION:
            raise ValueError(
                f"normalization stats format_version {data.get('format_version')!r} is not "
                f"{STATS_FORMAT_VERSION}; recompute them with compute_stats()"
            )
        return cls(
            qpos=FeatureStats.from_dict(data["qpos"]),
            action=FeatureStats.from_dict(data["action"]),
            min_std=float(data["min_std"]),
        )

    def save(self, path: str | Path) -> Path:
        """Write JSON atomically (temp file + rename), so readers never see half a file."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        temp = process_temp_path(path)
        temp.write_text(json.dumps(self.to_dict(), indent=2))
        os.replace(temp, path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> NormStats:
        """Raises InputFileError naming ``path`` when it is damaged or not a stats file."""
        with reading(path, "delete it; it is recomputed from the episodes"):
            return cls.from_dict(json.loads(Path(path).read_text()))

    def is_finite(self) -> bool:
        return all(np.isfinite(getattr(feature, name)).all() for feature in (self.qpos, self.action)
                   for name in ("mean", "std", "min", "max"))


class _RunningMoments:
    """Exact mean/variance over many episodes in float64 (Chan et al.'s pairwise merge)."""

    def __init__(self, width: int) -> None:
        self.count = 0
        self.mean = np.zeros(width)
        self.m2 = np.zeros(width)
        self.min = np.full(width, np.inf)
        self.max = np.full(width, -np.inf)

    def add(self, values: np.ndarray) -> None:
        values = values.astype(np.float64)
        n = len(values)
        if n == 0:
            return
        batch_mean = values.mean(axis=0)
        batch_m2 = ((values - batch_mean) ** 2).sum(axis=0)
        total = self.count + n
        delta = batch_mean - self.mean
        self.mean = self.mean + delta * n / total
        self.m2 = self.m2 + batch_m2 + delta**2 * self.count * n / total
        self.count = total
        self.min = np.minimum(self.min, values.min(axis=0))
        self.max = np.maximum(self.max, values.max(axis=0))

    def result(self, min_std: float) -> FeatureStats:
        std = np.sqrt(self.m2 / self.count)
        return FeatureStats(
            mean=self.mean.astype(np.float32),
            std=np.maximum(std, min_std).astype(np.float32),
            min=self.min.astype(np.float32),
            max=self.max.astype(np.float32),
            count=self.count,
        )


def compute_stats(files: Sequence[str | Path], min_std: float = MIN_STD) -> NormStats:
    """Statistics over every step of every episode in ``files`` (images are not read)."""
    if not files:
        raise ValueError("compute_stats needs at least one episode file")
    qpos = action = None
    for path in files:
        episode = read_episode(path, load_images=False)
        if qpos is None:  # widths from the data: 14 in the simulator, any on other robots
            qpos, action = _RunningMoments(episode.qpos.shape[1]), _RunningMoments(episode.action.shape[1])
        qpos.add(episode.qpos)
        action.add(episode.action)
    return NormStats(qpos=qpos.result(min_std), action=action.result(min_std), min_std=min_std)


def load_or_compute_stats(
    files: Sequence[str | Path], cache_dir: str | Path, min_std: float = MIN_STD
) -> tuple[NormStats, Path]:
    """Stats for ``files`` from ``cache_dir/stats-<fingerprint>.json``, computed on first use."""
    path = Path(cache_dir) / f"stats-{files_fingerprint(files)}.json"
    if path.exists():
        try:
            stats = NormStats.load(path)
        except InputFileError as error:  # a cache: recompute it rather than stop
            logger.warning("%s: %s; recomputing it", path, error.problem)
        else:
            # Non-finite stats were cached before episodes were checked on read: recomputing
            # names the episode that holds the NaN.
            if stats.min_std == min_std and stats.is_finite():
                return stats, path
    stats = compute_stats(files, min_std=min_std)
    return stats, stats.save(path)

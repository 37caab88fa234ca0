"""Normalization statistics: exact values, the std floor, JSON round trip and the cache."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from foam.data import stats as stats_module
from foam.data.episode import read_episode, write_episode
from foam.data.stats import MIN_STD, NormStats, compute_stats, load_or_compute_stats
from foam.data.synthetic import synthetic_episode


@pytest.fixture
def files(tmp_path: Path) -> list[Path]:
    rng = np.random.default_rng(3)
    paths = []
    for index, length in enumerate((20, 30, 45)):
        episode = synthetic_episode(rng, length=length, image_size=(16, 16))
        episode.action[:, 4] = 0.25  # a joint the expert never moves
        paths.append(write_episode(tmp_path / f"ep{index}.hdf5", episode))
    return paths


def test_stats_equal_those_of_all_steps_together(files: list[Path]) -> None:
    stats = compute_stats(files)
    episodes = [read_episode(path, load_images=False) for path in files]
    for name in ("qpos", "action"):
        values = np.concatenate([getattr(episode, name) for episode in episodes]).astype(np.float64)
        feature = getattr(stats, name)
        np.testing.assert_allclose(feature.mean, values.mean(axis=0), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(feature.std, np.maximum(values.std(axis=0), MIN_STD), rtol=1e-5)
        np.testing.assert_array_equal(feature.min, values.min(axis=0).astype(np.float32))
        np.testing.assert_array_equal(feature.max, values.max(axis=0).astype(np.float32))
        assert feature.count == 95


def test_std_of_a_constant_column_is_clipped(files: list[Path]) -> None:
    stats = compute_stats(files, min_std=0.05)
    assert stats.action.std[4] == pytest.approx(0.05)
    assert stats.action.mean[4] == pytest.approx(0.25)


def test_json_round_trip(files: list[Path], tmp_path: Path) -> None:
    stats = compute_stats(files)
    back = NormStats.load(stats.save(tmp_path / "stats.json"))
    for name in ("qpos", "action"):
        for field in ("mean", "std", "min", "max"):
            np.testing.assert_array_equal(getattr(getattr(back, name), field), getattr(getattr(stats, name), field))
    assert back.to_dict() == stats.to_dict()
    # The policy reads {"qpos": {"mean", "std"}, "action": {"mean", "std"}} from this layout.
    assert len(back.to_dict()["qpos"]["mean"]) == 14 and len(back.to_dict()["action"]["std"]) == 14


def test_cached_stats_are_reused_until_a_file_changes(
    files: list[Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cache = tmp_path / "cache"
    first, path = load_or_compute_stats(files, cache)
    assert path.parent == cache and path.exists()

    def no_recompute(*args: object, **kwargs: object) -> NormStats:
        raise AssertionError("stats were recomputed although cached")

    monkeypatch.setattr(stats_module, "compute_stats", no_recompute)
    again, same_path = load_or_compute_stats(files, cache)
    assert same_path == path and again.to_dict() == first.to_dict()

    monkeypatch.undo()
    episode = synthetic_episode(np.random.default_rng(99), length=25, image_size=(16, 16))
    write_episode(files[0], episode, overwrite=True)
    _, new_path = load_or_compute_stats(files, cache)
    assert new_path != path


def test_refuses_no_files() -> None:
    with pytest.raises(ValueError, match="at least one episode"):
        compute_stats([])

"""Data path throughput: episode writes, the one-time frame cache build, and DataLoader samples/s.

    .venv/bin/python benchmarks/data_speed.py [--episodes 4] [--length 450] [--workers 0]

Writes synthetic 480x640 episodes (sim-like frames, so compression is realistic) to a temporary
folder, then for each training image size builds the resized-frame cache and times a DataLoader
over it. Prints one JSON line. Set OMP_NUM_THREADS to the cores you mean to use.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from foam.data.dataset import EpisodeDataset, ResumableSampler
from foam.data.episode import write_episode
from foam.data.synthetic import synthetic_episode

TRAIN_SIZES = ((96, 128), (64, 80))
RECORDED_SIZE = (480, 640)


class _ConstantEmbeddings(dict):
    """The language model is not part of the data path: embeddings are looked up once per episode."""

    def __missing__(self, instruction: str) -> np.ndarray:
        return np.full(384, 384**-0.5, np.float32)


def _write_episodes(folder: Path, count: int, length: int) -> dict[str, float]:
    rng = np.random.default_rng(0)
    seconds, sizes = [], []
    for index in range(count):
        episode = synthetic_episode(rng, length=length, image_size=RECORDED_SIZE, task=f"task_{index % 2}", seed=index)
        start = time.perf_counter()
        path = write_episode(folder / f"episode_{index:03d}.hdf5", episode)
        seconds.append(time.perf_counter() - start)
        sizes.append(path.stat().st_size)
    return {"episode_write_s": round(float(np.mean(seconds)), 2), "episode_mb": round(float(np.mean(sizes)) / 1e6, 1)}


def _loader_samples_per_s(dataset: EpisodeDataset, batch_size: int, workers: int, batches: int) -> float:
    loader = DataLoader(
        dataset,
        batch_size=batch_size,
        sampler=ResumableSampler(len(dataset), seed=0),
        num_workers=workers,
        persistent_workers=workers > 0,
    )
    iterator = iter(loader)
    for _ in range(3):  # warm-up: worker start, first page faults
        next(iterator)
    start = time.perf_counter()
    for _ in range(batches):
        next(iterator)
    return batches * batch_size / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--length", type=int, default=450)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--batches", type=int, default=100)
    parser.add_argument("--workers", type=int, default=0)
    args = parser.parse_args()

    result: dict[str, object] = {
        "episodes": args.episodes,
        "length": args.length,
        "batch_size": args.batch_size,
        "num_workers": args.workers,
        "torch_threads": torch.get_num_threads(),
    }
    with tempfile.TemporaryDirectory() as folder:
        folder_path = Path(folder)
        result.update(_write_episodes(folder_path, args.episodes, args.length))
        files = sorted(folder_path.glob("*.hdf5"))
        cache_build_s, samples_per_s = {}, {}
        for size in TRAIN_SIZES:
            key = f"{size[0]}x{size[1]}"
            start = time.perf_counter()
            dataset = EpisodeDataset(
                files, chunk_size=args.length, image_size=size, instruction_embeddings=_ConstantEmbeddings()
            )
            cache_build_s[key] = round(time.perf_counter() - start, 2)
            samples_per_s[key] = round(_loader_samples_per_s(dataset, args.batch_size, args.workers, args.batches))
        result["cache_build_s"] = cache_build_s
        result["samples_per_s"] = samples_per_s
    print(json.dumps(result))


if __name__ == "__main__":
    main()

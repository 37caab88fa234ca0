"""Recording speed: seconds per recorded 450-step episode and bytes per episode file.

For each image size (480×640, 120×160) and worker count (1, 2) it records fresh episodes of
one task into a temporary folder with `foam.data.record.record` (rendering, expert, IK,
physics, compression and the atomic write all included). Prints one JSON line.
    .venv/bin/python benchmarks/record_speed.py [--task open_top_drawer] [--episodes 2] [--repeats 1]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

from foam.data.record import record


def seconds_per_episode(task: str, size: tuple[int, int], workers: int, episodes: int) -> tuple[float, float]:
    with tempfile.TemporaryDirectory() as folder:
        started = time.perf_counter()
        record([task], episodes, folder, image_size=size, workers=workers, progress=False)
        elapsed = time.perf_counter() - started
        sizes = [path.stat().st_size for path in Path(folder).glob("*.hdf5")]
    return elapsed / episodes, statistics.mean(sizes)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="open_top_drawer")
    parser.add_argument("--episodes", type=int, default=2, help="episodes per worker and measurement")
    parser.add_argument("--repeats", type=int, default=1)
    args = parser.parse_args()
    result = {"benchmark": "record_speed", "task": args.task, "steps": 450, "repeats": args.repeats}
    for height, width in ((480, 640), (120, 160)):
        for workers in (1, 2):
            runs = [seconds_per_episode(args.task, (height, width), workers, args.episodes * workers)
                    for _ in range(args.repeats)]
            result[f"s_per_episode_{height}x{width}_w{workers}"] = round(statistics.median(r[0] for r in runs), 2)
            result[f"bytes_per_episode_{height}x{width}"] = round(statistics.median(r[1] for r in runs))
    print(json.dumps(result))


if __name__ == "__main__":
    main()

"""Recording speed: seconds per recorded 450-step episode and bytes per episode file.

For each image size (480×640, 120×160) and worker count (1, 2) it records fresh episodes of
each task into a temporary folder with `foam.data.record.record` (rendering, expert, IK,
physics, compression and the atomic write all included). Prints one JSON line per task with
wall and CPU seconds per episode; with several tasks, each line after the first also gives its
times as ratios of the first task's.
    .venv/bin/python benchmarks/record_speed.py [--task open_top_drawer ...] [--episodes 2] [--repeats 1]
    .venv/bin/python benchmarks/record_speed.py --task pick_right_yellow_block transfer_right_yellow_block \
        cover_upper_right_marker_left_red_block
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import tempfile
import time
from pathlib import Path

from foam.data.record import record


def _cpu_seconds() -> float:
    """CPU time of this process (all threads) and of its finished worker processes."""
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + children.ru_utime + children.ru_stime


def seconds_per_episode(task: str, size: tuple[int, int], workers: int, episodes: int) -> tuple[float, float, float]:
    """(wall seconds, CPU seconds, bytes) per episode. CPU seconds do not count time the
    process waited for a core, so they stay comparable between tasks on a busy machine."""
    with tempfile.TemporaryDirectory() as folder:
        started, cpu_started = time.perf_counter(), _cpu_seconds()
        record([task], episodes, folder, image_size=size, workers=workers, progress=False)
        elapsed, cpu = time.perf_counter() - started, _cpu_seconds() - cpu_started
        sizes = [path.stat().st_size for path in Path(folder).glob("*.hdf5")]
    return elapsed / episodes, cpu / episodes, statistics.mean(sizes)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", nargs="+", default=["open_top_drawer"], help="first task is the reference")
    parser.add_argument("--episodes", type=int, default=2, help="episodes per worker and measurement")
    parser.add_argument("--repeats", type=int, default=1)
    args = parser.parse_args()
    reference: dict[str, float] = {}
    for task in args.task:
        result: dict = {"benchmark": "record_speed", "task": task, "steps": 450, "repeats": args.repeats}
        for height, width in ((480, 640), (120, 160)):
            for workers in (1, 2):
                runs = [seconds_per_episode(task, (height, width), workers, args.episodes * workers)
                        for _ in range(args.repeats)]
                key = f"s_per_episode_{height}x{width}_w{workers}"
                result[key] = round(statistics.median(r[0] for r in runs), 2)
                result[f"cpu_{key}"] = round(statistics.median(r[1] for r in runs), 2)
                result[f"bytes_per_episode_{height}x{width}"] = round(statistics.median(r[2] for r in runs))
                if reference:
                    result[f"ratio_{height}x{width}_w{workers}"] = round(result[key] / reference[key], 2)
                    result[f"cpu_ratio_{height}x{width}_w{workers}"] = round(result[f"cpu_{key}"] /
                                                                             reference[f"cpu_{key}"], 2)
        if not reference:
            reference = {k: v for k, v in result.items() if "s_per_episode" in k}
        print(json.dumps(result), flush=True)


if __name__ == "__main__":
    main()

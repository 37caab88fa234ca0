"""`make demo`: the main job on a small embedded default, end to end on a CPU.

1. record success-filtered expert episodes of the three Open Cabinet Drawer tasks at the cpu
   preset's image size,
2. train FoAM (cpu preset) on them,
3. evaluate it closed-loop with oracle goal images and temporal aggregation,
4. print the success table (Table I layout), where the videos are, and the total time.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class DemoConfig:
    """The embedded default; ``quick`` shrinks it to a smoke test of the same path."""

    tasks: tuple[str, ...] = ("open_top_drawer", "open_middle_drawer", "open_bottom_drawer")
    episodes: int = 12
    image_size: tuple[int, int] = (96, 128)
    policy: str = "foam"
    steps: int = 2500
    batch_size: int = 16
    trials: int = 20
    workers: int = 2
    videos: int = 3

    @classmethod
    def quick(cls) -> DemoConfig:
        return cls(tasks=("open_top_drawer",), episodes=2, steps=4, batch_size=4, trials=1, videos=1)


def run_demo(out: Path, quick: bool = False) -> None:
    from foam.data.record import record
    from foam.evaluate import evaluate
    from foam.report import results_markdown
    from foam.train import TrainConfig, train

    config = DemoConfig.quick() if quick else DemoConfig()
    started = time.time()
    out.mkdir(parents=True, exist_ok=True)
    data, run = out / "data", out / "run"

    print(f"[1/3] recording {config.episodes} expert episodes of {len(config.tasks)} tasks "
          f"at {config.image_size[0]}x{config.image_size[1]} into {data}")
    summary = record(list(config.tasks), config.episodes, data, image_size=config.image_size,
                     workers=config.workers)
    print(f"      {summary.written} written, {summary.skipped} already there, {summary.seconds:.0f} s")

    print(f"[2/3] training {config.policy} (cpu preset) for {config.steps} steps into {run}")
    trained = train(TrainConfig(policy=config.policy, data=str(data), out=str(run), preset="cpu",
                                steps=config.steps, batch_size=config.batch_size,
                                resume=(run / "checkpoints").exists()))
    print(f"      final loss {trained.train.get('loss', float('nan')):.4f}, "
          f"{trained.samples_per_s:.0f} samples/s")

    print(f"[3/3] evaluating {config.trials} trials per task (oracle goal images)")
    evaluation = evaluate(run, list(config.tasks), config.trials, out / "eval", workers=config.workers,
                          videos=config.videos)
    print()
    # The tables, without the config block that results.md carries.
    print(results_markdown(evaluation.results).split("## Config")[0].rstrip())
    print(f"results: {evaluation.results_json}")
    for video in evaluation.videos:
        print(f"video: {video}")
    print(f"demo finished in {(time.time() - started) / 60:.1f} min")

"""Training throughput and peak memory of FoAM at the paper and cpu presets, fp32 and bf16.

    .venv/bin/python benchmarks/train_speed.py [--threads 2] [--steps 3] [--warmup 2]
        [--cases paper:no,paper:bf16,cpu:no,cpu:bf16] [--cpu-batch 32] [--loop-steps 40]

Each case runs in a fresh process, since peak RSS (getrusage ru_maxrss) is per process: the
policy, its AdamW (``train.make_optimizer``, stepping in backward where ``train()`` would:
``step_in_backward`` in the output) and accelerate's autocast as ``train()`` sets them up, on
synthetic tensors (the paper preset: batch 2, 480x640, k = 450). samples/s is the batch
over the median of ``--steps`` timed optimizer steps after ``--warmup`` untimed ones.

A last case runs ``train()`` itself at the cpu preset on synthetic episodes (96x128) with 0 and
1 DataLoader workers, and reports the fraction of step time spent waiting for data (the mean
over its log windows after the first, which holds the workers' start). Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CASES = ("paper:no", "paper:bf16", "cpu:no", "cpu:bf16")
PAPER_BATCH = 2
GIB = 2**30


def run_case(preset: str, precision: str, batch_size: int, steps: int, warmup: int,
             in_backward: bool | None = None) -> dict:
    """One case in this process: build, warm up, time ``steps`` optimizer steps.

    ``in_backward``: TrainConfig.step_in_backward (None = train()'s automatic choice)."""
    import torch
    import torch.nn.functional as F
    from accelerate import Accelerator

    from foam.policy.config import PolicyConfig
    from foam.policy.policy import FoamPolicy, NormalizationStats
    from foam.runtime import keep_freed_memory
    from foam.train import TrainConfig, make_optimizer, step_in_backward, wants_step_in_backward

    keep_freed_memory()  # as train() does
    accelerator = Accelerator(mixed_precision=precision, cpu=True)
    config = PolicyConfig.preset("foam", preset)
    features = config.features
    torch.manual_seed(0)
    policy = FoamPolicy(config, NormalizationStats.identity(features), load_backbone_weights=False)
    model, optimizer = accelerator.prepare(policy, make_optimizer(policy))
    run = TrainConfig(policy="foam", data="-", out="-", preset=preset, batch_size=batch_size,
                      mixed_precision=precision, step_in_backward=in_backward)
    fused = wants_step_in_backward(run, policy, processes=1)
    if fused:
        step_in_backward(optimizer.optimizer)
    k = features.chunk_size
    batch = {
        "images": torch.rand(batch_size, len(features.cameras), 3, *features.image_size),
        "qpos": torch.randn(batch_size, features.state_dim),
        "goal_image": torch.rand(batch_size, 3, *features.image_size),
        "instruction_embedding": F.normalize(torch.randn(batch_size, 384), dim=-1),
        "action": torch.randn(batch_size, k, features.action_dim),
        "action_pad": torch.arange(k)[None].expand(batch_size, k) >= k - 10,
        "goal_index": torch.full((batch_size,), k - 11),
    }
    seconds = []
    for step in range(warmup + steps):
        started = time.perf_counter()
        loss, _ = model(batch)
        accelerator.backward(loss)
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        if step >= warmup:
            seconds.append(time.perf_counter() - started)
    step_s = statistics.median(seconds)
    return {
        "preset": preset,
        "mixed_precision": precision,
        "step_in_backward": fused,
        "batch_size": batch_size,
        "image_size": list(features.image_size),
        "chunk_size": k,
        "samples_per_s": round(batch_size / step_s, 3),
        "step_s": round(step_s, 3),
        "step_s_min": round(min(seconds), 3),
        "step_s_all": [round(s, 3) for s in seconds],
        "peak_rss_gib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / GIB, 2),
        **policy.num_parameters(),
    }


def run_loop(steps: int, batch_size: int) -> dict:
    """``train()`` at the cpu preset on synthetic episodes: throughput and data-wait fraction."""
    import numpy as np

    from foam.data.episode import write_episode
    from foam.data.synthetic import synthetic_episode
    from foam.policy.language import InstructionTable
    from foam.train import TrainConfig, read_log, train

    tasks = ("open_top_drawer", "open_middle_drawer")
    rng = np.random.default_rng(0)
    # The language model is not part of the loop; fixed unit vectors stand in for it.
    vectors = rng.normal(size=(len(tasks), 384)).astype(np.float32)
    table = InstructionTable({task: v / np.linalg.norm(v) for task, v in zip(tasks, vectors)})
    results = {}
    with tempfile.TemporaryDirectory() as folder:
        data = Path(folder) / "data"
        for index in range(8):
            task = tasks[index % 2]
            episode = synthetic_episode(rng, length=150, image_size=(96, 128), task=task,
                                        instruction=task, seed=index)
            write_episode(data / f"{task}_ep{index:05d}.hdf5", episode)
        for workers in (0, 1):
            out = Path(folder) / f"run_{workers}"
            config = TrainConfig(policy="foam", data=data, out=out, preset="cpu", steps=steps,
                                 batch_size=batch_size, log_every=max(steps // 4, 1),
                                 save_every=steps, eval_every=0, num_workers=workers)
            result = train(config, instruction_table=table)
            windows = read_log(out / "train_log.jsonl")[1:]
            results[f"workers_{workers}"] = {
                "samples_per_s": round(statistics.mean(w["samples_per_s"] for w in windows), 2),
                "data_time_fraction": round(
                    statistics.mean(w["data_time_fraction"] for w in windows), 4),
                "data_time_fraction_incl_start": round(result.data_time_fraction, 4),
            }
    return {"preset": "cpu", "batch_size": batch_size, "steps": steps, **results}


def _in_subprocess(arguments: list[str], threads: int) -> dict:
    environment = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    command = [sys.executable, __file__, *arguments, "--threads", str(threads)]
    completed = subprocess.run(command, env=environment, capture_output=True, text=True)
    if completed.returncode:
        raise RuntimeError(f"{' '.join(arguments)} failed:\n{completed.stderr[-3000:]}")
    return json.loads(completed.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=3, help="timed steps per case")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--cases", default=",".join(CASES), help="preset:precision[:fused|:plain] (step in backward forced on or off; "
                        "default: as train() chooses), comma-separated")
    parser.add_argument("--cpu-batch", type=int, default=32, help="batch of the cpu-preset cases")
    parser.add_argument("--loop-steps", type=int, default=40, help="0 skips the train() case")
    parser.add_argument("--case", help=argparse.SUPPRESS)  # one case, in a child process
    parser.add_argument("--loop", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()

    if args.case or args.loop:
        import torch

        torch.set_num_threads(args.threads)
        if args.loop:
            print(json.dumps(run_loop(args.loop_steps, args.cpu_batch)))
        else:
            preset, precision, *mode = args.case.split(":")
            in_backward = {"": None, "fused": True, "plain": False}[mode[0] if mode else ""]
            batch = PAPER_BATCH if preset == "paper" else args.cpu_batch
            print(json.dumps(run_case(preset, precision, batch, args.steps, args.warmup,
                                      in_backward)))
        return

    # Other jobs on a shared machine slow every case; the load averages say how much.
    load_before = [round(x, 2) for x in os.getloadavg()]
    shared = ["--steps", str(args.steps), "--warmup", str(args.warmup),
              "--cpu-batch", str(args.cpu_batch), "--loop-steps", str(args.loop_steps)]
    cases = [_in_subprocess(["--case", case, *shared], args.threads)
             for case in args.cases.split(",") if case]
    result = {
        "threads": args.threads,
        "cpu": platform.processor() or platform.machine(),
        "cases": cases,
    }
    if args.loop_steps:
        result["train_loop"] = _in_subprocess(["--loop", *shared], args.threads)
    result["load_average_before_after"] = [load_before, [round(x, 2) for x in os.getloadavg()]]
    print(json.dumps(result))


if __name__ == "__main__":
    main()

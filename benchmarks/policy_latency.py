"""Closed-loop control-step latency: one policy query (batch 1) plus temporal aggregation.

    .venv/bin/python benchmarks/policy_latency.py [--policy foam] [--steps 20] [--threads 2]

For the policy at the ``cpu`` preset and at the ``paper`` preset (480x640, k = 450), in fp32
and under bf16 autocast (weights cast once, as ``foam eval --bf16`` does), times what
``foam eval`` does each control step with query_every = 1:
``predict_chunk`` on one observation with the goal encoded once per rollout
(``encode_goal``, timed apart as ``*_goal_encoding_ms``), then ``TemporalAggregator.add`` and
``.action``. Each figure is the median over ``--steps`` steps after ``--warmup`` steps. The
weights are random (speed does not depend on them). Also reports, per configuration, the
median time spent in each top-level part of the network (observation encoder, goal encoder,
transformer encoder, decoder) for a pass that encodes the goal too, measured with forward
hooks in separate timed passes, so the profile never slows the headline number. Prints one
JSON line.
On a shared machine, run it when nothing else is: two threads stall on a busy core.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import platform
import statistics
import time

import torch

from foam.policy.aggregation import TemporalAggregator
from foam.policy.config import PolicyConfig
from foam.policy.policy import FoamPolicy, NormalizationStats
from foam.runtime import keep_freed_memory

# Targets from the issue: the authors report 552 ms per step for FoAM.
TARGET_MS = {"cpu": 20.0, "paper": 200.0}
PARTS = ("obs_encoder", "goal_encoder", "encoder", "decoder", "gpt")


def build(policy: str, preset: str) -> FoamPolicy:
    config = PolicyConfig.preset(policy, preset)
    stats = NormalizationStats.identity(config.features)
    model = FoamPolicy(config, stats, load_backbone_weights=False)
    return model.eval()


def make_batch(config: PolicyConfig, generator: torch.Generator) -> dict[str, torch.Tensor]:
    f = config.features
    batch = {
        "images": torch.rand(1, len(f.cameras), 3, *f.image_size, generator=generator),
        "qpos": torch.randn(1, f.state_dim, generator=generator),
    }
    if config.goal_image:
        batch["goal_image"] = torch.rand(1, 3, *f.image_size, generator=generator)
    if config.uses_language:
        embedding = torch.randn(1, 384, generator=generator)
        batch["instruction_embedding"] = embedding / embedding.norm()
    return batch


def autocast(bf16: bool):
    return torch.autocast("cpu", dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()


def control_step_ms(
    model: FoamPolicy, bf16: bool, steps: int, warmup: int
) -> tuple[list[float], float]:
    """ms per control step (a new observation each step, the goal encoded once per rollout as
    the evaluator does), and ms of that one goal encoding."""
    f = model.config.features
    aggregator = TemporalAggregator(f.chunk_size, f.action_dim, agg_range=100, agg_lambda=0.01)
    generator = torch.Generator().manual_seed(0)
    episode = make_batch(model.config, generator)
    with torch.inference_mode(), autocast(bf16):
        model.encode_goal(episode)  # warm-up
        start = time.perf_counter()
        goal_tokens = model.encode_goal(episode)
        goal_ms = (time.perf_counter() - start) * 1e3
    times = []
    for t in range(warmup + steps):
        batch = {**make_batch(model.config, generator), **{
            key: episode[key] for key in ("goal_image", "instruction_embedding") if key in episode}}
        start = time.perf_counter()
        with torch.inference_mode(), autocast(bf16):
            chunk = model.predict_chunk(batch, goal_tokens=goal_tokens)[0].numpy()
        aggregator.add(chunk, t)
        aggregator.action(t)
        elapsed = (time.perf_counter() - start) * 1e3
        if t >= warmup:
            times.append(elapsed)
    return times, goal_ms


def part_ms(model: FoamPolicy, bf16: bool, passes: int) -> dict[str, float]:
    """Median ms per pass in each top-level part, from forward pre/post hooks."""
    core = model.core
    spent: dict[str, list[float]] = {}
    started: dict[str, float] = {}
    handles = []
    for name in PARTS:
        module = getattr(core, name, None)
        if module is None:
            continue

        def before(_module, _inputs, name=name):
            started[name] = time.perf_counter()

        def after(_module, _inputs, _output, name=name):
            spent.setdefault(name, []).append((time.perf_counter() - started[name]) * 1e3)

        handles += [module.register_forward_pre_hook(before), module.register_forward_hook(after)]
    generator = torch.Generator().manual_seed(1)
    totals = []
    try:
        for _ in range(passes):
            batch = make_batch(model.config, generator)
            start = time.perf_counter()
            with torch.inference_mode(), autocast(bf16):
                model.predict_chunk(batch)
            totals.append((time.perf_counter() - start) * 1e3)
    finally:
        for handle in handles:
            handle.remove()
    # The obs encoder runs once per pass; with a shared goal encoder it sees both images.
    parts = {name: round(statistics.median(values), 2) for name, values in spent.items()}
    parts["rest"] = round(statistics.median(totals) - sum(parts.values()), 2)
    return parts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="foam")
    parser.add_argument("--presets", default="cpu,paper")
    parser.add_argument("--precisions", default="fp32,bf16")
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--profile-passes", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    keep_freed_memory()  # as foam eval does
    result = {
        "benchmark": "policy_latency", "policy": args.policy, "threads": args.threads,
        "steps": args.steps, "warmup": args.warmup, "torch": torch.__version__,
        "machine": platform.processor() or platform.machine(),
    }
    for preset in args.presets.split(","):
        model = build(args.policy, preset)
        f = model.config.features
        result[f"{preset}_image_size"] = list(f.image_size)
        result[f"{preset}_chunk_size"] = f.chunk_size
        result[f"{preset}_inference_params"] = model.num_parameters()["inference_params"]
        result[f"{preset}_target_ms"] = TARGET_MS.get(preset)
        for precision in args.precisions.split(","):
            bf16 = precision == "bf16"
            # As foam eval --bf16 does; the fp32 model stays as it is for the other precision.
            runner = copy.deepcopy(model).cast_matmul_weights() if bf16 else model
            times, goal_ms = control_step_ms(runner, bf16, args.steps, args.warmup)
            result[f"{preset}_{precision}_ms"] = round(statistics.median(times), 2)
            result[f"{preset}_{precision}_goal_encoding_ms"] = round(goal_ms, 2)
            result[f"{preset}_{precision}_parts_ms"] = part_ms(runner, bf16, args.profile_passes)
    print(json.dumps(result))


if __name__ == "__main__":
    main()

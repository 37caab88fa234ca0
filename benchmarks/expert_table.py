"""Expert table: successes out of N fresh seeds and mean steps to success, per task.

Runs `foam.sim.rollout.expert_report` (the code behind `foam expert`) on every task the
selectors name: one JSON line per task as it finishes, then a markdown table (for
docs/benchmark.md) and the total. Each rollout stops once success has held (successes and
steps to success are those of the full 450-step episode; tracking errors cover the steps run).
    .venv/bin/python benchmarks/expert_table.py transfer_blocks cover_markers --episodes 50 --seed 1000
"""

from __future__ import annotations

import argparse
import json
import time

from foam.sim.registry import select_tasks
from foam.sim.rollout import expert_report


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("select", nargs="+", help="task, scenario or category names, or 'all'")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--workers", type=int, default=1)
    args = parser.parse_args()
    started = time.perf_counter()
    rows = []
    for task in select_tasks(args.select):
        report = expert_report(task.name, args.episodes, args.seed, args.workers, stop_at_success=True)
        rows.append((task, report))
        print(json.dumps(report.summary() | {"max_tracking_error": round(report.max_tracking_error, 4),
                                             "rms_tracking_error": round(report.rms_tracking_error, 4),
                                             "failed_seeds": [f["seed"] for f in report.failures]}), flush=True)
    print(f"\n| task | scenario | successes / {args.episodes} | mean steps to success | rms tracking error (rad) |")
    print("|---|---|--:|--:|--:|")
    for task, report in rows:
        steps = f"{report.mean_steps_to_success:.0f}" if report.mean_steps_to_success is not None else "–"
        print(f"| {task.name} | {task.scenario} | {report.successes} | {steps} | {report.rms_tracking_error:.4f} |")
    total = sum(r.successes for _, r in rows)
    last = args.seed + args.episodes - 1
    print(f"\n{total} / {len(rows) * args.episodes} episodes succeeded on seeds {args.seed}..{last} "
          f"in {time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()

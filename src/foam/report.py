"""Evaluation reporting: success rates with Wilson intervals, results.json, results.md, plots.

Independent of the simulator and the policy: it turns per-episode records into the
``results.json`` object of the interfaces spec, checks such objects, and renders them as the
paper's Table I (one row per policy, one column per task category).

Shape of a results object (``build_results`` produces it, ``validate_results`` checks it)::

    {"tasks": {TASK: {"category", "trials", "successes", "success_rate", "ci95": [lo, hi],
                      "episodes": [{"seed", "success", ...extra per-episode fields}]}},
     "categories": {CATEGORY: SUMMARY},        # only categories that have tasks
     "overall": {"all" | "seen" | "unseen": SUMMARY},   # only groups that have tasks
     "config": {...}}                           # checkpoint, goal provider, aggregation, seeds

    SUMMARY = {"tasks", "trials", "successes", "success_rate", "ci95": [lo, hi]}

A summary's ``success_rate`` is the mean over its tasks (the paper averages tasks, so a task
with more trials does not weigh more). Its interval is Wilson's at the effective sample size
of that mean (see ``_summarize``); with equal trials per task it is the Wilson interval of the
pooled counts.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path, PurePath
from typing import Any

import numpy as np

from foam.files import temp_path_beside

__all__ = [
    "CATEGORIES",
    "SEEN_CATEGORIES",
    "build_results",
    "category_table",
    "plot_category_bars",
    "results_from_tasks",
    "results_markdown",
    "run_label",
    "validate_results",
    "wilson_interval",
    "write_results",
]

# Table I's column order; "unseen" comes last, after the seen average.
CATEGORIES: tuple[str, ...] = ("dual_arm", "block", "cabinet", "locker", "others", "unseen")
SEEN_CATEGORIES: tuple[str, ...] = CATEGORIES[:-1]
_GROUPS: dict[str, tuple[str, ...]] = {
    "all": CATEGORIES,
    "seen": SEEN_CATEGORIES,
    "unseen": ("unseen",),
}
_TASK_FIELDS = ("category", "trials", "successes", "success_rate", "ci95", "episodes")
_SUMMARY_FIELDS = ("tasks", "trials", "successes", "success_rate", "ci95")
# Values recomputed from the same formulas agree to rounding; JSON keeps floats exactly.
_TOLERANCE = 1e-9
_MISSING = "—"


def wilson_interval(successes: int, trials: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (95% for z = 1.96).

    Unlike the normal approximation it stays inside [0, 1] and is not degenerate at 0/n or
    n/n, which matter here: many tasks sit at 0% or 100% with 10–50 trials.
    """
    if trials < 1:
        raise ValueError(f"trials must be >= 1, got {trials}")
    if not 0 <= successes <= trials:
        raise ValueError(f"successes must be in [0, trials={trials}], got {successes}")
    return _wilson(successes / trials, trials, z)


def _wilson(p: float, n: float, z: float = 1.96) -> tuple[float, float]:
    """Wilson interval for an observed proportion p at (possibly fractional) sample size n."""
    z2n = z * z / n
    center = (p + z2n / 2) / (1 + z2n)
    half = z * math.sqrt(p * (1 - p) / n + z2n / (4 * n)) / (1 + z2n)
    # At p = 0 or 1 the bound is exactly 0 or 1; the subtraction would leave rounding residue.
    low = 0.0 if p == 0 else max(0.0, center - half)
    high = 1.0 if p == 1 else min(1.0, center + half)
    return low, high


def _summarize(task_entries: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Mean success over tasks, with a Wilson interval at the mean's effective sample size.

    Var(mean of K task rates) = p(1-p) * sum(1/n_j) / K^2 for a common p, i.e. that of one
    proportion over n_eff = K^2 / sum(1/n_j) trials; with equal n_j, n_eff is the pooled count.
    """
    rates = [entry["success_rate"] for entry in task_entries]
    mean = sum(rates) / len(rates)
    n_eff = len(rates) ** 2 / sum(1 / entry["trials"] for entry in task_entries)
    return {
        "tasks": len(task_entries),
        "trials": sum(entry["trials"] for entry in task_entries),
        "successes": sum(entry["successes"] for entry in task_entries),
        "success_rate": mean,
        "ci95": list(_wilson(mean, n_eff)),
    }


def _plain(value: Any) -> Any:
    """Turn numpy values, tuples and paths into the JSON types they stand for."""
    if isinstance(value, Mapping):
        return {str(key): _plain(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(item) for item in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, PurePath):
        return str(value)
    return value


def _is_int(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _task_order(name: str, category: str) -> tuple[int, str]:
    return CATEGORIES.index(category), name


def build_results(
    episodes: Iterable[Mapping[str, Any]],
    task_categories: Mapping[str, str],
    config: Mapping[str, Any],
) -> dict[str, Any]:
    """Assemble the results.json object from per-episode records.

    Args:
        episodes: one record per rollout with ``task``, ``seed`` (int) and ``success`` (bool);
            any other fields (``reason``, ``steps``, ...) are kept in that episode's entry.
            Order does not matter: episodes are sorted by seed within each task.
        task_categories: task name -> category; may list more tasks than were evaluated
            (e.g. the whole registry), only tasks with episodes appear in the results.
        config: what produced the numbers (checkpoint, goal provider, aggregation settings,
            seeds, command); stored as given, converted to plain JSON types.
    """
    per_task: dict[str, list[dict[str, Any]]] = {}
    for record in episodes:
        record = _plain(record)
        missing = [key for key in ("task", "seed", "success") if key not in record]
        if missing:
            raise ValueError(f"episode record {record!r} lacks {missing}")
        task = record.pop("task")
        if task not in task_categories:
            raise ValueError(f"episode of task {task!r}, which has no category")
        if task_categories[task] not in CATEGORIES:
            raise ValueError(
                f"task {task!r} has category {task_categories[task]!r}, not one of {CATEGORIES}"
            )
        if not _is_int(record["seed"]) or not isinstance(record["success"], bool):
            raise ValueError(f"episode of {task!r} needs an int seed and a bool success: {record}")
        # seed and success first so the JSON reads the same for every episode.
        per_task.setdefault(task, []).append(
            {"seed": record.pop("seed"), "success": record.pop("success"), **record}
        )

    tasks: dict[str, dict[str, Any]] = {}
    for name in sorted(per_task, key=lambda task: _task_order(task, task_categories[task])):
        category = task_categories[name]
        runs = sorted(per_task[name], key=lambda episode: episode["seed"])
        seeds = [episode["seed"] for episode in runs]
        if len(set(seeds)) != len(seeds):
            raise ValueError(f"task {name!r} has repeated seeds: {seeds}")
        successes = sum(episode["success"] for episode in runs)
        tasks[name] = {
            "category": category,
            "trials": len(runs),
            "successes": successes,
            "success_rate": successes / len(runs),
            "ci95": list(wilson_interval(successes, len(runs))),
            "episodes": runs,
        }
    return results_from_tasks(tasks, config)


def results_from_tasks(tasks: Mapping[str, Mapping[str, Any]], config: Mapping[str, Any]) -> dict[str, Any]:
    """The results object of per-task entries (as in a results.json's ``tasks``): its category
    and overall summaries computed from them, ``config`` stored as plain JSON."""
    tasks = dict(tasks)
    return {
        "tasks": tasks,
        "categories": _group_summaries(tasks, {c: (c,) for c in CATEGORIES}),
        "overall": _group_summaries(tasks, _GROUPS),
        "config": _plain(config),
    }


def _group_summaries(
    tasks: Mapping[str, Mapping[str, Any]], groups: Mapping[str, tuple[str, ...]]
) -> dict[str, dict[str, Any]]:
    """Summary per group of categories, for the groups that have at least one task."""
    summaries = {}
    for group, categories in groups.items():
        members = [entry for entry in tasks.values() if entry["category"] in categories]
        if members:
            summaries[group] = _summarize(members)
    return summaries


def validate_results(obj: Any) -> list[str]:
    """Problems that make ``obj`` not a well-formed, self-consistent results object.

    Checks the shape and types, that counts, rates and intervals agree with the episodes,
    and that category and overall summaries agree with the tasks. Returns [] when all is well;
    never raises.
    """
    if not isinstance(obj, Mapping):
        return [f"results must be an object, got {type(obj).__name__}"]
    problems = [f"missing top-level field {key!r}"
                for key in ("tasks", "categories", "overall", "config") if key not in obj]
    if "config" in obj and not isinstance(obj["config"], Mapping):
        problems.append("config must be an object")
    try:
        json.dumps(obj, allow_nan=False)
    except (TypeError, ValueError) as error:
        problems.append(f"not JSON-serialisable: {error}")

    if "tasks" not in obj:
        return problems
    tasks = obj["tasks"]
    if not isinstance(tasks, Mapping) or not tasks:
        return [*problems, "tasks must be a non-empty object"]
    good_tasks = {}
    for name, entry in tasks.items():
        task_problems = _task_problems(entry)
        problems += [f"tasks.{name}: {problem}" for problem in task_problems]
        if not task_problems:
            good_tasks[name] = entry
    if len(good_tasks) < len(tasks):
        # Summaries cannot be checked against tasks that are themselves broken.
        return problems

    for section, groups in (("categories", {c: (c,) for c in CATEGORIES}), ("overall", _GROUPS)):
        if isinstance(obj.get(section), Mapping):
            problems += _summary_problems(section, obj[section], _group_summaries(tasks, groups))
        elif section in obj:
            problems.append(f"{section} must be an object")
    return problems


def _task_problems(entry: Any) -> list[str]:
    if not isinstance(entry, Mapping):
        return ["must be an object"]
    missing = [key for key in _TASK_FIELDS if key not in entry]
    if missing:
        return [f"missing field {key!r}" for key in missing]
    problems = []
    if entry["category"] not in CATEGORIES:
        problems.append(f"category {entry['category']!r} is not one of {CATEGORIES}")
    trials, successes, episodes = entry["trials"], entry["successes"], entry["episodes"]
    if not _is_int(trials) or trials < 1:
        problems.append(f"trials must be an int >= 1, got {trials!r}")
    if not _is_int(successes):
        problems.append(f"successes must be an int, got {successes!r}")
    if not _is_number(entry["success_rate"]):
        problems.append(f"success_rate must be a number, got {entry['success_rate']!r}")
    if not _is_interval(entry["ci95"]):
        problems.append(f"ci95 must be [low, high] within [0, 1], got {entry['ci95']!r}")
    if not isinstance(episodes, list):
        problems.append("episodes must be a list")
    else:
        for index, episode in enumerate(episodes):
            if not isinstance(episode, Mapping) or not {"seed", "success"} <= episode.keys():
                problems.append(f"episodes[{index}] must be an object with seed and success")
            elif not _is_int(episode["seed"]) or not isinstance(episode["success"], bool):
                problems.append(f"episodes[{index}] needs an int seed and a bool success")
    if problems:
        return problems

    seeds = [episode["seed"] for episode in episodes]
    if len(set(seeds)) != len(seeds):
        problems.append(f"repeated seeds {seeds}")
    if len(episodes) != trials:
        problems.append(f"trials is {trials} but there are {len(episodes)} episodes")
    counted = sum(episode["success"] for episode in episodes)
    if successes != counted:
        problems.append(f"successes is {successes} but {counted} episodes succeeded")
    if problems:
        return problems
    if abs(entry["success_rate"] - successes / trials) > _TOLERANCE:
        problems.append(f"success_rate {entry['success_rate']} != {successes}/{trials}")
    expected = wilson_interval(successes, trials)
    if any(abs(a - b) > _TOLERANCE for a, b in zip(entry["ci95"], expected)):
        problems.append(f"ci95 {entry['ci95']} is not the Wilson interval {list(expected)}")
    return problems


def _is_interval(value: Any) -> bool:
    return (
        isinstance(value, list)
        and len(value) == 2
        and all(_is_number(bound) for bound in value)
        and 0 <= value[0] <= value[1] <= 1
    )


def _summary_problems(
    section: str, given: Mapping[str, Any], expected: Mapping[str, Mapping[str, Any]]
) -> list[str]:
    problems = [f"{section}.{key}: no tasks of this group" for key in given if key not in expected]
    for key, want in expected.items():
        have = given.get(key)
        if not isinstance(have, Mapping):
            problems.append(f"{section}.{key}: missing")
            continue
        for field in _SUMMARY_FIELDS:
            if field not in have:
                problems.append(f"{section}.{key}: missing field {field!r}")
            elif not _close(have[field], want[field]):
                problems.append(
                    f"{section}.{key}.{field} is {have[field]!r}, the tasks give {want[field]!r}"
                )
    return problems


def _close(have: Any, want: Any) -> bool:
    if isinstance(want, list):
        return (
            isinstance(have, list)
            and len(have) == len(want)
            and all(_close(a, b) for a, b in zip(have, want))
        )
    if isinstance(want, int):
        return _is_int(have) and have == want
    return _is_number(have) and abs(have - want) <= _TOLERANCE


def _cell(summary: Mapping[str, Any] | None) -> str:
    if summary is None:
        return _MISSING
    low, high = summary["ci95"]
    return f"{100 * summary['success_rate']:.1f}% [{100 * low:.1f}–{100 * high:.1f}]"


def category_table(rows: Mapping[str, Mapping[str, Any]]) -> str:
    """Table I layout: one row per label (policy or checkpoint) -> results object.

    Columns: the seen categories, "seen avg" (mean over seen tasks), then unseen. A cell is
    "rate [95% interval]"; "—" where the results have no task of that column.
    """
    header = ["policy", *SEEN_CATEGORIES, "seen avg", "unseen"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for label, results in rows.items():
        categories, overall = results["categories"], results["overall"]
        cells = [_cell(categories.get(category)) for category in SEEN_CATEGORIES]
        cells += [_cell(overall.get("seen")), _cell(categories.get("unseen"))]
        lines.append("| " + " | ".join([label, *cells]) + " |")
    return "\n".join(lines) + "\n"


def run_label(config: Mapping[str, Any]) -> str:
    """What a reader calls the evaluated policy: ``"foam @ 2500"`` from the config's ``policy``
    and ``step``; the policy alone without a step, the checkpoint without a policy."""
    policy, step = config.get("policy"), config.get("step")
    if policy is None:
        return str(config.get("checkpoint", "policy"))
    return f"{policy} @ {step}" if step is not None else str(policy)


def results_markdown(results: Mapping[str, Any], label: str | None = None) -> str:
    """results.md: the Table I row, then one row per task, then the config.

    ``label`` names the row; by default :func:`run_label` of the config (the checkpoint's
    path stays in the config block).
    """
    config = results["config"]
    label = label if label is not None else run_label(config)
    counts = ", ".join(
        f"{category} {summary['tasks']}" for category, summary in results["categories"].items()
    )
    lines = [
        "# Evaluation results",
        "",
        "Success rate, mean over the tasks of each category, with its 95% Wilson interval.",
        f"Tasks evaluated: {counts}.",
        "",
        category_table({label: results}),
        "## Per task",
        "",
        "| task | category | success | 95% CI | successes / trials |",
        "|---|---|---|---|---|",
    ]
    for name, entry in results["tasks"].items():
        low, high = entry["ci95"]
        lines.append(
            f"| {name} | {entry['category']} | {100 * entry['success_rate']:.1f}% "
            f"| [{100 * low:.1f}–{100 * high:.1f}] | {entry['successes']} / {entry['trials']} |"
        )
    lines += ["", "## Config", "", "```json", json.dumps(config, indent=2), "```", ""]
    return "\n".join(lines)


def plot_category_bars(results: Mapping[str, Any], path: str | os.PathLike[str]) -> Path:
    """PNG bar chart of success per category (and the seen average), Wilson error bars."""
    # Imported here: matplotlib is slow to import and only plotting needs it. The Agg canvas
    # is used directly, so no pyplot state and no GUI backend is ever involved.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    bars = [(c, results["categories"][c]) for c in SEEN_CATEGORIES if c in results["categories"]]
    if "seen" in results["overall"]:
        bars.append(("seen avg", results["overall"]["seen"]))
    if "unseen" in results["categories"]:
        bars.append(("unseen", results["categories"]["unseen"]))
    if not bars:
        raise ValueError("results have no categories to plot")

    labels = [label for label, _ in bars]
    rates = [100 * summary["success_rate"] for _, summary in bars]
    errors = [
        [rate - 100 * summary["ci95"][0] for rate, (_, summary) in zip(rates, bars)],
        [100 * summary["ci95"][1] - rate for rate, (_, summary) in zip(rates, bars)],
    ]
    colours = ["tab:grey" if label == "seen avg" else "tab:blue" for label in labels]

    figure = Figure(figsize=(1.1 * len(bars) + 2, 3.6), layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots()
    axes.bar(labels, rates, yerr=errors, capsize=4, color=colours)
    axes.set_ylim(0, 118)  # headroom for the labels above a 100% interval
    axes.set_yticks(range(0, 101, 20))
    axes.set_ylabel("success rate (%)")
    axes.set_title(f"{run_label(results['config'])}: success, 95% Wilson CI")
    for index, (rate, (_, summary)) in enumerate(zip(rates, bars)):
        # Above the interval's upper end, so the error bar never crosses the text.
        axes.annotate(f"{rate:.1f}%\n{summary['tasks']} task(s)",
                      (index, 100 * summary["ci95"][1]),
                      xytext=(0, 3), textcoords="offset points", ha="center", fontsize=8)

    path = Path(path)
    _atomic_write(path, lambda tmp: figure.savefig(tmp, format="png", dpi=120))
    return path


def write_results(
    results: Mapping[str, Any], out_dir: str | os.PathLike[str], stem: str = "results"
) -> tuple[Path, Path]:
    """Validate, then write ``<stem>.json`` and ``<stem>.md`` atomically; return their paths.

    ``stem`` keeps runs apart that share a folder (e.g. ``results_snatch`` for a disturbed run).
    """
    problems = validate_results(results)
    if problems:
        raise ValueError("invalid results:\n  " + "\n  ".join(problems))
    if not stem or PurePath(stem).name != stem:
        raise ValueError(f"stem {stem!r} must be a plain file name without a folder")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    json_path, md_path = out_dir / f"{stem}.json", out_dir / f"{stem}.md"
    text = json.dumps(results, indent=2, allow_nan=False) + "\n"
    _atomic_write(json_path, lambda tmp: tmp.write_text(text, encoding="utf-8"))
    markdown = results_markdown(results)
    _atomic_write(md_path, lambda tmp: tmp.write_text(markdown, encoding="utf-8"))
    return json_path, md_path


def _atomic_write(path: Path, write: Callable[[Path], object]) -> None:
    """Let ``write`` fill a temporary file beside ``path``, then rename it into place, so a
    crash never leaves a truncated file under the final name."""
    tmp = temp_path_beside(path)
    try:
        write(tmp)
        with open(tmp, "rb+") as handle:
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise

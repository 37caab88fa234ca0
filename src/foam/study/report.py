"""The study report, rebuilt from a study folder alone: report.json, report.md, report.png.

Reads ``DIR/study.toml``, each policy's ``DIR/results/<name>/results.json`` (``foam eval``'s
file) and ``training.json``, and ``DIR/timings.json`` when there. Policies without results
are listed as not evaluated; everything else is computed from the per-episode records, so the
committed small files are enough to rebuild it.

Everything but the ``timings`` entry (and the markdown's wall-time section) depends only on
the results, so an interrupted and resumed study gives the same report as an uninterrupted one.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from foam.errors import InputFileError, reading
from foam.report import CATEGORIES, SEEN_CATEGORIES, _atomic_write, category_table, validate_results
from foam.study.config import PolicySpec, Study
from foam.study.paired import TEST_NAME, TEST_WHY, paired_counts, pooled

__all__ = ["REPORT_JSON", "REPORT_MD", "REPORT_PNG", "Report", "build_report", "write_report"]

REPORT_JSON, REPORT_MD, REPORT_PNG = "report.json", "report.md", "report.png"
STUDY_FILE = "study.toml"
RESULTS_DIR = "results"
RESULTS_FILE = "results.json"
TRAINING_FILE = "training.json"
SELECTION_FILE = "selection.json"
TIMINGS_FILE = "timings.json"
ALPHA = 0.05
_GROUPS = {"all": CATEGORIES, "seen": SEEN_CATEGORIES, "unseen": ("unseen",)}
_RESULTS_FIX = "re-run `foam study run` for that policy, or restore the file from where it was committed"

# The paper's claims (Table I and its text), each as (claim, policy A, policy B, group): A
# beats B on that group. Policies are matched by kind, so a study may label them freely.
CLAIMS: tuple[tuple[str, str, str, str], ...] = (
    ("1. multi-modal goals beat instruction-only", "foam", "mt_act", "seen"),
    ("1. multi-modal goals beat goal-image-only", "foam", "gimg_act", "seen"),
    ("2. on unseen tasks goal-image policies beat instruction-only", "gimg_act", "mt_act", "unseen"),
    ("2. on unseen tasks FoAM beats instruction-only", "foam", "mt_act", "unseen"),
    ("3. foresight augmentation helps", "foam", "foam_no_fa", "seen"),
    ("4. FoAM beats BAKU", "foam", "baku", "seen"),
)


@dataclass
class Report:
    """What ``write_report`` wrote: the report object and its three files."""

    report: dict[str, Any]
    json: Path
    markdown: Path
    plot: Path | None

    def summary(self) -> str:
        evaluated = [name for name, entry in self.report["policies"].items() if entry["evaluated"]]
        lines = [f"report of {len(evaluated)} of {len(self.report['policies'])} policies "
                 f"({', '.join(evaluated) or 'none yet'})"]
        lines += [f"wrote {path}" for path in (self.json, self.markdown, self.plot) if path]
        return "\n".join(lines)


def _read_json(path: Path) -> Any:
    with reading(path, _RESULTS_FIX):
        return json.loads(path.read_text(encoding="utf-8"))


def load_results(out: Path, name: str) -> dict[str, Any] | None:
    """A policy's results.json, None when it has not been evaluated; checked for consistency."""
    path = out / RESULTS_DIR / name / RESULTS_FILE
    if not path.is_file():
        return None
    results = _read_json(path)
    problems = validate_results(results)
    if problems:
        raise InputFileError(path, f"is not a consistent results file ({problems[0]})", _RESULTS_FIX)
    return results


def _task_table(results: Mapping[str, Any]) -> dict[str, Any]:
    return {name: {key: entry[key] for key in ("category", "trials", "successes", "success_rate", "ci95")}
            for name, entry in results["tasks"].items()}


def _comparison(first: Mapping[str, Any], second: Mapping[str, Any]) -> dict[str, Any]:
    """Per-task and pooled paired counts of ``first`` (reference) against ``second``."""
    tasks = {}
    for name, entry in first["tasks"].items():
        if name in second["tasks"]:
            tasks[name] = {"category": entry["category"],
                           **paired_counts(entry["episodes"], second["tasks"][name]["episodes"])}
    groups = {}
    for group, categories in _GROUPS.items():
        members = [entry for entry in tasks.values() if entry["category"] in categories]
        if members:
            groups[group] = pooled(members)
    return {"tasks": tasks, "pooled": groups}


def _verdict(entry: Mapping[str, Any] | None) -> str:
    if entry is None or not entry["pairs"]:
        return "not measured"
    if entry["p_value"] < ALPHA:
        return "holds" if entry["difference"] > 0 else "fails: the opposite is significant"
    return "cannot be told apart at this scale"


def build_report(out: str | Path, study: Study, timings: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The report object of study folder ``out`` (see the module docstring)."""
    out = Path(out)
    results = {spec.name: load_results(out, spec.name) for spec in study.policies}
    policies: dict[str, Any] = {}
    for spec in study.policies:
        entry = policy_entry(spec, results[spec.name])
        entry["training"] = reported_training(out, spec.name)
        selection = out / RESULTS_DIR / spec.name / SELECTION_FILE
        if selection.is_file():
            chosen = _read_json(selection)
            entry["selection"] = {key: chosen.get(key) for key in ("chosen", "seed", "trials", "tasks")}
            entry["selection"]["candidates"] = [{k: c[k] for k in ("step", "successes", "rollouts")}
                                                for c in chosen.get("candidates", [])]
        policies[spec.name] = entry
    return report_object(study, policies, results, timings)


def policy_entry(spec: PolicySpec, results: Mapping[str, Any] | None) -> dict[str, Any]:
    """A policy's entry in the report: what it is and, once evaluated, its tables."""
    entry: dict[str, Any] = {"policy": spec.policy, "preset": spec.preset, "set": spec.overrides,
                             "evaluated": results is not None}
    if results is not None:
        entry.update(step=results["config"].get("step"), categories=results["categories"],
                     overall=results["overall"], tasks=_task_table(results))
    return entry


def report_object(study: Study, policies: Mapping[str, Any], results: Mapping[str, Mapping[str, Any] | None],
                  timings: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The report of ``study`` from its policies' entries and ``results`` (policy name ->
    results, None when not evaluated): the reference's paired comparisons and the claims."""
    reference = results[study.reference]
    comparisons = {}
    if reference is not None:
        for spec in study.policies:
            if spec.name != study.reference and results[spec.name] is not None:
                comparisons[spec.name] = _comparison(reference, results[spec.name])

    by_kind = {spec.policy: spec.name for spec in reversed(study.policies)}  # first of each kind
    claims = []
    for claim, first, second, group in CLAIMS:
        a, b = by_kind.get(first), by_kind.get(second)
        pooled_entry = None
        if a and b and results[a] is not None and results[b] is not None:
            pooled_entry = _comparison(results[a], results[b])["pooled"].get(group)
        claims.append({"claim": claim, "first": a or first, "second": b or second, "group": group,
                       "comparison": pooled_entry, "verdict": _verdict(pooled_entry)})

    return {
        "study": study.to_dict(),
        "budget": {"steps": study.train.steps, "batch_size": study.train.batch_size,
                   "samples": study.train.steps * study.train.batch_size},
        "policies": dict(policies),
        "not_evaluated": [name for name, r in results.items() if r is None],
        "paired": {"reference": study.reference, "test": TEST_NAME, "why": TEST_WHY, "alpha": ALPHA,
                   "baselines": comparisons},
        "claims": claims,
        "timings": dict(timings or {}),
    }


def reported_training(out: Path, name: str) -> dict[str, Any] | None:
    """What the report shows of policy ``name``'s training in study folder ``out``; None untrained."""
    path = out / RESULTS_DIR / name / TRAINING_FILE
    if not path.is_file():
        return None
    training = _read_json(path)
    return {key: training.get(key) for key in ("steps", "batch_size", "final", "val", "last_tenth_change")}


# --- rendering --------------------------------------------------------------------------------

def _pct(value: float | None) -> str:
    return "—" if value is None else f"{100 * value:.1f}%"


def _number(value: float | None) -> str:
    return "—" if value is None else f"{value:.4f}"


def _p(value: float) -> str:
    return f"{value:.3g}" if value >= 1e-3 else f"{value:.1e}"


def report_markdown(report: Mapping[str, Any]) -> str:
    study, budget = report["study"], report["budget"]
    data, evaluation = study["data"], study["eval"]
    ref = report["paired"]["reference"]
    evaluated = {name: entry for name, entry in report["policies"].items() if entry["evaluated"]}
    sources = report.get("sources")  # a combined report (foam.study.combine)
    lines = [
        f"# Study {study['name']}",
        "",
        f"Every policy: {budget['steps']} steps × batch {budget['batch_size']} = {budget['samples']} samples, "
        f"on {data['episodes']} expert episodes per task of {', '.join(data['tasks'])} recorded at "
        f"{data['size'][0]}×{data['size'][1]}; evaluated on {', '.join(evaluation['tasks'])}, "
        f"{evaluation['trials']} trials per task from the same initial states (goal {evaluation['goal']}, "
        f"seed {evaluation['seed']})." + ("" if sources else " The study file is `study.toml` in this folder."),
        "",
    ]
    if sources:
        lines += ["Combined from study folders that differ only in their tasks. Each row joins one run "
                  "per folder, each trained on that folder's tasks only: specialists per group of "
                  "scenarios, not one policy trained on every task.", ""]
        lines += [f"- `{s['folder']}`: study {s['study']}, tasks {', '.join(s['tasks'])}; evaluated "
                  f"{', '.join(s['evaluated']) or 'none'}" for s in sources]
        lines.append("")
    lines += [
        "## Table I: success by category",
        "",
        "Mean over the tasks of each column, with its 95% Wilson interval.",
        "",
    ]
    lines.append(category_table(evaluated).rstrip() if evaluated else "No policy evaluated yet.")
    if report.get("not_evaluated_in"):
        lines += ["", "Not in the table (not evaluated in every folder): " + "; ".join(
            f"{name} (not in {', '.join(f'`{f}`' for f in folders)})"
            for name, folders in report["not_evaluated_in"].items()) + "."]
    elif report["not_evaluated"]:
        lines += ["", f"Not evaluated yet: {', '.join(report['not_evaluated'])}."]

    tasks: dict[str, str] = {}
    for entry in evaluated.values():
        for name, task in entry["tasks"].items():
            tasks[name] = task["category"]
    if tasks:
        order = sorted(tasks, key=lambda t: (CATEGORIES.index(tasks[t]), t))
        lines += ["", "## Per task", "", "Successes / trials, rate [95% Wilson interval].", "",
                  "| task | category | " + " | ".join(evaluated) + " |",
                  "|---|---|" + "---|" * len(evaluated)]
        for name in order:
            cells = []
            for entry in evaluated.values():
                task = entry["tasks"].get(name)
                cells.append("—" if task is None else
                             f"{task['successes']}/{task['trials']} {_pct(task['success_rate'])} "
                             f"[{100 * task['ci95'][0]:.0f}–{100 * task['ci95'][1]:.0f}]")
            lines.append(f"| {name} | {tasks[name]} | " + " | ".join(cells) + " |")

    baselines = report["paired"]["baselines"]
    lines += ["", f"## Paired comparison: {ref} against each baseline", "",
              f"Test: {report['paired']['test']}. Why: {report['paired']['why']}. "
              f"Difference = {ref}'s success rate minus the baseline's over the same pairs; "
              f"'{ref} only' / 'baseline only' are the discordant pairs; p-values are not "
              "corrected for the number of comparisons.", ""]
    if not baselines:
        lines.append(f"Needs {ref} and at least one baseline evaluated.")
    else:
        header = (f"| baseline | {{}} | pairs | {ref} | baseline | difference | {ref} only | "
                  "baseline only | p |")
        lines += [header.format("group"), "|---|---|---|---|---|---|---|---|---|"]
        for name, comparison in baselines.items():
            for group, entry in comparison["pooled"].items():
                lines.append(_pair_row(name, f"pooled {group}", entry))
        lines += ["", "Per task:", "", header.format("task"), "|---|---|---|---|---|---|---|---|---|"]
        for name, comparison in baselines.items():
            for task, entry in comparison["tasks"].items():
                lines.append(_pair_row(name, task, entry))

    lines += ["", "## The paper's claims", "",
              f"Each as a paired comparison on the pooled group; 'holds' needs p < {report['paired']['alpha']} "
              "in the claimed direction.", "",
              "| claim | comparison | group | difference | p | verdict |", "|---|---|---|---|---|---|"]
    for claim in report["claims"]:
        entry = claim["comparison"]
        diff = "—" if entry is None else _pct(entry["difference"])
        p = "—" if entry is None else _p(entry["p_value"])
        lines.append(f"| {claim['claim']} | {claim['first']} vs {claim['second']} | {claim['group']} | "
                     f"{diff} | {p} | {claim['verdict']} |")

    selected = {name: e["selection"] for name, e in report["policies"].items() if e.get("selection")}
    if selected:
        lines += ["", "## Checkpoint selection", "",
                  "Each kept checkpoint's successes on validation rollouts (seeds the tables above "
                  "never use); the one with the most (ties: the later step) is the one evaluated.", "",
                  "| policy | validation rollouts | successes by step | evaluated step |", "|---|---|---|---|"]
        for name, chosen in selected.items():
            steps = ", ".join(f"{c['step']}: {c['successes']}/{c['rollouts']}" for c in chosen["candidates"])
            lines.append(f"| {name} | {chosen['trials']} per task of {len(chosen['tasks'] or ())} tasks, "
                         f"seed {chosen['seed']} | {steps} | {chosen['chosen']} |")

    # A combined report's rows each have one training per source folder.
    by_folder = "training_by_source" in report
    trained = report["training_by_source"] if by_folder else {
        name: [e["training"]] for name, e in report["policies"].items() if e["training"]}
    trained = {name: runs for name, runs in trained.items() if runs}
    if trained:
        lines += ["", "## Training", "",
                  "Loss change over the last tenth of the logged steps (against the tenth before): "
                  "near 0 means the curve has flattened.", "",
                  "| policy | " + "folder | " * by_folder + "steps × batch | final loss | last val loss | "
                  "change over the last tenth |", "|---|" + "---|" * by_folder + "---|---|---|---|"]
        for name, runs in trained.items():
            for t in runs:
                final, val, change = t["final"] or {}, t["val"] or {}, t.get("last_tenth_change")
                cells = ([f"`{t['folder']}`"] if by_folder else []) + [
                    f"{t['steps']} × {t['batch_size']}", _number(final.get("loss")), _number(val.get("val_loss")),
                    "—" if change is None else f"{100 * change:+.1f}%"]
                lines.append(f"| {name} | " + " | ".join(cells) + " |")

    timings = report.get("timings") or {}
    if timings:
        lines += ["", "## Wall time", "", _timings_text(timings)]
    return "\n".join(lines) + "\n"


def _pair_row(baseline: str, where: str, entry: Mapping[str, Any]) -> str:
    n = entry["pairs"]
    return (f"| {baseline} | {where} | {n} | {entry['reference_successes']}/{n} | "
            f"{entry['baseline_successes']}/{n} | {_pct(entry['difference'])} | {entry['reference_only']} | "
            f"{entry['baseline_only']} | {_p(entry['p_value'])} |")


def _minutes(seconds: float) -> str:
    return f"{seconds / 60:.1f} min"


def _timings_text(timings: Mapping[str, Any]) -> str:
    parts = []
    if "record" in timings:
        parts.append(("record", timings["record"]))
    for stage in ("train", "select", "eval"):
        for name, seconds in timings.get(stage, {}).items():
            parts.append((f"{stage} {name}", seconds))
    text = ("Summed over every run of the study (resumed runs add up): "
            + ", ".join(f"{key} {_minutes(seconds)}" for key, seconds in parts) + ".")
    if timings.get("train_step_s"):
        text += " Median training step: " + ", ".join(
            f"{name} {seconds:.2f} s" for name, seconds in timings["train_step_s"].items()) + "."
    machines = timings.get("machines", {})
    if len(set(machines.values())) > 1:  # wall times from different machines do not compare
        stages: dict[str, list[str]] = {}
        for key, _ in parts:
            stages.setdefault(machines.get(key, "machine not recorded"), []).append(key)
        text += " Machines: " + "; ".join(f"{machine} ({', '.join(keys)})" for machine, keys in stages.items()) + "."
    elif timings.get("machine"):
        text += f" Machine: {timings['machine']}."
    return text


def plot_policies(report: Mapping[str, Any], path: Path) -> Path | None:
    """Grouped bars: one group per category (and seen avg), one bar per policy, Wilson whiskers."""
    evaluated = {name: e for name, e in report["policies"].items() if e["evaluated"]}
    if not evaluated:
        return None
    columns = []
    for category in SEEN_CATEGORIES:
        if any(category in e["categories"] for e in evaluated.values()):
            columns.append((category, lambda e, c=category: e["categories"].get(c)))
    if any("seen" in e["overall"] for e in evaluated.values()):
        columns.append(("seen avg", lambda e: e["overall"].get("seen")))
    if any("unseen" in e["categories"] for e in evaluated.values()):
        columns.append(("unseen", lambda e: e["categories"].get("unseen")))

    width = 0.8 / len(evaluated)
    figure, axes = bar_axes(len(columns))
    for index, (name, entry) in enumerate(evaluated.items()):
        xs, rates, low, high = [], [], [], []
        for column, (_, pick) in enumerate(columns):
            summary = pick(entry)
            if summary is None:
                continue
            rate = 100 * summary["success_rate"]
            xs.append(column - 0.4 + width * (index + 0.5))
            rates.append(rate)
            low.append(rate - 100 * summary["ci95"][0])
            high.append(100 * summary["ci95"][1] - rate)
        axes.bar(xs, rates, width * 0.95, yerr=[low, high], capsize=2, label=name)
    return save_bars(figure, axes, [label for label, _ in columns],
                     f"{report['study']['name']}: success per category, 95% Wilson CI", len(evaluated), path)


def bar_axes(columns: int) -> tuple[Any, Any]:
    """A figure and axes for grouped success bars, ``columns`` groups wide."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(1.6 * columns + 2.5, 3.8), layout="constrained")
    FigureCanvasAgg(figure)
    return figure, figure.subplots()


def save_bars(figure: Any, axes: Any, labels: list[str], title: str, series: int, path: Path) -> Path:
    """Label the grouped bars of :func:`bar_axes` and write them as a PNG atomically."""
    axes.set_xticks(range(len(labels)), labels)
    axes.set_ylim(0, 105)
    axes.set_ylabel("success rate (%)")
    axes.set_title(title)
    # Below the axes: inside, it would cover the whiskers of rates near 100%.
    axes.legend(fontsize=8, ncols=min(series, 5), loc="upper center", bbox_to_anchor=(0.5, -0.1))
    _atomic_write(path, lambda tmp: figure.savefig(tmp, format="png", dpi=120))
    return path


def write_report_files(out: Path, report: Mapping[str, Any], markdown: str,
                       plot: Callable[[Mapping[str, Any], Path], Path | None]) -> tuple[Path, Path, Path | None]:
    """Write ``report`` as out/report.json, ``markdown`` as report.md and ``plot``'s report.png, atomically."""
    text = json.dumps(report, indent=2, allow_nan=False) + "\n"
    json_path, md_path = out / REPORT_JSON, out / REPORT_MD
    _atomic_write(json_path, lambda tmp: tmp.write_text(text, encoding="utf-8"))
    _atomic_write(md_path, lambda tmp: tmp.write_text(markdown, encoding="utf-8"))
    png = plot(report, out / REPORT_PNG)
    if png is None:
        (out / REPORT_PNG).unlink(missing_ok=True)  # a stale plot must not outlive its data
    return json_path, md_path, png


def derived_report_folder(out: str | Path, kind: str) -> Path:
    """``out`` as the folder of a report built from study folders (pooled, combined): never a
    study folder, whose report is its own and would be overwritten."""
    out = Path(out)
    if (out / STUDY_FILE).exists():
        raise ValueError(f"{out} is a study folder (it has {STUDY_FILE}); its report is its own: "
                         f"write the {kind} report into a new folder")
    return out


def write_report(out: str | Path, study: Study, timings: Mapping[str, Any] | None = None) -> Report:
    """Build the report of ``out`` and write report.json, report.md and report.png atomically."""
    out = Path(out)
    report = build_report(out, study, timings)
    return Report(report, *write_report_files(out, report, report_markdown(report), plot_policies))

"""Studies of other tasks, as one Table I: ``foam study combine DIR DIR ... --out OUT``.

A 2-core CPU cannot train one policy on all 86 tasks in a session, so the CPU-scale studies
each take a group of scenarios (``studies/cpu_goal.toml``, ``cpu_objects.toml``,
``cpu_markers_transfer.toml``) with the same recipe, budget, data size and evaluation. This
joins such folders, which must differ only in their tasks, into one report of the study
report's layout: every category and the seen average from all their tasks, the per-task
table, the reference's paired comparisons and the paper's claims pooled over every task's
pairs (each task's pairs come from one folder, so pooling them is as sound as within a study).

What a row is: for each policy, one run per folder, each trained on that folder's tasks only.
That is a table of specialists per group of scenarios, not the paper's one multi-task policy
trained on all 82 seen tasks; the report says so at its top. A policy enters only when every
folder has evaluated it (a row over some groups' tasks would not compare with the others);
the rest are listed as not evaluated, naming the folders that lack them.

Reads only what ``foam study report`` reads (study.toml, results/<policy>/results.json and
training.json), so the committed small files are enough; writes OUT/report.json, report.md and
report.png.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from foam.errors import InputFileError
from foam.report import _plain, results_from_tasks
from foam.study.config import PolicySpec, Study
from foam.study.folder import study_in
from foam.study.report import RESULTS_DIR, RESULTS_FILE, STUDY_FILE, Report, load_results, plot_policies, \
    derived_report_folder, policy_entry, report_markdown, report_object, reported_training, write_report_files

__all__ = ["combine_report", "write_combined_report"]

_COMBINE_FIX = ("combine only folders of studies that differ in their tasks alone "
                "(e.g. studies/cpu_goal.toml, cpu_objects.toml and cpu_markers_transfer.toml)")
_TASK_KEYS = frozenset({"data.tasks", "eval.tasks", "select.tasks"})


def _studies(dirs: Sequence[Path]) -> list[Study]:
    if len(dirs) < 2:
        raise ValueError(f"got {len(dirs)} study folder(s); combine at least two studies of other tasks")
    studies = [study_in(d) for d in dirs]
    for folder, study in zip(dirs[1:], studies[1:], strict=True):
        changed = study.changed(studies[0], ignore=_TASK_KEYS)
        if changed:
            key, mine, theirs = changed[0]
            raise InputFileError(folder / STUDY_FILE, f"has {key} = {mine!r} where the first has {theirs!r} "
                                 f"({dirs[0] / STUDY_FILE})", _COMBINE_FIX)
        if study.reference != studies[0].reference:
            raise InputFileError(folder / STUDY_FILE, f"compares with {study.reference!r} where the first "
                                 f"compares with {studies[0].reference!r}", _COMBINE_FIX)
    return studies


def _policies(studies: Sequence[Study]) -> tuple[PolicySpec, ...]:
    """Every folder's policies, in the first folder's order, then each later one's new ones."""
    specs: dict[str, PolicySpec] = {}
    for study in studies:
        for spec in study.policies:
            specs.setdefault(spec.name, spec)
    return tuple(specs.values())


def _merged(name: str, parts: Sequence[tuple[Path, Mapping[str, Any]]]) -> dict[str, Any]:
    """One results object of a policy's results from several folders (their tasks disjoint)."""
    tasks: dict[str, Any] = {}
    where: dict[str, Path] = {}
    for folder, results in parts:
        for task, entry in results["tasks"].items():
            if task in tasks:
                raise InputFileError(folder / RESULTS_DIR / name / RESULTS_FILE,
                                     f"evaluates {task}, as {where[task] / RESULTS_DIR / name / RESULTS_FILE} does",
                                     "combine studies of disjoint tasks")
            tasks[task], where[task] = entry, folder
    steps = {results["config"].get("step") for _, results in parts}
    return results_from_tasks(tasks, {"policy": parts[0][1]["config"].get("policy"),
                                      "step": steps.pop() if len(steps) == 1 else None})  # None: they differ


def combine_report(dirs: Sequence[str | Path], labels: Sequence[str] | None = None) -> dict[str, Any]:
    """The combined report object of the study folders ``dirs`` (see the module docstring),
    which it names as ``labels`` (default: as given)."""
    dirs = [Path(d) for d in dirs]
    labels = [str(d) for d in dirs] if labels is None else list(labels)
    studies = _studies(dirs)
    specs = _policies(studies)
    first = studies[0]
    combined = dataclasses.replace(
        first, name=" + ".join(study.name for study in studies), policies=specs,
        data=dataclasses.replace(first.data, tasks=tuple(t for s in studies for t in s.data.tasks)),
        eval=dataclasses.replace(first.eval, tasks=tuple(t for s in studies for t in s.eval.tasks or s.data.tasks)))

    found = {spec.name: [(folder, load_results(folder, spec.name)) for folder in dirs] for spec in specs}
    lacking = {name: [label for label, (_, results) in zip(labels, parts, strict=True) if results is None]
               for name, parts in found.items()}
    results = {name: None if lacking[name] else _merged(name, parts) for name, parts in found.items()}
    policies = {spec.name: policy_entry(spec, results[spec.name]) | {"training": None} for spec in specs}
    report = report_object(combined, policies, results)
    report["sources"] = [
        {"folder": labels[index], "study": study.name, "tasks": list(study.eval.tasks or study.data.tasks),
         "evaluated": [name for name, parts in found.items() if parts[index][1] is not None]}
        for index, study in enumerate(studies)]
    report["not_evaluated_in"] = {name: folders for name, folders in lacking.items() if folders}
    # Each row has one training per folder: their summaries, as each folder's own report shows them.
    report["training_by_source"] = {
        spec.name: [{"folder": label, **summary} for folder, label in zip(dirs, labels, strict=True)
                    if (summary := reported_training(folder, spec.name))]
        for spec in specs}
    return _plain(report)


def write_combined_report(dirs: Sequence[str | Path], out: str | Path, labels: Sequence[str] | None = None) -> Report:
    """Combine the study folders ``dirs`` (named as ``labels``) and write report.json/md/png into
    ``out`` (not one of them)."""
    out = derived_report_folder(out, "combined")
    report = combine_report(dirs, labels)
    out.mkdir(parents=True, exist_ok=True)
    return Report(report, *write_report_files(out, report, report_markdown(report), plot_policies))

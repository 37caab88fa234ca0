"""Several training runs of one study, pooled: ``foam study pool DIR DIR ... --out OUT``.

A study trains each policy once, and one run cannot rank policies whose own runs spread more
than the gaps between them (FoAM's runs of one recipe spread 53-98% on the block tasks,
docs/results.md). The study folders pooled here hold runs of the same study that differ only in
``[train] seed``: the same data, budget, recipe and evaluation initial states. A run's seed also
draws which episodes it holds out for validation, unless ``[train] split_seed`` fixes that split
(runs that set it differently pool too; the report names each run's split). The pooled report
gives each policy's median, minimum and maximum over its runs, and answers each claim twice:
per run (does it hold in every run?) and pooled, an exact McNemar test over the pairs of every
run (policy A's run with seed s against policy B's run with seed s, on the same initial
states), so it weighs every run rather than one run's luck. The pooled test still treats each
rollout pair as independent: it says whether these runs of A beat these runs of B, not whether
another seed would (with two or three runs no test can); the per-run verdicts show whether the
runs agree. Only runs where both policies were evaluated enter a comparison.

Reads only what ``foam study report`` reads (study.toml, results/<policy>/results.json), so the
committed small files are enough; writes OUT/report.json, report.md and report.png.
"""

from __future__ import annotations

import statistics
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from foam.errors import InputFileError
from foam.report import SEEN_CATEGORIES, _plain
from foam.study.config import Study
from foam.study.paired import TEST_NAME, pooled
from foam.study.report import _GROUPS, ALPHA, CLAIMS, STUDY_FILE, Report, _comparison, _p, _pct, _verdict, \
    bar_axes, derived_report_folder, load_results, save_bars, write_report_files

__all__ = ["PooledReport", "pool_report", "write_pooled_report"]

_POOL_FIX = ("pool only folders of one study that differ in [train] seed or split_seed "
             "(e.g. studies/cpu_goal_seed1.toml)")
_SEEDS = frozenset({"train.seed", "train.split_seed"})
_COLUMNS = (*SEEN_CATEGORIES, "seen", "unseen")


class PooledReport(Report):
    """What ``write_pooled_report`` wrote: the pooled report object and its three files."""

    def summary(self) -> str:
        runs = {name: len(entry["runs"]) for name, entry in self.report["policies"].items()}
        lines = ["pooled " + ", ".join(f"{name} ({count} run{'s' * (count != 1)})" for name, count in runs.items())]
        lines += [f"wrote {path}" for path in (self.json, self.markdown, self.plot) if path]
        return "\n".join(lines)


def _studies(dirs: Sequence[Path]) -> list[Study]:
    from foam.study.folder import study_in

    if len(dirs) < 2:
        raise ValueError(f"got {len(dirs)} study folder(s); pool at least two runs of one study")
    studies = [study_in(d) for d in dirs]
    seeds: dict[int, Path] = {}
    for folder, study in zip(dirs, studies, strict=True):
        changed = study.changed(studies[0], ignore=_SEEDS)
        if changed:
            key, mine, theirs = changed[0]
            raise InputFileError(folder / STUDY_FILE, f"has {key} = {mine!r} where the first has {theirs!r} "
                                 f"({dirs[0] / STUDY_FILE})", _POOL_FIX)
        if study.train.seed in seeds:
            raise InputFileError(folder / STUDY_FILE, f"trains with seed {study.train.seed}, as "
                                 f"{seeds[study.train.seed] / STUDY_FILE} does", "give each run its own [train] seed")
        seeds[study.train.seed] = folder
    return studies


def _column(results: Mapping[str, Any], column: str) -> float | None:
    summary = (results["overall"] if column == "seen" else results["categories"]).get(column)
    return None if summary is None else summary["success_rate"]


def pool_report(dirs: Sequence[str | Path], labels: Sequence[str] | None = None) -> dict[str, Any]:
    """The pooled report object of the study folders ``dirs`` (see the module docstring), which
    it names as ``labels`` (default: as given)."""
    dirs = [Path(d) for d in dirs]
    studies = _studies(dirs)
    names: list[str] = []
    kinds: dict[str, str] = {}
    for study in studies:
        for spec in study.policies:
            if spec.name not in names:
                names.append(spec.name)
                kinds[spec.name] = spec.policy
    # results[name][seed]: that policy's results in the run trained with that seed.
    results: dict[str, dict[int, dict[str, Any]]] = {name: {} for name in names}
    for folder, study in zip(dirs, studies, strict=True):
        for spec in study.policies:
            found = load_results(folder, spec.name)
            if found is not None:
                results[spec.name][study.train.seed] = found

    policies = {}
    for name in names:
        runs = results[name]
        columns = {}
        for column in _COLUMNS:
            # Keyed by the seed as text, as JSON keys are: the markdown reads the object or its file.
            rates = {str(seed): _column(r, column) for seed, r in runs.items()}
            rates = {seed: rate for seed, rate in rates.items() if rate is not None}
            if rates:
                values = list(rates.values())
                columns[column] = {"runs": rates, "median": statistics.median(values), "min": min(values),
                                   "max": max(values)}
        policies[name] = {"policy": kinds[name], "runs": sorted(runs), "columns": columns}

    by_kind = {kinds[name]: name for name in reversed(names)}  # first of each kind, as the study report
    claims = []
    for claim, first, second, group in CLAIMS:
        a, b = by_kind.get(first), by_kind.get(second)
        per_run, task_entries = [], []
        for seed in sorted(set(results.get(a, {})) & set(results.get(b, {}))):
            comparison = _comparison(results[a][seed], results[b][seed])
            entry = comparison["pooled"].get(group)
            if entry is None:
                continue
            task_entries += [t for t in comparison["tasks"].values()
                             if t["category"] in _GROUPS[group]]
            per_run.append({"seed": seed, **{k: entry[k] for k in ("pairs", "difference", "reference_only",
                                                                   "baseline_only", "p_value")},
                            "verdict": _verdict(entry)})
        together = pooled(task_entries) if task_entries else None
        if together is not None:
            together.pop("tasks")
            together["runs"] = len(per_run)
        claims.append({"claim": claim, "first": a or first, "second": b or second, "group": group,
                       "pooled": together, "verdict": _verdict(together), "per_run": per_run})

    # Plain JSON types, so that the object and its report.json read the same.
    folders = [str(d) for d in dirs] if labels is None else list(labels)
    return _plain({"folders": folders, "seeds": [s.train.seed for s in studies],
                   "split_seeds": [_split_seed(s) for s in studies],
                   "study": studies[0].to_dict(), "policies": policies,
                   "test": TEST_NAME, "alpha": ALPHA, "claims": claims})


def _split_seed(study: Study) -> int:
    return study.train.seed if study.train.split_seed is None else study.train.split_seed


def pooled_markdown(report: Mapping[str, Any]) -> str:
    study = report["study"]
    lines = [f"# Study {study['name']}: {len(report['folders'])} training runs pooled", "",
             "Runs of one study that differ only in the training seed (same recorded episodes, budget and "
             "evaluation initial states). The train/val split is seeded too: runs with other split "
             "seeds train on partly other episodes.", ""]
    lines += [f"- `{folder}`: training seed {seed}, train/val split of seed {split}"
              for folder, seed, split in zip(report["folders"], report["seeds"], report["split_seeds"], strict=True)]
    shown = [c for c in _COLUMNS if any(c in p["columns"] for p in report["policies"].values())]
    labels = {"seen": "seen avg"}
    lines += ["", "## Success by category over the runs", "",
              "Median over the policy's runs [lowest–highest run]; each run's rate is the mean over the "
              "column's tasks, as in Table I.", "",
              "| policy | runs | " + " | ".join(labels.get(c, c) for c in shown) + " |",
              "|---|---|" + "---|" * len(shown)]
    for name, entry in report["policies"].items():
        cells = []
        for column in shown:
            c = entry["columns"].get(column)
            if c is None:
                cells.append("—")
            elif len(c["runs"]) == 1:
                cells.append(f"{_pct(c['median'])} (one run)")
            else:
                cells.append(f"{_pct(c['median'])} [{_pct(c['min'])}–{_pct(c['max'])}]")
        lines.append(f"| {name} | {len(entry['runs'])} | " + " | ".join(cells) + " |")

    lines += ["", "Each run:", "", "| policy | training seed | " + " | ".join(labels.get(c, c) for c in shown) + " |",
              "|---|---|" + "---|" * len(shown)]
    for name, entry in report["policies"].items():
        for seed in entry["runs"]:
            cells = [_pct(entry["columns"][c]["runs"].get(str(seed))) if c in entry["columns"] else "—"
                     for c in shown]
            lines.append(f"| {name} | {seed} | " + " | ".join(cells) + " |")

    lines += ["", "## The paper's claims over the runs", "",
              f"Pooled: {report['test']} over the pairs of every run in which both policies were evaluated "
              "(run with seed s against run with seed s, same initial states); 'holds' needs "
              f"p < {report['alpha']} in the claimed direction. A–B: discordant pairs (first only, second only). "
              "The pooled test treats each rollout pair as independent: it compares these runs, not the "
              "spread another seed could add; 'each run' shows whether the runs agree.",
              "", "| claim | comparison | group | runs | pooled difference | A–B | p | verdict | each run |",
              "|---|---|---|---|---|---|---|---|---|"]
    for claim in report["claims"]:
        entry = claim["pooled"]
        each = "; ".join(f"seed {r['seed']}: {_pct(r['difference'])}, {r['reference_only']}–{r['baseline_only']}, "
                         f"p = {_p(r['p_value'])}" for r in claim["per_run"]) or "—"
        if entry is None:
            cells = ["0", "—", "—", "—"]
        else:
            cells = [str(entry["runs"]), _pct(entry["difference"]),
                     f"{entry['reference_only']}–{entry['baseline_only']}", _p(entry["p_value"])]
        lines.append(f"| {claim['claim']} | {claim['first']} vs {claim['second']} | {claim['group']} | "
                     + " | ".join(cells) + f" | {claim['verdict']} | {each} |")
    return "\n".join(lines) + "\n"


def plot_pooled(report: Mapping[str, Any], path: Path) -> Path | None:
    """Bars at each policy's median over its runs, one dot per run."""
    policies = {name: e for name, e in report["policies"].items() if e["runs"]}
    columns = [c for c in _COLUMNS if any(c in e["columns"] for e in policies.values())]
    if not policies or not columns:
        return None
    width = 0.8 / len(policies)
    figure, axes = bar_axes(len(columns))
    for index, (name, entry) in enumerate(policies.items()):
        xs, medians = [], []
        for column_index, column in enumerate(columns):
            c = entry["columns"].get(column)
            if c is None:
                continue
            x = column_index - 0.4 + width * (index + 0.5)
            xs.append(x)
            medians.append(100 * c["median"])
            runs = list(c["runs"].values())
            axes.plot([x] * len(runs), [100 * r for r in runs], "k.", markersize=4, zorder=3)
        axes.bar(xs, medians, width * 0.95, label=f"{name} ({len(entry['runs'])} runs)")
    return save_bars(figure, axes, [{"seen": "seen avg"}.get(c, c) for c in columns],
                     f"{report['study']['name']}: median over training runs, dots = each run", len(policies), path)


def write_pooled_report(dirs: Sequence[str | Path], out: str | Path,
                        labels: Sequence[str] | None = None) -> PooledReport:
    """Pool the study folders ``dirs`` (named as ``labels``) and write report.json/md/png into
    ``out`` (not one of them)."""
    out = derived_report_folder(out, "pooled")
    report = pool_report(dirs, labels)
    out.mkdir(parents=True, exist_ok=True)
    return PooledReport(report, *write_report_files(out, report, pooled_markdown(report), plot_pooled))

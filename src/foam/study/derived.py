"""Report folders built from study folders (``foam study pool``, ``foam study combine``): which
folders a report.json was built from, where they are now, rebuilding it, and whether it is up to
date with them. Such a folder has no study.toml; its report.json names its sources."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from foam.errors import InputFileError
from foam.study.folder import StudyError, read_json
from foam.study.report import REPORT_JSON, STUDY_FILE, Report

__all__ = ["DerivedReport", "derived_report", "derived_status", "format_derived_status", "rebuild_derived"]


@dataclass(frozen=True)
class DerivedReport:
    """A pooled or combined report folder: ``command`` ("pool" or "combine") built it from the
    study folders ``recorded`` (as its report.json, ``stored``, names them)."""

    out: Path
    command: str
    recorded: tuple[str, ...]
    stored: dict[str, Any] = field(repr=False, compare=False)

    def sources(self) -> list[Path]:
        """The recorded study folders, found from the working directory or from a folder above
        ``out`` (a report built at the repository root records paths relative to it)."""
        bases = [Path(), *self.out.resolve().parents]
        for base in bases:
            if all((base / folder / STUDY_FILE).is_file() for folder in self.recorded):
                return [base / folder for folder in self.recorded]
        nowhere = [f for f in self.recorded if not any((base / f / STUDY_FILE).is_file() for base in bases)]
        missing = (nowhere or self.recorded)[0]
        raise StudyError(f"{self.out / REPORT_JSON} was built from {missing}, which is no study folder from here or "
                         f"above {self.out}; run `foam study {self.command} FOLDER... --out {self.out}` with the "
                         "folders where they are now")

    def build(self) -> dict[str, Any]:
        """The report its sources give now, as report.json would hold it (nothing written)."""
        from foam.study.combine import combine_report
        from foam.study.seeds import pool_report

        make = pool_report if self.command == "pool" else combine_report
        return json.loads(json.dumps(make(self.sources(), list(self.recorded)), allow_nan=False))

    def write(self) -> Report:
        from foam.study.combine import write_combined_report
        from foam.study.seeds import write_pooled_report

        write = write_pooled_report if self.command == "pool" else write_combined_report
        return write(self.sources(), self.out, list(self.recorded))


def derived_report(out: str | Path) -> DerivedReport | None:
    """``out`` as a pooled or combined report folder; None when it is a study folder or its
    report.json is neither."""
    out = Path(out)
    if (out / STUDY_FILE).is_file() or not (out / REPORT_JSON).is_file():
        return None
    earlier = read_json(out / REPORT_JSON, "rebuild it with the `foam study pool` or `combine` that wrote it")
    if not isinstance(earlier, dict):
        return None
    if "seeds" in earlier and "folders" in earlier:
        return DerivedReport(out, "pool", tuple(str(folder) for folder in earlier["folders"]), earlier)
    if "sources" in earlier:
        return DerivedReport(out, "combine", tuple(str(source["folder"]) for source in earlier["sources"]), earlier)
    return None


def rebuild_derived(out: str | Path) -> Report | None:
    """Rebuild the pooled or combined report in ``out`` from the study folders it names, keeping
    the names as recorded; None when ``out`` is no such folder."""
    derived = derived_report(out)
    return None if derived is None else derived.write()


def derived_status(derived: DerivedReport) -> dict[str, Any]:
    """``foam study status`` of a pooled or combined folder: its sources' states, and whether
    report.json still equals what they give (a source evaluated again since makes it stale)."""
    from foam.study.status import study_status

    out = derived.out
    try:
        sources = derived.sources()
    except StudyError as error:
        return {"dir": str(out), "derived": derived.command, "state": "sources missing", "problem": str(error),
                "sources": [{"folder": f, "state": None} for f in derived.recorded], "report": str(out / REPORT_JSON)}
    try:
        current, problem = derived.build() == derived.stored, None
    except (InputFileError, StudyError) as error:  # the folders no longer pool or combine
        current, problem = None, f"{error}; `foam study report {out}` cannot rebuild it until that is fixed"
    if current is False:
        problem = f"report.json differs from what its folders give now; rebuild it with `foam study report {out}`"
    return {"dir": str(out), "derived": derived.command,
            "state": {True: "up to date", False: "stale", None: "cannot rebuild"}[current], "problem": problem,
            "sources": [_source_state(recorded, path, study_status(path))
                        for recorded, path in zip(derived.recorded, sources)],
            "report": str(out / REPORT_JSON)}


def _source_state(recorded: str, path: Path, status: dict[str, Any]) -> dict[str, Any]:
    evals = [s for s in status["stages"] if s["stage"].startswith("eval ")]
    return {"folder": recorded, "path": str(path), "state": status["state"],
            "evaluated": [s["policy"] for s in evals if s["state"] == "done"], "policies": len(evals)}


def format_derived_status(status: dict[str, Any]) -> str:
    """The lines ``foam study status`` prints for a pooled or combined folder."""
    kind = {"pool": "pooled", "combine": "combined"}[status["derived"]]
    lines = [f"{kind} report in {status['dir']} (`foam study {status['derived']}` of "
             f"{len(status['sources'])} study folders): {status['state']}"]
    width = max(len(source["folder"]) for source in status["sources"])
    for source in status["sources"]:
        state = "not found" if source["state"] is None else (
            f"{source['state']}, {len(source['evaluated'])}/{source['policies']} policies evaluated")
        lines.append(f"  {source['folder']:<{width}}  {state}")
    if status["problem"]:
        lines.append(f"  {status['problem']}")
    lines.append(f"  report: {status['report']}")
    return "\n".join(lines)

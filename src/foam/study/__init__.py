"""Studies: one TOML declares an experiment (record -> train -> evaluate -> report), run
resumably by ``foam study run``; see :mod:`foam.study.folder` for the folder layout."""

from __future__ import annotations

from foam.study.config import Study, load_study
from foam.study.folder import StudyError
from foam.study.paired import mcnemar_exact
from foam.study.runner import rebuild_report, run_study
from foam.study.status import format_status, study_status

__all__ = ["Study", "StudyError", "format_status", "load_study", "mcnemar_exact", "rebuild_report",
           "run_study", "study_status"]

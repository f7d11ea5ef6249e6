"""The static browsable report (``cordriver report``) from the JSON the other commands write.

:func:`find_runs` reads the outputs of ``experiment``, ``eval``, ``closedloop`` and
``annotate``; :func:`build_report` turns them into one HTML page (Jinja2, Plotly, offline).
Nothing imports this package except :mod:`cordriver.cli`. Needs the ``report`` extra.
"""

from cordriver.report.page import INSTALL_HINT, Report, SampleFigure, SampleInfo, build_report, require_extra
from cordriver.report.runs import (
    AnnotationRun,
    ClosedLoopRun,
    ExperimentRun,
    OpenLoopRun,
    Run,
    find_runs,
    run_from_file,
)

__all__ = [
    "INSTALL_HINT",
    "AnnotationRun",
    "ClosedLoopRun",
    "ExperimentRun",
    "OpenLoopRun",
    "Report",
    "Run",
    "SampleFigure",
    "SampleInfo",
    "build_report",
    "find_runs",
    "require_extra",
    "run_from_file",
]

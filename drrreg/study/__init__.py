"""The thesis's idealised-environment study (thesis 3.3.1, Tables 4.1-4.6) in one call.

`run_study` registers the cases of `thesis_cases` (`drrreg.study.protocol`:
poses, objectives, settings, aims and the per-run worker) on the batch runner
(`drrreg.batch.run_jobs`: a local process pool or a Dask cluster), then writes
from the whole run store the summaries, the report and its figures.

Output folder
-------------
``runs.csv``
    One line per registration, appended durably (one write, flush and
    fsync per line) as each finishes; runs already there are not redone
    (`drrreg.study.store`).
``errors.csv``
    Per case and selection (all runs, the 3 with the lowest objective), the
    columns of ``data/thesis_errors.csv`` plus projection, evaluations,
    seconds and the geodesic error.
``report.md`` and ``figures/``
    The thesis's tables with its numbers beside drrreg's, checked against the
    study's `AIMS`, error and convergence plots and overlays of the best run
    per pose (`drrreg.study.report`, `drrreg.study.figures`).

The summary files are regenerated from the whole ``runs.csv`` at the end.
"""

from .figures import ambiguity_figure, convergence_figure, error_figure, write_figures
from .protocol import (AIMS, DEFAULT_MESH, OBJECTIVES, PLANES, PROJECTIONS, RANGES, THESIS_ERRORS, THESIS_POSES, Aim,
                       Case, Objective, StudySettings, StudyWorker, euler_error_deg, read_thesis_errors,
                       read_thesis_poses, run_case, study_mesh, study_views, thesis_cases)
from .report import comparison_lines, minima_lines, uniform_check, write_report
from .run import StudyResult, run_study
from .store import RUN_COLUMNS, parse_attempts, read_runs, summarise

__all__ = [
    "DEFAULT_MESH",
    "THESIS_POSES",
    "THESIS_ERRORS",
    "OBJECTIVES",
    "PLANES",
    "PROJECTIONS",
    "RANGES",
    "AIMS",
    "Aim",
    "Objective",
    "StudySettings",
    "Case",
    "StudyResult",
    "StudyWorker",
    "RUN_COLUMNS",
    "read_thesis_poses",
    "read_thesis_errors",
    "thesis_cases",
    "euler_error_deg",
    "study_views",
    "study_mesh",
    "run_case",
    "read_runs",
    "parse_attempts",
    "summarise",
    "run_study",
    "write_report",
    "write_figures",
    "error_figure",
    "convergence_figure",
    "comparison_lines",
    "minima_lines",
    "uniform_check",
    "ambiguity_figure",
]

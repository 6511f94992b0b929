"""`run_study`: the study's runs on the batch runner, then its summaries and report."""

from __future__ import annotations

import sys
import time
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path

from ..batch import run_jobs
from ..checks import plain
from ..io.files import lock_folder
from ..errors import InputError
from .protocol import DEFAULT_MESH, Case, StudySettings, StudyWorker, read_thesis_poses, run_case, study_mesh
from .report import write_report
from .store import append_run, read_runs, resume, setup_id, summarise, write_errors

__all__ = ["StudyResult", "run_study"]


@dataclass
class StudyResult:
    """What `run_study` did.

    Attributes
    ----------
    out : Path
        The output folder.
    computed, skipped : int
        Runs computed now, and runs found done in ``runs.csv``.
    wall_seconds : float
        Wall time of the registrations of this call.
    summary : list of dict
        The rows of ``errors.csv``.
    """

    out: Path
    computed: int
    skipped: int
    wall_seconds: float
    summary: list


def run_study(out, cases: list[Case], runs: int = 20, mesh_path=DEFAULT_MESH, settings: StudySettings | None = None,
              jobs: int = 2, platform=None, renderer=None, progress: bool = True,
              scheduler: str = "local") -> StudyResult:
    """Run the cases' registrations not yet in ``out/runs.csv``, then write the summaries.

    Parameters
    ----------
    out : path
        Output folder (created; locked while the study runs).
    cases : list of Case
        From `thesis_cases`.
    runs : int
        Seeded runs per case (seeds 0 .. runs - 1).
    mesh_path : path
        The bone mesh (centred at its centroid for the study).
    settings : StudySettings, optional
    jobs : int
        Worker processes of the local scheduler, one renderer each; 1 runs in this process.
    platform : str, optional
        GL platform of the renderers.
    renderer : drrreg.render.Renderer, optional
        Reused when the runs are made in this process (and for the figures).
    progress : bool
        Show a tqdm bar on stderr.
    scheduler : str
        "local" or a Dask scheduler address (`drrreg.batch.run_jobs`); the
        runs are appended here as the workers return them.

    Notes
    -----
    Local workers are spawned (a forked GL context is unusable), so a script
    that calls this with ``jobs > 1`` needs the usual
    ``if __name__ == "__main__":`` guard.

    Raises
    ------
    drrreg.errors.InputError
        Bad arguments, or a ``runs.csv`` that is malformed or was made with
        other settings or another mesh.
    drrreg.errors.OutputError
        Another study is running in `out` (`drrreg.io.files.lock_folder`).
    ChildProcessError
        A worker process died (the finished runs are kept).
    """
    if int(runs) != runs or runs < 1:
        raise InputError(f"runs must be a positive integer, got {plain(runs)}")
    if int(jobs) != jobs or jobs < 1:
        raise InputError(f"jobs must be a positive integer, got {plain(jobs)}")
    settings = settings or StudySettings()
    with lock_folder(out):
        return _run_locked(Path(out), cases, runs, mesh_path, settings, jobs, platform, renderer, progress, scheduler)


def _run_locked(out: Path, cases, runs, mesh_path, settings, jobs, platform, renderer, progress,
                scheduler) -> StudyResult:
    from tqdm import tqdm

    from ..render import Renderer  # GL: imported where used

    runs_path = out / "runs.csv"
    setup = setup_id(study_mesh(mesh_path, settings.model_faces), settings)
    pose_names = list(read_thesis_poses())
    done, pending = resume(runs_path, cases, runs, setup, pose_names)
    own = renderer is None
    renderer = Renderer(platform) if own else renderer  # here, so that a GL problem shows before any worker starts
    worker_args = (str(mesh_path), settings, setup, renderer.platform)
    if scheduler == "local" and (jobs == 1 or len(pending) <= 1):
        finished = run_jobs(run_case, pending, StudyWorker, worker_args, "inline",
                            state=StudyWorker(*worker_args, renderer=renderer))
    else:
        finished = run_jobs(run_case, pending, StudyWorker, worker_args, scheduler, int(jobs))
    bar = tqdm(total=len(pending), unit="run", file=sys.stderr, disable=not progress or not pending, smoothing=0.05)
    start = time.perf_counter()
    try:
        for _, row in finished:
            if isinstance(row, BrokenProcessPool):
                raise ChildProcessError(f"a worker process died (killed, or out of memory); the finished runs are "
                                        f"kept in {runs_path}: run the same command again to resume") from None
            if isinstance(row, BaseException):
                raise row
            append_run(runs_path, row)
            bar.update()
        bar.close()
        wall = time.perf_counter() - start
        all_runs = read_runs(runs_path, pose_names)
        summary = summarise(all_runs)
        write_errors(out / "errors.csv", summary)
        timing = {"computed": len(pending), "wall_seconds": wall, "jobs": int(jobs)}
        write_report(out, all_runs, summary, settings, mesh_path, timing, renderer)
    finally:
        finished.close()  # cancels the runs not started if one failed
        bar.close()
        if own:
            renderer.close()
    return StudyResult(out, len(pending), len(done), wall, summary)

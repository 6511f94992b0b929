"""Many registrations and trackings at once: a local process pool, or a Dask cluster.

`run_batch` runs every entry of a manifest (`drrreg.io.manifest`: scene and
sequence files): a scene is registered as ``drrreg register`` does, its result
written to ``OUT/NAME.json``; a sequence is tracked as ``drrreg track`` does,
its poses written to ``OUT/NAME.csv``.  ``OUT/batch.json`` lists every entry
with its status, rewritten as each one finishes.  Rerunning resumes: scenes
whose result exists are kept when their inputs are those it was made from
(the result records them: `drrreg.io.scene.input_record`), registered again
otherwise; sequences continue where they stopped (`drrreg.track.track`
refuses a CSV tracked from other inputs).

`run_jobs` is the runner underneath, for any task (the study's registrations
too).  Every worker makes its state (a renderer, a mesh and its targets) once
and keeps it for its life:

- scheduler ``"local"``: a pool of spawned processes, each making its state in
  its initializer.  Workers die with the process that started them, however
  it ends (SIGKILL included): nothing keeps running, or writing, after it.
- ``"inline"``: this process, one job after another (one state).
- any other value is the address of a Dask scheduler
  (``dask.distributed.Client(address)``, e.g. ``tcp://10.0.0.5:8786``); each
  worker thread makes its state on its first task and keeps it.  Workers must
  have drrreg installed, and see the input files and outputs at the same paths
  (a shared file system), since they read the inputs and write the outputs
  themselves.  A state holds a renderer, i.e. a GL context owned by its
  thread and released on it: start workers with one thread each
  (``dask worker --nthreads 1``; ``LocalCluster(threads_per_worker=1)``) and
  as many workers as cores, since llvmpipe already renders on every core and
  each extra thread would hold another context and its uploads.

`drrreg.io.files.lock_folder` keeps a second run (of either) out of an output folder while one
writes into it.
"""

from __future__ import annotations

import ctypes
import json
import logging
import os
import pickle
import signal
import socket
import sys
import threading
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict
from multiprocessing import get_context
from pathlib import Path

from .checks import plain
from .errors import DrrregError, InputError
from .io.files import lock_folder, write_json
from .io.manifest import Job, read_manifest
from .io.scene import changed_inputs, input_record, load_scene
from .render.context import GLUnavailableError
from .scene_registration import register_scene
from .track import FLAGS, load_sequence, track

__all__ = ["USER_ERRORS", "JobError", "JobInputError", "run_jobs", "run_job", "run_batch"]

#: The errors of a user's input or system (a bad file, no GL), which the command line prints without a traceback.
USER_ERRORS = (DrrregError, ValueError, OSError, GLUnavailableError)

logger = logging.getLogger(__name__)

_LOCAL = threading.local()
_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _worker_state(setup, setup_args: tuple):
    """This thread's ``setup(*setup_args)``, made on first use and kept for the process's life."""
    states = _LOCAL.__dict__.setdefault("states", {})
    key = pickle.dumps((setup, setup_args))
    if key not in states:
        states[key] = setup(*setup_args)
    return states[key]


class JobError(Exception):
    """What a job raised, as it travels back from its worker: its type's name, its message and, for a fault
    that is not one of `USER_ERRORS`, the formatted traceback.

    The exception itself may not pickle (nlopt's hold a SWIG object), and the caller would then see only
    "cannot pickle 'SwigPyObject' object" instead of the cause.
    """

    def __init__(self, type_name: str, message: str, traceback_text: str = ""):
        super().__init__(type_name, message, traceback_text)
        self.type_name, self.message, self.traceback_text = type_name, message, traceback_text

    def __str__(self) -> str:
        return f"{self.type_name}: {self.message}" if self.message else self.type_name


class JobInputError(JobError, InputError):
    """One of `USER_ERRORS` raised by a job: the command line prints its message as the original's."""

    def __str__(self) -> str:
        return self.message


def job_error(exc: Exception) -> JobError:
    """`exc` as a `JobError`, which pickles whatever `exc` holds."""
    kind = type(exc)
    ours = kind.__module__.split(".")[0] in ("builtins", "drrreg")
    name = kind.__qualname__ if ours else f"{kind.__module__}.{kind.__qualname__}"
    if isinstance(exc, USER_ERRORS):
        return JobInputError(name, str(exc))
    return JobError(name, str(exc), "".join(traceback.format_exception(exc)))


def _call(task, setup, setup_args: tuple, job):
    try:
        return task(_worker_state(setup, setup_args), job)
    except Exception as exc:
        raise job_error(exc) from None


def _watch_parent(parent_pid: int) -> None:
    while os.getppid() == parent_pid:
        time.sleep(0.5)
    os._exit(1)


def _die_with_parent(parent_pid: int) -> None:
    """End this process as soon as its parent has gone, however the parent ended."""
    if sys.platform.startswith("linux"):
        # the kernel sends SIGKILL when the parent's thread that started this process ends
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) != 0:
            raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG) failed")
    else:
        threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True).start()
    if os.getppid() != parent_pid:  # the parent ended before the signal was set up
        os._exit(1)


def _init_local(parent_pid: int, setup, setup_args: tuple) -> None:
    _die_with_parent(parent_pid)
    _worker_state(setup, setup_args)


def _local(task, jobs, setup, setup_args, workers: int):
    """(job, result or exception) as each job finishes in a pool of spawned processes."""
    # spawn, not fork: a forked GL context is not usable in the child; submit() starts the workers in this
    # thread, whose end (with the process) their parent-death signal follows
    pool = ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=_init_local,
                               initargs=(os.getpid(), setup, setup_args))
    try:
        futures = {pool.submit(_call, task, setup, setup_args, job): job for job in jobs}
        for future in as_completed(futures):
            yield futures[future], future.exception() or future.result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _inline(task, jobs, state):
    """(job, result or exception) of each job, run one after another in this process."""
    for job in jobs:
        try:
            outcome = task(state, job)
        except Exception as exc:  # reported to the caller, as a worker's failure is
            outcome = job_error(exc)
        yield job, outcome


def _dask(task, jobs, setup, setup_args, address: str):
    """(job, result or exception) as each job finishes on the Dask cluster at `address`."""
    try:
        from dask.distributed import Client, as_completed
    except ImportError:
        raise InputError("a scheduler address needs Dask: pip install 'dask[distributed]' (or use --scheduler "
                         "local)") from None
    try:
        client = Client(address, timeout=30)
    except (OSError, TimeoutError) as exc:
        raise InputError(f"cannot reach the Dask scheduler at {address!r}: {exc}") from None
    with client:
        futures = {client.submit(_call, task, setup, setup_args, job, pure=False): job for job in jobs}
        for future in as_completed(futures):
            yield futures[future], future.exception() or future.result()


def run_jobs(task, jobs, setup, setup_args: tuple = (), scheduler: str = "local", workers: int | None = None,
             state=None):
    """Run ``task(state, job)`` for every job in workers that each keep one state.

    Parameters
    ----------
    task : callable
        ``task(state, job) -> result``; a module-level function (it is pickled).
    jobs : sequence
        Picklable job descriptions.
    setup : callable
        ``setup(*setup_args) -> state``: what a worker makes once and keeps
        (a renderer, say); module-level, picklable arguments.
    scheduler : str
        "local" (spawned processes), "inline" (this process) or a Dask
        scheduler address.
    workers : int, optional
        Processes of the local pool (default: the CPU count, at most the number of jobs).
    state : optional
        The state of "inline" (default: ``setup(*setup_args)``).

    Returns
    -------
    iterator of (job, result or exception)
        In the order jobs finish; a failed job yields its exception as a
        `JobError` (`JobInputError` for one of `USER_ERRORS`) and the others
        go on (a local worker that died yields
        `concurrent.futures.process.BrokenProcessPool`).  Closing the iterator
        early cancels the jobs not started.

    Raises
    ------
    drrreg.errors.InputError
        A bad number of workers, or a Dask scheduler that cannot be reached.
    """
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise InputError(f"the number of local workers (--jobs) must be a whole number >= 1, got {plain(workers)}")
    jobs = list(jobs)
    if not jobs:
        return _inline(task, jobs, state)  # nothing to run: no worker, no state
    if scheduler == "local":
        return _local(task, jobs, setup, setup_args, min(workers or os.cpu_count() or 1, len(jobs)))
    if scheduler == "inline":
        return _inline(task, jobs, setup(*setup_args) if state is None else state)
    return _dask(task, jobs, setup, setup_args, scheduler)


def _renderer(platform: str | None):
    from .render import Renderer  # GL: imported where used

    return Renderer(platform)


def _kept_inputs(out: Path) -> dict | None:
    """The `input_record` an earlier run wrote into the scene result `out` ({} if none); None without a result."""
    try:
        kept = json.loads(out.read_text(encoding="utf-8"))["inputs"]
    except FileNotFoundError:
        return None
    except (OSError, ValueError, KeyError, TypeError):  # unreadable, or written before inputs were recorded
        return {}
    return kept if isinstance(kept, dict) else {}


def run_job(renderer, job: Job) -> dict:
    """Register a scene or track a sequence with `renderer`; writes the output file.

    Returns
    -------
    dict
        The job's fields with ``status`` ("done" or "kept": a scene result
        already there from the same inputs, `drrreg.io.scene.input_record`;
        one from other inputs is registered again, with a warning), ``seconds``, ``worker`` (host:pid) and a summary:
        objective and evaluations of a scene; frames and flags of a sequence.
    """
    start = time.perf_counter()
    info = {**asdict(job), "worker": f"{socket.gethostname()}:{os.getpid()}"}
    if job.kind == "scene":
        inputs = input_record(job.path)
        kept = _kept_inputs(Path(job.out))
        if kept is not None:
            changed = changed_inputs(kept, inputs) if kept else None
            if changed == []:
                return {**info, "status": "kept", "seconds": 0.0}
            why = f"{', '.join(changed)} changed since {job.out} was written" if changed else (
                f"{job.out} records no inputs to compare")
            logger.warning("%s: registered again: %s", job.path, why)
        result = register_scene(load_scene(job.path), renderer)
        write_json(job.out, {"scene": job.path, "inputs": inputs, **result.to_dict()})
        summary = {"objective": result.objective, "evaluations": result.evaluations}
    else:
        result = track(load_sequence(job.path), job.out, renderer)
        summary = {"frames": len({r["frame"] for r in result.rows}), "computed": result.computed,
                   **{flag: len(result.frames_with(flag)) for flag in FLAGS}}
    return {**info, "status": "done", "seconds": time.perf_counter() - start, **summary}


def run_batch(manifest, out_dir, scheduler: str = "local", workers: int | None = None, platform: str | None = None,
              progress=None) -> dict:
    """Run every entry of a manifest; a failed entry is reported and the others go on.

    Parameters
    ----------
    manifest : path
        See `drrreg.io.manifest`.
    out_dir : path
        Created; receives the outputs and ``batch.json``; locked (`lock_folder`) while the batch runs.
    scheduler : str
        "local" or a Dask scheduler address (see `run_jobs`).
    workers : int, optional
        Processes of the local pool (default: the CPU count, at most the number of jobs).
    platform : {"egl", "osmesa"}, optional
        GL platform of the workers.
    progress : callable, optional
        Called as ``progress(entry_summary)`` when each entry finishes.

    Returns
    -------
    dict
        What ``batch.json`` holds: manifest, scheduler, seconds and the
        entries in manifest order, each with its status ("done", "kept" or
        "error" with the error's type and message, and the traceback of an
        error that is not one of `USER_ERRORS`).

    Raises
    ------
    drrreg.errors.InputError
        A bad manifest or number of workers.
    drrreg.errors.OutputError
        Another run is writing into `out_dir`.
    """
    start = time.perf_counter()
    jobs = read_manifest(manifest, out_dir)
    finished = run_jobs(run_job, jobs, _renderer, (platform,), scheduler, workers)
    with lock_folder(out_dir) as out:
        entries = {job.path: {**asdict(job), "status": "pending"} for job in jobs}
        summary = {"manifest": str(Path(manifest).resolve()), "scheduler": scheduler, "seconds": 0.0,
                   "entries": list(entries.values())}
        write_json(out / "batch.json", summary)
        for job, outcome in finished:
            if isinstance(outcome, BaseException):
                failure = outcome if isinstance(outcome, JobError) else job_error(outcome)  # a worker that died
                error, trace = f"{failure.type_name}: {failure.message}", failure.traceback_text
                logger.error("%s: %s%s", job.path, error, f" (traceback in {out / 'batch.json'})" if trace else "")
                outcome = {**asdict(job), "status": "error", "error": error, **({"traceback": trace} if trace else {})}
            entries[job.path] = outcome
            summary.update(entries=list(entries.values()), seconds=time.perf_counter() - start)
            write_json(out / "batch.json", summary)
            if progress is not None:
                progress(outcome)
    return summary

"""Many registrations and trackings at once: a local process pool, or a Dask cluster.

A manifest is a JSON list of scene files (registered as ``drrreg register``
does) and sequence files (tracked as ``drrreg track`` does, see
`drrreg.track`), relative to the manifest's folder::

    ["case1/scene.json", "case2/scene.json", "walk/sequence.json"]

A file with a "bones" key is a sequence, any other a scene.  Each entry's
output goes to ``OUT/NAME.json`` (a scene's result, as ``drrreg register``
writes it) or ``OUT/NAME.csv`` (a sequence's poses), NAME being the entry's
path relative to the manifest's folder without its suffix, folders joined by
``__`` (``case1__scene.json``).  ``OUT/batch.json`` lists every entry with
its status, rewritten as each one finishes.  Rerunning resumes: scenes whose
result exists are kept, sequences continue where they stopped.

Scheduler ``"local"``: a pool of spawned processes, each with one
`drrreg.render.Renderer` made by its initializer.  Any other value is the
address of a Dask scheduler (``dask.distributed.Client(address)``, e.g.
``tcp://10.0.0.5:8786``); each worker thread makes one renderer on its first
task and keeps it.  Workers must have drrreg installed, and see the manifest's
files and OUT at the same paths (a shared file system), since they read the
inputs and write the outputs themselves.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path

__all__ = ["Job", "read_manifest", "run_job", "run_batch", "worker_renderer"]

_LOCAL = threading.local()


@dataclass(frozen=True)
class Job:
    """One manifest entry: absolute paths of its input and output, and its kind ("scene" or "sequence")."""

    path: str
    kind: str
    out: str


def _kind(path: Path, where: str) -> str:
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{where}: cannot read {path}: {exc}") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{where}: {path} is neither a scene nor a sequence file (not a JSON object)")
    return "sequence" if "bones" in doc else "scene"


def read_manifest(manifest, out_dir) -> list[Job]:
    """The jobs of a manifest file.

    Raises
    ------
    ValueError
        If the manifest is not a JSON list of file paths, names a file twice
        or a file that is missing or not a JSON object (naming the entry).
    """
    manifest = Path(manifest).expanduser().resolve()
    try:
        entries = json.loads(manifest.read_text())
    except FileNotFoundError:
        raise ValueError(f"{manifest}: manifest not found") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{manifest}: not valid JSON: {exc}") from None
    if not isinstance(entries, list) or not entries or not all(isinstance(e, str) and e for e in entries):
        raise ValueError(f"{manifest}: a manifest is a non-empty JSON list of scene or sequence file paths, "
                         'e.g. ["case1/scene.json", "walk/sequence.json"]')
    out_dir = Path(out_dir).expanduser().resolve()
    jobs, names = [], {}
    for i, entry in enumerate(entries):
        where = f"{manifest}: entry {i} ({entry!r})"
        path = (manifest.parent / Path(entry).expanduser()).resolve()
        if not path.is_file():
            raise ValueError(f"{where}: file not found: {path}")
        try:
            rel = path.relative_to(manifest.parent)
        except ValueError:
            rel = path.relative_to(path.anchor)
        name = "__".join(rel.with_suffix("").parts)
        if name in names:
            raise ValueError(f"{where}: the same file as entry {names[name]}; list each file once")
        names[name] = i
        kind = _kind(path, where)
        jobs.append(Job(str(path), kind, str(out_dir / f"{name}{'.csv' if kind == 'sequence' else '.json'}")))
    return jobs


def worker_renderer(platform: str | None = None):
    """This thread's `drrreg.render.Renderer`, made on first use and kept for the process's life."""
    renderer = getattr(_LOCAL, "renderer", None)
    if renderer is None:
        from .render import Renderer

        renderer = _LOCAL.renderer = Renderer(platform)
    return renderer


def run_job(job: Job, platform: str | None = None) -> dict:
    """Register a scene or track a sequence with this worker's renderer; writes the output file.

    Returns
    -------
    dict
        The job's fields with ``status`` ("done" or "kept": a scene result
        already there), ``seconds``, ``worker`` (host:pid) and a summary:
        objective and evaluations of a scene; frames and flags of a sequence.
    """
    import socket

    start = time.perf_counter()
    info = {**asdict(job), "worker": f"{socket.gethostname()}:{os.getpid()}"}
    if job.kind == "scene":
        if Path(job.out).exists():
            return {**info, "status": "kept", "seconds": 0.0}
        from .io.files import write_json
        from .io.scene import load_scene
        from .registration import register_scene

        result = register_scene(load_scene(job.path), worker_renderer(platform))
        write_json(job.out, {"scene": job.path, **result.to_dict()})
        summary = {"objective": result.objective, "evaluations": result.evaluations}
    else:
        from .track import FLAGS, load_sequence, track

        result = track(load_sequence(job.path), job.out, worker_renderer(platform))
        summary = {"frames": len({r["frame"] for r in result.rows}), "computed": result.computed,
                   **{flag: len(result.frames_with(flag)) for flag in FLAGS}}
    return {**info, "status": "done", "seconds": time.perf_counter() - start, **summary}


def _init_worker(platform) -> None:
    worker_renderer(platform)


def _local(jobs, workers: int, platform):
    """(job, result or exception) as each job finishes in a pool of spawned processes."""
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from multiprocessing import get_context

    # spawn, not fork: a forked GL context is not usable in the child
    with ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=_init_worker,
                             initargs=(platform,)) as pool:
        futures = {pool.submit(run_job, job, platform): job for job in jobs}
        for future in as_completed(futures):
            yield futures[future], future.exception() or future.result()


def _dask(jobs, address: str, platform):
    """(job, result or exception) as each job finishes on the Dask cluster at `address`."""
    try:
        from dask.distributed import Client, as_completed
    except ImportError:
        raise ValueError("a scheduler address needs Dask: pip install 'dask[distributed]' (or use --scheduler "
                         "local)") from None
    try:
        client = Client(address, timeout=30)
    except (OSError, TimeoutError) as exc:
        raise ValueError(f"cannot reach the Dask scheduler at {address!r}: {exc}") from None
    with client:
        futures = {client.submit(run_job, job, platform, pure=False): job for job in jobs}
        for future in as_completed(futures):
            yield futures[future], future.exception() or future.result()


def run_batch(manifest, out_dir, scheduler: str = "local", workers: int | None = None, platform: str | None = None,
              progress=None) -> dict:
    """Run every entry of a manifest; a failed entry is reported and the others go on.

    Parameters
    ----------
    manifest : path
    out_dir : path
        Created; receives the outputs and ``batch.json``.
    scheduler : str
        "local" or a Dask scheduler address.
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
        "error" with the message).
    """
    from .io.files import write_json

    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise ValueError(f"the number of local workers (--jobs) must be a whole number >= 1, got {workers!r}")
    start = time.perf_counter()
    jobs = read_manifest(manifest, out_dir)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if scheduler == "local":
        workers = min(workers or os.cpu_count() or 1, len(jobs))
        finished = _local(jobs, workers, platform)
    else:
        finished = _dask(jobs, scheduler, platform)
    entries = {job.path: {**asdict(job), "status": "pending"} for job in jobs}
    summary = {"manifest": str(Path(manifest).resolve()), "scheduler": scheduler, "seconds": 0.0,
               "entries": list(entries.values())}
    write_json(out / "batch.json", summary)
    for job, outcome in finished:
        if isinstance(outcome, BaseException):
            print(f"drrreg: error: {job.path}: {outcome}", file=sys.stderr)
            outcome = {**asdict(job), "status": "error", "error": f"{type(outcome).__name__}: {outcome}"}
        entries[job.path] = outcome
        summary.update(entries=list(entries.values()), seconds=time.perf_counter() - start)
        write_json(out / "batch.json", summary)
        if progress is not None:
            progress(outcome)
    return summary

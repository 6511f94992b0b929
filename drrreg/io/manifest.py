"""The batch manifest format: a JSON list of scene and sequence files.

A manifest lists scene files (registered as ``drrreg register`` does) and
sequence files (tracked as ``drrreg track`` does, see `drrreg.track`),
relative to the manifest's folder::

    ["case1/scene.json", "case2/scene.json", "walk/sequence.json"]

A file with a "bones" key is a sequence, any other a scene.  Each entry's
output goes to ``OUT/NAME.json`` (a scene's result) or ``OUT/NAME.csv`` (a
sequence's poses), NAME being the entry's path relative to the manifest's
folder without its suffix, folders joined by ``__`` (``case1__scene.json``).
Where two files would get one NAME (``a__b/scene.json`` and ``a/b__scene.json``),
each gets a short hash of its relative path appended (``a__b__scene-1c2d3e4f``),
whatever their order in the manifest.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

from ..errors import InputError
from .files import read_text

__all__ = ["Job", "read_manifest"]


@dataclass(frozen=True)
class Job:
    """One manifest entry: absolute paths of its input and output, and its kind ("scene" or "sequence")."""

    path: str
    kind: str
    out: str


def _kind(path: Path, where: str) -> str:
    try:
        doc = json.loads(read_text(path, "scene or sequence file"))
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"{where}: cannot read {path}: {exc}") from None
    if not isinstance(doc, dict):
        raise InputError(f"{where}: {path} is neither a scene nor a sequence file (not a JSON object)")
    return "sequence" if "bones" in doc else "scene"


def read_manifest(manifest, out_dir) -> list[Job]:
    """The jobs of a manifest file, their outputs in `out_dir`.

    Raises
    ------
    drrreg.errors.InputError
        If the manifest is not a JSON list of file paths, names a file twice
        or a file that is missing or not a JSON object (naming the entry).

    Examples
    --------
    >>> import json, pathlib, tempfile
    >>> folder = pathlib.Path(tempfile.mkdtemp())
    >>> _ = (folder / "case1").mkdir(), (folder / "case1" / "scene.json").write_text("{}")
    >>> _ = (folder / "manifest.json").write_text(json.dumps(["case1/scene.json"]))
    >>> [(job.kind, pathlib.Path(job.out).name) for job in read_manifest(folder / "manifest.json", folder / "out")]
    [('scene', 'case1__scene.json')]
    """
    manifest = Path(manifest).expanduser().resolve()
    try:
        entries = json.loads(read_text(manifest, "manifest"))
    except FileNotFoundError:
        raise InputError(f"{manifest}: manifest not found") from None
    except json.JSONDecodeError as exc:
        raise InputError(f"{manifest}: not valid JSON: {exc}") from None
    if not isinstance(entries, list) or not entries or not all(isinstance(e, str) and e for e in entries):
        raise InputError(f"{manifest}: a manifest is a non-empty JSON list of scene or sequence file paths, "
                         'e.g. ["case1/scene.json", "walk/sequence.json"]')
    out_dir = Path(out_dir).expanduser().resolve()
    found, seen = [], {}
    for i, entry in enumerate(entries):
        where = f"{manifest}: entry {i} ({entry!r})"
        path = (manifest.parent / Path(entry).expanduser()).resolve()
        if not path.is_file():
            raise InputError(f"{where}: file not found: {path}")
        if path in seen:
            raise InputError(f"{where}: the same file as entry {seen[path]}; list each file once")
        seen[path] = i
        try:
            rel = path.relative_to(manifest.parent)
        except ValueError:
            rel = path.relative_to(path.anchor)
        found.append((path, rel, "__".join(rel.with_suffix("").parts), _kind(path, where)))
    taken = [name for _, _, name, _ in found]
    jobs = []
    for path, rel, name, kind in found:
        if taken.count(name) > 1:
            name = f"{name}-{hashlib.sha1(rel.as_posix().encode()).hexdigest()[:8]}"
        jobs.append(Job(str(path), kind, str(out_dir / f"{name}{'.csv' if kind == 'sequence' else '.json'}")))
    return jobs

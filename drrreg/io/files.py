"""Writing files without losing data.

One implementation serves every writer in drrreg:

- `write_atomic` / `write_text` / `write_json` replace a file's whole content
  atomically: the data go to a uniquely named temporary file in the target's
  folder, are flushed and fsync'ed, then renamed over the target.  A reader
  sees the old file or the new one, never half of one; two writers of one path
  never share a temporary file; the temporary file is removed on every error.
- `append_text` appends whole lines durably (one write, flush, fsync), so an
  interrupted run loses at most the line being written.
- `write_folder` gives a temporary folder that replaces an output folder
  when it is complete (all or nothing for outputs of many files); a rerun
  removes those a killed run left.
- `check_writable` refuses, before any work starts, an output whose folder
  cannot be written, that is read-only, or whose path is not a regular file
  or is a dangling link; `check_outputs` applies it to a command's outputs
  and refuses an output that is one of its inputs (every CLI command's
  policy); `check_name` refuses a view or bone name that would put a file
  outside its folder.
- `read_text` reads a text input as UTF-8 and names the file when it is not.
- `lock_folder` and `lock_file` keep a second run from writing the same
  output while one does (``fcntl`` locks: they end with the process, however
  it ends, so a killed run leaves none).

Missing folders on the way to an output are created.

Symbolic links are followed deliberately: writing through a link replaces the
file it points to and keeps the link; a link to nothing is refused (writing
would create what it names, wherever that is).  Anything else that is not a regular
file (a folder, a FIFO, a device) is refused with `drrreg.errors.OutputError`.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import shutil
import stat
import tempfile
from pathlib import Path

import numpy as np

from ..errors import InputError, OutputError

__all__ = ["append_text", "check_name", "check_outputs", "check_writable", "json_default", "lock_file", "lock_folder",
           "read_text", "write_atomic", "write_folder", "write_json", "write_text"]


def _regular_target(path) -> Path:
    """The path to write, links resolved; refuse anything that is not a regular file."""
    path = Path(path)
    target = path.resolve() if path.is_symlink() else path
    try:
        mode = target.stat().st_mode
    except FileNotFoundError:
        if path.is_symlink():  # writing would create the file (and folders) the link names, wherever that is
            raise OutputError(f"{path}: a symbolic link to {os.readlink(path)}, which does not exist; remove the "
                              "link or give the path of the file to write") from None
        return target
    except NotADirectoryError:
        raise OutputError(f"{path}: a part of the path on the way to it is a file, not a folder; "
                          "choose another output path") from None
    if not stat.S_ISREG(mode):
        raise OutputError(f"{path}: not a regular file (a folder, FIFO or device); "
                          "choose the path of a file to write")
    return target


def check_writable(path) -> Path:
    """Refuse an output that cannot be written, before any work is done.

    Returns the path that will be written (symbolic links resolved).
    """
    target = _regular_target(path)
    folder = target.parent
    while not folder.exists():  # writers create missing folders: the nearest existing one must be writable
        folder = folder.parent
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputError(f"{path}: folder {folder} is not writable; choose another output path")
    # no write permission bit is read-only even for root, whom os.access lets write anything
    if target.exists() and (not os.access(target, os.W_OK) or not target.stat().st_mode & 0o222):
        raise OutputError(f"{path}: the file exists and is read-only; choose another output path (or make it "
                          "writable to replace it)")
    return target


def check_outputs(files: dict, inputs=(), folders: dict | None = None) -> None:
    """Refuse, before any work, outputs that would destroy an input or cannot be written.

    Every command checks its outputs with this one policy: an output file must
    not be one of the command's inputs (compared as files: through symbolic and
    hard links), must be a regular file or new, writable (`check_writable`),
    and not a dangling link; an output folder must be a folder or new, and not
    an input file.

    Parameters
    ----------
    files : dict[str, path or list of paths or None]
        The output files by the option that names them, e.g. ``{"--out": "r.json"}``;
        for an output folder, the files the command writes into it.  None is skipped.
    inputs : iterable of path or None
        Every file the command reads, those a scene or sequence names included; a
        folder (a DICOM series) stands for the files in it.  None is skipped.
    folders : dict[str, path or None], optional
        The output folders by their option.

    Raises
    ------
    drrreg.errors.OutputError
        Naming the option, the path and what to do.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> scene = pathlib.Path(tempfile.mkdtemp()) / "scene.json"
    >>> _ = scene.write_text("{}")
    >>> check_outputs({"--out": scene}, [scene])  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    drrreg.errors.OutputError: --out ...scene.json: is the input ...scene.json; ...
    """
    def identity(path: Path):  # what os.path.samefile compares (links followed); None if there is no such file
        try:
            found = path.stat()
        except OSError:
            return None
        return found.st_dev, found.st_ino

    existing = {}  # file identity -> the input: one lookup per output, however many frames a sequence has
    for path in (Path(p) for p in inputs if p is not None):
        for file in (p for p in path.iterdir() if p.is_file()) if path.is_dir() else [path]:
            existing.setdefault(identity(file), file)
    existing.pop(None, None)

    def input_at(path: Path):
        return existing.get(identity(path))

    for option, path in (folders or {}).items():
        if path is None:
            continue
        path = Path(path)
        same = input_at(path)
        if same is not None:
            raise OutputError(f"{option} {path}: is the input {same}, not a folder; choose another output path "
                              "(a folder to write into)")
        if path.is_symlink() and not path.exists():
            raise OutputError(f"{option} {path}: a symbolic link to {os.readlink(path)}, which does not exist; "
                              "remove the link or give the path of the folder to write")
        if path.exists() and not path.is_dir():
            raise OutputError(f"{option} {path}: exists and is not a folder (a file, FIFO or device); give a "
                              "folder for the outputs")
        check_writable(path / "_")
    for option, paths in files.items():
        for path in [paths] if isinstance(paths, (str, os.PathLike)) else paths or ():
            same = input_at(Path(path))
            if same is not None:
                raise OutputError(f"{option} {path}: is the input {same}; writing it would destroy the input: "
                                  "choose another output path")
            check_writable(path)


def check_name(name: str, where: str) -> str:
    """Refuse a name (of a view, a bone) that becomes part of output file names but would leave their folder.

    Path separators, ``..``, NUL and a leading dot are refused (a name
    ``../../evil`` would write two folders above the output folder, a leading
    dot hide the file).  Returns `name`.

    Examples
    --------
    >>> check_name("../../evil", 'scene.json: views["../../evil"]')  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    drrreg.errors.InputError: scene.json: views["../../evil"]: the name becomes part of output file names: ...
    """
    if any(bad in name for bad in ("/", "\\", "..", "\0")) or name.startswith("."):
        raise InputError(f"{where}: the name becomes part of output file names: give it without path separators "
                         "(/ or \\), '..', NUL or a leading dot (e.g. letters, digits, '_' and '-')")
    return name


@contextlib.contextmanager
def write_atomic(path, mode: str = "w", newline: str | None = None):
    """Open a temporary file that replaces ``path`` when the block ends without error.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> out = pathlib.Path(tempfile.mkdtemp()) / "a.txt"
    >>> with write_atomic(out) as f:
    ...     _ = f.write("hello\\n")
    >>> out.read_text()
    'hello\\n'
    """
    target = _regular_target(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        kwargs = {} if "b" in mode else {"newline": newline, "encoding": "utf-8"}
        with os.fdopen(fd, mode, **kwargs) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        with contextlib.suppress(FileNotFoundError):
            # Keep the permissions of a file being replaced (mkstemp makes 0600).
            os.chmod(tmp, stat.S_IMODE(target.stat().st_mode))
        if not target.exists():
            os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def write_folder(path):
    """Yield a temporary folder beside ``path`` that becomes ``path`` when the block ends without error.

    All or nothing for outputs of many files: a reader finds the whole folder
    or none, and an error removes the temporary folder.  ``path`` must not
    exist, or be an empty folder.  Temporary folders of ``path`` that killed
    runs left (SIGKILL: no clean-up ran) are removed first; the one being
    written is locked, so a run beside it leaves it alone.

    Raises
    ------
    OutputError
        If ``path`` exists and is not an empty folder, or its parent is not writable.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> out = pathlib.Path(tempfile.mkdtemp()) / "frames"
    >>> with write_folder(out) as tmp:
    ...     _ = (tmp / "a.txt").write_text("1")
    >>> sorted(p.name for p in out.iterdir())
    ['a.txt']
    """
    path = Path(path)
    if path.exists() and (not path.is_dir() or any(path.iterdir())):
        raise OutputError(f"{path}: exists and is not an empty folder; choose a new output folder")
    check_writable(path / "_")
    path.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_folders(path)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        # locked while it is written: a run killed before its end leaves it unlocked, for the next run to remove
        with _locked(os.open(tmp, os.O_RDONLY), f"{tmp}: another drrreg run is writing it"):
            os.chmod(tmp, 0o777 & ~_umask())
            yield tmp
            if path.exists():
                path.rmdir()
            os.rename(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _remove_stale_folders(path: Path) -> None:
    """Remove the temporary folders of `write_folder(path)` that killed runs left: those no live run holds locked."""
    pattern = re.compile(rf"\.{re.escape(path.name)}\.[a-z0-9_]{{8}}\.tmp")  # mkdtemp's names
    for stale in path.parent.iterdir():
        if not pattern.fullmatch(stale.name) or stale.is_symlink() or not stale.is_dir():
            continue
        fd = os.open(stale, os.O_RDONLY)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            continue  # a run writing it now
        finally:
            os.close(fd)
        shutil.rmtree(stale, ignore_errors=True)


def read_text(path, what: str = "file") -> str:
    """The content of a text input (a scene, sequence, manifest or CSV file), decoded as UTF-8.

    A UTF-8 byte-order mark is dropped.

    Raises
    ------
    drrreg.errors.InputError
        If the file is not UTF-8 text; the message names the file and the first bad byte.
    FileNotFoundError
        If it does not exist.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "scene.json"
    >>> _ = path.write_bytes(b'{"name": "caf\\xe9"}')
    >>> read_text(path, "scene file")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    drrreg.errors.InputError: ...scene.json: the scene file is not UTF-8 text (byte 0xe9 at offset 13); ...
    """
    data = Path(path).read_bytes()
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: the {what} is not UTF-8 text (byte 0x{data[exc.start]:02x} at offset {exc.start}); "
                         "save it as UTF-8 (plain ASCII is UTF-8 too)") from None


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_text(path, text: str) -> Path:
    """Replace ``path``'s content with ``text`` atomically; returns the path."""
    with write_atomic(path) as f:
        f.write(text)
    return Path(path)


def json_default(obj):
    """JSON encoding of numpy values and paths (for ``json.dumps(default=...)``)."""
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def write_json(path, data) -> Path:
    """Write ``data`` as indented JSON, atomically; numpy values become lists and numbers."""
    return write_text(path, json.dumps(data, indent=2, default=json_default) + "\n")


def append_text(path, text: str) -> None:
    """Append whole lines durably: one write, flushed and fsync'ed."""
    target = _regular_target(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    with open(target, "a", newline="", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())


@contextlib.contextmanager
def lock_folder(folder):
    """Hold an exclusive lock on an output folder (created) while a run writes into it.

    The lock ends with the process, however it ends: a killed run leaves none.

    Raises
    ------
    drrreg.errors.OutputError
        If another run holds the folder.

    Examples
    --------
    >>> import tempfile
    >>> with lock_folder(tempfile.mkdtemp()) as folder:  # doctest: +ELLIPSIS
    ...     with lock_folder(folder):
    ...         pass
    Traceback (most recent call last):
    ...
    drrreg.errors.OutputError: ...: another drrreg run is writing into this folder; ...
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    with _locked(os.open(folder, os.O_RDONLY), f"{folder}: another drrreg run is writing into this folder; "
                 "wait for it to end or choose another output folder"):  # the descriptor is not inherited by workers
        yield folder


@contextlib.contextmanager
def lock_file(path):
    """Hold an exclusive lock for writing the file `path` (on a hidden ``.NAME.lock`` beside it).

    The file itself is not locked because atomic rewrites replace it.

    Raises
    ------
    drrreg.errors.OutputError
        If another run is writing it.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> out = pathlib.Path(tempfile.mkdtemp()) / "poses.csv"
    >>> with lock_file(out):  # doctest: +ELLIPSIS
    ...     with lock_file(out):
    ...         pass
    Traceback (most recent call last):
    ...
    drrreg.errors.OutputError: ...poses.csv: another drrreg run is writing this file; ...
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lock = path.with_name(f".{path.name}.lock")
    with _locked(os.open(lock, os.O_RDWR | os.O_CREAT, 0o644),
                 f"{path}: another drrreg run is writing this file; wait for it to end or choose another output"):
        yield path


@contextlib.contextmanager
def _locked(fd: int, busy: str):
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise OutputError(busy) from None
        yield
    finally:
        os.close(fd)

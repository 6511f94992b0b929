"""drrreg.io.files: atomic replacement, unique temporary files, links, non-regular files, durable appends."""

import json
import os
import shutil
import stat
import tempfile
import threading
from pathlib import Path

import numpy as np
import pytest

from drrreg.errors import OutputError
from drrreg.io.files import append_text, check_writable, write_atomic, write_json, write_text

NOBODY = 65534


def leftovers(folder: Path, keep) -> list[str]:
    """Names in `folder` other than `keep` (temporary files a writer left behind)."""
    return sorted(p.name for p in folder.iterdir() if p.name not in keep)


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary_file(tmp_path):
    out = tmp_path / "result.json"
    out.write_text("old\n")
    with pytest.raises(RuntimeError, match="interrupted"):
        with write_atomic(out) as f:
            f.write("new, half written")
            raise RuntimeError("interrupted")
    assert out.read_text() == "old\n"
    assert leftovers(tmp_path, {"result.json"}) == []


def test_replacing_keeps_the_files_permissions(tmp_path):
    out = tmp_path / "shared.csv"
    out.write_text("old\n")
    out.chmod(0o640)
    write_text(out, "new\n")
    assert out.read_text() == "new\n"
    assert stat.S_IMODE(out.stat().st_mode) == 0o640


def test_two_writers_of_one_path_use_their_own_temporary_files(tmp_path):
    out = tmp_path / "out.json"
    both_open = threading.Barrier(2, timeout=10)
    errors = []
    texts = {"a": "A" * 100_000 + "\n", "b": "B" * 100_000 + "\n"}

    def writer(name):
        try:
            with write_atomic(out) as f:
                f.write(texts[name][:50_000])
                both_open.wait()  # both temporary files exist now
                f.write(texts[name][50_000:])
        except Exception as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=writer, args=(n,)) for n in texts]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert out.read_text() in texts.values()  # one writer's text, whole
    assert leftovers(tmp_path, {"out.json"}) == []


def test_nested_writers_see_two_temporary_files(tmp_path):
    out = tmp_path / "out.txt"
    with write_atomic(out) as first:
        first.write("first\n")
        with write_atomic(out) as second:
            second.write("second\n")
            assert len(leftovers(tmp_path, set())) == 2
        assert out.read_text() == "second\n"
    assert out.read_text() == "first\n"  # the last to finish wins, whole
    assert leftovers(tmp_path, {"out.txt"}) == []


def test_a_symbolic_link_is_followed_and_kept(tmp_path):
    real = tmp_path / "data" / "real.json"
    real.parent.mkdir()
    real.write_text("old\n")
    link = tmp_path / "link.json"
    link.symlink_to(real)
    assert check_writable(link) == real
    write_json(link, {"a": 1})
    assert link.is_symlink() and link.resolve() == real
    assert json.loads(real.read_text()) == {"a": 1}
    assert leftovers(tmp_path, {"data", "link.json"}) == []
    assert leftovers(real.parent, {"real.json"}) == []


def test_a_fifo_is_refused_and_not_replaced(tmp_path):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    for write in (lambda: check_writable(fifo), lambda: write_text(fifo, "x"), lambda: append_text(fifo, "x\n")):
        with pytest.raises(OutputError, match="pipe: not a regular file"):
            write()
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)
    assert leftovers(tmp_path, {"pipe"}) == []


def test_a_folder_is_refused(tmp_path):
    with pytest.raises(OutputError, match="not a regular file"):
        write_text(tmp_path, "x")


def _refused(path) -> bool:
    """Whether `check_writable(path)` raises OutputError, as an unprivileged user (root may write anywhere)."""
    if os.geteuid() != 0:
        try:
            check_writable(path)
        except OutputError:
            return True
        return False
    pid = os.fork()
    if pid == 0:  # the child drops root, checks, and reports through its exit status
        code = 4
        try:
            os.setgid(NOBODY)
            os.setuid(NOBODY)
            check_writable(path)
            code = 0
        except OutputError:
            code = 3
        finally:
            os._exit(code)
    _, status = os.waitpid(pid, 0)
    code = os.waitstatus_to_exitcode(status)
    assert code in (0, 3), f"the unprivileged check failed otherwise (exit {code})"
    return code == 3


def test_check_writable_refuses_a_read_only_folder_before_any_work():
    base = Path(tempfile.mkdtemp())
    try:
        base.chmod(0o755)  # reachable by the unprivileged user
        read_only, writable = base / "read_only", base / "writable"
        read_only.mkdir(mode=0o555)
        writable.mkdir()
        writable.chmod(0o777)
        read_only.chmod(0o555)
        assert _refused(read_only / "out.json")
        assert _refused(read_only / "missing" / "folders" / "out.json")  # the nearest existing folder counts
        assert not _refused(writable / "out.json")
        assert not _refused(writable / "missing" / "out.json")
    finally:
        shutil.rmtree(base)


def test_append_text_appends_whole_lines(tmp_path):
    log = tmp_path / "new" / "runs.csv"  # missing folders are created
    append_text(log, "a,b\n")
    append_text(log, "1,2\n")
    append_text(log, "3,4\n")
    assert log.read_text() == "a,b\n1,2\n3,4\n"


def test_write_json_writes_numpy_values_and_paths(tmp_path):
    out = write_json(tmp_path / "out.json", {"pose": np.eye(2), "x": np.float32(0.5), "n": np.int64(3),
                                             "path": Path("a/b.stl")})
    assert json.loads(out.read_text()) == {"pose": [[1.0, 0.0], [0.0, 1.0]], "x": 0.5, "n": 3, "path": "a/b.stl"}
    with pytest.raises(TypeError, match="object is not JSON serialisable"):
        write_json(tmp_path / "bad.json", {"x": object()})
    assert not (tmp_path / "bad.json").exists() and leftovers(tmp_path, {"out.json"}) == []

"""GL platform selection, and the GL test suite on the platform this process does not use."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from drrreg.render import GLUnavailableError, select_platform

HERE = Path(__file__).resolve().parent
OTHER = {"egl": "osmesa", "osmesa": "egl"}[os.environ.get("DRRREG_TEST_PLATFORM", "egl")]


def platform_works(name: str) -> bool:
    """Whether a fresh process can create a GL context on platform `name`."""
    env = {**os.environ, "PYOPENGL_PLATFORM": name}
    code = f"from drrreg.render.context import create_context; create_context({name!r})"
    return subprocess.run([sys.executable, "-c", code], capture_output=True, env=env).returncode == 0


@pytest.mark.slow
def test_render_tests_pass_on_the_other_platform():
    # PyOpenGL binds one platform per process: run the GL tests again in a fresh one.
    if not platform_works(OTHER):
        pytest.skip(f"no {OTHER} GL context on this machine (python -m drrreg.render --check says why)")
    env = {**os.environ, "DRRREG_TEST_PLATFORM": OTHER, "PYOPENGL_PLATFORM": OTHER}
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                           str(HERE / "test_render.py"), str(HERE / "test_volume_render.py")], capture_output=True, text=True, env=env, cwd=HERE.parent)
    assert proc.returncode == 0, f"GL tests failed on {OTHER}:\n{proc.stdout[-4000:]}\n{proc.stderr[-2000:]}"
    assert " passed" in proc.stdout


def test_unknown_platform_is_refused():
    with pytest.raises(GLUnavailableError, match="unknown GL platform"):
        select_platform("glx")


def test_another_platform_after_binding_is_refused(renderer):
    with pytest.raises(GLUnavailableError, match="already bound"):
        select_platform(OTHER)
    assert select_platform(renderer.platform) == renderer.platform


@pytest.mark.slow
def test_the_platform_check_reports_each_platform_cleanly():
    # What setup runs: one line per platform, each from its own process, and no warning around them.
    proc = subprocess.run([sys.executable, "-m", "drrreg.render", "--check"], capture_output=True, text=True)
    lines = proc.stdout.strip().splitlines()
    assert [line.split(":")[0] for line in lines] == ["egl", "osmesa"], proc.stdout
    works = [platform_works(name) for name in ("egl", "osmesa")]
    assert proc.returncode == (0 if any(works) else 1), (proc.stdout, works)
    assert "Warning" not in proc.stderr, proc.stderr


def _run_child(code: str, env: dict) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)


@pytest.mark.slow
def test_automatic_choice_prefers_egl_and_needs_no_variable():
    if not platform_works("egl"):
        pytest.skip("no EGL context on this machine (python -m drrreg.render --check says why)")
    env = {k: v for k, v in os.environ.items() if k != "PYOPENGL_PLATFORM"}
    proc = _run_child("from drrreg.render import Renderer; print(Renderer().platform)", env)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "egl"


@pytest.mark.slow
def test_missing_libraries_give_one_clear_error():
    # A machine with neither Mesa EGL nor OSMesa: the probes find nothing.
    env = {k: v for k, v in os.environ.items() if k != "PYOPENGL_PLATFORM"}
    code = ("import sys\nimport drrreg.render.context as gl\n"
            "gl._egl_can_open_display = lambda: False\ngl._osmesa_library_present = lambda: False\n"
            "try:\n    gl.create_context()\nexcept gl.GLUnavailableError as e:\n    print(e); sys.exit(3)\n")
    proc = _run_child(code, env)
    assert proc.returncode == 3, proc.stderr[-2000:]
    assert "libegl1" in proc.stdout and "libosmesa6" in proc.stdout and "scripts/setup.sh" in proc.stdout


@pytest.mark.slow
def test_cli_reports_missing_gl_without_traceback(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "PYOPENGL_PLATFORM"}
    code = ("import sys\nimport drrreg.render.context as gl\n"
            "gl._egl_can_open_display = lambda: False\ngl._osmesa_library_present = lambda: False\n"
            "from drrreg.cli import main\nsys.exit(main(['demo', '--out', sys.argv[1], '--quiet']))\n")
    proc = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, env=env)
    assert proc.returncode == 2
    assert proc.stderr.startswith("drrreg: error: neither EGL nor OSMesa") and "Traceback" not in proc.stderr

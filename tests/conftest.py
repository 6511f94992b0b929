"""Shared fixtures.  GL tests run on the platform named by DRRREG_TEST_PLATFORM
(EGL by default); tests/test_platforms.py re-runs them on the other platform in
a fresh process, since PyOpenGL binds to one platform per process."""

import os
from pathlib import Path

import pytest

DATA = Path(__file__).resolve().parent.parent / "data"
PLATFORM = os.environ.get("DRRREG_TEST_PLATFORM", "egl")


@pytest.fixture(scope="session")
def gl_platform():
    return PLATFORM


@pytest.fixture(scope="session")
def renderer():
    from drrreg.render import Renderer

    r = Renderer(PLATFORM)
    yield r
    r.close()


@pytest.fixture(scope="session")
def humerus():
    from drrreg.mesh import load_mesh

    return load_mesh(DATA / "humerus_phantom.stl")


def decimated_file(mesh, faces: int, path):
    """`mesh` decimated to about `faces` faces, written to `path` and read back as scene files see it."""
    from drrreg.mesh import levels_of_detail, load_mesh

    levels_of_detail(mesh, [faces])[0].export(path)
    return load_mesh(path)

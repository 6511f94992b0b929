"""Shared fixtures.  GL tests run on the platform named by DRRREG_TEST_PLATFORM
(EGL by default); tests/test_platforms.py re-runs them on the other platform in
a fresh process, since PyOpenGL binds to one platform per process."""

import os

import pytest

PLATFORM = os.environ.get("DRRREG_TEST_PLATFORM", "egl")
# Before --doctest-modules imports drrreg's modules: one that imports OpenGL binds this process's platform.
os.environ.setdefault("PYOPENGL_PLATFORM", PLATFORM)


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
    from drrreg.phantoms import phantom_path

    return load_mesh(phantom_path("humerus"))


@pytest.fixture(scope="session")
def decimated_file():
    """``decimated_file(mesh, faces, path)``: `mesh` decimated to about `faces` faces, written to `path`
    and read back as scene files see it."""
    from drrreg.mesh import levels_of_detail, load_mesh

    def decimate(mesh, faces: int, path):
        levels_of_detail(mesh, [faces])[0].export(path)
        return load_mesh(path)

    return decimate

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

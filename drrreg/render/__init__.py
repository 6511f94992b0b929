"""Rendering posed bone models through virtual fluoroscopes, headless OpenGL and CPU reference.

Modules, each over the ones before it:

`context`
    Offscreen EGL / OSMesa contexts and the choice of platform
    (``python -m drrreg.render --check`` reports what works here).
`resources`
    `GLResources`, the resource half: one context, its program cache, mesh
    and volume uploads cached by content hash, framebuffers, recovery from a
    lost context.
`views`
    The exact pixel projection, view and pose batches, tiled drawing.
`mesh_renderer`
    `Renderer`, the drawing half for meshes: silhouette, coverage, depth and
    path length.
`volume_renderer`
    `VolumeRenderer`, the drawing half for CT volumes: ray-marched line
    integrals (DRRs) and their Beer-Lambert intensity.
`drr`
    `DRRRenderer`, the DRR of bone models (`drrreg.model.BoneModel`): volumes,
    cortical shells and uniform meshes summed in one image.
`intensity`
    `beer_lambert`, X-ray intensity from line integrals.
`reference`
    `raycast` and `volume_line_integrals`, the CPU oracles (no OpenGL), used
    by the tests.

Shaders are package data in ``drrreg/render/shaders/``.
"""

import importlib

# Where each public name lives.  Loaded on first use (as scikit-image does), so
# importing the CPU reference loads no GL code.
_SUBMODULE = {
    "Renderer": "mesh_renderer", "KINDS": "mesh_renderer",
    "VolumeRenderer": "volume_renderer", "VOLUME_KINDS": "volume_renderer",
    "DRRRenderer": "drr",
    "beer_lambert": "intensity",
    "GLResources": "resources",
    "create_context": "context", "select_platform": "context", "Context": "context", "PLATFORMS": "context",
    "GLUnavailableError": "context", "ContextLostError": "context",
}

__all__ = list(_SUBMODULE)


def __getattr__(name: str):
    if name not in _SUBMODULE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f".{_SUBMODULE[name]}", __name__), name)


def __dir__():
    return sorted(set(globals()) | set(__all__))

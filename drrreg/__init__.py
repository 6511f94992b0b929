"""drrreg: the 3D pose of bones from X-ray fluoroscopy by 2D/3D registration.

The stages, each a module that knows only those below it: `pose` ->
`fluoroscope` -> `mesh`, `volume` -> `model` -> `render` (GL context, renderers, CPU reference), `contour` ->
`features`, `preparation`, `similarity` -> `targets` -> `objectives` -> `optimize` -> `registration`
-> `scene_registration` -> `track`, `study`, `batch` -> `evaluate` (scoring their outputs against known poses) -> `cli`; every
file format in `drrreg.io`.

>>> import drrreg
>>> from drrreg.io.scene import load_scene
>>> result = drrreg.register_scene(load_scene("scene.json"))   # doctest: +SKIP

`drrreg.register` registers a mesh to targets given in Python (see
`drrreg.registration.register`).
"""

from .registration import RegistrationResult, RegistrationSettings, register
from .scene_registration import register_scene

__all__ = ["register", "register_scene", "RegistrationSettings", "RegistrationResult"]
__version__ = "0.1.0"

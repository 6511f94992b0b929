"""drrreg: 3D pose of bones from X-ray fluoroscopy by 2D/3D registration."""

__version__ = "0.1.0"

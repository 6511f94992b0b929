"""Landmark files: anatomical points picked in the views (pixels) and on the bone model (mm).

Two CSV files, with a header naming the columns (any order; other columns are
ignored) and one row per point; blank lines are skipped::

    landmark,view,u_px,v_px            # picked in the radiographs (read_landmarks_2d)
    radial_styloid,cam01,412.5,288.0
    radial_styloid,cam02,377.0,301.5

    landmark,x_mm,y_mm,z_mm            # on the bone model (read_landmarks_3d)
    radial_styloid,12.1,-3.4,88.0

``u_px`` is the column and ``v_px`` the row of the image, 0-based, as most image
viewers show them (ImageJ / Fiji, GIMP, napari): ``(0, 0)`` is the centre of
the top-left pixel, ``v`` grows down (`drrreg.fluoroscope`'s convention).  A
viewer that counts from 1 (MATLAB) reads 1 more than these; one that puts
``(0, 0)`` at the top-left pixel's corner reads 0.5 more.  ``view`` is the name
of one of the scene's views.  The model points are in mm in the bone model's
frame as drrreg reads it: the mesh file's after its ``mesh_scale``, or a
volume's mm frame (`drrreg.io.volumes`).

Errors name the file, line and column.
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np

from ..errors import InputError
from .files import read_text

__all__ = ["LANDMARK_2D_COLUMNS", "LANDMARK_3D_COLUMNS", "read_landmarks_2d", "read_landmarks_3d"]

LANDMARK_2D_COLUMNS = ("landmark", "view", "u_px", "v_px")
LANDMARK_3D_COLUMNS = ("landmark", "x_mm", "y_mm", "z_mm")


def _rows(path, columns, what: str):
    """``(where, {column: text})`` of each row of a landmark CSV, `where` naming the file and line."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: {what} file not found")
    header = None
    with io.StringIO(read_text(p, what), newline="") as fh:
        for lineno, row in enumerate(csv.reader(fh), start=1):
            cells = [c.strip() for c in row]
            if not any(cells):
                continue
            if header is None:
                header = {name.lower(): i for i, name in enumerate(cells)}
                missing = [c for c in columns if c not in header]
                if missing:
                    raise InputError(f"{p}: line {lineno}: the header lacks column(s) {', '.join(missing)}: a "
                                     f"{what} file's header is {','.join(columns)}, got {','.join(cells)!r}")
                last = max(header[c] for c in columns)
                continue
            if len(cells) <= last:
                raise InputError(f"{p}: line {lineno}: {len(cells)} values, too few for the header's "
                                 f"{','.join(columns)}")
            yield f"{p}: line {lineno}", {c: cells[header[c]] for c in columns}
    if header is None:
        raise InputError(f"{p}: empty file: expected the header {','.join(columns)} and one row per landmark")


def _number(where: str, row: dict, column: str) -> float:
    try:
        value = float(row[column])
    except ValueError:
        raise InputError(f"{where}, column {column}: not a number: {row[column]!r}") from None
    if not math.isfinite(value):
        raise InputError(f"{where}, column {column}: must be finite, got {row[column]!r}")
    return value


def _name(where: str, row: dict, column: str) -> str:
    if not row[column]:
        raise InputError(f"{where}, column {column}: empty; give the {column}'s name")
    return row[column]


def read_landmarks_2d(path) -> dict[str, dict[str, np.ndarray]]:
    """Landmarks picked in the views: ``{landmark: {view: (u, v) px}}`` (see the module docstring).

    Raises
    ------
    InputError
        A missing file or column, a value that is not a finite number, an
        empty name, or a landmark given twice in one view; the message names
        the file, line and column.
    """
    picked: dict[str, dict[str, np.ndarray]] = {}
    for where, row in _rows(path, LANDMARK_2D_COLUMNS, "2D landmarks"):
        name, view = _name(where, row, "landmark"), _name(where, row, "view")
        uv = np.array([_number(where, row, "u_px"), _number(where, row, "v_px")])
        if view in picked.get(name, {}):
            raise InputError(f"{where}: landmark {name!r} is given twice in view {view!r}; keep one")
        picked.setdefault(name, {})[view] = uv
    return picked


def read_landmarks_3d(path) -> dict[str, np.ndarray]:
    """Landmarks on the bone model: ``{landmark: (x, y, z) mm}`` in the model's frame (see the module docstring).

    Raises
    ------
    InputError
        A missing file or column, a value that is not a finite number, an
        empty name, or a landmark given twice; the message names the file,
        line and column.
    """
    points: dict[str, np.ndarray] = {}
    for where, row in _rows(path, LANDMARK_3D_COLUMNS, "model landmarks"):
        name = _name(where, row, "landmark")
        if name in points:
            raise InputError(f"{where}: landmark {name!r} is given twice; keep one")
        points[name] = np.array([_number(where, row, c) for c in LANDMARK_3D_COLUMNS[1:]])
    return points

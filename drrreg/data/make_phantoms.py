#!/usr/bin/env python
"""Write the bundled bone phantoms ``humerus_phantom.stl`` and ``scapula_phantom.stl``.

The meshes come from `drrreg.phantoms` (implicit surfaces, marching cubes,
quadric decimation) and are fully deterministic: running this script with the
defaults reproduces the committed files byte for byte.  Both are binary STL in
mm, in the humerus's anatomical frame (+Z superior, +X lateral, +Y anterior,
origin at the humerus's volume centroid).

    python data/make_phantoms.py                 # rewrite data/*.stl
    python data/make_phantoms.py --out /tmp/ph --faces 10000
"""

from __future__ import annotations

import argparse
import hashlib
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from drrreg import phantoms

HERE = Path(__file__).resolve().parent


def stl_bytes(mesh, label: str) -> bytes:
    """Binary STL of `mesh` with a fixed 80-byte header (never starting with 'solid')."""
    data = mesh.export(file_type="stl")
    header = f"drrreg {label}, binary STL, mm".encode("ascii")[:80].ljust(80, b"\0")
    return header + data[80:]


def describe(name: str, mesh, path: Path, data: bytes) -> None:
    lo, hi = mesh.bounds
    print(f"{name}: {path}")
    print(f"  faces       {len(mesh.faces)}   vertices {len(mesh.vertices)}")
    print(f"  watertight  {mesh.is_watertight}   winding consistent {mesh.is_winding_consistent}   bodies {mesh.body_count}")
    print(f"  volume      {mesh.volume / 1000.0:.2f} cm^3   area {mesh.area / 100.0:.1f} cm^2")
    print(f"  centroid    {np.array2string(mesh.center_mass, precision=3)} mm")
    print(f"  bounds      x [{lo[0]:.1f}, {hi[0]:.1f}]  y [{lo[1]:.1f}, {hi[1]:.1f}]  z [{lo[2]:.1f}, {hi[2]:.1f}] mm")
    print(f"  size        {np.array2string(hi - lo, precision=1)} mm")
    print(f"  sha256      {hashlib.sha256(data).hexdigest()}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=HERE, help="output folder (default: %(default)s)")
    parser.add_argument(
        "--faces",
        type=int,
        default=None,
        help=f"target face count of both meshes (default: humerus {phantoms.HUMERUS_FACES}, "
        f"scapula {phantoms.SCAPULA_FACES})",
    )
    parser.add_argument("--spacing", type=float, default=phantoms.SPACING_MM, help="grid spacing, mm (default: %(default)s)")
    args = parser.parse_args(argv)
    if args.faces is not None and args.faces < 500:
        parser.error("--faces must be at least 500")
    args.out.mkdir(parents=True, exist_ok=True)

    t0 = time.perf_counter()
    humerus = phantoms.humerus_phantom(args.faces or phantoms.HUMERUS_FACES, spacing_mm=args.spacing)
    scapula = phantoms.scapula_phantom(args.faces or phantoms.SCAPULA_FACES, spacing_mm=args.spacing)
    elapsed = time.perf_counter() - t0

    for name, mesh in (("humerus", humerus), ("scapula", scapula)):
        path = args.out / f"{name}_phantom.stl"
        data = stl_bytes(mesh, f"{name} phantom")
        path.write_bytes(data)
        describe(name, mesh, path, data)

    # The frame's origin is a constant of drrreg.phantoms: it must stay the default humerus's centroid.
    offset = np.linalg.norm(humerus.center_mass)
    print(f"humerus centroid is {offset:.4f} mm from the origin")
    defaults = args.faces in (None, phantoms.HUMERUS_FACES) and args.spacing == phantoms.SPACING_MM
    if defaults and offset > 0.01:
        print(
            "error: update drrreg.phantoms._HUMERUS_CENTROID_DESIGN by adding "
            f"{np.array2string(humerus.center_mass, precision=4, separator=', ')}",
            file=sys.stderr,
        )
        return 1

    # The bones must not touch: no scapula vertex inside the humerus, a joint space left.
    inside = humerus.contains(scapula.vertices).sum()
    gap = cKDTree(humerus.vertices).query(scapula.vertices)[0].min()
    print(f"scapula vertices inside the humerus: {inside}; closest vertices {gap:.2f} mm apart")
    print(f"generated in {elapsed:.1f} s")
    if inside:
        print("error: the scapula intersects the humerus", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

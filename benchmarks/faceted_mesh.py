"""What a coarsely faceted mesh costs, and what Loop subdivision buys back.

Protocol (issue 14): the OpenSim humerus as published (676 faces,
``/work/shared/data/opensim/humerus_rv.stl``) registered biplane to masks of
its smooth twin (Loop-subdivided 3 times, 43k faces, rendered with drrreg's
renderer at known poses: the point is the model mismatch, not the renderer).
A biplane rig, beams ``--angle`` deg apart, SID 1000 mm, isocentre 700 mm,
``--size`` px over 512 mm (1024 px of 0.5 mm by default).  Each run draws a
true pose (a few deg / mm about a base pose) and a start ``--start`` deg /
mm off it, and registers with drrreg's defaults (global search, then
``contour_distance`` refinement) within +/-15 deg / mm of the start; the
same runs with the raw mesh and with it subdivided ``--subdivide`` times
(`drrreg.mesh.smooth_subdivide`: Loop's surface as it is, the default and
the twin's own, and with the volume kept, about 0.3 mm outside it).
``--single-plane`` uses the first view only.  Prints per mesh: its faces,
`drrreg.mesh.facet_deviation_mm` and that in pixels at the bone (what the
registration's warning says), the final objective, and the rotation error
about the bone's long axis, the geodesic rotation error and the centroid
error (mean and max over runs), evaluations and CPU time.

    .venv/bin/python benchmarks/faceted_mesh.py [--runs 3] [--size 1024] [--subdivide 1 2]
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _results import write_csv  # noqa: E402

from drrreg.fluoroscope import biplane, pixel_jacobian  # noqa: E402
from drrreg.mesh import facet_deviation_mm, load_mesh, mesh_centroid, smooth_subdivide  # noqa: E402
from drrreg.pose import geodesic_angle_deg, transform_points, world_from_mesh  # noqa: E402
from drrreg.registration import RegistrationSettings, register  # noqa: E402
from drrreg.render import Renderer  # noqa: E402
from drrreg.targets import make_target  # noqa: E402

RAW = Path("/work/shared/data/opensim/humerus_rv.stl")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--mesh", default=str(RAW), help="the coarse mesh (default: %(default)s)")
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--size", type=int, default=1024, help="image side, px (over 512 mm)")
    parser.add_argument("--angle", type=float, default=60.0, help="inter-beam angle, deg")
    parser.add_argument("--single-plane", action="store_true", help="the first view only")
    parser.add_argument("--subdivide", type=int, nargs="+", default=[2], help="subdivision counts to compare")
    parser.add_argument("--start", type=float, default=5.0, help="start off the truth, deg and mm per axis")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--csv", default="benchmarks/faceted_mesh.csv", help="per-run CSV (default: %(default)s)")
    args = parser.parse_args(argv)
    if not Path(args.mesh).is_file():
        print(f"skipped: {args.mesh} not found (the OpenSim meshes live in /work/shared/data/opensim/)")
        return 0
    logging.basicConfig(level=logging.WARNING, format="  log: %(message)s")
    raw = load_mesh(args.mesh)
    truth_mesh = smooth_subdivide(raw, 3, keep_volume=False, name="the smooth twin")
    meshes = {f"raw ({len(raw.faces)} faces)": raw}
    for n in args.subdivide:
        for keep in (False, True):
            smooth = smooth_subdivide(raw, n, keep_volume=keep)
            meshes[f"Loop x{n}{', volume kept' if keep else ''} ({len(smooth.faces)} f)"] = smooth
    pivot = mesh_centroid(truth_mesh)
    long_axis = int(np.argmax(truth_mesh.extents))  # the mesh frame's axis along the shaft
    views = biplane(1000.0, 700.0, 512.0 / args.size, (args.size, args.size), inter_beam_angle_deg=args.angle)
    if args.single_plane:
        views = dict(list(views.items())[:1])
    # the shaft across both beams (they turn about world Z)
    base = world_from_mesh([90.0 if long_axis == 1 else 0.0, 0.0, 20.0], [0, 0, 0], "thesis", pivot)
    px_per_mm = max(float(np.mean(np.linalg.svd(pixel_jacobian(f, transform_points(base, pivot)[None])[0],
                                                compute_uv=False))) for f in views.values())
    settings = RegistrationSettings(rotation_range_deg=15.0, translation_range_mm=15.0, objective={"distance": 1.0})
    rng = np.random.default_rng(args.seed)
    cases = []
    for _ in range(args.runs):
        truth = world_from_mesh(rng.uniform(-10, 10, 3), rng.uniform(-5, 5, 3), "rotvec",
                                transform_points(base, pivot)) @ base
        start = world_from_mesh(rng.uniform(-args.start, args.start, 3), rng.uniform(-args.start, args.start, 3),
                                "rotvec", transform_points(truth, pivot)) @ truth
        cases.append((truth, start))
    rows = []
    with Renderer() as renderer:
        targets = [{n: make_target(f.image_size_px, mask=renderer.render(f, truth_mesh, truth, "silhouette"))
                    for n, f in views.items()} for truth, _ in cases]
        for label, mesh in meshes.items():
            for k, ((truth, start), target) in enumerate(zip(cases, targets)):
                wall, cpu = time.perf_counter(), time.process_time()
                result = register(mesh, views, target, start, pivot, settings, renderer)
                wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
                T = result.world_from_mesh
                error = np.degrees(Rotation.from_matrix(T[:3, :3] @ truth[:3, :3].T).as_rotvec())
                rows.append({"mesh": label, "run": k, "faces": len(mesh.faces),
                             "facet_deviation_mm": facet_deviation_mm(mesh), "objective": result.objective,
                             "long_axis_deg": abs(float(error @ truth[:3, long_axis])),
                             "geodesic_deg": geodesic_angle_deg(T, truth),
                             "centroid_mm": float(np.linalg.norm(transform_points(T, pivot)
                                                                 - transform_points(truth, pivot))),
                             "evaluations": result.evaluations, "restarts": result.restarts,
                             "flag": result.quality["flag"],
                             "wall_s": wall, "cpu_s": cpu})
    geometry = "single plane" if args.single_plane else f"biplane {args.angle:g} deg"
    print(f"{geometry}, {args.size} px of {512 / args.size:.3g} mm ({px_per_mm:.2f} px per mm at the bone), masks "
          f"of the {len(truth_mesh.faces)}-face Loop twin, {args.runs} runs, start {args.start:g} deg/mm off")
    print(f"{'mesh':36s} {'facets mm':>9s} {'px':>5s} {'objective':>9s} {'long axis deg':>15s} "
          f"{'geodesic deg':>13s} {'centroid mm':>12s} {'evals':>6s} {'CPU s':>6s}")
    for label in meshes:
        mine = [r for r in rows if r["mesh"] == label]

        def stat(key, rows=mine):
            values = np.array([r[key] for r in rows])
            return f"{values.mean():6.2f} ({values.max():5.2f})"

        deviation = mine[0]["facet_deviation_mm"]
        print(f"{label:36s} {deviation:9.3f} {deviation * px_per_mm:5.2f} "
              f"{np.mean([r['objective'] for r in mine]):9.3g} {stat('long_axis_deg'):>15s} "
              f"{stat('geodesic_deg'):>13s} {stat('centroid_mm'):>12s} "
              f"{np.mean([r['evaluations'] for r in mine]):6.0f} {np.mean([r['cpu_s'] for r in mine]):6.1f}")
    print("errors: mean (max) over runs")
    write_csv(args.csv, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Capture range on real radiographs: the wrist's frame 0002 against its independent reference.

Data: ``../shared/data/autoscoper_wrist`` (real biplane videoradiography of a
cadaveric wrist, two calibrated MayaCam 2 views, CT volumes of radius and
ulna) and ``reference_0002.json``, an image-based reference pose of both bones
made by another method (tolerance 1 deg / 0.5 mm for the radius, 4 deg /
0.5 mm for the ulna: a judgement, there is no marker truth).

Each bone is registered, the other fixed in the DRR at its reference pose,
from the wrist notebook's hand-set ``INITIAL`` pose (37 deg and 17.6 mm from
the reference for the radius: a roll about its long axis and a slide along
it) and from ``--starts`` seeded starts drawn uniformly within +/-``--range-deg``
(rotation vector about the bone's centroid) and +/-``--range-mm`` of the
reference.  The recipe is the README's: gradient correlation of the log
radiograph flattened over 50 px, the collimator excluded, a ROI following the
bone 5 mm around its projection, the search of `drrreg.registration` with its
axial scan (``--axial-starts`` turns, slides within +/-``--axial-range-mm``)
finished at ``--finest`` px.  Errors are the geodesic rotation and the
distance at the reference's centroid; a run succeeds within the bone's
tolerance, and a "good" flag is wrong beyond twice it.  Prints the success
rate per bone, the capture range by start distance, the flags' calibration,
evaluations and seconds, and writes every run to CSV.

    .venv/bin/python benchmarks/wrist.py [--starts 40] [--finest 880] [--csv benchmarks/wrist.csv]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _results import capture_lines, profile_lines, write_csv  # noqa: E402

DATA = Path(os.environ.get("DRRREG_SHARED", Path(__file__).resolve().parents[2] / "shared")) / "data" / \
    "autoscoper_wrist"
VIEWS = ("cam01", "cam02")
VOXEL_MM = (0.39625, 0.39625, 0.625)  # Autoscoper's sample trial file for these volumes
#: The wrist notebook's hand-set initial poses (6-digit rotations, re-orthonormalised on reading).
INITIAL = {
    "radius": [[-0.587583, -0.805188, -0.080110, 131.805248], [-0.060035, 0.142111, -0.988028, 134.840926],
               [0.806934, -0.575740, -0.131842, 71.032083], [0.0, 0.0, 0.0, 1.0]],
    "ulna": [[-0.221877, 0.967991, 0.117318, 114.033146], [-0.087142, 0.100150, -0.991149, 124.014104],
             [-0.971173, -0.230137, 0.062132, 113.543427], [0.0, 0.0, 0.0, 1.0]],
}
OTHER = {"radius": "ulna", "ulna": "radius"}
CAPTURE_EDGES_DEG, CAPTURE_EDGES_MM = (0, 10, 20, 30, 40, 60), (0, 5, 10, 15, 20, 40)


def load():
    """Cameras, radiographs, collimator exclusions, bone models and reference of frame 0002."""
    from scipy import ndimage

    from drrreg.io.cameras import read_mayacam
    from drrreg.io.images import read_image
    from drrreg.io.volumes import read_volume
    from drrreg.model import BoneModel
    from drrreg.pose import check_rigid

    cameras = {c: read_mayacam(DATA / "calibration" / f"xr_calib_wrist_{c}.txt") for c in VIEWS}
    radiographs = {c: read_image(DATA / "radiographs" / c / f"xr_rad_uln_{c}_UND.0002.tif") for c in VIEWS}
    # the collimator's black border and 24 px around it (the README's recipe; a scene file's "exclude")
    exclude = {c: ~ndimage.binary_erosion(radiographs[c] >= 8, iterations=24) for c in VIEWS}
    bones = {name: BoneModel(volume=read_volume(DATA / "volumes" / f"{stem}_dcm_cropped.tif", voxel_size_mm=VOXEL_MM,
                                                frame="autoscoper"), name=name)
             for name, stem in (("radius", "rad"), ("ulna", "uln"))}
    reference = json.loads((DATA / "reference_0002.json").read_text())["bones"]
    initial = {name: check_rigid(pose, f"INITIAL[{name!r}]") for name, pose in INITIAL.items()}
    return cameras, radiographs, exclude, bones, reference, initial


def errors(reference: dict, pose) -> tuple[float, float]:
    """Geodesic rotation (deg) and distance at the reference's centroid (mm) of a pose from the reference."""
    from drrreg.pose import geodesic_angle_deg, transform_points

    truth = np.asarray(reference["world_from_mesh"], dtype=float)
    centroid = np.asarray(reference["centroid_mesh_mm"], dtype=float)
    return (float(geodesic_angle_deg(pose, truth)),
            float(np.linalg.norm(transform_points(pose, centroid) - transform_points(truth, centroid))))


def start_pose(reference: dict, seed: int, range_deg: float, range_mm: float):
    """A start drawn uniformly within +/- the ranges (rotation vector, translation) of the reference."""
    from drrreg.pose import transform_points, world_from_mesh

    rng = np.random.default_rng(seed)
    truth = np.asarray(reference["world_from_mesh"], dtype=float)
    centre = transform_points(truth, reference["centroid_mesh_mm"])
    rotation_deg, translation_mm = rng.uniform(-range_deg, range_deg, 3), rng.uniform(-range_mm, range_mm, 3)
    offset = world_from_mesh(rotation_deg, translation_mm, "rotvec", centre)
    return offset @ truth


def register_once(data, name: str, start, args, renderer):
    """One registration of bone `name` from `start`, the other bone at its reference pose."""
    from drrreg.preparation import Preparation
    from drrreg.registration import RegistrationSettings, projection_roi, register
    from drrreg.targets import RoiSpec, make_target

    cameras, radiographs, exclude, bones, reference, _ = data
    preparation = Preparation(log=True, flatten_px=50.0, normalise=True)
    targets = {c: make_target(cameras[c].image_size_px, image=radiographs[c], preparation=preparation,
                              exclude=exclude[c], roi=projection_roi(renderer, bones[name], cameras[c], start,
                                                                     margin_mm=args.margin))
               for c in VIEWS}
    settings = RegistrationSettings(objective={"gradient_correlation": 1.0}, finest_size_px=args.finest,
                                    rotation_range_deg=args.box_deg, translation_range_mm=args.box_mm,
                                    global_max_evals=args.global_evals, axial_starts=args.axial_starts,
                                    axial_range_mm=args.axial_range_mm, hypotheses=args.hypotheses, restarts=0,
                                    seed=args.seed)
    other = OTHER[name]
    return register(bones[name], cameras, targets, start, settings=settings, renderer=renderer,
                    fixed=[(bones[other], np.asarray(reference[other]["world_from_mesh"]))],
                    follow_roi={c: RoiSpec(margin_mm=args.margin, follow=True) for c in VIEWS})


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--starts", type=int, default=40, help="random starts per bone (default: %(default)s)")
    p.add_argument("--range-deg", type=float, default=30.0, help="start rotations, +/- deg (default: %(default)s)")
    p.add_argument("--range-mm", type=float, default=20.0, help="start translations, +/- mm (default: %(default)s)")
    p.add_argument("--bones", nargs="+", default=["radius", "ulna"], choices=["radius", "ulna"])
    p.add_argument("--finest", type=int, help="finest level's image side, px (default: from the voxels, 880)")
    p.add_argument("--box-deg", type=float, default=20.0, help="search box, +/- deg (default: %(default)s)")
    p.add_argument("--box-mm", type=float, default=20.0, help="search box, +/- mm (default: %(default)s)")
    p.add_argument("--global-evals", type=int, default=1000, help="global search budget (default: %(default)s)")
    p.add_argument("--axial-starts", type=int, default=12, help="turns of the axial scan (default: %(default)s)")
    p.add_argument("--axial-range-mm", type=float, default=20.0, help="slides of the axial scan, +/- mm")
    p.add_argument("--hypotheses", type=int, default=3, help="hypotheses per source (default: %(default)s)")
    p.add_argument("--margin", type=float, default=5.0, help="ROI margin around the bone, mm (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="search seed (default: %(default)s)")
    p.add_argument("--csv", default="benchmarks/wrist.csv", help="per-run CSV (default: %(default)s)")
    return p


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    if not DATA.is_dir():
        print(f"wrist data not found at {DATA}: set DRRREG_SHARED to the folder holding data/autoscoper_wrist",
              file=sys.stderr)
        return 2
    from drrreg.render import Renderer

    data = load()
    reference, initial = data[4], data[5]
    tolerance = {name: (reference[name]["tolerance"]["rotation_deg"], reference[name]["tolerance"]["centroid_mm"])
                 for name in args.bones}
    rows = []
    with Renderer() as renderer:
        for name in args.bones:
            starts = [("INITIAL", initial[name])] + [(f"random {seed}", start_pose(reference[name], seed,
                                                                                    args.range_deg, args.range_mm))
                                                     for seed in range(args.starts)]
            for label, start in starts:
                began = time.perf_counter()
                result = register_once(data, name, start, args, renderer)
                deg, mm = errors(reference[name], result.world_from_mesh)
                start_deg, start_mm = errors(reference[name], start)
                max_deg, max_mm = tolerance[name]
                rows.append({"bone": name, "start": label, "start_deg": start_deg, "start_mm": start_mm,
                             "rotation_deg": deg, "translation_mm": mm, "success": deg <= max_deg and mm <= max_mm,
                             "wrong": deg > 2 * max_deg or mm > 2 * max_mm, "flag": result.quality["flag"],
                             "basin_gap": result.quality["basin_gap"], "basins": len(result.basins),
                             "objective": result.objective, "evaluations": result.evaluations,
                             "stages": result.stages,
                             "seconds": time.perf_counter() - began})
                print(f"\r{len(rows)}/{len(args.bones) * len(starts)} runs", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    print(f"wrist frame 0002 against reference_0002.json; starts +/-{args.range_deg:g} deg / +/-{args.range_mm:g} mm "
          f"of it and INITIAL; box +/-{args.box_deg:g} deg / {args.box_mm:g} mm, {args.global_evals} global "
          f"evaluations, finest {args.finest or 'auto'} px, axial scan {args.axial_starts} turns x +/-"
          f"{args.axial_range_mm:g} mm, {args.hypotheses} hypotheses; one process on {os.cpu_count()} cores "
          f"(load {os.getloadavg()[0]:.1f})")
    print(f"{'bone':7} {'start':10} {'success':>8} {'med deg':>8} {'med mm':>7} {'good&wrong':>10} {'evals':>6} "
          f"{'s/reg':>6}")
    for name in args.bones:
        for label, group in (("INITIAL", [r for r in rows if r["bone"] == name and r["start"] == "INITIAL"]),
                             ("random", [r for r in rows if r["bone"] == name and r["start"] != "INITIAL"])):
            if not group:
                continue
            print(f"{name:7} {label:10} {100 * np.mean([r['success'] for r in group]):7.0f}% "
                  f"{np.median([r['rotation_deg'] for r in group]):8.2f} "
                  f"{np.median([r['translation_mm'] for r in group]):7.2f} "
                  f"{sum(r['flag'] == 'good' and r['wrong'] for r in group):10d} "
                  f"{np.mean([r['evaluations'] for r in group]):6.0f} {np.mean([r['seconds'] for r in group]):6.1f}")
    for name in args.bones:
        group = [r for r in rows if r["bone"] == name]
        print(f"{name}: capture range (success within {tolerance[name][0]:g} deg / {tolerance[name][1]:g} mm; "
              "wrong: beyond twice that)")
        print("\n".join(capture_lines(group, "start_deg", CAPTURE_EDGES_DEG, "deg")))
        print("\n".join(capture_lines(group, "start_mm", CAPTURE_EDGES_MM, "mm")))
    print(f"profile of the optimiser stages, every run ({len(rows)}):")
    print("\n".join(profile_lines([s for r in rows for s in r["stages"]], 1760)))
    write_csv(args.csv, rows, [k for k in rows[0] if k != "stages"])
    return 0


if __name__ == "__main__":
    sys.exit(main())

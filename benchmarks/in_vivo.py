"""Registration of in-vivo-like images: segmentation, overlap, calibration, magnification.

Simulated shoulder fluoroscopy (drrreg.synthetic: humerus under the scapula in a
soft-tissue body, quantum noise, blur, 8 bits, 1024 px at 0.3 mm) is segmented
inside a user-like ROI box (morphological Chan-Vese).  The global search uses
the segmented outline (robust, truncated distance); the refinement compares
DRR-like renders with the image itself inside the ROI (gradient correlation),
since the segmentation is biased where the bone is thin and cut where the
scapula overlaps (Nelder-Mead: the image noise makes that objective rough,
where BOBYQA's quadratic models stop early; with a budget of 1200 evaluations
per level, since a single plane's flat depth direction takes the simplex long).  Registered:

- biplane and single plane, with the true (calibrated) geometry;
- with the SID unknown (estimated with the pose);
- with a 20% wrong magnification and no estimation (the thesis's failure).

Prints pose errors (geodesic deg, centroid mm; single plane: in-plane and
out-of-plane translation), fitted SIDs, and times; writes a CSV.

    .venv/bin/python benchmarks/in_vivo.py [--runs 3] [--csv benchmarks/in_vivo.csv]
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _results import write_csv  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SETTINGS = dict(objective={"distance": 1.0}, refine_objective={"gradient_correlation": 1.0},
                objective_options={"distance": {"loss": "truncated", "scale_px": 4.0}},
                rotation_range_deg=10, translation_range_mm=10, local_algorithm="LN_NELDERMEAD", local_max_evals=1200)


def _case(renderer, humerus, scapula, seed: int):
    from drrreg.fluoroscope import biplane
    from drrreg.targets import make_target
    from drrreg.pose import world_from_mesh
    from drrreg.segmentation import roi_from_box, segment_bone
    from drrreg.synthetic import simulate_fluoroscopy

    rng = np.random.default_rng(seed)
    # The phantoms share a frame: the scapula where it belongs, the arm a little rotated about its centroid.
    world_from_scapula = world_from_mesh([0, 0, 0], [0, 0, -60], "thesis", [0, 0, 0])
    truth = world_from_mesh(rng.uniform(-6, 6, 3), np.r_[rng.uniform(-3, 3, 3)] + [0, 0, -60], "thesis", [0, 0, 0])
    views = biplane(1000.0, 700.0, 0.3, (1024, 1024), 60.0, isocentre_mm=(0.0, 0.0, 60.0))
    targets, segmentation_iou = {}, {}
    for name, fluoro in views.items():
        sim = simulate_fluoroscopy(renderer, humerus, truth, fluoro, others=[(scapula, world_from_scapula, 0.9)],
                                   seed=seed * 10 + len(targets))
        rows, cols = np.nonzero(sim.bone_mask)
        # A user's box around the humerus: 25 px margins, clipped to the image.
        box = (max(cols.min() - 25, 0), max(rows.min() - 25, 0), min(cols.max() + 25, 1023), min(rows.max() + 25, 1023))
        roi = roi_from_box((1024, 1024), box)
        mask = segment_bone(sim.image, roi, "chan_vese")
        truth_roi = sim.bone_mask & roi
        segmentation_iou[name] = float((mask & truth_roi).sum() / (mask | truth_roi).sum())
        targets[name] = make_target((1024, 1024), mask=mask, image=sim.image.astype(np.float32), roi=roi)
    return truth, views, targets, segmentation_iou


def _errors(found, truth, pivot, view=None):
    from drrreg.pose import geodesic_angle_deg, transform_points

    d = transform_points(found, pivot) - transform_points(truth, pivot)
    out = {"rotation_deg": geodesic_angle_deg(found, truth), "translation_mm": float(np.linalg.norm(d))}
    if view is not None:  # as the thesis: along the central beam (out of plane) and across it (in plane)
        from scipy.spatial.transform import Rotation

        beam = view.world_from_source[:3, 2]
        out["out_of_plane_mm"] = float(abs(d @ beam))
        out["in_plane_mm"] = float(np.linalg.norm(d - (d @ beam) * beam))
        error = Rotation.from_matrix(found[:3, :3] @ truth[:3, :3].T).as_rotvec(degrees=True)
        out["in_plane_deg"] = float(abs(error @ beam))  # rotation about the beam
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=3, help="simulated cases (default: %(default)s)")
    parser.add_argument("--csv", default="benchmarks/in_vivo.csv")
    args = parser.parse_args(argv)
    from drrreg.mesh import levels_of_detail, mesh_centroid
    from drrreg.phantoms import load_phantom
    from drrreg.pose import transform_points, world_from_mesh
    from drrreg.registration import RegistrationSettings, register
    from drrreg.render import Renderer

    humerus, scapula = load_phantom("humerus"), load_phantom("scapula")
    model = levels_of_detail(humerus, [10000])[0]
    pivot = mesh_centroid(humerus)
    rows = []
    with Renderer() as renderer:
        for seed in range(args.runs):
            truth, views, targets, iou = _case(renderer, humerus, scapula, seed)
            rng = np.random.default_rng(100 + seed)
            start = world_from_mesh(rng.uniform(-8, 8, 3), rng.uniform(-8, 8, 3), "rotvec",
                                    transform_points(truth, pivot)) @ truth
            wrong = {n: replace(f, source_to_image_mm=1.2 * f.source_to_image_mm) for n, f in views.items()}
            uncertain = {n: replace(f, source_to_image_mm=f.source_to_image_mm * (1.05, 0.96)[i])
                         for i, (n, f) in enumerate(views.items())}
            cases = [
                ("biplane, calibrated", views, targets, {}),
                ("biplane, SID estimated (nominal +5%/-4%)", uncertain, targets,
                 {"estimate_sid": True, "local_max_evals": 2000}),
                ("biplane, magnification 20% wrong", wrong, targets, {}),
                ("single plane, calibrated", {"A": views["A"]}, {"A": targets["A"]}, {}),
                ("single plane, magnification 20% wrong", {"A": wrong["A"]}, {"A": targets["A"]}, {}),
            ]
            for label, fluoros, tg, extra in cases:
                t0 = time.perf_counter()
                settings = RegistrationSettings(**{**SETTINGS, "seed": seed, **extra})
                result = register(model, fluoros, tg, start, pivot, settings, renderer)
                row = {"case": label, "seed": seed, "segmentation_iou": min(iou[n] for n in tg),
                       **_errors(result.world_from_mesh, truth, pivot, views["A"] if len(tg) == 1 else None),
                       "sid_error_percent": max((abs(result.sid_mm[n] / views[n].source_to_image_mm - 1) * 100
                                                 for n in result.sid_mm), default=float("nan")),
                       "evaluations": result.evaluations, "seconds": time.perf_counter() - t0}
                rows.append(row)
                print(f"{label:42} seed {seed}: {row['rotation_deg']:.3f} deg {row['translation_mm']:.3f} mm"
                      + (f" (in-plane {row['in_plane_deg']:.3f} deg {row['in_plane_mm']:.3f} mm, out-of-plane "
                         f"{row['out_of_plane_mm']:.2f} mm)" if "in_plane_mm" in row else "")
                      + (f", SID error {row['sid_error_percent']:.2f}%" if result.sid_mm else "")
                      + f", segmentation IoU {row['segmentation_iou']:.3f}, {row['seconds']:.1f} s", flush=True)
    print(f"\n{'case (max over runs)':42} {'deg':>7} {'mm':>7} {'in-plane deg':>12} {'in-plane mm':>11} {'SID %':>6}")
    for label in dict.fromkeys(r["case"] for r in rows):
        part = [r for r in rows if r["case"] == label]
        worst = {k: max(r.get(k, np.nan) for r in part) for k in
                 ("rotation_deg", "translation_mm", "in_plane_deg", "in_plane_mm", "sid_error_percent")}
        print(f"{label:42} {worst['rotation_deg']:7.3f} {worst['translation_mm']:7.3f} {worst['in_plane_deg']:12.3f} "
              f"{worst['in_plane_mm']:11.3f} {worst['sid_error_percent']:6.2f}")
    write_csv(args.csv, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())

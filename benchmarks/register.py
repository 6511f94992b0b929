"""Registration accuracy and speed on synthetic biplane images of the humerus phantom.

Protocol (issue "registration engine"): a perspective biplane fluoroscope
(SID 1000 mm, isocentre 700 mm from the sources, 90 deg apart, 1024 px at
0.5 mm, so the bone spans about 850 px), images rendered from the full
phantom at a true pose, the model a lighter level of detail (10k faces by
default), and starts drawn uniformly within +/-RANGE deg (rotation vector) and
+/-RANGE mm of the truth, searched inside start +/-RANGE.  Each objective gets
its own target: masks for the outline and area terms, the DRR-like grey image
for the intensity terms.  Prints per objective the mean and max error per DOF
(thesis convention, about the centroid), the geodesic rotation error, the
success rate (every DOF within 0.05 deg / 0.05 mm), evaluations and wall time
per registration; writes every run to CSV.

    .venv/bin/python benchmarks/register.py [--runs 100] [--objectives distance area inertia ncc] [--jobs 2]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _results import write_csv  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
OBJECTIVES = {  # name -> (target kind, search objective)
    "distance": ("mask", {"distance": 1.0}),
    "area": ("mask", {"iou": 1.0}),
    "inertia": ("mask", {"inertia": 1.0}),
    "ncc": ("image", {"ncc": 1.0}),
    "gradient_correlation": ("image", {"gradient_correlation": 1.0}),
}
THESIS_GA_EVALS = 400 * 200
TRUE_POSE = ([10.0, -20.0, 5.0], [2.0, -3.0, 4.0])  # thesis convention, deg / mm, about the centroid

_state = {}


def _setup(size: int, faces: int):
    from drrreg.fluoroscope import biplane
    from drrreg.features import attenuation_image
    from drrreg.mesh import levels_of_detail, load_mesh, mesh_centroid
    from drrreg.targets import make_target
    from drrreg.pose import world_from_mesh
    from drrreg.render import Renderer, beer_lambert

    full = load_mesh(ROOT / "data" / "humerus_phantom.stl")
    model = levels_of_detail(full, [faces])[0]
    pivot = mesh_centroid(full)
    views = biplane(1000.0, 700.0, 0.5 * 1024 / size, (size, size), 90.0)
    truth = world_from_mesh(*TRUE_POSE, "thesis", pivot)
    renderer = Renderer()
    targets = {"mask": {}, "image": {}}
    for name, f in views.items():
        targets["mask"][name] = make_target(f.image_size_px, mask=renderer.render(f, full, truth, "silhouette"))
        # Raw detector intensity, then its logarithm: the line integral the renders are linear in.
        image = beer_lambert(renderer.render(f, full, truth, "path_length"), 0.04, "dark")
        targets["image"][name] = make_target(f.image_size_px, image=attenuation_image(image), polarity="bright")
    _state.update(model=model, pivot=pivot, views=views, truth=truth, renderer=renderer, targets=targets)


def _run(job):
    from drrreg.pose import geodesic_angle_deg, pose_parameters, world_from_mesh
    from drrreg.registration import RegistrationSettings, register

    objective, seed, span, options = job
    s = _state
    rng = np.random.default_rng(seed)
    start = world_from_mesh(rng.uniform(-span, span, 3), rng.uniform(-span, span, 3), "rotvec",
                            s["truth"][:3, :3] @ s["pivot"] + s["truth"][:3, 3]) @ s["truth"]
    kind, weights = OBJECTIVES[objective]
    settings = RegistrationSettings(**{"rotation_range_deg": span, "translation_range_mm": span, "objective": weights,
                                       "seed": seed, **options})
    t0 = time.perf_counter()
    res = register(s["model"], s["views"], s["targets"][kind], start, s["pivot"], settings, s["renderer"])
    seconds = time.perf_counter() - t0
    found = np.r_[pose_parameters(res.world_from_mesh, "thesis", s["pivot"])]
    true = np.r_[pose_parameters(s["truth"], "thesis", s["pivot"])]
    err = np.abs(found - true)
    return {"objective": objective, "seed": seed, "d_alpha_deg": err[0], "d_beta_deg": err[1], "d_gamma_deg": err[2],
            "d_x_mm": err[3], "d_y_mm": err[4], "d_z_mm": err[5],
            "geodesic_deg": geodesic_angle_deg(res.world_from_mesh, s["truth"]),
            "success": bool(err[:3].max() <= 0.05 and err[3:].max() <= 0.05),
            "evaluations": res.evaluations, "seconds": seconds, "restarts": res.restarts, "objective_value": res.objective}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=20, help="seeded runs per objective (default: %(default)s)")
    parser.add_argument("--objectives", nargs="+", default=["distance", "area", "inertia", "ncc"], choices=list(OBJECTIVES))
    parser.add_argument("--range", type=float, default=20.0, help="start offset and search range, deg and mm")
    parser.add_argument("--size", type=int, default=1024, help="image size, px (default: %(default)s)")
    parser.add_argument("--faces", type=int, default=10000, help="faces of the model mesh (default: %(default)s)")
    parser.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE",
                        help="RegistrationSettings fields, e.g. global_max_evals=1500 coarse_size_px=64")
    parser.add_argument("--jobs", type=int, default=1, help="processes (default 1: clean per-core timings)")
    parser.add_argument("--csv", default="benchmarks/register.csv", help="per-run CSV (default: %(default)s)")
    args = parser.parse_args(argv)
    options = {}
    for item in args.set:
        key, _, value = item.partition("=")
        options[key] = json.loads(value) if value not in ("None", "none") else None
    jobs = [(o, seed, args.range, options) for o in args.objectives for seed in range(args.runs)]
    with ProcessPoolExecutor(args.jobs, initializer=_setup, initargs=(args.size, args.faces)) as pool:
        rows = []
        for i, row in enumerate(pool.map(_run, jobs), 1):
            rows.append(row)
            print(f"\r{i}/{len(jobs)} runs", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    print(f"biplane {args.size} px, model {args.faces} faces, starts and search +/-{args.range:g} deg/mm, "
          f"{args.runs} runs per objective, {args.jobs} process(es) on {os.cpu_count()} cores, settings {options}")
    dofs = ["d_alpha_deg", "d_beta_deg", "d_gamma_deg", "d_x_mm", "d_y_mm", "d_z_mm"]
    print(f"{'objective':22} {'stat':5} " + " ".join(f"{d[2:]:>9}" for d in dofs)
          + f" {'geodesic':>9} {'success':>8} {'evals':>6} {'s/reg':>6} {'GA/evals':>8}")
    for objective in args.objectives:
        part = [r for r in rows if r["objective"] == objective]
        ok = sum(r["success"] for r in part)
        evals = np.mean([r["evaluations"] for r in part])
        secs = np.mean([r["seconds"] for r in part])
        for stat, fn in (("mean", np.mean), ("max", np.max)):
            print(f"{objective:22} {stat:5} " + " ".join(f"{fn([r[d] for r in part]):9.4f}" for d in dofs)
                  + f" {fn([r['geodesic_deg'] for r in part]):9.4f}"
                  + (f" {ok:>4}/{len(part):<3} {evals:6.0f} {secs:6.2f} {THESIS_GA_EVALS / evals:8.1f}" if stat == "mean" else ""))
    write_csv(args.csv, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())

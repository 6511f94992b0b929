"""Coverage of the standard errors: does the 95% interval hold the measured error 95% of the time?

Protocol (issue 14): single-plane registrations of the humerus phantom
(decimated to ``--faces``) with ``contour_distance`` refinement, to targets
made noisy so that errors are not zero.  Each run draws a true pose (a few
degrees and mm about a base pose), a start (``--start`` deg and mm off the
truth) and the noise, then refines by Gauss-Newton (the local stage of
`drrreg.registration.register`, one level) and compares the pose error
projected on each reported direction with ``1.96`` times its standard error
from the result's covariance:

* ``depth``: the pivot's translation along the beam,
* ``across_u``, ``across_v``: the two directions across the beam,
* ``rot_x``, ``rot_y``, ``rot_z``: rotation about the bone's own axes.

Noise (``--noise``): ``segmented``, the antialiased render plus Gaussian
pixel noise (``--sigma``), blurred (``--blur`` px) and thresholded at 0.5 (a segmented noisy image: the
outline's errors are correlated over a few pixels); ``outline``, the exact
outline displaced along its normal by smooth noise (``--sigma`` px,
correlated over ``--length`` px).  Coverage should be 90-99% per DOF
(binomial sd over 100 runs: 2.2%).

    .venv/bin/python benchmarks/uncertainty_coverage.py [--runs 100] [--size 128] [--noise segmented]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _results import write_csv  # noqa: E402

from drrreg.features import outline_contours  # noqa: E402
from drrreg.fluoroscope import single_plane  # noqa: E402
from drrreg.mesh import levels_of_detail, load_mesh, mesh_centroid  # noqa: E402
from drrreg.phantoms import phantom_path  # noqa: E402
from drrreg.pose import transform_points, world_from_mesh  # noqa: E402
from drrreg.registration import RegistrationSettings, beam_directions, register  # noqa: E402
from drrreg.render import Renderer  # noqa: E402
from drrreg.targets import make_target  # noqa: E402

DOFS = ("depth", "across_u", "across_v", "rot_x", "rot_y", "rot_z")


def noisy_target(renderer, fluoro, mesh, pose, rng, noise, sigma, length, blur):
    """A target of the mesh at `pose` whose outline carries correlated errors."""
    coverage = renderer.render(fluoro, mesh, pose, "coverage")
    if noise == "segmented":
        grey = ndimage.gaussian_filter(coverage + rng.normal(0.0, sigma, coverage.shape), blur)
        return make_target(fluoro.image_size_px, mask=grey >= 0.5)
    pieces = []
    for piece in outline_contours(coverage):
        step = np.linalg.norm(np.roll(piece, -1, axis=0) - piece, axis=1)
        tangent = np.roll(piece, -1, axis=0) - np.roll(piece, 1, axis=0)
        normal = np.c_[tangent[:, 1], -tangent[:, 0]] / np.maximum(np.linalg.norm(tangent, axis=1), 1e-9)[:, None]
        # white noise smoothed along the arc length (wrapping round the closed outline), unit variance
        white = rng.normal(size=len(piece))
        kernel_px = length / max(float(np.mean(step)), 1e-9)
        smooth = ndimage.gaussian_filter1d(white, kernel_px, mode="wrap")
        smooth *= sigma / max(float(np.std(smooth)), 1e-12)
        pieces.append(piece + smooth[:, None] * normal)
    return make_target(fluoro.image_size_px, outline=pieces)


def run_once(renderer, fluoros, mesh, pivot, base, rng, args) -> dict:
    (name, fluoro), = fluoros.items()
    centre = transform_points(base, pivot)
    truth = world_from_mesh(rng.uniform(-5, 5, 3), rng.uniform(-5, 5, 3), "rotvec", centre) @ base
    true_centre = transform_points(truth, pivot)
    start = world_from_mesh(rng.uniform(-args.start, args.start, 3), rng.uniform(-args.start, args.start, 3),
                            "rotvec", true_centre) @ truth
    target = noisy_target(renderer, fluoro, mesh, truth, rng, args.noise, args.sigma, args.length, args.blur)
    settings = RegistrationSettings(global_algorithm=None, objective={"distance": 1.0}, coarse_size_px=args.size,
                                    rotation_range_deg=15, translation_range_mm=40, restarts=0)
    result = register(mesh, fluoros, {name: target}, start, pivot, settings, renderer)
    C = np.asarray(result.covariance)[:6, :6]
    T = result.world_from_mesh
    rot_err = np.degrees(Rotation.from_matrix(T[:3, :3] @ truth[:3, :3].T).as_rotvec())
    trans_err = transform_points(T, pivot) - true_centre
    beam = beam_directions(fluoros, transform_points(T, pivot))[name]
    across = np.linalg.svd(np.eye(3) - np.outer(beam, beam))[0][:, :2]
    directions = {"depth": (beam, False), "across_u": (across[:, 0], False), "across_v": (across[:, 1], False),
                  **{f"rot_{a}": (T[:3, k], True) for k, a in enumerate("xyz")}}
    row = {"objective": result.objective, "evaluations": result.evaluations, "flag": result.quality["flag"]}
    for dof, (d, is_rotation) in directions.items():
        block, err = (C[:3, :3], rot_err) if is_rotation else (C[3:, 3:], trans_err)
        se = float(np.sqrt(d @ block @ d))
        row[f"{dof}_error"], row[f"{dof}_se"] = float(d @ err), se
        row[f"{dof}_inside"] = bool(abs(d @ err) <= 1.96 * se)
    return row


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=100)
    parser.add_argument("--size", type=int, default=128, help="image side, px")
    parser.add_argument("--faces", type=int, default=2000)
    parser.add_argument("--noise", choices=("segmented", "outline"), default="segmented")
    parser.add_argument("--sigma", type=float, default=None,
                        help="pixel noise sd (segmented, default 0.3) or outline displacement sd px (outline, "
                             "default 0.5)")
    parser.add_argument("--blur", type=float, default=1.0, help="segmented: Gaussian blur before the threshold, px")
    parser.add_argument("--length", type=float, default=4.0, help="outline noise correlation length, px")
    parser.add_argument("--start", type=float, default=2.0, help="start off the truth, deg and mm per axis")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--csv", default="benchmarks/uncertainty_coverage.csv",
                        help="per-run CSV (default: %(default)s)")
    args = parser.parse_args(argv)
    args.sigma = (0.3 if args.noise == "segmented" else 0.5) if args.sigma is None else args.sigma
    mesh = levels_of_detail(load_mesh(phantom_path("humerus")), [args.faces])[0]
    pivot = mesh_centroid(mesh)
    # 300 mm of humerus over about 0.8 of the image
    fluoros = single_plane(1000.0, 700.0, 300 * 1000 / 700 / (0.8 * args.size), (args.size, args.size))
    base = world_from_mesh([10, 15, 20], [0, 0, 0], "thesis", pivot)
    rng = np.random.default_rng(args.seed)
    rows = []
    wall, cpu = time.perf_counter(), time.process_time()
    with Renderer() as renderer:
        for _ in range(args.runs):
            rows.append(run_once(renderer, fluoros, mesh, pivot, base, rng, args))
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    print(f"single plane, {args.size} px, {len(mesh.faces)} faces, noise {args.noise} (sigma {args.sigma}"
          f"{f', length {args.length} px' if args.noise == 'outline' else f', blur {args.blur} px'}), "
          f"{args.runs} runs, "
          f"{wall:.1f} s wall, {cpu:.1f} s CPU")
    print(f"{'dof':10s} {'coverage':>9s} {'rms error':>10s} {'rms se':>8s} {'rms z':>6s}")
    for dof in DOFS:
        err = np.array([r[f"{dof}_error"] for r in rows])
        se = np.array([r[f"{dof}_se"] for r in rows])
        inside = np.mean([r[f"{dof}_inside"] for r in rows])
        unit = "deg" if dof.startswith("rot") else "mm"
        print(f"{dof:10s} {100 * inside:8.0f}% {np.sqrt(np.mean(err ** 2)):7.3f} {unit:3s}"
              f"{np.sqrt(np.mean(se ** 2)):7.3f} {np.sqrt(np.mean((err / se) ** 2)):6.2f}")
    flags = [r["flag"] for r in rows]
    print("flags:", {f: flags.count(f) for f in sorted(set(flags))},
          f"mean evaluations {np.mean([r['evaluations'] for r in rows]):.0f}")
    write_csv(args.csv, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Tracking accuracy and throughput on a synthetic biplane sequence of the humerus phantom.

Protocol (issue "Track whole fluoroscopy sequences"): the biplane fluoroscope
of benchmarks/register.py (SID 1000 mm, isocentre 700 mm from the sources, 90
deg apart, 1024 px at 0.5 mm), masks rendered from the full phantom moving
smoothly (sums of sines on the three rotation-vector and three translation
components, scaled so the largest step between frames is --step deg of
geodesic rotation and --step mm of centroid motion), the model a lighter
level of detail (10k faces by default) and the first frame's initial pose 1
deg / 1 mm off the truth; the masks binary, or with --soft-masks 8-bit soft
masks (the 4x multisampled coverage, as an anti-aliased or probabilistic
segmentation gives).  Tracks it with `drrreg.track.track` in this one
process (one renderer) and prints the per-frame errors (geodesic rotation,
centroid translation, per thesis DOF) against the truth, the frames within
0.05 deg / 0.05 mm, the global fallbacks, the throughput (frames per second of
wall time, and CPU seconds per frame), and a profile of one more frame.

    .venv/bin/python benchmarks/track.py [--frames 100] [--size 1024] [--faces 10000] [--downsample 1] [--soft-masks]
"""

from __future__ import annotations

import argparse
import cProfile
import io
import os
import pstats
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
BASE_POSE = ([10.0, -20.0, 5.0], [2.0, -3.0, 4.0])  # thesis convention, deg / mm, about the centroid
PERIODS = np.array([[50.0, 70.0, 90.0], [60.0, 80.0, 45.0]])  # frames, rotation / translation components
PHASES = np.array([[0.0, 1.0, 2.0], [0.5, 1.5, 3.0]])


def motion(frames: int, step: float, pivot) -> np.ndarray:
    """(frames, 4, 4) true poses whose largest frame-to-frame step is `step` deg and `step` mm."""
    from drrreg.pose import geodesic_angle_deg, transform_points, world_from_mesh

    base = world_from_mesh(*BASE_POSE, "thesis", pivot)
    centre = transform_points(base, pivot)
    k = np.arange(frames)[:, None]
    waves = np.sin(2 * np.pi * k[None] / PERIODS[:, None, :] + PHASES[:, None, :])  # (2, frames, 3)
    scale = np.ones(2)
    for _ in range(3):  # the geodesic step is nearly linear in the amplitude: a few rescalings make it exact
        poses = np.stack([world_from_mesh(scale[0] * r, scale[1] * d, "rotvec", centre) @ base
                          for r, d in zip(*waves)])
        rot = max(geodesic_angle_deg(a, b) for a, b in zip(poses[:-1], poses[1:]))
        mm = np.linalg.norm(np.diff(transform_points(poses, pivot), axis=0), axis=1).max()
        scale *= step / np.array([rot, mm])
    return poses


def errors(poses, truth, pivot) -> dict:
    from drrreg.pose import geodesic_angle_deg, pose_parameters, transform_points

    found = np.r_[pose_parameters(poses, "thesis", pivot)]
    true = np.r_[pose_parameters(truth, "thesis", pivot)]
    d = transform_points(poses, pivot) - transform_points(truth, pivot)
    return {"geodesic_deg": geodesic_angle_deg(poses, truth), "centroid_mm": float(np.linalg.norm(d)),
            **dict(zip(["alpha", "beta", "gamma", "x", "y", "z"], np.abs(found - true)))}


def print_errors(label: str, errs: list) -> None:
    keys = ["geodesic_deg", "centroid_mm", "alpha", "beta", "gamma", "x", "y", "z"]
    print(f"{label}:\n{'error':5} " + " ".join(f"{k:>12}" for k in keys))
    for stat, fn in (("mean", np.mean), ("max", np.max)):
        print(f"{stat:5} " + " ".join(f"{fn([e[k] for e in errs]):12.4f}" for k in keys))
    within = sum(e["geodesic_deg"] <= 0.05 and e["centroid_mm"] <= 0.05 for e in errs)
    dof_within = sum(max(e[k] for k in keys[2:5]) <= 0.05 and max(e[k] for k in keys[5:]) <= 0.05 for e in errs)
    print(f"frames within 0.05 deg / 0.05 mm: {within}/{len(errs)} (geodesic, centroid), {dof_within}/{len(errs)} "
          f"(every thesis DOF)")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--size", type=int, default=1024, help="image size, px (default: %(default)s)")
    parser.add_argument("--faces", type=int, default=10000, help="faces of the model mesh (default: %(default)s)")
    parser.add_argument("--step", type=float, default=2.0, help="largest step per frame, deg and mm")
    parser.add_argument("--downsample", type=int, default=1, help="tracking resolution: 1 full, 2 half")
    parser.add_argument("--smooth", type=int, default=7, help="also score the poses smoothed over this many frames")
    parser.add_argument("--soft-masks", action="store_true",
                        help="frames as 8-bit soft masks of the multisampled coverage instead of binary masks")
    parser.add_argument("--out", help="folder for the sequence and poses.csv (default: a temporary one)")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        return run(args, Path(args.out or tmp))


def run(args, out: Path) -> int:
    from drrreg.fluoroscope import biplane
    from drrreg.mesh import levels_of_detail, load_mesh, mesh_centroid
    from drrreg.pose import transform_points, world_from_mesh
    from drrreg.render import Renderer
    from drrreg.synthetic import write_synthetic_sequence
    from drrreg.track import POSE_COLUMNS, load_sequence, smooth_poses, track

    out.mkdir(parents=True, exist_ok=True)
    full = load_mesh(ROOT / "data" / "humerus_phantom.stl")
    model_path = out / f"humerus_{args.faces}.stl"
    levels_of_detail(full, [args.faces])[0].export(model_path)
    pivot = mesh_centroid(load_mesh(model_path))
    views = biplane(1000.0, 700.0, 0.5 * 1024 / args.size, (args.size, args.size), 90.0)
    truth = motion(args.frames + 1, args.step, pivot)  # one more frame, for the profile
    centre = transform_points(truth[0], pivot)
    start = world_from_mesh([1.0, -0.5, 0.5], [0.5, 0.5, -0.5], "rotvec", centre) @ truth[0]
    renderer = Renderer()
    write_synthetic_sequence(out / "case", views, {"humerus": (model_path, full)}, {"humerus": truth}, renderer,
                             {"humerus": start}, frame_type="soft_mask" if args.soft_masks else "mask",
                             tracking={"downsample": args.downsample})
    sequence = load_sequence(out / "case" / "sequence.json")
    profiled = sequence.frames.pop()  # tracked alone at the end, under the profiler
    csv = out / "poses.csv"
    csv.unlink(missing_ok=True)
    load = os.getloadavg()
    wall, cpu = time.perf_counter(), time.process_time()
    result = track(sequence, csv, renderer)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    rows = [r for r in result.rows if r["flag"] != "missing_frame"]
    step_mm = np.linalg.norm(np.diff(transform_points(truth, pivot), axis=0), axis=1).max()
    print(f"biplane {args.size} px, model {args.faces} faces ({'soft' if args.soft_masks else 'binary'} masks from the "
          f"full {len(full.faces)}), "
          f"{args.frames} frames, largest step {args.step:g} deg / {step_mm:.2f} mm, tracking at 1/{args.downsample} "
          f"resolution, 1 process on {os.cpu_count()} cores (load average {load[0]:.1f} at start, "
          f"{os.getloadavg()[0]:.1f} at end)")
    smoothed = smooth_poses(rows, {"humerus": pivot}, args.smooth)
    for label, poses in (("tracked", rows), (f"smoothed over {args.smooth} frames", smoothed)):
        print_errors(label, [errors(np.array([r[c] for c in POSE_COLUMNS]).reshape(4, 4), truth[r["frame"]], pivot)
                             for r in poses])
    flags = {f: len(result.frames_with(f)) for f in ("ok", "global_fallback", "poor", "missing_frame")}
    print(f"flags: {flags}; global fallbacks at frames {result.frames_with('global_fallback') or 'none'}")
    evals = np.array([r["evaluations"] for r in rows])
    print(f"throughput: {args.frames / wall:.2f} frames/s ({wall / args.frames:.3f} s wall, {cpu / args.frames:.3f} s "
          f"CPU per frame); evaluations per frame mean {evals.mean():.0f}, max {evals.max()}")

    sequence.frames.append(profiled)  # resuming the CSV tracks this frame alone
    profile = cProfile.Profile()
    profile.enable()
    last = track(sequence, csv, renderer).rows[-1]
    profile.disable()
    text = io.StringIO()
    pstats.Stats(profile, stream=text).sort_stats("tottime").print_stats(12)
    print(f"profile of frame {profiled} ({last['evaluations']} evaluations, {last['seconds']:.3f} s under the "
          f"profiler), by own time:")
    print("\n".join(line for line in text.getvalue().splitlines()[4:] if line.strip()))
    renderer.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Registration on realistic radiographs: synthetic CT, overlapping anatomy, noise, blur and 8 bits.

Protocol (issue "registration on real radiographs"): a synthetic CT of the
humerus phantom (`drrreg.synthetic.phantom_ct`: cortical shell over marrow
with a trabecular texture, the scapula over the humeral head, rib-like tubes
crossing the shaft, a soft-tissue envelope) is posed at a true pose in a
perspective biplane rig (SID 1000 mm, isocentre 700 mm from the sources,
views 75 deg apart) and projected by the CPU reference
(`drrreg.render.reference.volume_line_integrals`, not the GL path).  The
image chain of a flat-panel detector follows: Beer-Lambert transmission
``exp(-mu_scale L)`` with a smooth heel-effect trend, Poisson quantum noise,
a Gaussian detector PSF, electronic noise, and 8-bit quantisation, bone dark.  The noise is one
draw per ``--seed`` (each view its own stream; Poisson quanta by the inverse CDF, so a change in the
line integrals' last digits redraws nothing); the runs of one seed share it and vary the start, so
the error floor is that draw's: report several seeds (0.16 and 0.41 deg medians were two draws).

The models registered are what a user would have (`drrreg.synthetic.target_model`),
not the generator's voxels: ``volume``, the bone segmented from the CT and
resampled to a rotated grid, shown against soft tissue as a DRR's transfer
function would (the muscle attenuation it displaces subtracted, ``--background``:
without it the marrow, barely denser than muscle in the radiograph, is a
solid bone in the model, and the fit is biased by ~0.3 deg about the long
axis and ~0.15 mm along it); ``mesh``, its marching-cubes surface, decimated,
of uniform density; ``mesh+shell``, that mesh with a cortical shell
(`drrreg.model.CorticalShell`) whose thickness, guessed at ``--shell-mm``, is
estimated from the images (``estimate_shell_thickness``; ``--no-estimate-shell``
keeps the guess).  Neither the other bone nor the ribs nor the
soft tissue is modelled: they are clutter.  Each view's target is prepared
as a user would (log of the raw intensity, optional background flattening,
contrast normalisation) inside the bone's projection at the *start* pose
dilated by a margin (15 mm: it must hold the bone wherever the start put it),
re-made 15 mm around the projection at the current estimate before each
refinement stage (``--follow-margin``: from the start's ROI the objective's
minimum lay up to 1 deg off the truth's about the long axis).
Flattening (``--flatten``) helps ``ncc`` against the soft tissue's trend but
removes the bone's own low frequencies that the model's DRR keeps, so it is
off by default.  The axial rotation of the humerus (about its long axis,
world Z here) is the weakly seen direction: its objective is nearly flat at
the coarse levels, so the full-resolution refinement carries it.

Starts are drawn uniformly within +/-RANGE deg (rotation vector) and
+/-RANGE mm of the truth (seeded); the search box around each start covers
the truth.  The search: a global nlopt search at the coarsest pyramid level,
then local refinement level by level to full resolution, restarting where
the final objective is poor (``--restart-threshold '{"gradient_correlation":
"agree"}' --restarts 2``: until two searches agree on the pose), then the
Hessian of the standard errors, a Newton step and a line search along its
flattest direction, as `drrreg.registration.register` does by default.  Per model and
objective it prints the success rate (geodesic rotation error <= 0.5 deg and
pivot error <= 0.5 mm), median and 95th percentile errors, evaluations and
wall time per biplane registration, and writes every run to CSV.  Rendered images are cached in a
temporary folder keyed by the arguments that make them.

    .venv/bin/python benchmarks/real_images.py [--runs 20] [--models volume mesh mesh+shell]
        [--objectives gradient_correlation local_ncc ncc mutual_information] [--csv benchmarks/real_images.csv]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _results import capture_lines, profile_lines, write_csv  # noqa: E402

MODELS = ("volume", "mesh", "mesh+shell")
OBJECTIVES = ("gradient_correlation", "local_ncc", "ncc", "mutual_information")
#: Objective options of the search (the benchmark's tuned values).
OBJECTIVE_OPTIONS = {"local_ncc": {"patch_px": [9.0]}, "mutual_information": {"bins": 32}}
#: True pose of the humerus: rotation vector (deg) about its centroid, which sits this far from the isocentre (mm).
TRUE_ROTVEC_DEG = (4.0, -6.0, 10.0)
TRUE_OFFSET_MM = (3.0, -2.0, -40.0)
SUCCESS_DEG, SUCCESS_MM = 0.5, 0.5
#: A fit flagged "good" this far from the truth is a wrong flag (issue: at most 1 run in 100).
WRONG_DEG, WRONG_MM = 2.0, 2.0
#: Bins of the start's distance from the truth (deg of rotation, mm of translation) of the capture range.
CAPTURE_EDGES = (0, 10, 20, 30, 40, 60)


@dataclass
class Case:
    """One benchmark scene: the rig, the true pose, the radiographs, and the models a user would have."""

    views: dict
    truth: np.ndarray  # world_from_mesh
    pivot_mm: np.ndarray
    images: dict  # view -> (h, w) uint8 radiograph, bone dark
    models: dict  # kind -> BoneModel


def image_chain(line_integral, rng, mu_scale: float = 1.0, photons: float = 2000.0, psf_px: float = 0.8,
                electronic: float = 2.0, heel: float = 0.1, air_grey: float = 240.0) -> np.ndarray:
    """A flat-panel radiograph (uint8, bone dark) of a line-integral image.

    ``exp(-mu_scale L)`` times a smooth trend (heel effect and uneven
    exposure, +/- `heel`), Poisson noise at `photons` quanta per unattenuated
    pixel, a Gaussian PSF of `psf_px` pixels, Gaussian electronic noise of
    `electronic` grey levels, and 8 bits with the unattenuated beam at `air_grey`.
    """
    from scipy import ndimage

    h, w = line_integral.shape
    v, u = np.mgrid[0:h, 0:w] / max(h, w)
    from scipy.stats import poisson

    phase = rng.uniform(0, 2 * np.pi, 2)
    trend = 1.0 + heel * (0.6 * (u - 0.5) + 0.4 * np.sin(2.0 * v + phase[0]) * np.cos(1.5 * u + phase[1]))
    # Poisson quanta by the inverse CDF of uniforms drawn apart from the expected counts: numpy's sampler takes
    # a varying number of draws, so a 1e-6 change in the line integrals (a CPU reference's summation order)
    # redrew 85-93% of the pixels, and the benchmark's median moved from 0.16 to 0.41 deg with the draw alone.
    uniform, electronic_noise = rng.uniform(size=(h, w)), rng.normal(0.0, electronic, (h, w))
    quanta = poisson.ppf(uniform, photons * trend * np.exp(-mu_scale * np.asarray(line_integral, dtype=float)))
    blurred = ndimage.gaussian_filter(quanta, psf_px) if psf_px > 0 else quanta
    grey = blurred * (air_grey / photons) + electronic_noise
    return np.clip(np.round(grey), 0, 255).astype(np.uint8)


def _cache_key(args) -> str:
    """The radiographs' arguments and the code that makes them (a cache keyed on arguments alone kept stale images)."""
    import inspect

    from drrreg.render import reference
    from drrreg.synthetic import ct

    keys = {k: getattr(args, k) for k in ("ct_spacing", "seed", "size", "fov", "angle", "mu_scale", "photons", "psf",
                                          "electronic", "heel", "step", "ribs", "other_bone", "soft_tissue")}
    code = "".join(inspect.getsource(m) for m in (reference, ct)) + inspect.getsource(image_chain)
    keys.update(rotvec=TRUE_ROTVEC_DEG, offset=TRUE_OFFSET_MM, code=hashlib.sha1(code.encode()).hexdigest())
    return hashlib.sha1(json.dumps(keys, sort_keys=True).encode()).hexdigest()[:16]


def make_case(args) -> Case:
    """The CT, rig, true pose, radiographs (cached) and models of the benchmark's arguments."""
    from drrreg.fluoroscope import biplane
    from drrreg.mesh import levels_of_detail
    from drrreg.model import BoneModel, CorticalShell
    from drrreg.pose import world_from_mesh
    from drrreg.render.reference import volume_line_integrals
    from drrreg.synthetic import MU_CORTICAL_PER_MM, MU_MARROW_PER_MM, MU_MUSCLE_PER_MM, phantom_ct, target_model
    from drrreg.volume import Volume

    ct = phantom_ct("humerus", spacing_mm=args.ct_spacing, seed=args.seed, other_bone=args.other_bone,
                    n_ribs=args.ribs, soft_tissue_mm=args.soft_tissue)
    volume, mesh = target_model(ct, spacing_mm=args.model_spacing)
    pivot = np.asarray(mesh.center_mass, dtype=float)
    magnification = 1000.0 / 700.0
    views = biplane(1000.0, 700.0, args.fov * magnification / args.size, (args.size, args.size), args.angle)
    truth = world_from_mesh(TRUE_ROTVEC_DEG, np.asarray(TRUE_OFFSET_MM) - pivot, "rotvec", pivot)
    cache = None if args.cache in ("", "none") else Path(args.cache) / f"{_cache_key(args)}.npz"
    if cache is not None and cache.exists():
        images = dict(np.load(cache))
    else:
        # one noise stream per view: a view's noise does not depend on the other's image
        images = {name: image_chain(volume_line_integrals(ct.volume, f, truth, step_voxels=args.step),
                                    np.random.default_rng([args.seed, i]), args.mu_scale, args.photons, args.psf,
                                    args.electronic, args.heel)
                  for i, (name, f) in enumerate(views.items())}
        if cache is not None:
            cache.parent.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(cache, **images)
    # A DRR's transfer function shows bone against soft tissue: the tissue the bone displaces is subtracted.
    contrast = np.maximum(volume.attenuation_per_mm - args.background * MU_MUSCLE_PER_MM, 0.0).astype(np.float32)
    volume = Volume(contrast, volume.mesh_from_voxel, name=volume.name)
    light = levels_of_detail(mesh, [args.faces])[0]
    shell = CorticalShell(thickness_mm=args.shell_mm, cortex=MU_CORTICAL_PER_MM - args.background * MU_MUSCLE_PER_MM,
                          marrow=max(MU_MARROW_PER_MM - args.background * MU_MUSCLE_PER_MM, 0.0))
    models = {"volume": BoneModel(mesh=light, volume=volume, name="humerus"),
              "mesh": BoneModel(mesh=light, name="humerus"),
              "mesh+shell": BoneModel(mesh=light, shell=shell, name="humerus")}
    return Case(views, truth, pivot, images, models)


def start_pose(case: Case, seed: int, span: float) -> np.ndarray:
    """A start drawn uniformly within +/-span deg (rotation vector about the pivot) and +/-span mm of the truth."""
    from drrreg.pose import world_from_mesh

    rng = np.random.default_rng(seed)
    pivot_world = case.truth[:3, :3] @ case.pivot_mm + case.truth[:3, 3]
    return world_from_mesh(rng.uniform(-span, span, 3), rng.uniform(-span, span, 3), "rotvec", pivot_world) @ case.truth


def targets_at(case: Case, model, start, renderer, margin_mm: float, flatten_px: float | None) -> dict:
    """Each view's prepared target, its ROI the model's projection at `start` dilated by `margin_mm`."""
    from drrreg.preparation import Preparation
    from drrreg.registration import projection_roi
    from drrreg.targets import make_target

    preparation = Preparation(polarity="dark", log=True, flatten_px=flatten_px, normalise=True)
    return {name: make_target(f.image_size_px, image=case.images[name], preparation=preparation,
                              roi=projection_roi(renderer, model, f, start, margin_mm=margin_mm,
                                                 pivot_mm=case.pivot_mm))
            for name, f in case.views.items()}


def pose_errors(case: Case, world_from_mesh) -> tuple[np.ndarray, np.ndarray]:
    """The rotation error (world rotation vector, deg) and the pivot's displacement error (world, mm).

    Their norms are the geodesic rotation error and the pivot's distance from the truth.
    """
    from scipy.spatial.transform import Rotation

    T, truth = np.asarray(world_from_mesh), case.truth
    rotation = Rotation.from_matrix(T[:3, :3] @ truth[:3, :3].T).as_rotvec(degrees=True)
    moved = T[:3, :3] @ case.pivot_mm + T[:3, 3] - (truth[:3, :3] @ case.pivot_mm + truth[:3, 3])
    return rotation, moved


def settings_for(objective: str, args, seed: int, overrides: dict):
    """The tuned search of the benchmark, for one objective."""
    from drrreg.registration import RegistrationSettings

    search = args.range + args.box_extra
    options = {k: v for k, v in OBJECTIVE_OPTIONS.items() if k == objective}
    kwargs = dict(objective={objective: 1.0}, objective_options=options, rotation_range_deg=search,
                  translation_range_mm=search, global_algorithm="GN_CRS2_LM", global_max_evals=args.global_evals,
                  local_algorithm="LN_BOBYQA", local_max_evals=args.local_evals, coarse_size_px=args.coarse,
                  restarts=args.restarts, restart_threshold=args.restart_threshold.get(objective), seed=seed,
                  xtol_deg=0.005, xtol_mm=0.005, ftol_rel=1e-8)
    kwargs.update(overrides)
    return RegistrationSettings(**kwargs)


def run_one(case: Case, kind: str, objective: str, seed: int, args, renderer, overrides: dict) -> dict:
    """One biplane registration from a seeded start; its errors, time and evaluations."""
    from drrreg.registration import register
    from drrreg.targets import RoiSpec

    model = case.models[kind]
    start = start_pose(case, seed, args.range)
    t0, cpu0 = time.perf_counter(), time.process_time()
    targets = targets_at(case, model, start, renderer, args.margin, args.flatten)
    follow = {name: RoiSpec(margin_mm=args.follow_margin) for name in case.views} if args.follow_margin else {}
    settings = settings_for(objective, args, seed, overrides)
    if kind == "mesh+shell" and args.estimate_shell:
        settings = replace(settings, estimate_shell_thickness=True)
    result = register(model, case.views, targets, start, case.pivot_mm, settings, renderer, follow_roi=follow)
    seconds, cpu_seconds = time.perf_counter() - t0, time.process_time() - cpu0
    start_rotation, start_moved = pose_errors(case, start)
    rotation, moved = pose_errors(case, result.world_from_mesh)
    rotation_deg, translation_mm = float(np.linalg.norm(rotation)), float(np.linalg.norm(moved))
    return {"model": kind, "objective": objective, "seed": seed, "start_deg": float(np.linalg.norm(start_rotation)),
            "start_mm": float(np.linalg.norm(start_moved)), "rotation_deg": rotation_deg, "translation_mm": translation_mm,
            **{f"r{axis}_deg": float(v) for axis, v in zip("xyz", rotation)},
            **{f"t{axis}_mm": float(v) for axis, v in zip("xyz", moved)},
            "success": bool(rotation_deg <= SUCCESS_DEG and translation_mm <= SUCCESS_MM),
            "wrong": bool(rotation_deg > WRONG_DEG or translation_mm > WRONG_MM), "flag": result.quality["flag"],
            "basins": len(result.basins), "basin_gap": result.quality.get("basin_gap"),
            "objective_value": result.objective, "shell_mm": result.shell_thickness_mm,
            "restarts": result.restarts, "evaluations": result.evaluations, "stages": result.stages,
            "seconds": seconds, "cpu_seconds": cpu_seconds}


def summary(rows: list[dict]) -> dict:
    """Success rate, median and 95th percentile errors, mean evaluations and seconds of some runs."""
    rot = np.array([r["rotation_deg"] for r in rows])
    mm = np.array([r["translation_mm"] for r in rows])
    return {"runs": len(rows), "success": sum(r["success"] for r in rows) / len(rows),
            "median_deg": float(np.median(rot)), "p95_deg": float(np.percentile(rot, 95)),
            "median_mm": float(np.median(mm)), "p95_mm": float(np.percentile(mm, 95)),
            "evaluations": float(np.mean([r["evaluations"] for r in rows])),
            "seconds": float(np.mean([r["seconds"] for r in rows])),
            "cpu_seconds": float(np.mean([r["cpu_seconds"] for r in rows])),
            "good_wrong": sum(r["flag"] == "good" and r["wrong"] for r in rows)}


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, default=20, help="seeded starts per model and objective (default: %(default)s)")
    p.add_argument("--models", nargs="+", default=list(MODELS), choices=MODELS)
    p.add_argument("--objectives", nargs="+", default=list(OBJECTIVES), choices=OBJECTIVES)
    p.add_argument("--range", type=float, default=10.0, help="start offsets, +/- deg and mm (default: %(default)s)")
    p.add_argument("--box-extra", type=float, default=2.0,
                   help="the search box around the start is range + this, deg and mm (default: %(default)s)")
    g = p.add_argument_group("scene")
    g.add_argument("--seed", type=int, default=0, help="CT and noise seed (default: %(default)s)")
    g.add_argument("--ct-spacing", type=float, default=1.0, help="CT voxel size, mm (default: %(default)s)")
    g.add_argument("--model-spacing", type=float, default=1.0, help="model volume voxel size, mm (default: %(default)s)")
    g.add_argument("--ribs", type=int, default=3, help="rib-like tubes crossing the shaft (default: %(default)s)")
    g.add_argument("--other-bone", action=argparse.BooleanOptionalAction, default=True,
                   help="the scapula over the humeral head (default: yes)")
    g.add_argument("--soft-tissue", type=float, default=15.0,
                   help="mean soft tissue around the bones, mm (default: %(default)s)")
    g.add_argument("--faces", type=int, default=20000, help="faces of the model mesh (default: %(default)s)")
    g.add_argument("--background", type=float, default=1.0,
                   help="soft tissue subtracted from the models, in muscle attenuations (default: %(default)s)")
    g.add_argument("--shell-mm", type=float, default=2.0,
                   help="cortical shell thickness, mm: the guess the search starts from (default: %(default)s)")
    g.add_argument("--estimate-shell", action=argparse.BooleanOptionalAction, default=True,
                   help="estimate the shell's thickness from the images after the first fit, then refine the pose "
                        "with it (default: yes)")
    g.add_argument("--size", type=int, default=256, help="detector side, px (default: %(default)s)")
    g.add_argument("--fov", type=float, default=250.0, help="field of view at the isocentre, mm (default: %(default)s)")
    g.add_argument("--angle", type=float, default=75.0, help="angle between the beams, deg (default: %(default)s)")
    g.add_argument("--step", type=float, default=0.5, help="CPU reference step, voxels (default: %(default)s)")
    g = p.add_argument_group("image chain")
    g.add_argument("--mu-scale", type=float, default=1.0, help="attenuation scale of the CT (default: %(default)s)")
    g.add_argument("--photons", type=float, default=2000.0, help="quanta per unattenuated pixel (default: %(default)s)")
    g.add_argument("--psf", type=float, default=0.8, help="detector PSF sigma, px (default: %(default)s)")
    g.add_argument("--electronic", type=float, default=2.0, help="electronic noise, grey levels (default: %(default)s)")
    g.add_argument("--heel", type=float, default=0.1, help="smooth exposure trend, +/- fraction (default: %(default)s)")
    g = p.add_argument_group("search")
    g.add_argument("--margin", type=float, default=15.0, help="ROI margin around the start's projection, mm")
    g.add_argument("--follow-margin", type=float, default=15.0,
                   help="re-make the ROI before each refinement stage from the projection at the current estimate, "
                        "dilated by this, mm (0: keep the start's ROI; default: %(default)s)")
    g.add_argument("--flatten", type=float, default=0.0, help="background flattening sigma, px (0: none)")
    g.add_argument("--coarse", type=int, default=64, help="image side at the global stage, px (default: %(default)s)")
    g.add_argument("--global-evals", type=int, default=300, help="global search budget (default: %(default)s)")
    g.add_argument("--local-evals", type=int, default=100, help="budget of each local stage (default: %(default)s)")
    g.add_argument("--restarts", type=int, default=1, help="extra global searches where the fit is poor")
    g.add_argument("--restart-threshold", type=json.loads, default={"gradient_correlation": 0.95},
                   help='JSON objective -> final value above which to restart, or "agree", e.g. '
                        '\'{"gradient_correlation": 0.6}\'')
    g.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE",
                   help="further RegistrationSettings fields (JSON values), e.g. local_algorithm='\"LN_NELDERMEAD\"'")
    p.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "drrreg_real_images"),
                   help="folder of rendered radiographs, keyed by the scene's arguments ('none': no cache)")
    p.add_argument("--csv", default="benchmarks/real_images.csv", help="per-run CSV (default: %(default)s)")
    return p


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    args.flatten = args.flatten or None
    overrides = {}
    for item in args.set:
        key, _, value = item.partition("=")
        overrides[key] = json.loads(value) if value not in ("None", "none") else None
    from drrreg.render import Renderer

    t0 = time.perf_counter()
    case = make_case(args)
    print(f"scene ready in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    rows = []
    cells = [(m, o) for m in args.models for o in args.objectives]
    with Renderer() as renderer:
        for i, (kind, objective) in enumerate(cells):
            for seed in range(args.runs):
                rows.append(run_one(case, kind, objective, seed, args, renderer, overrides))
                print(f"\r{len(rows)}/{len(cells) * args.runs} runs", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    print(f"humerus CT {args.ct_spacing:g} mm with scapula, ribs and soft tissue; biplane {args.size} px, "
          f"{args.fov:g} mm field, {args.angle:g} deg apart; {args.photons:g} quanta/px, PSF {args.psf:g} px, 8 bits; "
          f"starts +/-{args.range:g} deg/mm, {args.runs} runs per cell, one process on {os.cpu_count()} cores "
          f"(load {os.getloadavg()[0]:.1f}); search: global {args.global_evals} evals at {args.coarse} px, "
          f"local {args.local_evals}/level, ROI margin {args.margin:g} mm then {args.follow_margin:g} mm, "
          f"flatten {args.flatten} px, {overrides}")
    print(f"{'model':11} {'objective':21} {'success':>8} {'med deg':>8} {'p95 deg':>8} {'med mm':>8} {'p95 mm':>8} "
          f"{'evals':>6} {'s/reg':>6} {'cpu s':>6} {'good&wrong':>10}")
    for kind, objective in cells:
        s = summary([r for r in rows if r["model"] == kind and r["objective"] == objective])
        print(f"{kind:11} {objective:21} {100 * s['success']:7.0f}% {s['median_deg']:8.3f} {s['p95_deg']:8.3f} "
              f"{s['median_mm']:8.3f} {s['p95_mm']:8.3f} {s['evaluations']:6.0f} {s['seconds']:6.2f} {s['cpu_seconds']:6.2f} {s['good_wrong']:10d}")
    print(f"capture range (success: within {SUCCESS_DEG:g} deg and {SUCCESS_MM:g} mm; wrong: beyond {WRONG_DEG:g} deg "
          f"or {WRONG_MM:g} mm), every cell's runs by the start's rotation and translation from the truth:")
    for key, unit in (("start_deg", "deg"), ("start_mm", "mm")):
        print("\n".join(capture_lines(rows, key, CAPTURE_EDGES, unit)))
    print(f"profile of the optimiser stages, every run ({len(rows)}):")
    print("\n".join(profile_lines([s for r in rows for s in r["stages"]], args.size)))
    shells = [r["shell_mm"] for r in rows if r["shell_mm"] is not None]
    if shells:
        print(f"shell thickness estimated from the images: median {np.median(shells):.2f} mm "
              f"({min(shells):.2f}-{max(shells):.2f}; the search started from {args.shell_mm:g} mm)")
    write_csv(args.csv, rows, [k for k in rows[0] if k != "stages"])
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The ``drrreg`` command line: one entry point, one subcommand per job.

Every error a user can cause (a bad scene file, a missing image, no GL) ends
in one line ``drrreg: error: ...`` on stderr and exit status 2 (set
``DRRREG_DEBUG=1`` for the traceback).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

from .gl import PLATFORMS, GLUnavailableError
from .phantoms import phantom_path

RENDER_KINDS = {"silhouette": "silhouette", "coverage": "coverage", "depth": "depth", "drr": "path_length"}


class UsageError(Exception):
    """A user-facing error: printed without a traceback, exit status 2."""


def _write_png(path: Path, image: np.ndarray, kind: str) -> dict:
    """Write a render as PNG (silhouette 8-bit, others 16-bit) and say how to read it back."""
    import cv2

    if kind in ("silhouette", "coverage"):
        png = np.round(np.clip(image, 0, 1) * 255).astype(np.uint8)
        scale = {"bits": 8, "value_per_level": 1 / 255}
    else:
        valid = np.isfinite(image)
        top = float(image[valid].max()) if valid.any() else 0.0
        step = top / 65535 if top > 0 else 1.0
        png = np.where(valid, np.round(np.nan_to_num(image) / step), 0).astype(np.uint16)
        scale = {"bits": 16, "mm_per_level": step, "empty": 0}
    if not cv2.imwrite(str(path), png):
        raise UsageError(f"cannot write {path}")
    return scale


def _renderer(platform):
    from .render import Renderer

    try:
        return Renderer(platform)
    except GLUnavailableError as exc:
        raise UsageError(str(exc)) from None


def _render_views(renderer, fluoroscopes: dict, meshes, poses, kinds, out: Path, attenuation=None) -> dict:
    from .io.files import write_json

    out.mkdir(parents=True, exist_ok=True)
    written = {}
    for name, fluoro in fluoroscopes.items():
        for label in kinds:
            image = renderer.render(fluoro, meshes, poses, RENDER_KINDS[label], attenuation)
            if image.dtype == bool:
                image = image.astype(np.float32)
            if label != "silhouette" and not np.any(image):
                print(f"drrreg: warning: view {name!r} shows nothing of the mesh (outside the field of view?)",
                      file=sys.stderr)
            stem = f"{name}_{label}"
            np.save(out / f"{stem}.npy", image.astype(np.float32))
            written[stem] = {"png": f"{stem}.png", "npy": f"{stem}.npy", "view": name, "kind": label,
                             "unit": "mm" if label in ("depth", "drr") else "fraction",
                             "png_scale": _write_png(out / f"{stem}.png", image, label)}
    write_json(out / "renders.json", written)
    return written


def _scale(text):
    """A --mesh-scale value: a unit name or a number."""
    if text is None or text in ("m", "cm", "mm"):
        return text
    try:
        return float(text)
    except ValueError:
        raise UsageError(f"--mesh-scale must be a number or one of m, cm, mm, got {text!r}") from None


def cmd_render(args) -> int:
    from .io.scene import load_scene

    scene = load_scene(args.scene, _scale(args.mesh_scale))
    with _renderer(args.platform) as renderer:
        written = _render_views(renderer, scene.fluoroscopes, scene.mesh, scene.initial_world_from_mesh,
                                args.kind, Path(args.out))
    print(f"wrote {len(written)} images of {len(scene.views)} view(s) to {args.out}")
    return 0


class _Progress:
    """A tqdm bar fed by `drrreg.registration.register`'s progress callback."""

    def __init__(self, enabled: bool):
        self.enabled, self.bar = enabled, None

    def __call__(self, stage: str, done: int, budget: int) -> None:
        if not self.enabled:
            return
        if self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(total=budget, unit="eval", leave=False, file=sys.stderr, mininterval=0.2)
        self.bar.set_description(stage, refresh=False)
        self.bar.total = max(self.bar.total, done)
        self.bar.update(done - self.bar.n)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def _register_and_report(scene, renderer, out_json: Path, overlay_dir, quiet: bool, **overrides):
    from .io.files import write_json
    from .registration import register_scene

    progress = _Progress(not quiet)
    try:
        result = register_scene(scene, renderer, progress, **overrides)
    finally:
        progress.close()
    doc = {"scene": str(scene.path), **result.to_dict()}
    write_json(out_json, doc)
    if overlay_dir is not None:
        _write_overlays(scene, renderer, result.world_from_mesh, Path(overlay_dir))
    return result


def _write_overlays(scene, renderer, world_from_mesh, out: Path) -> None:
    from .features import outline_contours
    from .io.images import read_image
    from .overlay import write_overlay
    from .registration import targets_from_scene

    targets = targets_from_scene(scene)
    for name, view in scene.views.items():
        projection = renderer.render(view.fluoroscope, scene.mesh, world_from_mesh, "silhouette")
        target = targets[name]
        image = read_image(view.image) if view.image is not None else None
        write_overlay(out / f"{name}_overlay.png", target.mask, projection, image,
                      list(target.contours), outline_contours(projection))


def cmd_register(args) -> int:
    from .io.scene import load_scene

    scene = load_scene(args.scene, _scale(args.mesh_scale))
    with _renderer(args.platform) as renderer:
        result = _register_and_report(scene, renderer, Path(args.out), args.overlay, args.quiet,
                                      seed=args.seed, global_max_evals=args.max_evals)
    rot = ", ".join(f"{a:.3f}" for a in result.rotation_deg)
    tra = ", ".join(f"{t:.3f}" for t in result.translation_mm)
    print(f"pose ({result.convention}): rotation [{rot}] deg, translation [{tra}] mm; objective "
          f"{result.objective:.4g} after {result.evaluations} evaluations in {result.seconds:.1f} s -> {args.out}")
    return 0


def cmd_demo(args) -> int:
    from .fluoroscope import biplane
    from .mesh import load_mesh, mesh_centroid
    from .pose import geodesic_angle_deg, world_from_mesh
    from .io.scene import load_scene
    from .synthetic import write_case

    out = Path(args.out)
    mesh_path = phantom_path("humerus")
    mesh = load_mesh(mesh_path)
    pivot = mesh_centroid(mesh)
    views = biplane(source_to_image_mm=1000.0, source_to_isocentre_mm=700.0, pixel_spacing_mm=0.5 * 1024 / args.size,
                    image_size_px=(args.size, args.size), inter_beam_angle_deg=90.0)
    truth = world_from_mesh([10.0, -20.0, 5.0], [2.0, -3.0, 4.0], "thesis", pivot)
    start = world_from_mesh([12.0, -8.0, 6.0], [9.0, -6.0, 5.0], "rotvec", pivot) @ truth
    with _renderer(args.platform) as renderer:
        written = _render_views(renderer, views, mesh, truth, ["silhouette", "depth", "drr"], out / "renders")
        scene_path = write_case(out, mesh_path, mesh, views, truth, start, renderer, target="mask",
                                search={"rotation_deg": 20, "translation_mm": 20},
                                objective={"distance": 1.0}, optimizer={"seed": 0})
        scene = load_scene(scene_path)
        result = _register_and_report(scene, renderer, out / "result.json", out / "overlays", args.quiet)
    error_deg = geodesic_angle_deg(result.world_from_mesh, truth)
    offset = result.world_from_mesh - truth
    error_mm = np.linalg.norm(offset[:3, :3] @ pivot + offset[:3, 3])  # at the centroid
    print(f"rendered the bundled humerus phantom ({len(mesh.faces)} faces) through a biplane fluoroscope on "
          f"{renderer.platform} ({len(written)} images in {out / 'renders'}); registered it from a start "
          f"{geodesic_angle_deg(start, truth):.1f} deg / {np.linalg.norm(start[:3, 3] - truth[:3, 3]):.1f} mm away: "
          f"error {error_deg:.4f} deg, {error_mm:.4f} mm at the centroid, {result.evaluations} evaluations, "
          f"{result.seconds:.1f} s. Result: {out / 'result.json'}, overlays: {out / 'overlays'}")
    return 0


def cmd_calibrate(args) -> int:
    from . import calibration
    from .io import cameras

    out = Path(args.out)
    if args.format == "dlt":
        if args.image_size is None:
            raise UsageError("calibration needs --image-size W H")
        fluoro, report = calibration.calibrate_dlt_file(args.file, tuple(args.image_size), args.pixel_spacing)
        cameras.write_fluoroscope(out, fluoro, report)
        print(f"calibrated from {report['points_csv']}: reprojection RMS {report['rms_reprojection_px']:.3f} px, "
              f"SID {report['source_to_image']:.2f} {report['source_to_image_unit']}, principal point "
              f"({fluoro.principal_point_px[0]:.1f}, {fluoro.principal_point_px[1]:.1f}) px -> {out}")
        return 0
    if args.format == "xmalab":
        if args.image_size is None:
            raise UsageError("XMALab DLT coefficients need --image-size W H")
        fluoros = cameras.read_xmalab_dlt(args.file, tuple(args.image_size), args.pixel_spacing or 1.0)
    else:
        fluoros = [cameras.read_mayacam(args.file, args.pixel_spacing or 1.0)]
    names = [f"{out.stem}_{i}{out.suffix}" for i in range(len(fluoros))] if len(fluoros) > 1 else [out.name]
    for name, fluoro in zip(names, fluoros):
        cameras.write_fluoroscope(out.with_name(name), fluoro, {"source": str(args.file), "format": args.format})
    print(f"imported {len(fluoros)} fluoroscope(s) from {args.file}: {', '.join(names)}")
    return 0


def cmd_segment(args) -> int:
    import cv2

    from .features import outline_contours
    from .io.images import read_image, read_mask, write_outline_csv
    from .overlay import write_overlay
    from .segmentation import roi_from_box, segment_bone

    image = read_image(args.image)
    h, w = image.shape
    if (args.roi is None) == (args.roi_box is None):
        raise UsageError("give the region of interest as --roi MASK.png or --roi-box U0 V0 U1 V1")
    roi = read_mask(args.roi) if args.roi is not None else roi_from_box((w, h), args.roi_box)
    if roi.shape != image.shape:
        raise UsageError(f"--roi is {roi.shape[1]}x{roi.shape[0]} px but the image is {w}x{h}")
    mask = segment_bone(image, roi, args.method, args.polarity, args.seed)
    pieces = outline_contours(mask)
    write_outline_csv(args.out, max(pieces, key=len))
    if args.mask:
        cv2.imwrite(str(args.mask), mask.astype(np.uint8) * 255)
    if args.overlay:
        write_overlay(args.overlay, mask, None, image, pieces)
    print(f"segmented {mask.sum()} px with {args.method}: outline of {len(max(pieces, key=len))} points -> {args.out}")
    return 0


def cmd_study(args) -> int:
    from .study import StudySettings, comparison_lines, read_thesis_errors, run_study, thesis_cases

    cases = thesis_cases(args.poses, args.ranges, args.objectives, args.planes, args.projection)
    settings = StudySettings() if args.size is None else StudySettings(image_size_px=args.size)
    result = run_study(args.out, cases, args.runs, args.mesh, settings, args.jobs, args.platform,
                       progress=not args.quiet, scheduler=args.scheduler)
    selected = {(c.projection, c.planes, c.objective, c.range_deg_mm, c.pose) for c in cases}
    rows = [r for r in result.summary if (r["projection"], r["planes"], r["study_objective"],
                                          float(r["range_deg_mm"]), r["pose"]) in selected]
    print("\n".join(comparison_lines(rows, read_thesis_errors())))
    print(f"{result.computed} runs computed in {result.wall_seconds:.0f} s ({result.skipped} already in "
          f"{Path(args.out) / 'runs.csv'}); report: {Path(args.out) / 'report.md'}")
    return 0


def cmd_track(args) -> int:
    from .track import FLAGS, load_sequence, smooth_poses, track, write_overlays, write_poses

    if args.smooth is not None and (args.smooth < 3 or args.smooth % 2 == 0):
        raise UsageError(f"--smooth must be an odd number of frames >= 3, got {args.smooth}")
    sequence = load_sequence(args.sequence)
    out = Path(args.out)
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(unit="frame", file=sys.stderr, leave=False)

    def progress(done, total):
        bar.total = total
        bar.update(done - bar.n)

    with _renderer(args.platform) as renderer:
        try:
            result = track(sequence, out, renderer, progress if bar is not None else None)
        finally:
            if bar is not None:
                bar.close()
        sheet = write_overlays(sequence, result.rows, Path(args.overlay), renderer) if args.overlay else None
    counts = ", ".join(f"{len(result.frames_with(flag))} {flag}" for flag in FLAGS)
    rate = result.computed / result.seconds if result.seconds > 0 else 0.0
    print(f"tracked {result.computed} frame(s) of {len(sequence.bones)} bone(s) in {result.seconds:.1f} s "
          f"({rate:.2f} frames/s; {result.resumed} already in {out}): {counts} -> {out}")
    for flag in FLAGS[1:]:
        if result.frames_with(flag):
            print(f"{flag}: frames {' '.join(map(str, result.frames_with(flag)))}")
    if args.smooth:
        smoothed = out.with_name(f"{out.stem}_smoothed{out.suffix}")
        write_poses(smoothed, smooth_poses(result.rows, {b.name: b.pivot_mm for b in sequence.bones}, args.smooth))
        print(f"smoothed over {args.smooth} frames -> {smoothed}")
    if sheet is not None:
        print(f"overlays and contact sheet -> {sheet}")
    return 0


def cmd_batch(args) -> int:
    from .batch import run_batch

    summary = run_batch(args.manifest, args.out, args.scheduler, args.jobs, args.platform,
                        progress=None if args.quiet else lambda e: print(f"{e['status']}: {e['path']}",
                                                                       file=sys.stderr))
    failed = [e for e in summary["entries"] if e["status"] == "error"]
    print(f"{len(summary['entries']) - len(failed)} of {len(summary['entries'])} entries done, {len(failed)} failed, "
          f"in {summary['seconds']:.1f} s ({args.scheduler}) -> {Path(args.out) / 'batch.json'}")
    return 1 if failed else 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="drrreg",
        description="Measure the 3D pose of a bone from X-ray fluoroscopy by rendering its mesh "
                    "through virtual fluoroscopes (headless OpenGL: EGL or OSMesa).",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def platform_option(p):
        p.add_argument("--platform", choices=PLATFORMS,
                       help="headless GL platform (default: $PYOPENGL_PLATFORM, else EGL if it works, else OSMesa)")

    def scale_option(p):
        p.add_argument("--mesh-scale", metavar="S",
                       help="units of the mesh file: m, cm, mm or a factor to mm (overrides the scene's mesh_scale)")

    p = sub.add_parser("render", help="render every view of a scene file at its initial pose",
                       description="Render every view of SCENE at its initial pose and write, per view and kind, "
                                   "a PNG (8-bit silhouette, 16-bit depth/drr; scales in renders.json) and a "
                                   "float32 .npy (mm for depth and drr).")
    p.add_argument("scene", help="scene file (JSON or YAML)")
    p.add_argument("--kind", nargs="+", choices=list(RENDER_KINDS), default=["silhouette"],
                   help="silhouette (binary), coverage (anti-aliased), depth (mm along the ray), "
                        "drr (X-ray path length, mm); several allowed")
    p.add_argument("--out", required=True, help="output folder (created)")
    platform_option(p)
    scale_option(p)
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("register", help="find the pose of the scene's mesh that matches its images",
                       description="Register the mesh of SCENE to its views' images, masks or contours: a global "
                                   "nlopt search on coarse renders, then local refinement at full resolution. "
                                   "Writes the pose, objective, evaluations and time as JSON, and with --overlay "
                                   "one PNG per view (target blue, projection red, overlap green).")
    p.add_argument("scene", help="scene file (JSON or YAML) with views, targets and the initial pose")
    p.add_argument("--out", required=True, help="result JSON file (written atomically)")
    p.add_argument("--overlay", metavar="DIR", help="write overlay pictures into DIR")
    p.add_argument("--seed", type=int, help="random seed (overrides the scene's optimizer.seed)")
    p.add_argument("--max-evals", type=int, help="global-stage evaluation budget (overrides optimizer.max_evals)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    platform_option(p)
    scale_option(p)
    p.set_defaults(func=cmd_register)

    p = sub.add_parser("calibrate", help="a fluoroscope from a calibration object, XMALab DLT or Autoscoper MayaCam",
                       description="dlt: fit P to markers of a 3D calibration object (CSV columns X,Y,Z,u,v; mm, "
                                   "pixels; >= 6 non-coplanar points) by DLT and reprojection-error refinement, "
                                   "decompose it into SID, principal point, pixel aspect and pose. xmalab / "
                                   "mayacam: import those tools' camera files. Writes the scene's fluoroscope form "
                                   "as JSON with the calibration report.")
    p.add_argument("format", choices=["dlt", "xmalab", "mayacam"])
    p.add_argument("file", help="markers CSV (dlt), XMALab DLT coefficients, or a MayaCam file")
    p.add_argument("--image-size", type=int, nargs=2, metavar=("W", "H"), help="image width and height, px")
    p.add_argument("--pixel-spacing", type=float, metavar="MM",
                   help="nominal detector pixel spacing along u, mm (gives SID in mm)")
    p.add_argument("--out", required=True, help="fluoroscope JSON (one per camera: NAME_0.json, ...)")
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser("segment", help="outline a bone in a fluoroscopic image inside a region of interest",
                       description="Segment the bone inside the ROI (morphological Chan-Vese, geodesic active "
                                   "contour or three-class Otsu) and write its outline as CSV (x,y pixels), with "
                                   "optional mask and overlay pictures to check it.")
    p.add_argument("image", help="grey image (PNG, TIFF, NPY, DICOM)")
    p.add_argument("--roi", help="ROI mask image (nonzero inside)")
    p.add_argument("--roi-box", type=float, nargs=4, metavar=("U0", "V0", "U1", "V1"), help="ROI box, px")
    p.add_argument("--method", choices=["chan_vese", "geodesic", "otsu"], default="chan_vese")
    p.add_argument("--polarity", choices=["dark", "bright"], default="dark", help="bone darker or brighter")
    p.add_argument("--seed", type=float, nargs=2, metavar=("U", "V"), help="a pixel inside the bone")
    p.add_argument("--out", required=True, help="outline CSV")
    p.add_argument("--mask", help="also write the mask PNG")
    p.add_argument("--overlay", help="also write an overlay PNG")
    p.set_defaults(func=cmd_segment)

    p = sub.add_parser("demo", help="the main job on bundled data: render and register the humerus phantom",
                       description="Renders the bundled humerus phantom through a biplane fluoroscope (silhouette, "
                                   "depth, DRR-like images), writes a synthetic registration case from it (masks + "
                                   "scene.json), registers it from a displaced start and reports the error against "
                                   "the known pose, with result.json and overlay pictures.")
    p.add_argument("--out", default="demo-output", help="output folder (default: %(default)s)")
    p.add_argument("--size", type=int, default=1024, help="image size in pixels (default: %(default)s)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    platform_option(p)
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("study", help="run a published study's protocol and compare with its numbers",
                       description="Run a study's protocol with drrreg and write its tables beside the published "
                                   "ones.")
    studies = p.add_subparsers(dest="study", required=True, metavar="STUDY")
    p = studies.add_parser("thesis", help="the thesis's idealised-environment tests (Tables 4.1-4.6)",
                           description="The five poses of the thesis's Table 3.1, search ranges +/-5 and +/-20 "
                                       "(deg, mm) around the truth, seeded runs from uniform starts, objectives "
                                       "distance, area, inertia and ncc, dual (XZ + YZ) and single (XZ) plane, "
                                       "orthographic as the thesis and a perspective twin. Every run is appended "
                                       "to OUT/runs.csv as it finishes (runs already there are not redone); "
                                       "errors.csv, report.md and figures/ are written from it at the end.")
    p.add_argument("--poses", nargs="+", metavar="POSE", help="poses of Table 3.1 (default: all)")
    p.add_argument("--ranges", nargs="+", type=float, metavar="R", help="search ranges, deg and mm (default: 5 20)")
    p.add_argument("--objectives", nargs="+", metavar="NAME",
                   help="distance, area, inertia, ncc (default: all in dual plane, distance in single plane)")
    p.add_argument("--planes", nargs="+", metavar="PLANES", help="dual, single (default: both)")
    p.add_argument("--projection", nargs="+", metavar="KIND", help="orthographic, perspective (default: both)")
    p.add_argument("--runs", type=int, default=20, help="seeded runs per case (default: %(default)s)")
    p.add_argument("--out", default="thesis-study", help="output folder (default: %(default)s)")
    p.add_argument("--mesh", default=str(phantom_path("humerus")),
                   help="bone mesh, centred at its centroid (default: the bundled humerus phantom)")
    p.add_argument("--size", type=int, help="image size in pixels (default: 256; the field of view stays 420 mm)")
    p.add_argument("--jobs", type=int, default=2, help="local worker processes (default: %(default)s)")
    p.add_argument("--scheduler", default="local",
                   help="'local' (a process pool, default) or a Dask scheduler address such as tcp://host:8786 "
                        "(workers need drrreg and the mesh at the same path)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    platform_option(p)
    p.set_defaults(func=cmd_study)

    p = sub.add_parser("track", help="track bones through a fluoroscopy sequence, frame by frame",
                       description="Track every frame of SEQUENCE (a JSON file: bones with meshes and the first "
                                   "frame's pose, views with fluoroscopes and frame files; see drrreg.track): a "
                                   "narrow local search from a constant-velocity prediction, the global search "
                                   "where the fit is poor. Appends one CSV row per frame and bone (4x4 pose, 6-DOF "
                                   "thesis pose about the centroid, objective, evaluations, seconds, flag ok / "
                                   "global_fallback / poor / missing_frame) as each frame finishes; rerun to "
                                   "resume an interrupted run.")
    p.add_argument("sequence", help="sequence file (JSON)")
    p.add_argument("--out", required=True, help="poses CSV (resumed if it exists)")
    p.add_argument("--overlay", metavar="DIR", help="write per-frame overlays and contact_sheet.png into DIR")
    p.add_argument("--smooth", type=int, metavar="N",
                   help="also write OUT_smoothed.csv: a quadratic Savitzky-Golay fit over N frames (odd)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    platform_option(p)
    p.set_defaults(func=cmd_track)

    p = sub.add_parser("batch", help="register or track every file of a manifest, locally or on a Dask cluster",
                       description="Run every scene (registration) and sequence (tracking) file of MANIFEST (a "
                                   "JSON list of paths) in worker processes that each keep one renderer; write "
                                   "OUT/NAME.json or OUT/NAME.csv per entry and OUT/batch.json. Rerun to resume.")
    p.add_argument("manifest", help="JSON list of scene or sequence files, relative to the manifest")
    p.add_argument("--scheduler", default="local",
                   help="'local' (a process pool, default) or a Dask scheduler address such as tcp://host:8786 "
                        "(workers need drrreg and the same file paths)")
    p.add_argument("--jobs", type=int, help="local worker processes (default: the CPU count)")
    p.add_argument("--out", required=True, help="output folder (created)")
    p.add_argument("--quiet", action="store_true", help="no line per finished entry")
    platform_option(p)
    p.set_defaults(func=cmd_batch)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (UsageError, ValueError, OSError, GLUnavailableError) as exc:
        if os.environ.get("DRRREG_DEBUG"):
            raise
        print(f"drrreg: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("drrreg: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

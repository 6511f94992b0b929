"""The ``drrreg`` command line: one entry point, one subcommand per job.

Every error a user can cause (a bad scene file, a missing image, no GL) ends
in one line ``drrreg: error: ...`` on stderr and exit status 2 (set
``DRRREG_DEBUG=1`` for the traceback).  Every command checks its outputs
first, with one policy (`drrreg.io.files.check_outputs`): none may be one of
its inputs, read-only, a dangling link or other than a regular file.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path

import numpy as np

from . import calibration, checks
from .batch import USER_ERRORS, run_batch
from .errors import InputError
from .evaluate import error_figure, evaluate, read_pose_table, read_results, read_truth, summarise, write_errors
from .features import outline_contours
from .fluoroscope import MIN_BEAM_ANGLE_DEG, biplane, close_views
from .io import cameras
from .io.autoscoper import autoscoper_scene, read_tra, write_tra
from .io.files import check_name, check_outputs, check_writable, write_atomic, write_folder, write_json
from .io.images import check_mask_path, read_image, read_mask, write_mask, write_outline_csv
from .io.landmarks import read_landmarks_2d, read_landmarks_3d
from .io.manifest import read_manifest
from .io.scene import _read_document, load_scene, parse_views
from .io.volumes import read_volume
from .mesh import SUPPORTED_EXTENSIONS, facet_deviation_mm, load_mesh, mesh_centroid, smooth_subdivide
from .landmarks import fit_landmarks
from .model import BoneModel
from .overlay import residual_image, write_overlay
from .phantoms import phantom_path
from .pose import geodesic_angle_deg, transform_points, world_from_mesh
from .scene_registration import register_bones, score_bones, targets_from_scene
from .render import PLATFORMS, DRRRenderer, GLUnavailableError
from .segmentation import roi_from_box, segment_bone
from .study import StudySettings, comparison_lines, read_thesis_errors, run_study, thesis_cases
from .synthetic import write_case, write_synthetic_sequence
from .track import (FLAGS, GOOD_FLAGS, POSE_COLUMNS, load_sequence, overlay_paths, read_poses, smooth_poses, track,
                    write_overlays, write_poses)
from .volume import hu_to_attenuation, mesh_from_volume

#: `drrreg render --kind` -> the renderer's kind; "volume_drr" is the DRR of the scene's bones
#: (`drrreg.render.DRRRenderer`: ray-marched volumes, cortical shells, uniform meshes).
RENDER_KINDS = {"silhouette": "silhouette", "coverage": "coverage", "depth": "depth", "drr": "path_length",
                "volume_drr": "volume_drr"}


logger = logging.getLogger(__name__)


class UsageError(Exception):
    """A user-facing error: printed without a traceback, exit status 2."""


class _StderrHandler(logging.Handler):
    """drrreg's log records as the user reads them: ``drrreg: warning: ...`` on the current stderr.

    The stream is looked up at each record (not kept), so redirecting stderr
    (as pytest's ``capsys`` does) redirects these lines too.
    """

    def emit(self, record: logging.LogRecord) -> None:
        try:
            message = record.getMessage().removeprefix("drrreg: ")  # some messages name drrreg already
            level = {logging.WARNING: "warning: ", logging.ERROR: "error: "}.get(record.levelno, "")
            print(f"drrreg: {level}{message}", file=sys.stderr)
        except Exception:  # noqa: BLE001 - a broken stderr must not end the run (logging's own rule)
            self.handleError(record)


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
    from .render import Renderer  # GL: imported where used

    try:
        return Renderer(platform)
    except GLUnavailableError as exc:
        raise UsageError(str(exc)) from None


def _render_views(renderer, fluoroscopes: dict, models, poses, kinds, out: Path) -> dict:
    """Render every view and kind of the posed bone models, then write them all (nothing if a render fails)."""
    from .render import DRRRenderer  # GL: imported where used

    if set(kinds) - {"volume_drr"}:  # a volume's DRR needs no mesh: none is made for it
        meshes, mesh_poses = (([m.mesh for m in models], np.asarray(poses)) if len(models) > 1
                              else (models[0].mesh, poses[0]))
    drr = DRRRenderer(renderer)
    images = {}
    for name, fluoro in fluoroscopes.items():
        for label in kinds:
            if label == "volume_drr":
                image = drr.render([fluoro], models, poses)[0]
            else:
                image = renderer.render(fluoro, meshes, mesh_poses, RENDER_KINDS[label])
            if image.dtype == bool:
                image = image.astype(np.float32)
            if label != "silhouette" and not np.any(image):
                logger.warning("view %r shows nothing of the bones (outside the field of view?)", name)
            images[_render_stem(name, label)] = (name, label, image)
    out.mkdir(parents=True, exist_ok=True)
    check_writable(out / "renders.json")
    written = {}
    for stem, (name, label, image) in images.items():
        with write_atomic(out / f"{stem}.npy", "wb") as f:
            np.save(f, image.astype(np.float32))
        unit = {"depth": "mm", "drr": "mm", "volume_drr": "line integral (dimensionless)"}.get(label, "fraction")
        written[stem] = {"png": f"{stem}.png", "npy": f"{stem}.npy", "view": name, "kind": label, "unit": unit,
                         "png_scale": _write_png(out / f"{stem}.png", image, label)}
    write_json(out / "renders.json", written)
    return written


def _render_stem(view: str, kind: str) -> str:
    """The name of a view's render of a kind, without its .png / .npy suffix."""
    return f"{view}_{kind}"


def _whole(least: int):
    """An argparse type: a whole number from `least` to 2^32 - 1."""
    def parse(text):
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or not least <= value < 2 ** 32:
            raise argparse.ArgumentTypeError(f"must be a whole number of at least {least} (below 2^32), got {text!r}")
        return value

    return parse


def _scale(text):
    """A --mesh-scale value: a unit name or a number."""
    if text is None or text in ("m", "cm", "mm"):
        return text
    try:
        return float(text)
    except ValueError:
        raise UsageError(f"--mesh-scale must be a number or one of m, cm, mm, got {text!r}") from None


#: `drrreg render --poses --kind` -> the sequence's frame type.
POSES_FRAME_TYPES = {"silhouette": "mask", "coverage": "soft_mask"}


def _render_poses(args, scene) -> int:
    """`drrreg render --poses`: every pose of the table as one frame of a sequence folder, with its sequence file."""
    if len(args.kind) != 1 or args.kind[0] not in POSES_FRAME_TYPES:
        raise UsageError(f"--poses renders mask frames: give --kind silhouette (binary masks) or coverage (soft "
                         f"masks), not {' '.join(args.kind)}")
    without_mesh = [b.name for b in scene.bones if b.model.mesh is None or b.mesh_path is None]
    if without_mesh:
        raise UsageError(f"--poses renders the bones' meshes: bone(s) {', '.join(without_mesh)} of {scene.path} "
                         "have none; give each a 'mesh'")
    names = [b.name for b in scene.bones]
    table = read_pose_table(args.poses, {b.name: b.model.centroid_mm for b in scene.bones})
    if any(bone is None for bone, _ in table):
        if len(names) > 1:
            raise UsageError(f"{args.poses}: {scene.path} has several bones ({', '.join(names)}): add a bone column")
        table = {(names[0], frame): pose for (_, frame), pose in table.items()}
    unknown = sorted({bone for bone, _ in table} - set(names))
    if unknown:
        raise UsageError(f"{args.poses}: bone(s) {', '.join(unknown)} are not in {scene.path} ({', '.join(names)})")
    frames = sorted({frame for _, frame in table})
    for bone in names:
        lacking = [f for f in frames if (bone, f) not in table]
        if lacking:
            raise UsageError(f"{args.poses}: bone {bone!r} has no pose for frame(s) {' '.join(map(str, lacking[:10]))}"
                             ": give every bone a pose in every frame")
    if frames[0] < 0:
        raise UsageError(f"{args.poses}: frame numbers must be 0 or more (they name the frame files), got {frames[0]}")
    out = Path(args.out)
    with _renderer(args.platform) as renderer, write_folder(out) as folder:
        # the meshes as loaded (in mm, repaired) go with the frames: the sequence needs neither the scene's mesh
        # files nor its mesh_scale
        meshes = {}
        for bone in scene.bones:
            path = folder / "meshes" / f"{bone.name}.stl"
            with write_atomic(path, "wb") as f:
                f.write(bone.model.mesh.export(file_type="stl"))
            meshes[bone.name] = (path, bone.model.mesh)
        poses = {bone: np.array([table[bone, f] for f in frames]) for bone in names}
        write_synthetic_sequence(folder, scene.fluoroscopes, meshes, poses, renderer,
                                 {b.name: b.initial_world_from_mesh for b in scene.bones},
                                 POSES_FRAME_TYPES[args.kind[0]], frames)
    print(f"rendered {len(frames)} frame(s) of {len(names)} bone(s) through {len(scene.views)} view(s) -> "
          f"{out / 'sequence.json'} (the poses as its truth; track it with drrreg track)")
    return 0


def _view_inputs(views: dict) -> list:
    """The files a scene's views read: their targets, ROIs and exclusions."""
    return [p for v in views.values() for p in (v.image, v.mask, v.contour, v.roi, v.exclude)
            if isinstance(p, Path)]  # a roi may be a margin instead


def _scene_inputs(scene) -> list:
    """The files a scene reads: its own, its views' (`_view_inputs`), its bones' meshes."""
    return [scene.path, *_view_inputs(scene.views), *(b.mesh_path for b in scene.bones)]


def _check_names(path, views, bones=()) -> None:
    """Refuse view and bone names of a scene or sequence file that cannot be part of output file names."""
    for key, names in (("views", views), ("bones", bones)):
        for name in names:
            check_name(name, f"{path}: {key}[{json.dumps(name)}]")


def cmd_render(args) -> int:
    if args.out is None and args.overlay is None:
        raise UsageError("give --out DIR (the renders), --overlay DIR (the initial poses over each view's "
                         "target, to review before registering), or both")
    if args.poses is not None and (args.out is None or args.overlay is not None):
        raise UsageError("--poses renders a sequence into --out DIR; --overlay is for the scene's initial poses")
    scene = load_scene(args.scene, _scale(args.mesh_scale))
    _check_names(scene.path, scene.views, [b.name for b in scene.bones])
    out = None if args.out is None else Path(args.out)
    written = [] if args.poses is not None or out is None else [out / "renders.json", *(  # --poses: a new folder
        out / f"{_render_stem(view, kind)}{ext}" for view in scene.views for kind in args.kind
        for ext in (".png", ".npy"))]
    overlays = [] if args.overlay is None else list(_overlay_paths(scene, Path(args.overlay)).values())
    check_outputs({"--out": written, "--overlay": overlays}, [*_scene_inputs(scene), args.poses],
                  {"--out": out, "--overlay": args.overlay})
    if args.poses is not None:
        return _render_poses(args, scene)
    with _renderer(args.platform) as renderer:
        if out is not None:
            written = _render_views(renderer, scene.fluoroscopes, [b.model for b in scene.bones],
                                    [b.initial_world_from_mesh for b in scene.bones], args.kind, out)
            print(f"wrote {len(written)} images of {len(scene.views)} view(s) to {args.out}")
        if args.overlay is not None:
            _write_overlays(scene, renderer, {b.name: b.initial_world_from_mesh for b in scene.bones if b.register},
                            Path(args.overlay))
            print(f"wrote {len(overlays)} overlay(s) of the initial pose over the views' targets to {args.overlay}")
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


def _register_and_report(scene, renderer, out_json: Path, overlay_dir, quiet: bool, **overrides) -> dict:
    """Register the scene's bones, write the result JSON (and overlays); ``{bone name: RegistrationResult}``."""
    check_writable(out_json)
    progress = _Progress(not quiet)
    try:
        results = register_bones(scene, renderer, progress, **overrides)
    finally:
        progress.close()
    if len(results) == 1:
        doc = {"scene": str(scene.path), **next(iter(results.values())).to_dict()}
    else:
        doc = {"scene": str(scene.path), "bones": {name: r.to_dict() for name, r in results.items()}}
    write_json(out_json, doc)
    if overlay_dir is not None:
        _write_overlays(scene, renderer, {name: r.world_from_mesh for name, r in results.items()}, Path(overlay_dir),
                        {name: r.quality for name, r in results.items()})
    return results


def _overlay_paths(scene, out: Path) -> dict:
    """(bone, view) -> the overlay picture of each registered bone in each view, in the folder `out`."""
    bones = [b.name for b in scene.bones if b.register]
    return {(bone, view): out / f"{view if len(bones) == 1 else f'{view}_{bone}'}_overlay.png"
            for bone in bones for view in scene.views}


def _write_overlays(scene, renderer, fitted: dict, out: Path, qualities: dict | None = None) -> None:
    """The review picture of each bone of `fitted` (name -> world_from_mesh) over each view's target, the
    other bones at their initial poses; `qualities` (name -> a registration's quality) titles them."""
    drr = DRRRenderer(renderer)
    paths = _overlay_paths(scene, out)
    poses = {b.name: fitted.get(b.name, b.initial_world_from_mesh) for b in scene.bones}
    for bone in (b for b in scene.bones if b.name in fitted):
        targets = targets_from_scene(scene, scene.settings.get("polarity", "dark"), renderer, bone,
                                     poses[bone.name])
        for name, view in scene.views.items():
            # coverage: its outline is sub-pixel smooth where a silhouette's is a staircase
            coverage = renderer.render(view.fluoroscope, bone.model.mesh, poses[bone.name], "coverage")
            target = targets[name]
            image = read_image(view.image) if view.image is not None else None
            residual = None
            if target.image is not None:  # beside the radiograph: what the DRR of every bone leaves unexplained
                rendered = drr.render([view.fluoroscope], [b.model for b in scene.bones],
                                      [poses[b.name] for b in scene.bones])[0]
                residual = residual_image(target.image, rendered, target.roi)
            quality = (qualities or {}).get(bone.name) or {}
            # over a radiograph alone (no target outline), the model's outline only: a filled projection hides the bone
            write_overlay(paths[bone.name, name], target.mask, coverage >= 0.5 if target.has_silhouette else None,
                          image, list(target.contours), outline_contours(coverage),
                          title=f"view {name} ({bone.name}): fit {quality.get('flag', 'not assessed')}",
                          fit=quality.get("views", {}).get(name), residual=residual,
                          notes=_overlay_notes(quality, name))


def _overlay_notes(quality: dict, view: str) -> list[str]:
    """The reasons of a fit that is not good that a view's overlay shows: the whole registration's, and the
    view's own when its fit line (`drrreg.overlay.fit_text`) does not already say it."""
    if quality.get("flag", "good") == "good":
        return []
    own = f"view {view}: "
    fit_said = bool(quality.get("views", {}).get(view))
    return [r for r in quality["reason"].split("; ")
            if not r.startswith("view ") or (r.startswith(own) and not fit_said)]


def _standard_errors_text(result) -> str:
    """The CLI's line of per-DOF standard errors (rotation about the bone's axes; depth per view)."""
    se = result.standard_errors
    if not se:
        return ""
    rot = ", ".join(f"{v:.3g}" for v in se["rotation_bone_deg"])
    depth = ", ".join(f"{name} {v['translation_along_beam_mm']:.3g}" for name, v in se["views"].items())
    across = ", ".join(f"{name} {v['translation_across_beam_mm']:.3g}" for name, v in se["views"].items())
    return (f"\n  standard errors: rotation about the bone's x, y, z [{rot}] deg; translation along each beam "
            f"(depth) [{depth}] mm, across [{across}] mm")


def cmd_register(args) -> int:
    scene = load_scene(args.scene, _scale(args.mesh_scale))
    overlays = []
    if args.overlay is not None:
        _check_names(scene.path, scene.views, [b.name for b in scene.bones if b.register])
        overlays = list(_overlay_paths(scene, Path(args.overlay)).values())
    check_outputs({"--out": args.out, "--overlay": overlays}, _scene_inputs(scene), {"--overlay": args.overlay})
    with _renderer(args.platform) as renderer:
        results = _register_and_report(scene, renderer, Path(args.out), args.overlay, args.quiet,
                                       seed=args.seed, global_max_evals=args.max_evals,
                                       finest_size_px=args.finest_size_px, hypotheses=args.hypotheses,
                                       axial_starts=args.axial_starts, axial_range_mm=args.axial_range_mm)
    for name, result in results.items():
        rot = ", ".join(f"{a:.3f}" for a in result.rotation_deg)
        tra = ", ".join(f"{t:.3f}" for t in result.translation_mm)
        label = "" if len(results) == 1 else f"{name}: "
        print(f"{label}pose ({result.convention}): rotation [{rot}] deg, translation [{tra}] mm; objective "
              f"{result.objective:.4g} after {result.evaluations} evaluations in {result.seconds:.1f} s"
              f"{'' if not result.restarts else f' ({result.restarts} restart(s))'}; fit {result.quality['flag']}"
              f" ({result.quality['reason']}){_standard_errors_text(result)}")
    print(f"-> {args.out}")
    return 0


def _bone_entry(doc: dict, bone, where) -> dict:
    """The object of a scene document that holds `bone`'s ``initial_pose``: its entry of ``bones``, or the
    document itself for a scene of one ``mesh``."""
    if "bones" not in doc:
        if bone not in (None, "bone"):
            raise UsageError(f"--bone {bone}: {where} has one bone, 'bone' (its 'mesh'); leave --bone out")
        return doc
    bones = doc["bones"]
    if not isinstance(bones, list) or not bones or not all(isinstance(b, dict) for b in bones):
        raise UsageError(f"{where}: 'bones' must be a non-empty list of bone objects")
    names = [str(b.get("name", "bone" if i == 0 else f"bone{i}")) for i, b in enumerate(bones)]  # as parse_bone
    if bone is None:
        if len(bones) > 1:
            raise UsageError(f"{where} has several bones ({', '.join(names)}): choose one with --bone")
        return bones[0]
    if bone not in names:
        raise UsageError(f"--bone {bone}: not a bone of {where} (its bones: {', '.join(names)})")
    return bones[names.index(bone)]


def cmd_init(args) -> int:
    # The scene's document, not load_scene: its bones may have no initial pose yet, and the copy keeps
    # every key as written.
    scene = Path(args.scene).expanduser().resolve()
    out = Path(args.out)
    if out.expanduser().resolve().parent != scene.parent:
        raise UsageError(f"--out {args.out}: write the new scene into the folder of {args.scene} ({scene.parent}): "
                         "the paths in a scene file are relative to its folder")
    doc = _read_document(scene)
    views = parse_views(doc.get("views"), scene.parent, str(scene))
    check_outputs({"--out": out}, [scene, args.landmarks_2d, args.landmarks_3d, *_view_inputs(views)])
    entry = _bone_entry(doc, args.bone, scene)
    fit = fit_landmarks(read_landmarks_3d(args.landmarks_3d), read_landmarks_2d(args.landmarks_2d),
                        {name: view.fluoroscope for name, view in views.items()},
                        observations_file=args.landmarks_2d, model_file=args.landmarks_3d)
    entry["initial_pose"] = {"world_from_mesh": fit.world_from_mesh.tolist()}
    write_json(out, doc)
    seen = [name for name in views if any(name in r for r in fit.residuals_px.values())]
    width = max(len("landmark"), *map(len, fit.residuals_px))
    print(f"{'landmark':<{width}}" + "".join(f" {name + ' px':>10}" for name in seen) + f" {'3D mm':>8}")
    for landmark, residuals in fit.residuals_px.items():
        mm = fit.residuals_mm.get(landmark)
        print(f"{landmark:<{width}}" + "".join(f" {residuals[v]:>10.2f}" if v in residuals else f" {'-':>10}"
                                              for v in seen) + (f" {mm:>8.2f}" if mm is not None else f" {'-':>8}"))
    count = sum(map(len, fit.residuals_px.values()))
    print(f"RMS {fit.rms_px:.2f} px over {count} picks; mm: triangulated landmark to the posed model's "
          f"(- where seen in one view); initial pose of {args.bone or entry.get('name', 'bone')} -> {args.out}")
    return 0


def cmd_score(args) -> int:
    scene = load_scene(args.scene, _scale(args.mesh_scale))
    check_outputs({"--out": args.out}, [*_scene_inputs(scene), args.poses])
    poses = {}
    if args.poses is not None:
        registered = [b.name for b in scene.bones if b.register]
        for found in read_results(args.poses):
            for (bone, _), pose in found.poses.items():
                # a result of one bone does not name it: it is the scene's one registered bone
                poses[registered[0] if bone is None and len(registered) == 1 else bone] = pose
    with _renderer(args.platform) as renderer:
        scores = score_bones(scene, poses, renderer, finest_size_px=args.finest_size_px)
    write_json(Path(args.out), {"scene": str(scene.path), "bones": scores})
    for name, score in scores.items():
        print(f"{name}: objective {score['objective']:.6g} at {score['finest_size_px']} px; fit "
              f"{score['quality']['flag']} ({score['quality']['reason']})")
    return 0


def cmd_demo(args) -> int:
    out = Path(args.out)
    check_outputs({}, (), {"--out": out})  # its inputs are drrreg's own
    mesh_path = phantom_path("humerus")
    mesh = load_mesh(mesh_path)
    pivot = mesh_centroid(mesh)
    views = biplane(source_to_image_mm=1000.0, source_to_isocentre_mm=700.0, pixel_spacing_mm=0.5 * 1024 / args.size,
                    image_size_px=(args.size, args.size), inter_beam_angle_deg=90.0)
    truth = world_from_mesh([10.0, -20.0, 5.0], [2.0, -3.0, 4.0], "thesis", pivot)
    start = world_from_mesh([12.0, -8.0, 6.0], [9.0, -6.0, 5.0], "rotvec", pivot) @ truth
    with _renderer(args.platform) as renderer:
        written = _render_views(renderer, views, [BoneModel(mesh=mesh)], [truth], ["silhouette", "depth", "drr"],
                                out / "renders")
        scene_path = write_case(out, mesh_path, mesh, views, truth, start, renderer, target="mask",
                                search={"rotation_deg": 20, "translation_mm": 20},
                                objective={"distance": 1.0}, optimizer={"seed": 0})
        scene = load_scene(scene_path)
        (result,) = _register_and_report(scene, renderer, out / "result.json", out / "overlays", args.quiet).values()
    error_deg = geodesic_angle_deg(result.world_from_mesh, truth)
    offset = result.world_from_mesh - truth
    error_mm = np.linalg.norm(transform_points(offset, pivot))  # at the centroid
    print(f"rendered the bundled humerus phantom ({len(mesh.faces)} faces) through a biplane fluoroscope on "
          f"{renderer.platform} ({len(written)} images in {out / 'renders'}); registered it from a start "
          f"{geodesic_angle_deg(start, truth):.1f} deg / {np.linalg.norm(start[:3, 3] - truth[:3, 3]):.1f} mm away: "
          f"error {error_deg:.4f} deg, {error_mm:.4f} mm at the centroid, {result.evaluations} evaluations, "
          f"{result.seconds:.1f} s. Result: {out / 'result.json'}, overlays: {out / 'overlays'}")
    return 0


#: The frame of `drrreg rig`'s views, said in its help and written into the rig file.
RIG_FRAME = ("world frame (mm): origin at the isocentre, +Z vertical (up in every image); view 1 looks along "
             "+Y (image: +X right, +Z up), each further view is turned by --angle more about +Z (right-handed: "
             "with 90 deg view 2 looks along -X)")


def cmd_rig(args) -> int:
    if args.views is not None and args.views < 1:
        raise UsageError(f"--views must be at least 1, got {args.views}")
    if args.views is not None and args.names and len(args.names) != args.views:
        raise UsageError(f"--views {args.views} but --names gives {len(args.names)} name(s): give as many names "
                         "as views (or leave one of them out)")
    count = 2 if args.views is None else args.views
    names = args.names or [chr(ord("A") + i) if i < 26 else f"view{i}" for i in range(count)]
    if len(set(names)) < len(names) or not all(names):
        raise UsageError(f"--names must be distinct, non-empty view names, got {' '.join(names)}")
    for name in names:  # scenes made from the rig name their output files after the views
        check_name(name, f"--names {name}")
    check_outputs({"--out": args.out})
    sid, sod = checks.positive(args.sid, "--sid"), checks.positive(args.sod, "--sod")
    if sod >= sid:
        raise UsageError(f"--sod {sod:g} must be less than --sid {sid:g}: the isocentre lies between the source "
                         "and the detector")
    if len(args.pixel_spacing) > 2:
        raise UsageError("--pixel-spacing takes one value (square pixels) or two (along u, along v), mm")
    spacing = checks.positive_pair(args.pixel_spacing if len(args.pixel_spacing) == 2 else args.pixel_spacing[0],
                                   "--pixel-spacing")
    size = checks.positive_pair(args.image_size, "--image-size", integer=True)
    angle = checks.finite(args.angle, "--angle")
    try:
        views = biplane(sid, sod, spacing, size, angle, names=names)
    except InputError as exc:  # --sid and --sod are checked above: two views along one line
        raise UsageError(f"--angle: {exc}; give an inter-beam angle such as 60 or 90") from None
    close = close_views(views, (0.0, 0.0, 0.0))  # at the isocentre
    if close:
        (a, b, apart), *_ = close
        raise UsageError(f"--angle {angle:g}: views {a!r} and {b!r} look along beams {apart:.2g} deg apart: together "
                         f"they see as one view does, and depth along the beams is unseen; give an inter-beam angle "
                         f"at least {MIN_BEAM_ANGLE_DEG:g} deg from any multiple of 180, such as 60 or 90")
    doc = {"views": [{"name": name, "fluoroscope": f.to_dict()} for name, f in views.items()],
           "rig": {"source_to_image_mm": sid, "source_to_isocentre_mm": sod, "pixel_spacing_mm": list(spacing),
                   "image_size_px": list(size), "inter_beam_angle_deg": angle, "magnification_at_isocentre": sid / sod,
                   "field_of_view_at_isocentre_mm": [n * s * sod / sid for n, s in zip(size, spacing)],
                   "frame": RIG_FRAME}}
    write_json(args.out, doc)
    fov = doc["rig"]["field_of_view_at_isocentre_mm"]
    print(f"{len(views)} view(s) ({', '.join(names)}), SID {sid:g} mm, isocentre at {sod:g} mm (magnification "
          f"{sid / sod:.3f}), {size[0]}x{size[1]} px seeing {fov[0]:.0f} x {fov[1]:.0f} mm at the isocentre"
          f"{f', beams {angle:g} deg apart' if len(views) > 1 else ''} -> {args.out}")
    return 0


def cmd_calibrate(args) -> int:
    out = Path(args.out)
    check_outputs({"--out": out}, [args.file])
    sizes = [tuple(s) for s in args.image_size or []]
    unit = cameras.LENGTH_UNITS_MM[args.length_unit]
    if args.format == "dlt":
        if len(sizes) != 1:
            raise UsageError("calibration needs one --image-size W H")
        if args.length_unit != "mm":
            raise UsageError("--length-unit is for imported camera files: a markers CSV is in mm")
        fluoro, report = calibration.calibrate_dlt_file(args.file, sizes[0], args.pixel_spacing)
        cameras.write_fluoroscope(out, fluoro, report)
        print(f"calibrated from {report['points_csv']}: reprojection RMS {report['rms_reprojection_px']:.3f} px, "
              f"SID {report['source_to_image']:.2f} {report['source_to_image_unit']}, principal point "
              f"({fluoro.principal_point_px[0]:.1f}, {fluoro.principal_point_px[1]:.1f}) px -> {out}")
        return 0
    spacing = args.pixel_spacing or 1.0
    if args.format == "xmalab":
        if not sizes:
            raise UsageError("XMALab DLT coefficients need --image-size W H (once for all cameras, or once per "
                             "camera in column order)")
        fluoros = cameras.read_xmalab_dlt(args.file, sizes[0] if len(sizes) == 1 else sizes, spacing, args.origin,
                                          unit)
    else:
        if sizes:
            raise UsageError("--image-size is for dlt and xmalab: MayaCam and VTKCam files give the image size")
        reader = cameras.read_vtkcam if args.format == "vtkcam" else cameras.read_autoscoper_camera
        fluoros = [reader(args.file, spacing, unit)]
    names = [f"{out.stem}_{i}{out.suffix}" for i in range(len(fluoros))] if len(fluoros) > 1 else [out.name]
    check_outputs({"--out": [out.with_name(name) for name in names]}, [args.file])  # one file per camera
    sid_unit = "mm" if args.pixel_spacing else "px"
    for name, fluoro in zip(names, fluoros):
        report = {"source": str(args.file), "format": args.format, "length_unit": args.length_unit,
                  "source_to_image": fluoro.source_to_image_mm, "source_to_image_unit": sid_unit}
        if args.format == "xmalab":
            report["origin"] = args.origin
        if not args.pixel_spacing:
            report["notes"] = ["--pixel-spacing was not given: source_to_image_mm is SID in pixels (the "
                               "fluoroscope's pixel spacing is 1 along u)"]
        cameras.write_fluoroscope(out.with_name(name), fluoro, report)
    print(f"imported {len(fluoros)} fluoroscope(s) from {args.file}: {', '.join(names)}")
    if not args.pixel_spacing:
        print("no --pixel-spacing: source_to_image_mm is SID in pixels (pixel spacing 1); give the detector's "
              "pixel spacing for SID in mm")
    return 0


def cmd_import_autoscoper(args) -> int:
    check_outputs({"--out": args.out}, [args.trial, *(spec.partition("=")[2] for spec in args.initial_tra or ())])
    scene = autoscoper_scene(args.trial, args.frame, args.pixel_spacing, cameras.LENGTH_UNITS_MM[args.length_unit])
    poses = {}
    names = [b["name"] for b in scene["bones"]]
    if args.initial_tra and args.tra_volumes > 1 and args.tra_volumes != len(names):
        raise UsageError(f"--tra-volumes {args.tra_volumes}: the trial has {len(names)} volume(s) "
                         f"({', '.join(names)}); a .tra of several volumes holds a matrix of each, in the "
                         "trial's order")
    for spec in args.initial_tra or ():
        bone, sep, path = spec.partition("=")
        if not sep or bone not in names:
            raise UsageError(f"--initial-tra {spec!r}: give BONE=FILE.tra with BONE one of {', '.join(names)}")
        frames = read_tra(path, rows=args.tra_order == "rows", length_unit_mm=cameras.LENGTH_UNITS_MM[args.tra_unit],
                          volumes=args.tra_volumes)
        pose = frames[args.frame] if args.frame < len(frames) else None
        if args.tra_volumes > 1 and pose is not None:
            pose = pose[names.index(bone)]  # the bone's matrix on the line
        if pose is None:
            raise UsageError(f"--initial-tra {spec!r}: {path} has no pose for frame {args.frame}")
        poses[bone] = pose
    for bone in scene["bones"]:
        if bone["name"] in poses:
            bone["initial_pose"] = {"world_from_mesh": poses[bone["name"]].tolist()}
    missing = [b["name"] for b in scene["bones"] if "initial_pose" not in b]
    if missing:
        scene["notes"].append(f"bones without an initial pose ({', '.join(missing)}): give each one an "
                              "'initial_pose' (or --initial-tra BONE=FILE.tra) before registering")
    write_json(args.out, scene)
    print(f"imported {args.trial} (frame {args.frame}): {len(scene['views'])} view(s), "
          f"{len(scene['bones'])} volume(s) -> {args.out}")
    for note in scene["notes"]:
        print(note)
    return 0


#: Most frames `drrreg export-tra` writes: a .tra file has a line per frame from 0 (16 min at 1000 frames/s).
MAX_TRA_FRAMES = 1_000_000


def cmd_export_tra(args) -> int:
    check_outputs({"--out": args.out}, [args.poses])
    bone, poses = (_registered_pose if Path(args.poses).suffix.lower() == ".json" else _tracked_poses)(args)
    write_tra(args.out, poses, delimiter="," if args.delimiter == "comma" else " ")
    print(f"wrote {sum(p is not None for p in poses)} pose(s) of {bone} (frames 0-{len(poses) - 1}, NaN where none) "
          f"-> {args.out}")
    return 0


def _registered_pose(args) -> tuple:
    """(bone, [pose]) of a register result JSON, as `read_results` reads it: one frame, the bone by --bone."""
    found = read_results(args.poses)
    if len(found) != 1 or any(frame is not None for _, frame in found[0].poses):  # a batch.json: one per entry
        raise UsageError(f"{args.poses} is a batch output: export one entry's own output (its 'out' in batch.json)")
    poses = {bone: pose for (bone, _), pose in found[0].poses.items()}
    if None in poses:  # one bone: its pose at the top level, its name not recorded
        if args.bone is not None:
            raise UsageError(f"--bone {args.bone}: {args.poses} holds the result of one bone (world_from_mesh at "
                             "its top level, no bone names); leave --bone out")
        return "the registered bone", [poses[None]]
    if args.bone is None and len(poses) > 1:
        raise UsageError(f"{args.poses} holds several bones ({', '.join(poses)}): choose one with --bone")
    bone = args.bone or next(iter(poses))
    if bone not in poses:
        raise UsageError(f"--bone {bone}: not a bone of {args.poses} (its bones: {', '.join(poses)})")
    return bone, [poses[bone]]


def _tracked_poses(args) -> tuple:
    """(bone, a pose or None per frame from 0) of a track CSV, the bone by --bone; flagged frames None."""
    rows = read_poses(args.poses)
    bones = sorted({r["bone"] for r in rows})
    if args.bone is None and len(bones) > 1:
        raise UsageError(f"{args.poses} holds several bones ({', '.join(bones)}): choose one with --bone")
    bone = args.bone or (bones[0] if bones else None)
    chosen, lines, untracked = {}, {}, 0  # frame -> pose (None: not tracked), its line
    for line, row in enumerate(rows, 2):  # numbered as read_poses numbers them
        if row["bone"] != bone:
            continue
        frame, where = row["frame"], f"{args.poses}, line {line}: frame {row['frame']}"
        if frame in chosen:
            raise UsageError(f"{where} of {bone} is also on line {lines[frame]}: keep one row per frame")
        if not 0 <= frame < MAX_TRA_FRAMES:
            raise UsageError(f"{where}: a .tra file has one line per frame from 0, so frame numbers run from 0 to "
                             f"{MAX_TRA_FRAMES - 1}; fix the frame column")
        pose = np.array([row[c] for c in POSE_COLUMNS]).reshape(4, 4)
        if row["flag"] in GOOD_FLAGS and np.isnan(pose).any():
            column = POSE_COLUMNS[int(np.flatnonzero(np.isnan(pose))[0])]
            raise UsageError(f"{where}: column {column} is empty or NaN in a pose flagged {row['flag']}; give the "
                             "whole pose, or flag the row missing_frame")
        untracked += row["flag"] not in GOOD_FLAGS
        chosen[frame], lines[frame] = (pose if row["flag"] in GOOD_FLAGS else None), line
    if not chosen:
        raise UsageError(f"{args.poses} has no poses of bone {bone!r} (bones: {', '.join(bones) or 'none'})")
    if untracked:
        flags = " or ".join(f for f in FLAGS if f not in GOOD_FLAGS)
        logger.warning("%s: %d frame(s) of %s flagged %s are written as NaN lines (not tracked, as Autoscoper writes "
                       "frames without a pose)", args.poses, untracked, bone, flags)
    return bone, [chosen.get(i) for i in range(max(chosen) + 1)]


def cmd_segment(args) -> int:
    if (args.roi is None) == (args.roi_box is None):
        raise UsageError("give the region of interest as --roi MASK.png or --roi-box U0 V0 U1 V1")
    # every output, before any work
    check_outputs({"--out": args.out, "--mask": args.mask, "--overlay": args.overlay}, [args.image, args.roi])
    if args.mask:
        check_mask_path(args.mask)
    if args.overlay and Path(args.overlay).suffix.lower() != ".png":
        raise UsageError(f"--overlay {args.overlay}: the overlay is a PNG picture; give a .png path")
    image = read_image(args.image)
    h, w = image.shape
    roi = read_mask(args.roi) if args.roi is not None else roi_from_box((w, h), args.roi_box)
    if roi.shape != image.shape:
        raise UsageError(f"--roi is {roi.shape[1]}x{roi.shape[0]} px but the image is {w}x{h}")
    mask = segment_bone(image, roi, args.method, args.polarity, args.seed)
    pieces = outline_contours(mask)
    write_outline_csv(args.out, max(pieces, key=len))
    if args.mask:
        write_mask(args.mask, mask)
    if args.overlay:
        write_overlay(args.overlay, mask, None, image, pieces)
    print(f"segmented {mask.sum()} px with {args.method}: outline of {len(max(pieces, key=len))} points -> {args.out}")
    return 0


def cmd_study(args) -> int:
    check_outputs({}, [args.mesh], {"--out": args.out})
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
    if args.smooth is not None and (args.smooth < 3 or args.smooth % 2 == 0):
        raise UsageError(f"--smooth must be an odd number of frames >= 3, got {args.smooth}")
    sequence = load_sequence(args.sequence)
    out = Path(args.out)
    smoothed = out.with_name(f"{out.stem}_smoothed{out.suffix}") if args.smooth else None
    overlays = []
    if args.overlay:
        _check_names(sequence.path, sequence.fluoroscopes)
        overlays = overlay_paths(sequence, args.overlay)
    frames = [f for b in sequence.bones for files in b.frames.values() for f in files.values()]
    # --out is read too: tracking resumes it
    check_outputs({"--out": out, "--smooth": smoothed, "--overlay": overlays},
                  [sequence.path, *(b.mesh_path for b in sequence.bones), *frames], {"--overlay": args.overlay})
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
        sheet = (write_overlays(sequence, result.rows, Path(args.overlay), renderer,
                                truth=read_truth(args.sequence, required=False)) if args.overlay else None)
    counts = ", ".join(f"{len(result.frames_with(flag))} {flag}" for flag in FLAGS)
    rate = result.computed / result.seconds if result.seconds > 0 else 0.0
    print(f"tracked {result.computed} frame(s) of {len(sequence.bones)} bone(s) in {result.seconds:.1f} s "
          f"({rate:.2f} frames/s; {result.resumed} already in {out}): {counts} -> {out}")
    for flag in FLAGS[1:]:
        if result.frames_with(flag):
            print(f"{flag}: frames {' '.join(map(str, result.frames_with(flag)))}")
    thresholds = ", ".join(f"{name} {t:.4g}" for name, t in result.thresholds.items() if t is not None)
    if thresholds and sequence.tracking.fallback_threshold is None:
        print(f"fallback threshold from the sequence's floor: {thresholds}")
    if result.advice:
        print(result.advice)
    if args.smooth:
        write_poses(smoothed, smooth_poses(result.rows, {b.name: b.pivot_mm for b in sequence.bones}, args.smooth))
        print(f"smoothed over {args.smooth} frames -> {smoothed}")
    if sheet is not None:
        print(f"overlays and contact sheet -> {sheet}")
    return 0


def cmd_batch(args) -> int:
    jobs = read_manifest(args.manifest, args.out)  # read again by run_batch: a small file
    check_outputs({"--out": [Path(args.out) / "batch.json", *(job.out for job in jobs)]},
                  [args.manifest, *(job.path for job in jobs)], {"--out": args.out})
    summary = run_batch(args.manifest, args.out, args.scheduler, args.jobs, args.platform,
                        progress=None if args.quiet else lambda e: print(f"{e['status']}: {e['path']}",
                                                                       file=sys.stderr))
    failed = [e for e in summary["entries"] if e["status"] == "error"]
    print(f"{len(summary['entries']) - len(failed)} of {len(summary['entries'])} entries done, {len(failed)} failed, "
          f"in {summary['seconds']:.1f} s ({args.scheduler}) -> {Path(args.out) / 'batch.json'}")
    return 1 if failed else 0


def cmd_evaluate(args) -> int:
    out = Path(args.out)
    figure = Path(args.figure or out.with_suffix(".png"))
    # without TRUTH, the scenes and sequences the results name hold it
    named = [found.inputs for found in read_results(args.results)]
    check_outputs({"--out": out, "--figure": figure}, [args.results, args.truth, args.scene, *named])
    result = evaluate(args.results, args.truth, args.landmark_mm, args.scene)
    if not result.rows:
        raise UsageError(f"{args.results}: no pose to score ({len(result.missing)} without a pose)")
    write_errors(out, result.rows)
    error_figure(figure, result.rows, f"{Path(args.results).name} against "
                                      f"{Path(args.truth).name if args.truth else 'the truth of its inputs'}")
    print(f"scored {len(result.rows)} pose(s) of {args.results} against {args.truth or 'the truth of its inputs'}; "
          f"{result.landmark}")
    print(f"{'error (magnitude)':<20} {'median':>9} {'95th pct':>9} {'max':>9}")
    for column, stats in summarise(result.rows).items():
        print(f"{column:<20} {stats['median']:9.4f} {stats['p95']:9.4f} {stats['max']:9.4f}")
    if result.missing:
        print(f"{len(result.missing)} with a truth but no pose: "
              + ", ".join(f"{s} {b or ''} {'' if f is None else f}".strip() for s, b, f in result.missing[:10]))
    print(f"-> {out}, {figure}")
    return 0


def cmd_mesh(args) -> int:
    if args.subdivide is not None and args.subdivide < 1:
        raise UsageError(f"--subdivide must be a whole number >= 1, got {args.subdivide}")
    from_mesh = Path(args.volume).suffix.lower() in SUPPORTED_EXTENSIONS
    if from_mesh:
        if args.threshold is not None or args.faces is not None:
            raise UsageError(f"{args.volume} is a mesh: --threshold and --faces are for CT volumes; give --subdivide")
        if args.subdivide is None:
            raise UsageError(f"{args.volume} is a mesh: give --subdivide N to smooth it (N Loop subdivisions)")
    elif args.threshold is None:
        raise UsageError("give --threshold HU, the CT number of the bone surface (e.g. 200)")
    elif args.threshold <= -1000:
        raise UsageError(f"--threshold {args.threshold:g} HU is at or below air (-1000 HU): give a bone threshold "
                         "such as 200")
    out = Path(args.out)
    check_outputs({"--out": out}, [args.volume])
    if from_mesh:
        mesh = load_mesh(args.volume)
        before = (len(mesh.faces), facet_deviation_mm(mesh), mesh.volume)
        frame = "the mesh's frame"
    else:
        volume = read_volume(args.volume, voxel_size_mm=args.voxel_size, origin_mm=args.origin, flip=args.flip,
                             frame=args.frame, rescale=args.rescale)
        mesh = mesh_from_volume(volume, float(hu_to_attenuation(args.threshold)), max_faces=args.faces)
        frame = "the volume's mm frame"
    if args.subdivide:
        mesh = smooth_subdivide(mesh, args.subdivide, name=str(args.volume))
    with write_atomic(out, "wb") as f:
        f.write(mesh.export(file_type="stl"))
    if from_mesh:
        print(f"{before[0]} -> {len(mesh.faces)} faces; facets off a smooth surface by {before[1]:.3g} -> "
              f"{facet_deviation_mm(mesh):.3g} mm; {before[2] / 1000:.4g} -> {mesh.volume / 1000:.4g} cm^3")
    print(f"{len(mesh.faces)} faces, {mesh.volume / 1000:.3g} cm^3, in {frame} -> {args.out}")
    return 0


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

    def finest_option(p):  # register and score: where a fit is finished and scored
        p.add_argument("--finest-size-px", type=_whole(16),
                       help="longest image side of the finest level, where the fit is finished and scored "
                            "(overrides optimizer.finest_size_px; default: for a CT, its pixels at the bone about "
                            "a voxel, else the full images)")

    p = sub.add_parser("render", help="render every view of a scene file at its initial pose, or at a list of poses",
                       description="Render every view of SCENE at its initial pose and write, per view and kind, "
                                   "a PNG (8-bit silhouette, 16-bit depth/drr; scales in renders.json) and a "
                                   "float32 .npy (mm for depth and drr). With --poses: render the bones at every "
                                   "pose of a CSV into a sequence folder OUT (masks VIEW/BONE_NNNNN.png, the meshes "
                                   "in mm, sequence.json with the scene's views, its initial poses and the CSV's "
                                   "poses as truth) that drrreg track reads; OUT is written whole or not at all.")
    p.add_argument("scene", help="scene file (JSON or YAML)")
    p.add_argument("--kind", nargs="+", choices=list(RENDER_KINDS), default=["silhouette"],
                   help="silhouette (binary), coverage (anti-aliased), depth (mm along the ray), "
                        "drr (X-ray path length, mm); several allowed (with --poses: silhouette or coverage)")
    p.add_argument("--poses", metavar="CSV",
                   help="poses to render, one row per frame (and bone): columns frame, bone (optional with one "
                        "bone), alpha_deg, beta_deg, gamma_deg (thesis convention), x_mm, y_mm, z_mm (the "
                        "centroid's displacement), as drrreg track writes (a track CSV itself is read from its "
                        "4x4 columns T00..T33)")
    p.add_argument("--out", help="output folder (created; with --poses it must be new or empty)")
    p.add_argument("--overlay", metavar="DIR",
                   help="write, per view, the initial pose's outline over the view's target (as drrreg register "
                        "--overlay does), to review a guessed pose (drrreg init) before registering")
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
    p.add_argument("--seed", type=_whole(0), help="random seed (overrides the scene's optimizer.seed)")
    p.add_argument("--max-evals", type=_whole(1), help="global-stage evaluation budget (overrides optimizer.max_evals)")
    finest_option(p)
    p.add_argument("--hypotheses", type=_whole(1),
                   help="distinct poses carried from the global search to the finest level (overrides "
                        "optimizer.hypotheses)")
    p.add_argument("--axial-starts", type=_whole(0),
                   help="scan turns of the initial pose about the bone's long axis, this many in a full circle "
                        "(overrides search.axial_starts)")
    p.add_argument("--axial-range-mm", type=float,
                   help="scan slides of the initial pose along the bone's long axis within +/- this (overrides "
                        "search.axial_range_mm)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    platform_option(p)
    scale_option(p)
    p.set_defaults(func=cmd_register)

    p = sub.add_parser("score", help="score poses of the scene's bones with its objective, ROI and preparation, "
                                     "without moving them",
                       description="Score the scene's initial poses (or those of --poses) as a registration ending "
                                   "there would: the refinement objective at the finest level, its terms per view "
                                   "and the fit's quality; to compare poses before and after a registration.")
    p.add_argument("scene", help="scene file (JSON or YAML)")
    p.add_argument("--poses", help="poses to score instead of the initial ones: a register result (JSON)")
    p.add_argument("--out", required=True, help="scores JSON file (written atomically)")
    finest_option(p)
    platform_option(p)
    scale_option(p)
    p.set_defaults(func=cmd_score)

    p = sub.add_parser("init", help="a bone's initial pose from anatomical landmarks picked in the views and on "
                                    "the model",
                       description="Fit a bone's rigid pose to landmarks picked in the scene's views (pixels) and "
                                   "on its model (mm): the landmarks seen in two or more views are triangulated and "
                                   "fitted rigidly, then the pose is refined on the reprojection error of every "
                                   "pick (one view works from 3 landmarks off a line, with a weak depth). Prints "
                                   "each landmark's residuals (px per view; mm between its triangulated point and "
                                   "the posed model's) and the RMS, and writes a copy of SCENE with the bone's "
                                   "initial_pose set (every other key kept). Refuses picks that do not fit one "
                                   "pose, naming the landmark and view to check.")
    p.add_argument("scene", help="scene file (JSON or YAML); its bones need no initial pose yet")
    p.add_argument("--landmarks-2d", required=True, metavar="CSV",
                   help="landmarks picked in the views: columns landmark,view,u_px,v_px (column and row, 0-based: "
                        "(0, 0) is the centre of the top-left pixel, v down; view: a view name of SCENE)")
    p.add_argument("--landmarks-3d", required=True, metavar="CSV",
                   help="the same landmarks on the bone model: columns landmark,x_mm,y_mm,z_mm (the model's frame: "
                        "the mesh after its mesh_scale, or the volume's mm frame)")
    p.add_argument("--bone", help="the bone to pose (needed when SCENE has several)")
    p.add_argument("--out", required=True,
                   help="new scene file (JSON, written atomically) in SCENE's folder, whose paths are relative to it")
    p.set_defaults(func=cmd_init)

    p = sub.add_parser("rig", help="write the fluoroscope views of a single-plane, biplane or N-view rig",
                       description="Write the views (name and fluoroscope, the form scene and sequence files take: "
                                   "paste the \"views\" list into one, adding each view's target or frames) of "
                                   "perspective views whose central rays cross at the isocentre, from the "
                                   "source-to-image distance, the source-to-isocentre distance, the detector's "
                                   "pixel spacing and size, and the angle between neighbouring beams. Frame: "
                                   + RIG_FRAME + ". Each principal point is the image centre.")
    p.add_argument("--sid", type=float, required=True, metavar="MM", help="source-to-image distance (SID), mm")
    p.add_argument("--sod", type=float, required=True, metavar="MM",
                   help="source-to-isocentre (source-to-object) distance, mm; less than --sid (magnification SID/SOD)")
    p.add_argument("--pixel-spacing", type=float, nargs="+", required=True, metavar="MM",
                   help="detector pixel spacing, mm: one value, or two (along image columns u, along rows v)")
    p.add_argument("--image-size", type=int, nargs=2, required=True, metavar=("W", "H"), help="image size, px")
    p.add_argument("--angle", type=float, default=90.0, metavar="DEG",
                   help="angle between neighbouring beams about the vertical axis, deg (default: %(default)s; "
                        "not a multiple of 180 with several views)")
    p.add_argument("--views", type=int, metavar="N", help="number of views (default: 2, or as many as --names)")
    p.add_argument("--names", nargs="+", metavar="NAME", help="view names (default: A, B, C, ...)")
    p.add_argument("--out", required=True, help="rig JSON file (written atomically)")
    p.set_defaults(func=cmd_rig)

    p = sub.add_parser("calibrate", help="a fluoroscope from a calibration object, XMALab DLT or Autoscoper MayaCam",
                       description="dlt: fit P to markers of a 3D calibration object (CSV columns X,Y,Z,u,v; mm, "
                                   "pixels; >= 6 non-coplanar points) by DLT and reprojection-error refinement, "
                                   "decompose it into SID, principal point, pixel aspect and pose. xmalab / vtkcam / "
                                   "mayacam: import those tools' camera files. Writes the scene's fluoroscope form "
                                   "as JSON with the calibration report.")
    p.add_argument("format", choices=["dlt", "xmalab", "mayacam", "vtkcam"])
    p.add_argument("file", help="markers CSV (dlt), XMALab DLT coefficients, a MayaCam or a VTKCam file")
    p.add_argument("--image-size", type=int, nargs=2, metavar=("W", "H"), action="append",
                   help="image width and height, px (dlt, xmalab); for xmalab once for all cameras or once per "
                        "camera, in column order")
    p.add_argument("--pixel-spacing", type=float, metavar="MM",
                   help="nominal detector pixel spacing along u, mm (gives SID in mm; without it SID is in pixels)")
    p.add_argument("--length-unit", choices=["mm", "cm", "m"], default="mm",
                   help="length unit of the xmalab / mayacam / vtkcam file's world (default: %(default)s; "
                        "MayaCam 1's documentation says cm, the files in use are mm)")
    p.add_argument("--origin", choices=["bottom-left", "top-left"], default="bottom-left",
                   help="image origin of the DLT coefficients' 1-based pixels (xmalab; default: %(default)s, "
                        "XMALab's)")
    p.add_argument("--out", required=True, help="fluoroscope JSON (one per camera: NAME_0.json, ...)")
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser("import-autoscoper", help="a drrreg scene from an Autoscoper trial (.cfg)",
                       description="Read an Autoscoper trial configuration (cameras, frame folders, volumes, "
                                   "voxel sizes, flips) and write a scene JSON: one view per camera at one frame, "
                                   "one bone per volume (its volume object).")
    p.add_argument("trial", help="Autoscoper trial configuration (.cfg)")
    p.add_argument("--frame", type=int, default=0, help="frame index (0-based, sorted TIFF names; default 0)")
    p.add_argument("--pixel-spacing", type=float, metavar="MM",
                   help="nominal detector pixel spacing, mm (gives SID in mm; without it SID is in pixels)")
    p.add_argument("--length-unit", choices=["mm", "cm", "m"], default="mm",
                   help="length unit of the camera files (default: %(default)s)")
    p.add_argument("--initial-tra", nargs="+", metavar="BONE=FILE",
                   help="initial poses from Autoscoper .tra files (the pose at --frame), e.g. radius=rad.tra")
    p.add_argument("--tra-unit", choices=["mm", "cm", "m"], default="mm",
                   help="length unit of the .tra files' translations (Autoscoper saves mm or cm; default: %(default)s)")
    p.add_argument("--tra-order", choices=["rows", "columns"], default="rows",
                   help="order of each 4x4 matrix's 16 numbers (Autoscoper's default: %(default)s)")
    p.add_argument("--tra-volumes", type=_whole(1), default=1, metavar="N",
                   help="matrices per line: 1 (a file per volume, default) or the trial's volume count (one file of "
                        "all volumes, in the trial's order: each bone takes its own)")
    p.add_argument("--out", required=True, help="scene JSON to write")
    p.set_defaults(func=cmd_import_autoscoper)

    p = sub.add_parser("export-tra", help="poses of one bone as an Autoscoper .tra file",
                       description="Write the poses of a track CSV, or the pose of a register result JSON as "
                                   "frame 0 (world_from_mesh, the model in Autoscoper's volume frame), as "
                                   "Autoscoper's tracking file: one line per frame 0..last, the 4x4 matrix row by "
                                   "row, NaN where a frame has no pose.")
    p.add_argument("poses", help="track CSV (drrreg track's output) or register result JSON")
    p.add_argument("--bone", help="the bone to export (needed when the file holds several)")
    p.add_argument("--delimiter", choices=["comma", "space"], default="comma", help="(default: %(default)s)")
    p.add_argument("--out", required=True, help=".tra file to write")
    p.set_defaults(func=cmd_export_tra)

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
    p.add_argument("--mask", help="also write the mask (.png, .tif, .tiff: 0 / 255; .npy: bool)")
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

    p = sub.add_parser("evaluate", help="score register / track / batch outputs against known poses",
                       description="Compare the poses of RESULTS (a register result JSON, a track CSV, or a batch "
                                   "output: batch.json or its folder) with the true poses of TRUTH (a CSV with frame, "
                                   "optional bone and the pose columns of a track CSV; or a scene or sequence file's "
                                   "'truth'; default: the truth of the scene or sequence each result came from). "
                                   "Per pose: rotation errors about the bone's own x, y, z axes (rotation vector of "
                                   "true^-1 found, deg), the geodesic rotation error (deg), the translation error "
                                   "of the pivot (world x, y, z and its length, mm; the pivot is the bone's "
                                   "centroid where the scene or sequence is at hand, else the mesh origin: the "
                                   "summary says which), and the error at a landmark (mm). Writes a CSV (one row "
                                   "per run or frame), a PNG figure (degrees and millimetres on separate axes) "
                                   "and prints the median, 95th percentile and maximum of each error's magnitude.")
    p.add_argument("results", help="register result (JSON), track CSV, or batch.json (or the batch output folder)")
    p.add_argument("truth", nargs="?",
                   help="pose CSV, scene or sequence file with a 'truth' (default: the results' own inputs)")
    p.add_argument("--out", required=True, help="errors CSV (written atomically)")
    p.add_argument("--figure", metavar="PNG", help="figure (default: OUT with .png)")
    p.add_argument("--landmark-mm", type=float, nargs=3, metavar=("X", "Y", "Z"),
                   help="landmark in the bone's mesh frame, mm (default: the bone's centroid where known, else the "
                        "origin)")
    p.add_argument("--scene", metavar="FILE",
                   help="scene or sequence file whose bones give the centroids (default: TRUTH's, else the "
                        "results' own)")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("mesh", help="a bone mesh (STL) from a CT volume: the surface at a CT-number threshold; or a "
                                    "coarse mesh smoothed",
                       description="Read VOLUME (a DICOM series folder, NIfTI, NRRD or TIFF stack; see "
                                   "drrreg.io.volumes for each format's mm frame), take the surface where it crosses "
                                   "--threshold (marching cubes), keep the largest piece, optionally re-mesh it on a "
                                   "coarser grid to at most --faces faces, and write a watertight binary STL in the "
                                   "volume's mm frame, so the mesh shares the volume's poses.  Or read a mesh "
                                   "(STL, PLY, OBJ, VTP) and with --subdivide N smooth its facets (N Loop "
                                   "subdivisions, faces x 4 each; drrreg.mesh.smooth_subdivide), same frame.")
    p.add_argument("volume", help="volume file or DICOM series folder, or a mesh file to --subdivide")
    p.add_argument("--threshold", type=float, metavar="HU",
                   help="CT number (HU, after --rescale) of the bone surface, e.g. 200 (volumes: required)")
    p.add_argument("--voxel-size", type=float, nargs=3, metavar=("SX", "SY", "SZ"),
                   help="voxel size along columns, rows, slices, mm (TIFF stacks)")
    p.add_argument("--origin", type=float, nargs=3, metavar=("X", "Y", "Z"), help="added to every position, mm (TIFF)")
    p.add_argument("--flip", type=int, nargs=3, choices=(0, 1), metavar=("FX", "FY", "FZ"),
                   help="Autoscoper's VolumeFlip (TIFF)")
    p.add_argument("--frame", help="autoscoper (default) or index for TIFF; lps (default) or ras for the others")
    p.add_argument("--rescale", type=float, nargs=2, metavar=("SLOPE", "INTERCEPT"),
                   help="stored values to HU (default: 1 -1024 for TIFF, 1 0 otherwise)")
    p.add_argument("--faces", type=int, metavar="N", help="at most N faces (the surface of a coarser grid)")
    p.add_argument("--subdivide", type=int, metavar="N",
                   help="N Loop subdivisions (faces x 4 each): a smooth bone from a coarsely faceted mesh, as "
                        "registration's 'faceted coarsely' warning asks")
    p.add_argument("--out", required=True, help="STL file (written atomically)")
    p.set_defaults(func=cmd_mesh)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    # One channel for the library's diagnostics (warnings and errors; info stays quiet), for this run only.
    handler = _StderrHandler(logging.WARNING)
    package_logger = logging.getLogger("drrreg")
    package_logger.addHandler(handler)
    try:
        return args.func(args)
    except (UsageError, *USER_ERRORS) as exc:
        if os.environ.get("DRRREG_DEBUG"):
            raise
        print(f"drrreg: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("drrreg: interrupted", file=sys.stderr)
        return 130
    finally:
        package_logger.removeHandler(handler)


if __name__ == "__main__":
    sys.exit(main())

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

DATA_DIR = Path(__file__).resolve().parent.parent / "data"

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
    from .scene import write_json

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


def cmd_render(args) -> int:
    from .scene import load_scene

    scene = load_scene(args.scene)
    with _renderer(args.platform) as renderer:
        written = _render_views(renderer, scene.fluoroscopes, scene.mesh, scene.initial_world_from_mesh,
                                args.kind, Path(args.out))
    print(f"wrote {len(written)} images of {len(scene.views)} view(s) to {args.out}")
    return 0


def cmd_demo(args) -> int:
    from .fluoroscope import biplane
    from .mesh import load_mesh, mesh_centroid
    from .pose import world_from_mesh
    from .scene import scene_dict, write_json

    out = Path(args.out)
    mesh_path = DATA_DIR / "humerus_phantom.stl"
    mesh = load_mesh(mesh_path)
    views = biplane(source_to_image_mm=1000.0, source_to_isocentre_mm=700.0, pixel_spacing_mm=0.9,
                    image_size_px=(args.size, args.size), inter_beam_angle_deg=90.0)
    pose = world_from_mesh([10.0, -20.0, 5.0], [2.0, -3.0, 4.0], "thesis", mesh_centroid(mesh))
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "scene.json", scene_dict(mesh_path, views, pose))
    with _renderer(args.platform) as renderer:
        written = _render_views(renderer, views, mesh, pose, ["silhouette", "depth", "drr"], out)
    print(f"rendered the bundled humerus phantom ({len(mesh.faces)} faces) through a biplane fluoroscope "
          f"on {renderer.platform}: {len(written)} images and scene.json in {out}")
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
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("demo", help="render the bundled humerus phantom through a biplane fluoroscope",
                       description="The main job on bundled data: writes a scene file and the silhouette, "
                                   "depth and DRR-like images of both views of a biplane fluoroscope.")
    p.add_argument("--out", default="demo-output", help="output folder (default: %(default)s)")
    p.add_argument("--size", type=int, default=512, help="image size in pixels (default: %(default)s)")
    platform_option(p)
    p.set_defaults(func=cmd_demo)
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

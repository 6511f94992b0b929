"""Rendering speed: drrreg's renderer against stock pyrender, by platform.

Measures milliseconds per view (and views per second) for image sizes 128 to
1024, meshes of about 1k, 10k and the full phantom's faces, single renders and
batches of 16 poses, silhouette / coverage / depth / path length; and stock
pyrender's ``OffscreenRenderer.render`` on the same scenes (its silhouette:
``RenderFlags.SEG``; its depth: ``DEPTH_ONLY``) as the baseline, so the gain
is a ratio from one run.  Each platform runs in its own process (PyOpenGL
binds one platform per process).

    .venv/bin/python benchmarks/render.py [--platforms egl osmesa] [--quick] [--csv out.csv]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _results import write_csv  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SIZES = (128, 256, 512, 1024)
FACES = (1000, 10000, None)  # None: the full phantom
KINDS = ("silhouette", "coverage", "depth", "path_length")


def _time(fn, repeat: int, blocks: int = 3) -> float:
    """Seconds per call: the best of `blocks` blocks of `repeat` calls (as timeit), robust to other load."""
    fn()
    best = float("inf")
    for _ in range(blocks):
        start = time.perf_counter()
        for _ in range(repeat):
            fn()
        best = min(best, (time.perf_counter() - start) / repeat)
    return best


def _cases(quick: bool):
    from drrreg.mesh import levels_of_detail, load_mesh, mesh_centroid
    from drrreg.fluoroscope import PerspectiveFluoroscope
    from drrreg.pose import world_from_mesh

    full = load_mesh(ROOT / "data" / "humerus_phantom.stl")
    meshes = levels_of_detail(full, [f or len(full.faces) for f in FACES])
    pose = world_from_mesh([20.0, -30.0, 10.0], [0.0, 0.0, 700.0], "thesis", mesh_centroid(full))
    sizes = SIZES[:3] if quick else SIZES
    for mesh in meshes:
        for size in sizes:
            # The bone spans about 85% of the image, as in a registration.
            fluoro = PerspectiveFluoroscope(1000.0, 0.9 * 512 / size, (size, size))
            yield mesh, fluoro, pose


def _pyrender_baseline(mesh, fluoro, pose, repeat):
    import pyrender

    scene = pyrender.Scene(bg_color=[0, 0, 0, 0])
    node = scene.add(pyrender.Mesh.from_trimesh(mesh), pose=pose)
    K = fluoro.pixel_from_camera
    w, h = fluoro.image_size_px
    camera = pyrender.IntrinsicsCamera(K[0, 0], K[1, 1], K[0, 2], h - 1 - K[1, 2], znear=100.0, zfar=2000.0)
    # pyrender's camera looks along -Z with +Y up; drrreg's source frame along +Z with +Y down.
    scene.add(camera, pose=fluoro.world_from_source @ np.diag([1.0, -1.0, -1.0, 1.0]))
    r = pyrender.OffscreenRenderer(w, h)
    seg = _time(lambda: r.render(scene, flags=pyrender.RenderFlags.SEG, seg_node_map={node: (255, 255, 255)}), repeat)
    depth = _time(lambda: r.render(scene, flags=pyrender.RenderFlags.DEPTH_ONLY), repeat)
    r.delete()
    return {"silhouette": seg, "depth": depth}


def run_platform(platform: str, quick: bool) -> list[dict]:
    from drrreg.render import Renderer

    rows = []
    renderer = Renderer(platform)
    for mesh, fluoro, pose in _cases(quick):
        size = fluoro.image_size_px[0]
        repeat = max(5, int(200 / (1 + len(mesh.faces) / 5000) / (size / 128)))
        if quick:
            repeat = max(3, repeat // 4)
        batch = np.repeat(pose[None], 16, axis=0)
        for kind in KINDS:
            single = _time(lambda: renderer.render(fluoro, mesh, pose, kind), repeat)
            batched = _time(lambda: renderer.render(fluoro, mesh, batch, kind), max(2, repeat // 16)) / 16
            rows.append({"platform": platform, "renderer": "drrreg", "faces": len(mesh.faces), "size_px": size,
                         "kind": kind, "ms_single": 1e3 * single, "ms_batched16": 1e3 * batched})
    renderer.close()
    for mesh, fluoro, pose in _cases(quick):
        size = fluoro.image_size_px[0]
        repeat = max(3, int(60 / (1 + len(mesh.faces) / 5000) / (size / 128)))
        for kind, seconds in _pyrender_baseline(mesh, fluoro, pose, repeat).items():
            rows.append({"platform": platform, "renderer": "pyrender", "faces": len(mesh.faces), "size_px": size,
                         "kind": kind, "ms_single": 1e3 * seconds, "ms_batched16": float("nan")})
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--platforms", nargs="+", default=["egl", "osmesa"], choices=["egl", "osmesa"])
    parser.add_argument("--quick", action="store_true", help="sizes up to 512, fewer repeats")
    parser.add_argument("--csv", default="benchmarks/render.csv", help="CSV output (default: %(default)s)")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        print(json.dumps(run_platform(args.child, args.quick)))
        return 0
    rows = []
    for platform in args.platforms:
        cmd = [sys.executable, __file__, "--child", platform] + (["--quick"] if args.quick else [])
        proc = subprocess.run(cmd, capture_output=True, text=True, env={**__import__("os").environ,
                                                                      "PYOPENGL_PLATFORM": platform})
        if proc.returncode != 0:
            print(f"{platform}: failed\n{proc.stderr[-2000:]}", file=sys.stderr)
            continue
        rows += json.loads(proc.stdout.strip().splitlines()[-1])
    if not rows:
        return 1
    baseline = {(r["platform"], r["faces"], r["size_px"], r["kind"]): r["ms_single"] for r in rows if r["renderer"] == "pyrender"}
    print(f"{'platform':8} {'faces':>6} {'px':>5} {'kind':12} {'single ms':>9} {'batch ms':>9} {'views/s':>8} {'pyrender ms':>11} {'gain':>6}")
    for r in rows:
        if r["renderer"] != "drrreg":
            continue
        base = baseline.get((r["platform"], r["faces"], r["size_px"], r["kind"]))
        r["pyrender_ms"] = base if base is not None else float("nan")
        best = min(r["ms_single"], r["ms_batched16"])
        r["gain_single"] = r["pyrender_ms"] / r["ms_single"]
        print(f"{r['platform']:8} {r['faces']:6d} {r['size_px']:5d} {r['kind']:12} {r['ms_single']:9.2f} "
              f"{r['ms_batched16']:9.2f} {1e3 / best:8.0f} {r['pyrender_ms']:11.2f} {r['gain_single']:6.1f}")
    write_csv(args.csv, rows, ["platform", "renderer", "faces", "size_px", "kind", "ms_single", "ms_batched16",
                               "pyrender_ms", "gain_single"])
    return 0


if __name__ == "__main__":
    sys.exit(main())

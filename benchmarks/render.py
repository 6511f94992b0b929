"""Rendering speed: drrreg's renderers against stock pyrender and the CPU reference, by platform.

Meshes: milliseconds per view (and views per second) for image sizes 128 to
1024, meshes of about 1k, 10k and the full phantom's faces, single renders and
batches of 16 poses, silhouette / coverage / depth / path length; and stock
pyrender's ``OffscreenRenderer.render`` on the same scenes (its silhouette:
``RenderFlags.SEG``; its depth: ``DEPTH_ONLY``) as the baseline, so the gain
is a ratio from one run.

Volumes: the ray-marched line integral of the wrist's radius CT
(``../shared/data/autoscoper_wrist/volumes/rad_dcm_cropped.tif``, 128 x 86 x 68
voxels of 0.39625 x 0.39625 x 0.625 mm, 0-4095 scaled to 0-0.05/mm; a synthetic
volume of that size where the data are absent) at 256 and 512 px per view, in
two geometries: ``wrist`` (the wrist's camera 1 intrinsics scaled to the image
size, the volume at 900 mm, where the trial puts it) and ``zoomed`` (its box
spanning about 85% of the image, the worst case); single renders and batches of
8 poses; against the CPU reference (`volume_line_integrals`, same step) and
the mesh path-length render of the bone's marching-cubes surface; and (256 px)
the largest relative error against the converged integral (step 0.05 voxel)
where it exceeds 5% of its maximum.  Wall times
on a loaded machine inflate with the load (printed), CPU time (all of llvmpipe's
threads) less so.

Each platform runs in its own process (PyOpenGL binds one platform per process).

    .venv/bin/python benchmarks/render.py [--platforms egl osmesa] [--quick] [--volumes-only] [--csv out.csv]
"""

from __future__ import annotations

import argparse
import json
import os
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
# ../shared beside the checkout (or beside the worktrees' folder).
WRIST_RADIUS = next((p for p in (root / "shared" / "data" / "autoscoper_wrist" / "volumes" / "rad_dcm_cropped.tif"
                                 for root in (ROOT.parent, ROOT.parent.parent)) if p.exists()), None)
WRIST_VOXEL_MM = (0.39625, 0.39625, 0.625)


def _time(fn, repeat: int, blocks: int = 3, cpu: bool = False):
    """Seconds per call: the best of `blocks` blocks of `repeat` calls (as timeit), robust to other load.

    With `cpu`, also the best CPU seconds per call (this process's threads, llvmpipe's included).
    """
    fn()
    best = best_cpu = float("inf")
    for _ in range(blocks):
        start, start_cpu = time.perf_counter(), time.process_time()
        for _ in range(repeat):
            fn()
        best = min(best, (time.perf_counter() - start) / repeat)
        best_cpu = min(best_cpu, (time.process_time() - start_cpu) / repeat)
    return (best, best_cpu) if cpu else best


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


def _wrist_radius():
    """The radius CT as a Volume (centred on its box), and whether it is the real one."""
    from drrreg.volume import Volume

    if WRIST_RADIUS is not None:
        import tifffile

        values = tifffile.imread(WRIST_RADIUS).astype(np.float32) * np.float32(0.05 / 4095)
        real = True
    else:  # a textured ellipsoid of the same size, 0 around it as in the cropped, masked CT
        import scipy.ndimage

        shape = (128, 86, 68)
        rng = np.random.default_rng(0)
        r2 = sum(((x - (n - 1) / 2) / (0.45 * n)) ** 2 for x, n in zip(np.indices(shape, dtype=float), shape))
        texture = 1 + 3 * scipy.ndimage.gaussian_filter(rng.standard_normal(shape), 2.0)
        values = (0.03 * (r2 < 1) * np.clip(texture, 0.2, None)).astype(np.float32)
        real = False
    values.flags.writeable = False  # hashed once for the upload cache
    mesh_from_voxel = np.diag([*WRIST_VOXEL_MM, 1.0])
    mesh_from_voxel[:3, 3] = -mesh_from_voxel[:3, :3] @ (np.array(values.shape[::-1]) - 1) / 2
    return Volume(values, mesh_from_voxel, "radius"), real


def _surface(volume):
    """The volume's bone surface (marching cubes at a third of its maximum) in its mm frame."""
    import trimesh
    from skimage.measure import marching_cubes

    from drrreg.pose import transform_points

    values = np.pad(volume.attenuation_per_mm, 1)  # closed where the bone touches the box
    verts, faces, _, _ = marching_cubes(values, level=float(values.max()) / 3)
    ijk = verts[:, ::-1] - 1.0
    mesh = trimesh.Trimesh(transform_points(volume.mesh_from_voxel, ijk), faces[:, ::-1])
    return max(mesh.split(only_watertight=True), key=lambda m: len(m.faces))


def run_volumes(platform: str, quick: bool) -> list[dict]:
    from drrreg.fluoroscope import PerspectiveFluoroscope
    from drrreg.pose import world_from_mesh
    from drrreg.render import Renderer
    from drrreg.render.reference import volume_line_integrals
    from drrreg.render.volume_renderer import VolumeRenderer

    volume, real = _wrist_radius()
    surface = _surface(volume)
    pose = world_from_mesh([30.0, 60.0, 20.0], [0.0, 0.0, 900.0])
    batch = np.repeat(pose[None], 8, axis=0)
    volumes = VolumeRenderer(platform)
    meshes = Renderer(resources=volumes.resources)
    length_mm = float(np.linalg.norm(np.array(volume.attenuation_per_mm.shape[::-1]) * WRIST_VOXEL_MM))
    rows = []
    for case in ("wrist", "zoomed"):
        for size in (256, 512):
            if case == "wrist":  # camera 1's focal length, 6167.35 px at 1760 px
                spacing = 1000.0 / (6167.35 * size / 1760)
            else:  # the box's diagonal spans 85% of the image
                spacing = length_mm * 1000.0 / 900.0 / (0.85 * size)
            fluoro = PerspectiveFluoroscope(1000.0, spacing, (size, size))
            repeat = 3 if quick else 10
            single, single_cpu = _time(lambda: volumes.render(fluoro, volume, pose), repeat, cpu=True)
            batched = _time(lambda: volumes.render(fluoro, volume, batch), max(1, repeat // 4)) / len(batch)
            mesh = _time(lambda: meshes.render(fluoro, surface, pose, "path_length"), repeat)
            start = time.perf_counter()
            volume_line_integrals(volume, fluoro, pose, step_voxels=0.5)  # the GL renders' step
            cpu_reference = time.perf_counter() - start
            image = volumes.render(fluoro, volume, pose)
            error = float("nan")
            if size == 256:  # against the converged integral (a tenth of the step), where it is > 5% of its max
                converged = volume_line_integrals(volume, fluoro, pose, step_voxels=0.05)
                significant = converged > 0.05 * converged.max()
                error = float(np.max(np.abs(image - converged)[significant] / converged[significant]))
            rows.append({"platform": platform, "renderer": "volume", "case": case, "size_px": size,
                         "volume": "wrist radius" if real else "synthetic", "ms_single": 1e3 * single,
                         "cpu_ms_single": 1e3 * single_cpu, "ms_batched8": 1e3 * batched,
                         "cpu_reference_ms": 1e3 * cpu_reference, "mesh_path_length_ms": 1e3 * mesh,
                         "covered": float((image > 0).mean()), "max_rel_error": error})
    volumes.close()
    return rows


def _print_volumes(rows) -> None:
    print(f"\nvolume line integrals ({rows[0]['volume']}), load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    print(f"{'platform':8} {'case':7} {'px':>4} {'single ms':>9} {'cpu ms':>7} {'batch ms':>8} {'CPU ref ms':>10} "
          f"{'ref/GL':>7} {'mesh ms':>7} {'GL/mesh':>7} {'covered':>7} {'max err':>8}")
    for r in rows:
        best = min(r["ms_single"], r["ms_batched8"])
        print(f"{r['platform']:8} {r['case']:7} {r['size_px']:4d} {r['ms_single']:9.1f} {r['cpu_ms_single']:7.1f} "
              f"{r['ms_batched8']:8.1f} {r['cpu_reference_ms']:10.0f} {r['cpu_reference_ms'] / best:7.0f} "
              f"{r['mesh_path_length_ms']:7.2f} {best / r['mesh_path_length_ms']:7.1f} {r['covered']:7.2f} "
              f"{r['max_rel_error']:8.4f}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--platforms", nargs="+", default=["egl", "osmesa"], choices=["egl", "osmesa"])
    parser.add_argument("--quick", action="store_true", help="sizes up to 512, fewer repeats")
    parser.add_argument("--volumes-only", action="store_true", help="only the volume line integrals")
    parser.add_argument("--csv", default="benchmarks/render.csv", help="CSV output (default: %(default)s)")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        rows = [] if args.volumes_only else run_platform(args.child, args.quick)
        print(json.dumps(rows + run_volumes(args.child, args.quick)))
        return 0
    rows = []
    for platform in args.platforms:
        cmd = ([sys.executable, __file__, "--child", platform] + (["--quick"] if args.quick else [])
               + (["--volumes-only"] if args.volumes_only else []))
        proc = subprocess.run(cmd, capture_output=True, text=True, env={**__import__("os").environ,
                                                                      "PYOPENGL_PLATFORM": platform})
        if proc.returncode != 0:
            print(f"{platform}: failed\n{proc.stderr[-2000:]}", file=sys.stderr)
            continue
        rows += json.loads(proc.stdout.strip().splitlines()[-1])
    if not rows:
        return 1
    volume_rows = [r for r in rows if r["renderer"] == "volume"]
    rows = [r for r in rows if r["renderer"] != "volume"]
    _print_volumes(volume_rows)
    csv_path = Path(args.csv)
    write_csv(csv_path.with_name(csv_path.stem + "_volumes.csv"), volume_rows)
    if args.volumes_only:
        return 0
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

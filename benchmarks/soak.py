"""Soak test: many renders and registrations in one process, watching its memory.

One `drrreg.render.Renderer` renders --renders images (kinds silhouette,
coverage, depth and path_length in turn, 128 and 256 px views, a new pose
each time, and every --new-mesh-every renders a fresh copy of the mesh, so
that the GPU copies of dropped meshes must be released), then runs
--registrations small biplane registrations of the humerus phantom (128 px,
starts within +/-5 deg/mm).  Prints the resident memory (now and peak) at the
start, every tenth of each phase and at the end: a leak shows as a steady
rise.  Linux only (reads /proc/self/status).

    .venv/bin/python benchmarks/soak.py [--renders 100000] [--registrations 200]
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
KINDS = ("silhouette", "coverage", "depth", "path_length")


def memory_mib() -> tuple[float, float]:
    """(resident, peak resident) memory of this process, MiB."""
    status = Path("/proc/self/status").read_text()
    rss = next(int(line.split()[1]) for line in status.splitlines() if line.startswith("VmRSS:"))
    return rss / 1024, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def report(label: str, start: float) -> None:
    rss, peak = memory_mib()
    print(f"{label:>28}: RSS {rss:8.1f} MiB, peak {peak:8.1f} MiB, {time.perf_counter() - start:8.1f} s", flush=True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--renders", type=int, default=100_000)
    parser.add_argument("--registrations", type=int, default=200)
    parser.add_argument("--faces", type=int, default=10000, help="faces of the model mesh (default: %(default)s)")
    parser.add_argument("--new-mesh-every", type=int, default=1000, help="renders between fresh mesh copies")
    args = parser.parse_args(argv)

    from drrreg.fluoroscope import biplane
    from drrreg.mesh import levels_of_detail, load_mesh, mesh_centroid
    from drrreg.targets import make_target
    from drrreg.pose import transform_points, world_from_mesh
    from drrreg.registration import RegistrationSettings, register
    from drrreg.render import Renderer

    start = time.perf_counter()
    report("start", start)
    full = load_mesh(ROOT / "data" / "humerus_phantom.stl")
    model = levels_of_detail(full, [args.faces])[0]
    pivot = mesh_centroid(full)
    rigs = [biplane(1000.0, 700.0, 512 / size, (size, size), 90.0) for size in (128, 256)]
    truth = world_from_mesh([10.0, -20.0, 5.0], [2.0, -3.0, 4.0], "thesis", pivot)
    centre = transform_points(truth, pivot)
    rng = np.random.default_rng(0)
    renderer = Renderer()
    report(f"renderer on {renderer.platform}", start)

    mesh = model
    tenth = max(1, args.renders // 10)
    for i in range(args.renders):
        if i and i % args.new_mesh_every == 0:
            mesh = model.copy()  # the previous copy is dropped: its GPU buffers must go with it
        views = rigs[i % 2]
        pose = world_from_mesh(rng.uniform(-5, 5, 3), rng.uniform(-5, 5, 3), "rotvec", centre) @ truth
        renderer.render(views["A" if i % 3 else "B"], mesh, pose, KINDS[i % 4])
        if (i + 1) % tenth == 0:
            report(f"{i + 1} renders", start)

    views = rigs[0]
    targets = {n: make_target(f.image_size_px, mask=renderer.render(f, full, truth, "silhouette"))
               for n, f in views.items()}
    settings = RegistrationSettings(rotation_range_deg=5, translation_range_mm=5, global_max_evals=100,
                                    local_max_evals=40, restarts=0)
    tenth = max(1, args.registrations // 10)
    objectives = []
    for i in range(args.registrations):
        initial = world_from_mesh(rng.uniform(-5, 5, 3), rng.uniform(-5, 5, 3), "rotvec", centre) @ truth
        result = register(model, views, targets, initial, pivot, replace(settings, seed=i), renderer)
        objectives.append(result.objective)
        if (i + 1) % tenth == 0:
            report(f"{i + 1} registrations", start)
    renderer.close()
    report("end", start)
    if objectives:
        print(f"registration objective: median {np.median(objectives):.3f}, max {np.max(objectives):.3f} px^2")
    return 0


if __name__ == "__main__":
    sys.exit(main())

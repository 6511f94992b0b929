"""Optimiser comparison on one objective and one set of cases, side by side in one run.

GN_CRS2_LM + local refinement (drrreg's default), GN_ISRES + the same
refinement, and a genetic algorithm with the thesis's settings (population
400, at most 200 generations, stop at 1e-4 relative change: scipy's
differential evolution, seeded, on the same coarse objective) + the same
refinement.  The case is benchmarks/register.py's synthetic biplane (1024 px,
10k-face model of the 30k-face phantom, starts within +/-RANGE deg/mm, the
distance objective).  Prints success rate (every DOF within 0.05 deg / 0.05
mm), mean and max geodesic error, evaluations and wall time per run, and the
ratios to drrreg's default.

    .venv/bin/python benchmarks/optimizers.py [--runs 5] [--range 20] [--csv benchmarks/optimizers.csv]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _results import write_csv  # noqa: E402
import register as case  # noqa: E402  (the synthetic case of benchmarks/register.py)

GA_POPULATION, GA_GENERATIONS, GA_TOLERANCE = 400, 200, 1e-4


def _ga_then_refine(start, span, seed):
    """The thesis's GA on the coarse objective, then drrreg's refinement from its best point."""
    from scipy.optimize import differential_evolution

    from drrreg.mesh import levels_of_detail
    from drrreg.registration import Problem, RegistrationSettings, pyramid_levels, pose_from_x, register

    s = case._state
    targets = s["targets"]["mask"]
    settings = RegistrationSettings(rotation_range_deg=span, translation_range_mm=span, seed=seed)
    level = pyramid_levels(s["views"], settings.coarse_size_px)[0]
    light = levels_of_detail(s["model"], [settings.global_faces])[0]
    coarse = Problem(s["renderer"], light, {n: v.downsampled(level) for n, v in s["views"].items()},
                     {n: t.downsampled(level) for n, t in targets.items()}, settings.objective, start, s["pivot"])
    bounds = [(-b, b) for b in settings.bounds]
    t0 = time.perf_counter()
    ga = differential_evolution(coarse, bounds, popsize=int(np.ceil(GA_POPULATION / 6)), maxiter=GA_GENERATIONS,
                                tol=GA_TOLERANCE, seed=seed, polish=False, init="random")
    refined = register(s["model"], s["views"], targets, pose_from_x(ga.x, start, s["pivot"]), s["pivot"],
                       RegistrationSettings(rotation_range_deg=span, translation_range_mm=span, global_algorithm=None,
                                            seed=seed), s["renderer"])
    return refined, coarse.evaluations + refined.evaluations, time.perf_counter() - t0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--range", type=float, default=20.0)
    parser.add_argument("--csv", default="benchmarks/optimizers.csv")
    args = parser.parse_args(argv)
    from drrreg.pose import geodesic_angle_deg, pose_parameters, transform_points, world_from_mesh
    from drrreg.registration import RegistrationSettings, register

    case._setup(1024, 10000)
    s = case._state
    truth, pivot = s["truth"], s["pivot"]
    rows = []
    for seed in range(args.runs):
        rng = np.random.default_rng(seed)
        start = world_from_mesh(rng.uniform(-args.range, args.range, 3), rng.uniform(-args.range, args.range, 3),
                                "rotvec", transform_points(truth, pivot)) @ truth
        for name in ("GN_CRS2_LM", "GN_ISRES", "GA (thesis settings)"):
            if name.startswith("GA"):
                result, evaluations, seconds = _ga_then_refine(start, args.range, seed)
            else:
                t0 = time.perf_counter()
                result = register(s["model"], s["views"], s["targets"]["mask"], start, pivot,
                                  RegistrationSettings(rotation_range_deg=args.range, translation_range_mm=args.range,
                                                       global_algorithm=name, seed=seed), s["renderer"])
                evaluations, seconds = result.evaluations, time.perf_counter() - t0
            err = np.abs(np.r_[pose_parameters(result.world_from_mesh, "thesis", pivot)]
                         - np.r_[pose_parameters(truth, "thesis", pivot)])
            rows.append({"optimizer": name, "seed": seed, "geodesic_deg": geodesic_angle_deg(result.world_from_mesh, truth),
                         "max_rotation_dof_deg": err[:3].max(), "max_translation_dof_mm": err[3:].max(),
                         "success": bool(err[:3].max() <= 0.05 and err[3:].max() <= 0.05),
                         "evaluations": evaluations, "seconds": seconds})
            print(f"{name:22} seed {seed}: {rows[-1]['geodesic_deg']:.4f} deg, {evaluations} evaluations, "
                  f"{seconds:.1f} s", flush=True)
    base = [r for r in rows if r["optimizer"] == "GN_CRS2_LM"]
    base_evals, base_secs = np.mean([r["evaluations"] for r in base]), np.mean([r["seconds"] for r in base])
    print(f"\n{'optimizer':22} {'success':>8} {'mean deg':>9} {'max deg':>8} {'evals':>7} {'s/run':>7} "
          f"{'evals/CRS2':>10} {'time/CRS2':>9}")
    for name in dict.fromkeys(r["optimizer"] for r in rows):
        part = [r for r in rows if r["optimizer"] == name]
        evals, secs = np.mean([r["evaluations"] for r in part]), np.mean([r["seconds"] for r in part])
        print(f"{name:22} {sum(r['success'] for r in part):>4}/{len(part):<3} "
              f"{np.mean([r['geodesic_deg'] for r in part]):9.4f} {max(r['geodesic_deg'] for r in part):8.4f} "
              f"{evals:7.0f} {secs:7.1f} {evals / base_evals:10.1f} {secs / base_secs:9.1f}")
    write_csv(args.csv, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())

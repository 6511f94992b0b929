"""DLT calibration accuracy: seeded noisy trials of a synthetic calibration cage.

Protocol (issue "fluoroscope calibration"): a fluoroscope with SID 1100 mm,
1024 x 1024 px at 0.35 x 0.351 mm, principal point (521.3, 497.8) px, looking
at a cage centred 750 mm from the source; the cage is two 150 mm planes at 90
deg (20, 40, 80 markers) or a 150 mm cube lattice (27, 64, 125 markers).
Gaussian noise of 0.2, 0.5 and 1.0 px (per coordinate) is added to the
projected markers, and `drrreg.calibration.calibrate_dlt` (given the nominal
0.35 mm spacing) is scored over the trials: the reprojection RMS (per-point
distance), the SID error, the principal point error, the source position
error and the rotation error (geodesic), as mean and 95th percentile, and
the time per calibration.

    .venv/bin/python benchmarks/calibration.py [--trials 50] [--seed 0] [--noise 0.2 0.5 1.0]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from drrreg.calibration import calibrate_dlt, calibration_cage
from drrreg.fluoroscope import PerspectiveFluoroscope, world_from_source_looking_at
from drrreg.pose import geodesic_angle_deg

SIZE = (1024, 1024)
SPACING = 0.35
CAGES = (("two-plane", 20), ("two-plane", 40), ("two-plane", 80), ("cube", 27), ("cube", 64), ("cube", 125))
COLUMNS = ("rms_px", "sid_%", "pp_px", "source_mm", "rot_deg")


def truth() -> PerspectiveFluoroscope:
    pose = world_from_source_looking_at([30.0, -750.0, 40.0], [0.0, 0.0, 0.0], up=(0.1, 0.0, 1.0))
    return PerspectiveFluoroscope(1100.0, (SPACING, 0.351), SIZE, (521.3, 497.8), pose)


def trial(true: PerspectiveFluoroscope, cage: np.ndarray, noise_px: float, rng) -> tuple[list[float], float]:
    uv = true.project(cage) + rng.normal(0.0, noise_px, (len(cage), 2))
    start = time.perf_counter()
    fluoro, report = calibrate_dlt(cage, uv, SIZE, SPACING)
    seconds = time.perf_counter() - start
    errors = [
        report["rms_reprojection_px"],
        100.0 * abs(fluoro.source_to_image_mm / true.source_to_image_mm - 1.0),
        float(np.hypot(*np.subtract(fluoro.principal_point_px, true.principal_point_px))),
        float(np.linalg.norm(fluoro.source_position_mm - true.source_position_mm)),
        geodesic_angle_deg(fluoro.world_from_source, true.world_from_source),
    ]
    return errors, seconds


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--noise", type=float, nargs="+", default=[0.2, 0.5, 1.0], help="pixels, per coordinate")
    args = parser.parse_args(argv)
    true = truth()
    print(f"{args.trials} trials per row; each error as mean / 95th percentile")
    print(f"{'cage':>14} {'noise':>5} " + " ".join(f"{c:>15}" for c in COLUMNS) + f" {'ms':>6}")
    for noise in args.noise:
        for layout, n in CAGES:
            cage = calibration_cage(n, 150.0, layout)
            rng = np.random.default_rng([args.seed, n, round(noise * 1000)])
            runs = [trial(true, cage, noise, rng) for _ in range(args.trials)]
            errors = np.array([e for e, _ in runs])
            ms = 1e3 * np.mean([s for _, s in runs])
            p95 = np.percentile(errors, 95, axis=0)
            cells = " ".join(f"{m:7.3f}/{p:7.3f}" for m, p in zip(errors.mean(axis=0), p95))
            print(f"{layout + ' ' + str(n):>14} {noise:5.1f} {cells} {ms:6.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

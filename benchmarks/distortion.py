"""Image-intensifier distortion calibration from synthetic bead-plate images.

For a few distortion strengths (`drrreg.distortion.RadialDistortion`, centred
a little off the image centre, pincushion or barrel plus S-distortion) and
noise levels, renders a bead plate (1024 px, 40 px pitch, 6 px beads, plate
turned 2 deg, background 1 and bead centres 0.5, so a noise of 0.05 is a
contrast-to-noise ratio of 10), calibrates it with
`calibrate_from_grid_image`, and prints:

- ``detected``: true beads matched to the grid (within 1 px), percent;
- ``centroid``: RMS error of those bead centres, pixels;
- ``rejected``: beads rejected as outliers by the fit;
- ``fit rms / max``: residuals of the polynomial fit, pixels;
- ``val rms / max``: error of the calibrated undistortion against the truth
  at 20000 random points within the beads' bounding box, up to the
  similarity that fixes the ideal image (`undistortion_error_px`), pixels;
- ``image rms / max``: the same over the whole image (corners extrapolated);
- ``s``: seconds for the calibration.

    .venv/bin/python benchmarks/distortion.py [--degrees 4 5] [--size 1024] [--pitch 40]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.spatial import cKDTree

from drrreg.distortion import RadialDistortion, calibrate_from_grid_image, undistortion_error_px
from drrreg.synthetic import bead_plate_image

DISTORTIONS = {  # name -> (k1, k2, s)
    "none": (0.0, 0.0, 0.0),
    "mild": (0.01, 0.0, 0.002),
    "typical": (0.02, 0.0, 0.004),
    "strong": (0.03, 0.01, 0.008),
    "barrel": (-0.02, 0.0, 0.004),
}
NOISE = (0.01, 0.05, 0.1)


def _truth(size: int, k1: float, k2: float, s: float) -> RadialDistortion:
    centred = RadialDistortion.centred((size, size), k1, k2, s)
    return RadialDistortion((centred.centre_px[0] + 0.03 * size, centred.centre_px[1] - 0.02 * size),
                            centred.radius_px, k1, k2, s)


def _rms(x) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def run_case(size: int, pitch: float, truth: RadialDistortion, noise: float, degree: int, rng) -> dict:
    image, ideal = bead_plate_image((size, size), pitch, 6.0, truth, noise, seed=1, rotation_deg=2.0)
    start = time.perf_counter()
    model, report = calibrate_from_grid_image(image, min_diameter_px=3.0, max_diameter_px=12.0, degree=degree)
    seconds = time.perf_counter() - start
    dist, _ = cKDTree(report.observed_uv).query(truth.distort(ideal))
    found = dist < 1.0
    lo, hi = report.observed_uv.min(axis=0), report.observed_uv.max(axis=0)
    inner = undistortion_error_px(model, truth, rng.uniform(lo, hi, (20000, 2)))
    whole = undistortion_error_px(model, truth, rng.uniform(-0.5, size - 0.5, (20000, 2)))
    corner = float(np.linalg.norm(truth.distort([[0.0, 0.0]]) - [0.0, 0.0]))
    return {"corner": corner, "detected": 100.0 * found.mean(), "centroid": _rms(dist[found]),
            "rejected": report.fit.n_rejected, "fit_rms": report.fit.rms_residual_px,
            "fit_max": report.fit.max_residual_px, "val_rms": _rms(inner), "val_max": float(inner.max()),
            "image_rms": _rms(whole), "image_max": float(whole.max()), "seconds": seconds}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--degrees", type=int, nargs="+", default=[4, 5])
    parser.add_argument("--size", type=int, default=1024)
    parser.add_argument("--pitch", type=float, default=40.0)
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)
    header = (f"{'distortion':>10} {'corner':>6} {'noise':>5} {'deg':>3} {'detected':>8} {'centroid':>8} {'rejected':>8} "
              f"{'fit rms':>7} {'fit max':>7} {'val rms':>7} {'val max':>7} {'image rms':>9} {'image max':>9} {'s':>5}")
    print(header)
    for name, coefficients in DISTORTIONS.items():
        truth = _truth(args.size, *coefficients)
        for noise in NOISE:
            for degree in args.degrees:
                r = run_case(args.size, args.pitch, truth, noise, degree, rng)
                print(f"{name:>10} {r['corner']:6.1f} {noise:5.2f} {degree:3d} {r['detected']:7.1f}% {r['centroid']:8.3f} "
                      f"{r['rejected']:8d} {r['fit_rms']:7.3f} {r['fit_max']:7.3f} {r['val_rms']:7.3f} {r['val_max']:7.3f} "
                      f"{r['image_rms']:9.3f} {r['image_max']:9.3f} {r['seconds']:5.2f}", flush=True)


if __name__ == "__main__":
    main()

"""In-vivo-like fluoroscopy from the phantoms: what registration meets on real images.

`simulate_fluoroscopy` forms an X-ray image of posed bone meshes inside a soft-
tissue body through a *true* fluoroscope, then degrades it as a clinical image
intensifier chain does: Beer-Lambert attenuation, quantum (Poisson) noise,
blur, pincushion/S distortion, and 8-bit quantisation.  It also returns a
*nominal* fluoroscope whose geometry is off (SID, principal point), as a
user's uncalibrated system description would be, and the true bone mask.

Examples
--------
>>> from drrreg.fluoroscope import single_plane
>>> from drrreg.phantoms import load_phantom
>>> sim = simulate_fluoroscopy(renderer, load_phantom("humerus"), pose,
...                            single_plane(1000, 700, 0.3, (1024, 1024))["A"],
...                            others=[(load_phantom("scapula"), pose, 1.0)])   # doctest: +SKIP
>>> sim.image.dtype, sim.image.shape                                             # doctest: +SKIP
(dtype('uint8'), (1024, 1024))
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from ..distortion import distort_image
from ..pose import transform_points

__all__ = ["SimulatedImage", "soft_tissue_body", "simulate_fluoroscopy", "nominal_geometry"]

#: Linear attenuation of cortical-bone-like material and of soft tissue, 1/mm (~60 keV).
MU_BONE_PER_MM = 0.05
MU_SOFT_PER_MM = 0.02


@dataclass(frozen=True, eq=False)
class SimulatedImage:
    """A simulated fluoroscopic image and the truth behind it.

    Attributes
    ----------
    image : (h, w) uint8
        Bone dark on a brighter background, as fluoroscopy displays it.
    true_fluoroscope, nominal_fluoroscope : PerspectiveFluoroscope
        The geometry that made the image, and the one a user would assume.
    world_from_mesh : (4, 4) ndarray
        True pose of the bone of interest.
    bone_mask : (h, w) bool
        Its true silhouette in the observed (distorted) image.
    distortion : object or None
        The image-intensifier distortion applied (``distort``/``undistort`` model).
    """

    image: np.ndarray
    true_fluoroscope: object
    nominal_fluoroscope: object
    world_from_mesh: np.ndarray
    bone_mask: np.ndarray
    distortion: object = None


def soft_tissue_body(centre_mm, radii_mm=(110.0, 90.0, 170.0), subdivisions: int = 4):
    """A closed ellipsoid mesh of soft tissue around the shoulder (world frame, mm)."""
    import trimesh

    body = trimesh.creation.icosphere(subdivisions, radius=1.0)
    body.apply_scale(np.asarray(radii_mm, dtype=float))
    body.apply_translation(np.asarray(centre_mm, dtype=float))
    return body


def nominal_geometry(true_fluoroscope, sid_error: float = 0.03, principal_point_error_px=(6.0, -4.0)):
    """The fluoroscope a user would assume: SID off by a fraction, principal point shifted."""
    cx, cy = true_fluoroscope.principal_point_px
    return replace(true_fluoroscope, source_to_image_mm=true_fluoroscope.source_to_image_mm * (1.0 + sid_error),
                   principal_point_px=(cx + principal_point_error_px[0], cy + principal_point_error_px[1]))


def simulate_fluoroscopy(renderer, mesh, world_from_mesh, true_fluoroscope, others=(), body=None,
                         mu_bone_per_mm: float = MU_BONE_PER_MM, mu_soft_per_mm: float = MU_SOFT_PER_MM,
                         photons_per_pixel: float = 3000.0, blur_sigma_px: float = 1.2, distortion=None,
                         nominal=None, seed: int = 0) -> SimulatedImage:
    """Simulate a clinical-looking fluoroscopic image.

    Parameters
    ----------
    renderer : drrreg.render.Renderer
    mesh : trimesh.Trimesh
        The bone of interest (mesh frame, mm).
    world_from_mesh : (4, 4) array_like
        Its true pose.
    true_fluoroscope : PerspectiveFluoroscope
    others : sequence of (mesh, world_from_mesh, relative attenuation)
        Further bones overlapping it (the scapula and clavicle over the humeral head).
    body : trimesh.Trimesh, optional
        Soft tissue (world frame); by default an ellipsoid around the bone's upper end.
    mu_bone_per_mm, mu_soft_per_mm : float
        Linear attenuations.
    photons_per_pixel : float
        Mean detected quanta per pixel without attenuation (quantum noise).
    blur_sigma_px : float
        Gaussian blur of focal spot and intensifier, pixels.
    distortion : object, optional
        An image-intensifier distortion model with ``undistort(uv)`` (observed ->
        ideal), e.g. `drrreg.distortion.RadialDistortion`.
    nominal : PerspectiveFluoroscope, optional
        The user's geometry; `nominal_geometry` of the true one by default.
    seed : int

    Returns
    -------
    SimulatedImage
    """
    rng = np.random.default_rng(seed)
    pose = np.asarray(world_from_mesh, dtype=float)
    if body is None:
        top = (pose[:3, :3] @ mesh.vertices.T).T[:, 2].argmax()
        head = transform_points(pose, mesh.vertices[top])
        body = soft_tissue_body(head - [40.0, 0.0, 80.0])
    meshes = [mesh, body] + [m for m, _, _ in others]
    poses = np.stack([pose, np.eye(4)] + [np.asarray(p, dtype=float) for _, p, _ in others])
    weights = [mu_bone_per_mm, mu_soft_per_mm] + [mu_bone_per_mm * a for _, _, a in others]
    line_integral = renderer.render(true_fluoroscope, meshes, poses, "path_length", attenuation=weights)
    bone = renderer.render(true_fluoroscope, mesh, pose, "silhouette")
    h, w = line_integral.shape
    # Slow variation of the background (tissue inhomogeneity, heel effect).
    v, u = np.mgrid[0:h, 0:w] / max(h, w)
    phase = rng.uniform(0, 2 * np.pi, 3)
    shading = 0.08 * np.sin(2.1 * u + phase[0]) * np.cos(1.7 * v + phase[1]) + 0.05 * (u - 0.5) + 0.03 * np.sin(3 * v + phase[2])
    transmitted = np.exp(-line_integral) * (1.0 + shading)
    quanta = rng.poisson(np.clip(transmitted, 0, None) * photons_per_pixel) / photons_per_pixel
    image = cv2.GaussianBlur(quanta.astype(np.float32), (0, 0), blur_sigma_px) if blur_sigma_px > 0 else quanta
    if distortion is not None:
        image = distort_image(image.astype(np.float32), distortion)
        bone = distort_image(bone.astype(np.float32), distortion) >= 0.5
    # Display chain: log-like contrast, then 8 bits.
    shown = np.log(np.clip(np.nan_to_num(image, nan=1.0), 1e-4, None))
    lo, hi = np.percentile(shown, [0.5, 99.5])
    image8 = np.round(np.clip((shown - lo) / (hi - lo), 0, 1) * 255).astype(np.uint8)
    return SimulatedImage(image8, true_fluoroscope, nominal if nominal is not None else nominal_geometry(true_fluoroscope),
                          pose, bone, distortion)

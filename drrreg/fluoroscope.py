"""Virtual fluoroscopes: the camera model of drrreg, in one place.

Conventions
-----------
Image
    An image is ``height x width`` pixels (rows, columns).  ``u`` is the column
    coordinate and grows to the right, ``v`` the row coordinate and grows down.
    Pixel ``(u, v) = (0, 0)`` is the *centre* of the top-left pixel, so the
    image spans ``u`` in [-0.5, width - 0.5].  Sizes are written
    ``(width, height)`` and spacings ``(along u, along v)``, in mm.
Perspective (X-ray source and flat detector)
    The *source frame* has its origin at the X-ray source, +z along the central
    ray toward the detector, +x along image columns (u), +y along rows (v).
    A point ``(x, y, z)`` in the source frame reaches the detector at::

        u = fx * x / z + s * y / z + cx,    fx = SID / pixel_spacing_u
        v = fy * y / z + cy,                fy = SID / pixel_spacing_v

    with ``(cx, cy)`` the principal point (foot of the perpendicular from the
    source onto the detector), ``s`` an optional skew (0 for a real detector)
    and SID the source-to-image distance.  In matrix form ``P = K [R | t]``
    where ``K = pixel_from_camera`` and ``[R | t] = source_from_world``.
    A point at source-to-object distance SOD is magnified by SID / SOD.
Orthographic (parallel projection, for comparison with the thesis)
    The *detector frame* has +z along the projection direction, +x along
    columns, +y along rows; ``u = x / pixel_spacing_u + cx``,
    ``v = y / pixel_spacing_v + cy``.  Depth is measured from the frame's
    ``z = 0`` plane, which must lie in front of the anatomy.

Every fluoroscope offers the same interface: ``image_size_px``,
``camera_from_world`` (source or detector frame), ``projection_matrix``,
`project`, `depth`, `rays`, `downsampled`, `to_dict`.
Build one from a scene-file dictionary with `fluoroscope_from_dict`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np
import scipy.linalg

from .checks import check_keys, downsampling_factor, finite_pair, plain, positive_pair
from .errors import GeometryError, InputError
from .pose import check_rigid, invert_rigid, rigid, transform_points

__all__ = [
    "PerspectiveFluoroscope",
    "OrthographicFluoroscope",
    "world_from_source_looking_at",
    "pixel_jacobian",
    "pixels_per_mm",
    "pixel_sid_derivative",
    "single_plane",
    "biplane",
    "orthographic_views",
    "close_views",
    "MIN_BEAM_ANGLE_DEG",
    "fluoroscope_from_dict",
    "pixel_grid",
]

def _read_only(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


def _principal_point(values, image_size_px) -> tuple[float, float]:
    if values is None:
        return ((image_size_px[0] - 1) / 2.0, (image_size_px[1] - 1) / 2.0)
    return finite_pair(values, "principal_point_px")


def _points(points_world) -> np.ndarray:
    pts = np.asarray(points_world, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
    return pts


def pixel_grid(image_size_px) -> np.ndarray:
    """(u, v) of every pixel centre, row-major, shape (height * width, 2)."""
    w, h = image_size_px
    v, u = np.mgrid[0:h, 0:w]
    return np.column_stack([u.ravel(), v.ravel()]).astype(float)


def _downsampled_principal_point(pp, factor: int) -> tuple[float, float]:
    # A coarse pixel covers factor x factor fine pixels: u_c = (u_f + 0.5) / f - 0.5.
    return ((pp[0] + 0.5) / factor - 0.5, (pp[1] + 0.5) / factor - 0.5)


@dataclass(frozen=True, eq=False)
class PerspectiveFluoroscope:
    """A point X-ray source and a flat detector (pinhole camera).

    Parameters
    ----------
    source_to_image_mm : float
        Source-to-image distance (SID) along the central ray, mm.
    pixel_spacing_mm : float or (float, float)
        Detector pixel spacing along u (columns) and v (rows), mm.
    image_size_px : (int, int)
        Image width and height, pixels.
    principal_point_px : (float, float), optional
        ``(cx, cy)``; defaults to the image centre ``((w - 1) / 2, (h - 1) / 2)``.
    world_from_source : (4, 4) array_like, optional
        Pose of the source frame in the world (rigid).  The identity by
        default, deliberately for Python use (the source at the world origin
        looking along +z, as in the examples); files must give it
        (`fluoroscope_from_dict` refuses one without it).
    skew_px : float, optional
        ``K[0, 1]``; zero for a real detector, kept so that a calibrated
        projection matrix recomposes exactly.

    Examples
    --------
    >>> f = PerspectiveFluoroscope(1000.0, 0.5, (512, 512))
    >>> f.project([[10.0, 0.0, 700.0]]).round(3)
    array([[284.071, 255.5  ]])
    >>> round(f.magnification(700.0), 4)
    1.4286
    """

    source_to_image_mm: float
    pixel_spacing_mm: tuple[float, float]
    image_size_px: tuple[int, int]
    principal_point_px: tuple[float, float] | None = None
    world_from_source: np.ndarray = field(default_factory=lambda: np.eye(4))
    skew_px: float = 0.0

    projection = "perspective"

    def __post_init__(self):
        sid = float(self.source_to_image_mm)
        if not np.isfinite(sid) or sid <= 0:
            raise ValueError("source_to_image_mm must be a positive finite distance, "
                             f"got {plain(self.source_to_image_mm)}")
        size = positive_pair(self.image_size_px, "image_size_px", integer=True)
        set_ = object.__setattr__
        set_(self, "source_to_image_mm", sid)
        set_(self, "pixel_spacing_mm", positive_pair(self.pixel_spacing_mm, "pixel_spacing_mm"))
        set_(self, "image_size_px", size)
        set_(self, "principal_point_px", _principal_point(self.principal_point_px, size))
        set_(self, "world_from_source", _read_only(check_rigid(self.world_from_source, "world_from_source").copy()))
        if not np.isfinite(self.skew_px):
            raise ValueError("skew_px must be finite")
        set_(self, "skew_px", float(self.skew_px))

    # --- matrices -------------------------------------------------------
    @property
    def focal_length_px(self) -> tuple[float, float]:
        """``(fx, fy)``: SID in pixels along u and v."""
        return (self.source_to_image_mm / self.pixel_spacing_mm[0], self.source_to_image_mm / self.pixel_spacing_mm[1])

    @property
    def pixel_from_camera(self) -> np.ndarray:
        """Intrinsic matrix K, shape (3, 3)."""
        fx, fy = self.focal_length_px
        cx, cy = self.principal_point_px
        return np.array([[fx, self.skew_px, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    @cached_property
    def source_from_world(self) -> np.ndarray:
        return _read_only(invert_rigid(self.world_from_source))

    @property
    def camera_from_world(self) -> np.ndarray:
        """The camera frame of this fluoroscope is its source frame."""
        return self.source_from_world

    @property
    def projection_matrix(self) -> np.ndarray:
        """``P = K [R | t]``, shape (3, 4), mapping homogeneous world points to pixels."""
        return self.pixel_from_camera @ self.source_from_world[:3]

    @property
    def source_position_mm(self) -> np.ndarray:
        """X-ray source position in world coordinates."""
        return self.world_from_source[:3, 3].copy()

    # --- geometry -------------------------------------------------------
    def magnification(self, source_to_object_mm) -> np.ndarray | float:
        """Geometric magnification SID / SOD of an object at distance SOD (mm)."""
        sod = np.asarray(source_to_object_mm, dtype=float)
        if np.any(sod <= 0):
            raise GeometryError("source-to-object distance must be positive")
        out = self.source_to_image_mm / sod
        return float(out) if out.ndim == 0 else out

    def source_to_object_mm(self, points_world) -> np.ndarray:
        """Distance along the central ray (source-frame z) of world points, mm."""
        return transform_points(self.source_from_world, _points(points_world))[:, 2]

    def project(self, points_world) -> np.ndarray:
        """Pixel coordinates ``(u, v)`` of world points, shape (N, 2).

        Points at or behind the source (z <= 0) give NaN.
        """
        cam = transform_points(self.source_from_world, _points(points_world))
        with np.errstate(divide="ignore", invalid="ignore"):
            uvw = cam @ self.pixel_from_camera.T
            uv = uvw[:, :2] / uvw[:, 2:3]
        uv[cam[:, 2] <= 0] = np.nan
        return uv

    def depth(self, points_world) -> np.ndarray:
        """Distance from the source to world points, mm (the depth image's unit)."""
        return np.linalg.norm(transform_points(self.source_from_world, _points(points_world)), axis=1)

    def rays(self, uv=None) -> tuple[np.ndarray, np.ndarray]:
        """World-space rays through pixel positions.

        Parameters
        ----------
        uv : (N, 2) array_like, optional
            Pixel coordinates; every pixel centre (row-major) by default.

        Returns
        -------
        origins, directions : ndarray, shape (N, 3)
            Ray origins (the source) and unit directions, world coordinates.
        """
        uv = pixel_grid(self.image_size_px) if uv is None else np.asarray(uv, dtype=float).reshape(-1, 2)
        homog = np.column_stack([uv, np.ones(len(uv))])
        d_cam = homog @ np.linalg.inv(self.pixel_from_camera).T
        d = d_cam @ self.world_from_source[:3, :3].T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return np.broadcast_to(self.source_position_mm, d.shape).copy(), d

    # --- derived fluoroscopes --------------------------------------------
    def downsampled(self, factor: int) -> "PerspectiveFluoroscope":
        """The same fluoroscope with pixels binned ``factor x factor`` (image pyramid)."""
        factor = downsampling_factor(factor, self.image_size_px)
        w, h = self.image_size_px
        return replace(
            self,
            pixel_spacing_mm=(self.pixel_spacing_mm[0] * factor, self.pixel_spacing_mm[1] * factor),
            image_size_px=(w // factor, h // factor),
            principal_point_px=_downsampled_principal_point(self.principal_point_px, factor),
            skew_px=self.skew_px / factor,
        )

    @classmethod
    def from_projection_matrix(cls, P, image_size_px, pixel_spacing_mm: float = 1.0) -> "PerspectiveFluoroscope":
        """Decompose a 3x4 projection matrix (a calibration or DLT) into a fluoroscope.

        Parameters
        ----------
        P : (3, 4) array_like
            Projection matrix, any non-zero scale, either sign.
        image_size_px : (int, int)
            Width and height, pixels.
        pixel_spacing_mm : float
            Nominal pixel spacing along u.  P determines focal lengths in
            pixels only; this spacing sets SID in mm (``SID = fx * spacing``),
            and the spacing along v follows from the pixel aspect ``fx / fy``.

        Raises
        ------
        ValueError
            If P is not 3x4 and finite or its left 3x3 block is singular.
        """
        P = np.asarray(P, dtype=float)
        if P.shape != (3, 4) or not np.all(np.isfinite(P)):
            raise ValueError(f"projection matrix must be a finite 3x4 matrix, got shape {P.shape}")
        M = P[:, :3]
        if abs(np.linalg.det(M)) <= 1e-12 * np.linalg.norm(M) ** 3:
            raise ValueError("projection matrix is degenerate: its left 3x3 block is singular (an affine camera?)")
        if np.linalg.det(M) < 0:
            P, M = -P, -M
        K, R = scipy.linalg.rq(M)
        # Make K's diagonal positive: K R = (K D)(D R) with D = diag(+-1).
        D = np.diag(np.sign(np.diag(K)))
        K, R = K @ D, D @ R
        t = np.linalg.solve(K, P[:, 3])  # independent of P's scale
        K = K / K[2, 2]
        fx, fy = K[0, 0], K[1, 1]
        skew = K[0, 1] if abs(K[0, 1]) > 1e-9 * fx else 0.0  # RQ leaves ~1e-13 of round-off skew
        spacing_u = float(pixel_spacing_mm)
        sid = fx * spacing_u
        return cls(
            source_to_image_mm=sid,
            pixel_spacing_mm=(spacing_u, sid / fy),
            image_size_px=image_size_px,
            principal_point_px=(K[0, 2], K[1, 2]),
            world_from_source=invert_rigid(rigid(R, t)),
            skew_px=skew,
        )

    def to_dict(self) -> dict:
        """Scene-file form (see `fluoroscope_from_dict`)."""
        out = {
            "projection": "perspective",
            "source_to_image_mm": self.source_to_image_mm,
            "pixel_spacing_mm": list(self.pixel_spacing_mm),
            "image_size_px": list(self.image_size_px),
            "principal_point_px": list(self.principal_point_px),
            "world_from_source": self.world_from_source.tolist(),
        }
        if self.skew_px:
            out["skew_px"] = self.skew_px
        return out


@dataclass(frozen=True, eq=False)
class OrthographicFluoroscope:
    """Parallel projection onto a detector (the thesis's idealised projections).

    Parameters
    ----------
    pixel_spacing_mm : float or (float, float)
        Pixel spacing along u and v, mm (object size per pixel).
    image_size_px : (int, int)
        Image width and height, pixels.
    world_from_detector : (4, 4) array_like, optional
        Pose of the detector frame (+z = projection direction); the identity
        by default in Python, required in files (as `PerspectiveFluoroscope`'s
        ``world_from_source``).
    principal_point_px : (float, float), optional
        Pixel where the detector frame's origin projects; image centre by default.
    """

    pixel_spacing_mm: tuple[float, float]
    image_size_px: tuple[int, int]
    world_from_detector: np.ndarray = field(default_factory=lambda: np.eye(4))
    principal_point_px: tuple[float, float] | None = None

    projection = "orthographic"

    def __post_init__(self):
        size = positive_pair(self.image_size_px, "image_size_px", integer=True)
        set_ = object.__setattr__
        set_(self, "pixel_spacing_mm", positive_pair(self.pixel_spacing_mm, "pixel_spacing_mm"))
        set_(self, "image_size_px", size)
        set_(self, "principal_point_px", _principal_point(self.principal_point_px, size))
        set_(self, "world_from_detector", _read_only(check_rigid(self.world_from_detector, "world_from_detector").copy()))

    @property
    def pixel_from_camera(self) -> np.ndarray:
        """Affine map from detector-frame points to pixels, shape (3, 4)."""
        su, sv = self.pixel_spacing_mm
        cx, cy = self.principal_point_px
        return np.array([[1 / su, 0, 0, cx], [0, 1 / sv, 0, cy], [0, 0, 0, 1.0]])

    @cached_property
    def detector_from_world(self) -> np.ndarray:
        return _read_only(invert_rigid(self.world_from_detector))

    @property
    def camera_from_world(self) -> np.ndarray:
        """The camera frame of this fluoroscope is its detector frame."""
        return self.detector_from_world

    @property
    def projection_matrix(self) -> np.ndarray:
        """Affine ``P`` (last row ``[0, 0, 0, 1]``), shape (3, 4)."""
        return self.pixel_from_camera @ self.detector_from_world

    @property
    def direction(self) -> np.ndarray:
        """Projection direction in world coordinates (unit vector)."""
        return self.world_from_detector[:3, 2].copy()

    def project(self, points_world) -> np.ndarray:
        """Pixel coordinates ``(u, v)`` of world points, shape (N, 2)."""
        pts = _points(points_world)
        return np.column_stack([pts, np.ones(len(pts))]) @ self.projection_matrix[:2].T

    def depth(self, points_world) -> np.ndarray:
        """Distance from the detector frame's z = 0 plane along the projection direction, mm."""
        return transform_points(self.detector_from_world, _points(points_world))[:, 2]

    def rays(self, uv=None) -> tuple[np.ndarray, np.ndarray]:
        """World-space rays (origins on the z = 0 plane, unit directions), shape (N, 3) each."""
        uv = pixel_grid(self.image_size_px) if uv is None else np.asarray(uv, dtype=float).reshape(-1, 2)
        su, sv = self.pixel_spacing_mm
        cx, cy = self.principal_point_px
        local = np.column_stack([(uv[:, 0] - cx) * su, (uv[:, 1] - cy) * sv, np.zeros(len(uv))])
        origins = transform_points(self.world_from_detector, local)
        return origins, np.broadcast_to(self.direction, origins.shape).copy()

    def downsampled(self, factor: int) -> "OrthographicFluoroscope":
        """The same projection with pixels binned ``factor x factor``."""
        factor = downsampling_factor(factor, self.image_size_px)
        w, h = self.image_size_px
        return replace(
            self,
            pixel_spacing_mm=(self.pixel_spacing_mm[0] * factor, self.pixel_spacing_mm[1] * factor),
            image_size_px=(w // factor, h // factor),
            principal_point_px=_downsampled_principal_point(self.principal_point_px, factor),
        )

    def to_dict(self) -> dict:
        return {
            "projection": "orthographic",
            "pixel_spacing_mm": list(self.pixel_spacing_mm),
            "image_size_px": list(self.image_size_px),
            "principal_point_px": list(self.principal_point_px),
            "world_from_detector": self.world_from_detector.tolist(),
        }


Fluoroscope = PerspectiveFluoroscope | OrthographicFluoroscope


def pixel_jacobian(fluoroscope, points_world) -> np.ndarray:
    """Derivatives of the pixel coordinates of world points, ``d(u, v) / d(x, y, z)``, px/mm.

    Parameters
    ----------
    fluoroscope : PerspectiveFluoroscope or OrthographicFluoroscope
    points_world : (N, 3) array_like
        In front of the source.

    Returns
    -------
    (N, 2, 3) float64
        With ``h = P [X; 1]`` and ``(u, v) = h[:2] / h[2]``:
        ``(P[:2, :3] - (u, v)^T P[2, :3]) / h[2]`` (for an orthographic view
        ``P[2, :3] = 0`` and the rows are constant).
    """
    P = fluoroscope.projection_matrix
    h = _points(points_world) @ P[:, :3].T + P[:, 3]
    uv = h[:, :2] / h[:, 2:3]
    return (P[None, :2, :3] - uv[:, :, None] * P[None, 2:3, :3]) / h[:, 2, None, None]


def pixels_per_mm(fluoroscope, point_world) -> float:
    """The image's scale at a world point: pixels per mm moved across the beam there (the mean of the two).

    >>> f = OrthographicFluoroscope(pixel_spacing_mm=0.5, image_size_px=(64, 64))
    >>> pixels_per_mm(f, [0.0, 0.0, 0.0])
    2.0
    """
    jacobian = pixel_jacobian(fluoroscope, np.asarray(point_world, dtype=float)[None])[0]
    return float(np.mean(np.linalg.svd(jacobian, compute_uv=False)))


def pixel_sid_derivative(fluoroscope, uv) -> np.ndarray:
    """``d(u, v) / d(SID)`` of image points whose world points stay fixed, px/mm: (N, 2).

    The focal lengths are ``SID / spacing``; the principal point and skew
    stay: ``du = (u - cx - skew (v - cy) / fy) / SID``, ``dv = (v - cy) / SID``.
    """
    if fluoroscope.projection != "perspective":
        raise ValueError("an orthographic fluoroscope has no source-to-image distance")
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    cx, cy = fluoroscope.principal_point_px
    dv = uv[:, 1] - cy
    du = uv[:, 0] - cx - fluoroscope.skew_px * dv / fluoroscope.focal_length_px[1]
    return np.column_stack([du, dv]) / fluoroscope.source_to_image_mm


def world_from_source_looking_at(source_mm, target_mm, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Pose of a source (or detector) frame at `source_mm` whose central ray passes `target_mm`.

    Image rows run against `up` (the world's up appears at the top of the image).
    """
    source = np.asarray(source_mm, dtype=float)
    z = np.asarray(target_mm, dtype=float) - source
    if np.linalg.norm(z) == 0:
        raise GeometryError("source and target coincide")
    z /= np.linalg.norm(z)
    up = np.asarray(up, dtype=float)
    y = -(up - (up @ z) * z)
    if np.linalg.norm(y) < 1e-9:
        raise GeometryError("the up direction is parallel to the central ray; choose another up")
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    return rigid(np.column_stack([x, y, z]), source)


def single_plane(
    source_to_image_mm=1000.0,
    source_to_isocentre_mm=700.0,
    pixel_spacing_mm=0.5,
    image_size_px=(1024, 1024),
    isocentre_mm=(0.0, 0.0, 0.0),
    name: str = "A",
) -> dict[str, PerspectiveFluoroscope]:
    """One perspective view looking along world +Y at the isocentre (image: X right, Z up).

    The defaults see 358 mm at the isocentre: a whole humerus fits.
    """
    return biplane(source_to_image_mm, source_to_isocentre_mm, pixel_spacing_mm, image_size_px,
                   isocentre_mm=isocentre_mm, names=(name,))


def biplane(
    source_to_image_mm=1000.0,
    source_to_isocentre_mm=700.0,
    pixel_spacing_mm=0.5,
    image_size_px=(1024, 1024),
    inter_beam_angle_deg=90.0,
    isocentre_mm=(0.0, 0.0, 0.0),
    names=("A", "B"),
) -> dict[str, PerspectiveFluoroscope]:
    """Perspective views whose central rays cross at the isocentre.

    View ``names[0]`` looks along world +Y; each further view is turned by
    `inter_beam_angle_deg` more about world Z (the vertical), so with 90 deg the
    second looks along -X, as the thesis's XZ and YZ projections.  Every
    image shows world +Z up.  The defaults (SID 1000 mm, isocentre at 700 mm,
    1024 px of 0.5 mm) see 358 mm at the isocentre.

    Raises
    ------
    InputError
        If the isocentre is not between source and detector, or two views
        would look along one line (their angle a multiple of 180 deg).

    Examples
    --------
    >>> views = biplane(inter_beam_angle_deg=60.0)
    >>> a, b = (f.world_from_source[:3, 2] for f in views.values())
    >>> round(float(np.degrees(np.arccos(a @ b))), 6)
    60.0
    """
    if not 0 < source_to_isocentre_mm < source_to_image_mm:
        raise InputError(f"source_to_isocentre_mm ({source_to_isocentre_mm:g}) must lie between 0 and "
                         f"source_to_image_mm ({source_to_image_mm:g}): the isocentre is between source and detector")
    for i in range(1, len(names)):
        if math.isclose(math.remainder(i * inter_beam_angle_deg, 180.0), 0.0, abs_tol=1e-9):
            raise InputError(f"inter_beam_angle_deg {inter_beam_angle_deg:g}: views {names[0]!r} and {names[i]!r} "
                             f"would look along one line ({i} x {inter_beam_angle_deg:g} deg is a multiple of 180)")
    iso = np.asarray(isocentre_mm, dtype=float)
    views = {}
    for i, name in enumerate(names):
        a = np.radians(inter_beam_angle_deg * i)
        beam = np.array([-np.sin(a), np.cos(a), 0.0])
        views[name] = PerspectiveFluoroscope(
            source_to_image_mm, pixel_spacing_mm, image_size_px,
            world_from_source=world_from_source_looking_at(iso - source_to_isocentre_mm * beam, iso),
        )
    return views


def orthographic_views(
    planes=("XZ", "YZ"), pixel_spacing_mm=0.5, image_size_px=(512, 512), centre_mm=(0.0, 0.0, 0.0),
    distance_mm=1000.0,
) -> dict[str, OrthographicFluoroscope]:
    """The thesis's orthographic projections onto world planes.

    ``"XZ"`` projects along +Y (image: X right, Z up); ``"YZ"`` along -X (image:
    Y right, Z up); ``"XY"`` along -Z (image: X right, Y up).  The detector
    frame's origin sits `distance_mm` before `centre_mm`, which maps to the
    image centre.
    """
    directions = {"XZ": ((0, 1, 0), (0, 0, 1)), "YZ": ((-1, 0, 0), (0, 0, 1)), "XY": ((0, 0, -1), (0, 1, 0))}
    centre = np.asarray(centre_mm, dtype=float)
    views = {}
    for plane in planes:
        if plane not in directions:
            raise ValueError(f"unknown plane {plane!r}: use one of {sorted(directions)}")
        d, up = (np.asarray(a, dtype=float) for a in directions[plane])
        views[plane] = OrthographicFluoroscope(
            pixel_spacing_mm, image_size_px,
            world_from_detector=world_from_source_looking_at(centre - distance_mm * d, centre, up),
        )
    return views


#: What to do about a missing key of a fluoroscope's dictionary, where more than its name helps.
_MISSING_HINTS = {
    "world_from_source": "the 4x4 pose of the X-ray source frame in the world (rigid, mm; +z along the central "
                         "ray): write a rig with `drrreg rig`, calibrate one with `drrreg calibrate`, or compute it "
                         "with drrreg.fluoroscope.world_from_source_looking_at",
    "world_from_detector": "the 4x4 pose of the detector frame in the world (rigid, mm; +z along the projection "
                           "direction), e.g. from drrreg.fluoroscope.world_from_source_looking_at",
}


#: Least angle (deg) between two views' beams through the bone: closer ones see it as one view does.
MIN_BEAM_ANGLE_DEG = 1.0


def close_views(fluoroscopes: dict, point_mm, least_deg: float = MIN_BEAM_ANGLE_DEG) -> list[tuple[str, str, float]]:
    """Pairs of views whose beams through `point_mm` lie within `least_deg` of one line: ``(a, b, angle_deg)``.

    Such views see a bone there as one view does: its position along the
    beams (its depth) is unseen.  Opposed views (180 deg apart) count as on
    one line.

    Examples
    --------
    >>> [(a, b, round(angle, 6)) for a, b, angle in close_views(biplane(inter_beam_angle_deg=0.0001), (0, 0, 0))]
    [('A', 'B', 0.0001)]
    >>> close_views(biplane(inter_beam_angle_deg=90.0), (0, 0, 0))
    []
    """
    point = np.asarray(point_mm, dtype=float)
    beams = {}
    for name, fluoroscope in fluoroscopes.items():
        ray = (fluoroscope.direction if isinstance(fluoroscope, OrthographicFluoroscope)
               else point - fluoroscope.source_position_mm)
        if np.linalg.norm(ray) > 0:  # a point at a source is refused where it is projected
            beams[name] = ray / np.linalg.norm(ray)
    names = list(beams)
    close = []
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            # atan2, not arccos: exact for beams a ten-thousandth of a degree apart
            angle = math.degrees(math.atan2(np.linalg.norm(np.cross(beams[a], beams[b])), abs(beams[a] @ beams[b])))
            if angle < least_deg:
                close.append((a, b, angle))
    return close


def _get(d: dict, key: str, where: str):
    if key not in d:
        hint = f" ({_MISSING_HINTS[key]})" if key in _MISSING_HINTS else ""
        raise ValueError(f"{where}: missing key {key!r}{hint}")
    return d[key]


#: Keys of a fluoroscope's dictionary that hold numbers (checked finite, and named in errors).
_NUMERIC_KEYS = ("source_to_image_mm", "pixel_spacing_mm", "image_size_px", "principal_point_px", "skew_px",
                 "world_from_source", "world_from_detector", "projection_matrix")


def _check_numbers(d: dict, where: str) -> None:
    for key in _NUMERIC_KEYS:
        if key not in d:
            continue
        try:
            values = np.asarray(d[key], dtype=float)
        except (TypeError, ValueError, OverflowError):
            raise ValueError(f"{where}.{key}: must be a number or a list of numbers, got {d[key]!r:.80}") from None
        if not np.all(np.isfinite(values)):
            raise ValueError(f"{where}.{key}: must be finite (no NaN, infinity or number beyond float range)")


#: Keys of each form of `fluoroscope_from_dict`.
_DICT_KEYS = {
    "perspective": {"projection", "source_to_image_mm", "pixel_spacing_mm", "image_size_px", "principal_point_px",
                    "world_from_source", "skew_px"},
    "projection_matrix": {"projection_matrix", "image_size_px", "pixel_spacing_mm"},
    "orthographic": {"projection", "pixel_spacing_mm", "image_size_px", "world_from_detector", "principal_point_px"},
}


def fluoroscope_from_dict(d: dict, where: str = "fluoroscope") -> Fluoroscope:
    """Build a fluoroscope from its scene-file dictionary.

    Three forms are accepted::

        {"projection": "perspective", "source_to_image_mm": 1000, "pixel_spacing_mm": [0.3, 0.3],
         "image_size_px": [w, h], "principal_point_px": [cx, cy], "world_from_source": 4x4}
        {"projection_matrix": 3x4, "image_size_px": [w, h], "pixel_spacing_mm": 0.3}
        {"projection": "orthographic", "pixel_spacing_mm": [...], "image_size_px": [...],
         "world_from_detector": 4x4}

    The pose (``world_from_source``, ``world_from_detector``) is required: a
    file that leaves it out would otherwise put the source at the world
    origin unnoticed.  Unknown keys are refused (a misspelt optional key would
    leave its default in silence).  Errors name `where` and the offending key.
    """
    if not isinstance(d, dict):
        raise ValueError(f"{where}: must be an object, got {type(d).__name__}")
    _check_numbers(d, where)
    kind = "projection_matrix" if "projection_matrix" in d else d.get("projection", "perspective")
    if isinstance(kind, str) and kind in _DICT_KEYS:
        check_keys(d, _DICT_KEYS[kind], where)
    try:
        if kind == "projection_matrix":
            spacing = d.get("pixel_spacing_mm", 1.0)
            spacing = spacing[0] if isinstance(spacing, (list, tuple)) else spacing
            return PerspectiveFluoroscope.from_projection_matrix(
                _get(d, "projection_matrix", where), _get(d, "image_size_px", where), spacing)
        if kind == "perspective":
            return PerspectiveFluoroscope(
                _get(d, "source_to_image_mm", where), _get(d, "pixel_spacing_mm", where),
                _get(d, "image_size_px", where), d.get("principal_point_px"),
                _get(d, "world_from_source", where), d.get("skew_px", 0.0))
        if kind == "orthographic":
            return OrthographicFluoroscope(
                _get(d, "pixel_spacing_mm", where), _get(d, "image_size_px", where),
                _get(d, "world_from_detector", where), d.get("principal_point_px"))
    except (TypeError, ValueError, OverflowError) as exc:
        msg = str(exc)
        raise ValueError(msg if msg.startswith(where) else f"{where}: {msg}") from None
    raise ValueError(f"{where}: unknown projection {kind!r}: use 'perspective' or 'orthographic'")

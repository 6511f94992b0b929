"""The objective of one pyramid level, over the search coordinates around the initial pose."""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np
from scipy.spatial.transform import Rotation

from .. import objectives as obj
from ..contour import contour_model, projected_contour, silhouette_outline
from ..errors import GeometryError
from ..fluoroscope import pixel_jacobian, pixel_sid_derivative
from ..model import BoneModel
from ..pose import rigid, transform_points
from ..render.drr import DRRRenderer

__all__ = ["Problem", "pose_from_x", "x_from_pose", "points_jacobian"]


def _shifted(mask: np.ndarray, du: int, dv: int) -> np.ndarray:
    """`mask` moved by whole pixels (du columns right, dv rows down), False where it enters."""
    out = np.zeros_like(mask)
    h, w = mask.shape
    if abs(du) < w and abs(dv) < h:
        out[max(dv, 0):h + min(dv, 0), max(du, 0):w + min(du, 0)] = mask[max(-dv, 0):h - max(dv, 0),
                                                                           max(-du, 0):w - max(du, 0)]
    return out


def pose_from_x(x, initial_world_from_mesh, pivot_mm) -> np.ndarray:
    """``world_from_mesh`` of search coordinates ``x = (rotvec deg, translation mm)``."""
    x = np.asarray(x, dtype=float)
    T0 = np.asarray(initial_world_from_mesh, dtype=float)
    c = np.asarray(pivot_mm, dtype=float)
    R = Rotation.from_rotvec(np.radians(x[:3])).as_matrix() @ T0[:3, :3]
    pivot_world = transform_points(T0, c) + x[3:6]
    return rigid(R, pivot_world - R @ c)


def x_from_pose(world_from_mesh, initial_world_from_mesh, pivot_mm) -> np.ndarray:
    """The search coordinates (rotvec deg, translation mm; 6 values) of a pose: `pose_from_x` inverted."""
    T, T0 = np.asarray(world_from_mesh, dtype=float), np.asarray(initial_world_from_mesh, dtype=float)
    rotation = Rotation.from_matrix(T[:3, :3] @ T0[:3, :3].T).as_rotvec(degrees=True)
    return np.r_[rotation, transform_points(T, pivot_mm) - transform_points(T0, pivot_mm)]


def _left_jacobian(rotvec_rad) -> np.ndarray:
    """``J`` with ``exp([r + dr]) = exp([J dr]) exp([r])`` to first order (SO(3)'s left Jacobian)."""
    r = np.asarray(rotvec_rad, dtype=float)
    theta = float(np.linalg.norm(r))
    K = np.cross(r, -np.eye(3))  # [r]x
    if theta < 1e-6:
        return np.eye(3) + 0.5 * K
    return (np.eye(3) + (1 - math.cos(theta)) / theta ** 2 * K
            + (theta - math.sin(theta)) / theta ** 3 * (K @ K))


def points_jacobian(x, points_world, initial_world_from_mesh, pivot_mm) -> np.ndarray:
    """``dX / dx`` of world points X that move with the bone, at search point x: (N, 3, 6).

    Columns are per degree of rotation vector and per mm of translation (see `pose_from_x`).
    """
    x = np.asarray(x, dtype=float)
    T0 = np.asarray(initial_world_from_mesh, dtype=float)
    pivot_world = transform_points(T0, pivot_mm) + x[3:6]
    arm = np.asarray(points_world, dtype=float) - pivot_world
    # a rotation omega moves X by omega x arm; omega = J dr (rad)
    columns = np.radians(_left_jacobian(np.radians(x[:3]))).T  # row k: omega per degree of r_k
    rotation = np.cross(columns[None, :, :], arm[:, None, :]).transpose(0, 2, 1)
    return np.concatenate([rotation, np.broadcast_to(np.eye(3), rotation.shape)], axis=2)


class Problem:
    """The objective of one pyramid level: x -> render -> weighted objectives.

    Parameters
    ----------
    renderer : drrreg.render.Renderer
    model : drrreg.model.BoneModel or trimesh.Trimesh
        The bone moved by x: its mesh gives silhouettes and contours, its
        `drrreg.model.BoneModel.drr` the ``path_length`` render.
    fluoroscopes : dict[str, fluoroscope]
    targets : dict[str, ViewTarget]
    weights : dict[str, float]
        Objective name -> weight.
    initial_world_from_mesh, pivot_mm
        Define the search coordinates (see `pose_from_x`).
    options : dict, optional
        Keyword arguments per objective.
    antialias : bool
        "coverage" renders multisampled instead of as binary silhouettes.
    sid_views : sequence of str
        Views whose SID offsets (mm) follow the pose in x: ``x[6 + i]`` for ``sid_views[i]``.
    fixed : sequence of (BoneModel, (4, 4) world_from_mesh)
        Other bones drawn into the ``path_length`` render (the DRR) at fixed poses.
    follow_roi : sequence of str
        Views whose ROI moves with the bone: shifted by the whole pixels its
        pivot's projection moved from `roi_world_from_mesh` (otherwise fixed).
    roi_world_from_mesh : (4, 4) array_like, optional
        The pose whose projection the following ROIs were made at (default:
        `initial_world_from_mesh`).
    """

    def __init__(self, renderer, model, fluoroscopes, targets, weights, initial_world_from_mesh, pivot_mm,
                 options=None, antialias=False, sid_views=(), fixed=(), follow_roi=(), roi_world_from_mesh=None):
        model = model if isinstance(model, BoneModel) else BoneModel(mesh=model)
        self.renderer, self.model, self.fluoroscopes, self.targets = renderer, model, fluoroscopes, targets
        self.weights, self.options = weights, options or {}
        self.initial, self.pivot = initial_world_from_mesh, pivot_mm
        self.fixed = list(fixed)
        self.kinds = sorted({obj.OBJECTIVES[name].render_kind for name, w in weights.items() if w})
        self._coverage_kind = "coverage" if antialias else "silhouette"
        self._contour = contour_model(model.mesh) if {"contour", "outline"} & set(self.kinds) else None
        self._drr = DRRRenderer(renderer) if "path_length" in self.kinds else None
        self.follow_roi = tuple(v for v in follow_roi if targets[v].roi is not None)
        roi_pose = initial_world_from_mesh if roi_world_from_mesh is None else roi_world_from_mesh
        self._pivot_px = {v: self._pivot_projection(roi_pose, fluoroscopes[v]) for v in self.follow_roi}
        self._followed = {}
        sizes = {f.image_size_px for f in fluoroscopes.values()}
        # Views of one size render in one call (tiles of one framebuffer).
        self._groups = [list(fluoroscopes)] if len(sizes) == 1 else [[n] for n in fluoroscopes]
        self.sid_views = tuple(sid_views)
        self.evaluations = 0
        #: Seconds spent rendering (GL and read-back) and comparing (preparation, ROIs, objectives), for profiles.
        self.render_seconds = self.objective_seconds = 0.0

    def views(self, x) -> dict:
        """The fluoroscopes at search point x (their SIDs moved by ``x[6:]``)."""
        if not self.sid_views:
            return self.fluoroscopes
        views = dict(self.fluoroscopes)
        for name, offset in zip(self.sid_views, np.asarray(x, dtype=float)[6:]):
            f = views[name]
            views[name] = replace(f, source_to_image_mm=f.source_to_image_mm + offset)
        return views

    def renders(self, world_from_mesh, fluoroscopes=None) -> dict:
        fluoroscopes = fluoroscopes or self.fluoroscopes
        out = {name: {} for name in fluoroscopes}
        for kind in self.kinds:
            if kind in ("contour", "outline"):
                for name, fluoro in fluoroscopes.items():
                    if "contour" not in out[name]:
                        out[name]["contour"] = projected_contour(self._contour, fluoro, world_from_mesh)
                    if kind == "outline":
                        out[name]["outline"] = silhouette_outline(out[name]["contour"])
                continue
            for group in self._groups:
                views = [fluoroscopes[n] for n in group]
                if kind == "path_length":
                    images = self._drr.render(views, [self.model] + [m for m, _ in self.fixed],
                                              [world_from_mesh] + [pose for _, pose in self.fixed])
                else:
                    render_kind = self._coverage_kind if kind == "coverage" else kind
                    images = self.renderer.render(views, self.model.mesh, world_from_mesh, render_kind)
                for name, image in zip(group, images):
                    out[name][kind] = image
        return out

    def sample_count(self) -> float:
        """How many independent residual-like terms the objective compares (for `drrreg.uncertainty`).

        Outline objectives: the target outline points every 2 px; intensity
        objectives: the ROI's pixels over 4 (image noise and the pyramid's
        block means are correlated over about 2 x 2 px).
        """
        count = 0.0
        for target in self.targets.values():
            if "path_length" in self.kinds:
                count += (target.roi.sum() if target.roi is not None else np.prod(target.image_size_px)) / 4.0
            else:
                count += len(obj.contour_points(target))
        return float(count)

    @property
    def least_squares(self) -> bool:
        """Whether the objective is a sum of squares with residuals (`residuals`): contour distances only."""
        return {n for n, w in self.weights.items() if w} == {"contour_distance"}

    def residuals(self, x) -> tuple[np.ndarray, np.ndarray]:
        """Residuals f with ``sum(f^2)`` the objective at x, and their Jacobian ``df/dx``.

        For `least_squares` objectives (`drrreg.objectives.contour_residuals`),
        analytically: the contour edges' ends move with the pose by
        `points_jacobian`, projected by `drrreg.fluoroscope.pixel_jacobian`,
        and with the SID by `drrreg.fluoroscope.pixel_sid_derivative`.  An
        empty contour gives constant residuals of the penalty and a zero Jacobian.
        """
        if not self.least_squares:
            raise ValueError(f"residuals need contour_distance as the only objective, got {self.weights}")
        self.evaluations += 1
        weight = float(self.weights["contour_distance"])
        kwargs = self.options.get("contour_distance", {})
        pose = pose_from_x(x, self.initial, self.pivot)
        views = self.views(x)
        fs, jacobians = [], []
        for name, fluoro in views.items():
            target = self.targets[name]
            segments, ends = projected_contour(self._contour, fluoro, pose, world_points=True)
            if len(segments) == 0:
                count = len(obj.contour_points(target))
                penalty = obj.contour_distance(target, segments, **kwargs)
                fs.append(np.full(count, math.sqrt(weight * penalty / max(count, 1))))
                jacobians.append(np.zeros((count, len(x))))
                continue
            f, index, t, df_dc = obj.contour_residuals(target, segments, **kwargs)
            moves = np.einsum("nij,njk->nik", pixel_jacobian(fluoro, ends.reshape(-1, 3)),
                              points_jacobian(x, ends.reshape(-1, 3), self.initial, self.pivot))
            columns = [moves]
            if name in self.sid_views:
                columns.append(pixel_sid_derivative(fluoro, segments.reshape(-1, 2))[:, :, None])
            moves = np.concatenate(columns, axis=2).reshape(len(segments), 2, 2, -1)
            dc = (1 - t)[:, None, None] * moves[index, 0] + t[:, None, None] * moves[index, 1]
            jac = np.zeros((len(f), len(x)))
            jac[:, :6] = np.einsum("ni,nik->nk", df_dc, dc[:, :, :6])
            if name in self.sid_views:
                jac[:, 6 + self.sid_views.index(name)] = np.einsum("ni,ni->n", df_dc, dc[:, :, 6])
            fs.append(math.sqrt(weight) * f)
            jacobians.append(math.sqrt(weight) * jac)
        return np.concatenate(fs), np.concatenate(jacobians)

    def _pivot_projection(self, world_from_mesh, fluoroscope) -> np.ndarray:
        T = np.asarray(world_from_mesh, dtype=float)
        return fluoroscope.project(transform_points(T, self.pivot)[None])[0]

    def targets_at(self, world_from_mesh, fluoroscopes=None) -> dict:
        """The targets, their ROIs moved with the bone in the `follow_roi` views."""
        if not self.follow_roi:
            return self.targets
        fluoroscopes = fluoroscopes or self.fluoroscopes
        targets = dict(self.targets)
        for view in self.follow_roi:
            moved = self._pivot_projection(world_from_mesh, fluoroscopes[view]) - self._pivot_px[view]
            du, dv = (int(round(d)) for d in np.nan_to_num(moved))
            key = (view, du, dv)
            if key not in self._followed:
                if len(self._followed) > 256:  # a search visits a few dozen shifts; keep memory bounded
                    self._followed.clear()
                base = self.targets[view]
                roi = _shifted(base.roi, du, dv)
                # a region pushed out of the image keeps the last one: the objective's own penalty takes over
                self._followed[key] = base.with_roi(roi) if (du, dv) != (0, 0) and roi.any() else base
            targets[view] = self._followed[key]
        return targets

    def terms(self, world_from_mesh, fluoroscopes=None) -> tuple[float, dict]:
        began = time.perf_counter()
        renders = self.renders(world_from_mesh, fluoroscopes)
        rendered = time.perf_counter()
        out = obj.evaluate(self.weights, self.targets_at(world_from_mesh, fluoroscopes), renders, self.options)
        self.render_seconds += rendered - began
        self.objective_seconds += time.perf_counter() - rendered
        return out

    def __call__(self, x) -> float:
        self.evaluations += 1
        try:
            return self.terms(pose_from_x(x, self.initial, self.pivot), self.views(x))[0]
        except GeometryError:  # a pose the bounds allow but the geometry does not (bone behind a source)
            return math.inf

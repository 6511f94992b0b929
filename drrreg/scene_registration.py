"""Registration of the bones of a loaded scene file: its targets, every bone in turn, passes."""

from __future__ import annotations

import numpy as np

from . import objectives as obj
from .errors import InputError
from .io.images import read_view_targets
from .registration import RegistrationResult, register, score_pose, settings_from_options
from .registration.rois import projection_roi
from .targets import RoiSpec, make_target

__all__ = ["targets_from_scene", "register_bones", "register_scene", "score_bones", "DEFAULT_ROI_MARGIN_MM"]


def targets_from_scene(scene, polarity: str = "dark", renderer=None, bone=None, world_from_mesh=None) -> dict:
    """`ViewTarget` per view of a loaded scene, from its image, mask or contour files.

    A view whose ROI is a `drrreg.io.scene.RoiSpec` (the bone's projection,
    dilated) gets it from `projection_roi` of `bone` (default: the scene's
    first bone to register) at `world_from_mesh` (default: its initial pose),
    drawn with `renderer`; so does an image target without any ROI, with a
    margin of `DEFAULT_ROI_MARGIN_MM`.

    Raises
    ------
    ValueError
        A view without target data, an unreadable file, or one whose size is
        not the fluoroscope's image size (the message names view and file).
    """
    bone = bone or scene.primary
    pose = bone.initial_world_from_mesh if world_from_mesh is None else world_from_mesh
    targets = {}
    for name, view in scene.views.items():
        try:
            data = read_view_targets(view)
            if "image" in data:
                data["polarity"] = polarity
                spec = view.roi if isinstance(view.roi, RoiSpec) else (
                    RoiSpec(margin_mm=DEFAULT_ROI_MARGIN_MM) if view.roi is None else None)
                if spec is not None:
                    if renderer is None:
                        raise InputError("a ROI from the bone's projection needs a renderer")
                    data["roi"] = projection_roi(renderer, bone.model, view.fluoroscope, pose, spec.margin_px,
                                                 spec.margin_mm, bone.pivot_mm)
            targets[name] = make_target(view.fluoroscope.image_size_px, **data)
        except (OSError, ValueError) as exc:
            raise InputError(f"{scene.path}: view {name!r}: {exc}") from None
    return targets


#: mm at the bone around its projection that an image target's default ROI keeps.
DEFAULT_ROI_MARGIN_MM = 10.0


def register_bones(scene, renderer=None, progress=None, **overrides) -> dict:
    """Register every bone of a loaded scene that has ``register``, one after another; ``{name: RegistrationResult}``.

    Each bone is registered with the others drawn into the DRR at their
    latest poses (initial, or registered earlier in the round); the scene's
    ``passes`` repeats the round.  Keyword overrides replace settings of the
    scene file (e.g. ``seed=3``).
    """
    settings = settings_from_options(scene.registration_options, str(scene.path), **overrides)
    needs_image = any(obj.OBJECTIVES[n].needs == "image" for n in {**settings.objective, **settings.refine_objective})
    own_renderer = renderer is None
    if own_renderer:
        from .render import Renderer

        renderer = Renderer()
    try:
        poses = {b.name: b.initial_world_from_mesh for b in scene.bones}
        results = {}
        for _ in range(scene.passes):
            for bone in (b for b in scene.bones if b.register):
                targets = targets_from_scene(scene, scene.settings.get("polarity", "dark"), renderer, bone,
                                             poses[bone.name])
                for name, target in targets.items():
                    if target.has_silhouette is False and not needs_image:
                        raise InputError(f"{scene.path}: view {name!r} has a grey image only; outline objectives "
                                         "need a mask or contour, or use the intensity objectives ('ncc', "
                                         "'gradient_correlation', 'local_ncc', 'mutual_information')")
                fixed = [(b.model, poses[b.name]) for b in scene.bones if b is not bone]
                result = register(bone.model, scene.fluoroscopes, targets, poses[bone.name], bone.pivot_mm,
                                  settings, renderer, progress, fixed=fixed, follow_roi=_following(scene))
                poses[bone.name] = result.world_from_mesh
                results[bone.name] = result
        return results
    finally:
        if own_renderer:
            renderer.close()


def register_scene(scene, renderer=None, progress=None, **overrides) -> RegistrationResult:
    """`register` with everything a loaded scene (`drrreg.io.scene.load_scene`) gives: its one bone to register.

    Keyword overrides replace settings of the scene file (e.g. ``seed=3``).
    Scenes that register several bones use `register_bones`.
    """
    registered = [b.name for b in scene.bones if b.register]
    if len(registered) > 1:
        raise InputError(f"{scene.path}: the scene registers {len(registered)} bones ({', '.join(registered)}): "
                         "use register_bones")
    return register_bones(scene, renderer, progress, **overrides)[registered[0]]


def _following(scene) -> dict:
    """The views whose ROI follows the bone: view name -> its `RoiSpec`."""
    return {n: v.roi for n, v in scene.views.items() if isinstance(v.roi, RoiSpec) and v.roi.follow}


def score_bones(scene, poses: dict | None = None, renderer=None, **overrides) -> dict:
    """Score poses of a loaded scene's registered bones without moving them (`drrreg.registration.score_pose`).

    Parameters
    ----------
    scene : drrreg.io.scene.Scene
    poses : dict[str, (4, 4) array_like], optional
        Bone name -> ``world_from_mesh`` to score (default: the scene's
        initial poses); the other bones are drawn into the DRR at theirs.
    renderer : drrreg.render.Renderer, optional
    **overrides
        Settings of the scene file replaced (e.g. ``finest_size_px=440``).

    Returns
    -------
    dict[str, dict]
        Bone name -> `score_pose`'s dict, with ``world_from_mesh``.
    """
    settings = settings_from_options(scene.registration_options, str(scene.path), **overrides)
    poses = {b.name: b.initial_world_from_mesh for b in scene.bones} | dict(poses or {})
    unknown = sorted(set(poses) - {b.name for b in scene.bones})
    if unknown:
        raise InputError(f"{scene.path}: no bone named {', '.join(map(repr, unknown))} to score; the scene's bones "
                         f"are {', '.join(b.name for b in scene.bones)}")
    own_renderer = renderer is None
    if own_renderer:
        from .render import Renderer

        renderer = Renderer()
    try:
        scores = {}
        for bone in (b for b in scene.bones if b.register):
            targets = targets_from_scene(scene, scene.settings.get("polarity", "dark"), renderer, bone,
                                         poses[bone.name])
            fixed = [(b.model, poses[b.name]) for b in scene.bones if b is not bone]
            scores[bone.name] = {"world_from_mesh": np.asarray(poses[bone.name], dtype=float).tolist(),
                                 **score_pose(bone.model, scene.fluoroscopes, targets, poses[bone.name],
                                              bone.pivot_mm, settings, renderer, fixed, _following(scene))}
        return scores
    finally:
        if own_renderer:
            renderer.close()

"""2D/3D registration: the pose of a bone model whose renders match the target views.

The search runs in a well-conditioned parametrisation around the initial pose
``T0``: ``x = (r, t)`` with ``r`` a rotation vector (deg) applied in the world
frame about the pivot, and ``t`` the pivot's displacement (mm)::

    R(x) = exp([r]) R0,    pivot(x) = T0 pivot + t

so ``x = 0`` is the initial pose and the box ``|r_i| <= rotation range``,
``|t_i| <= translation range`` has no gimbal lock anywhere.  Results are
reported in any convention of `drrreg.pose`.

Stages (`stages`): a global nlopt search (GN_CRS2_LM by default) on a coarse
level of the image pyramid (small renders, light mesh), then local refinement
on each finer level down to full resolution.  The refinement's objective
defaults to ``contour_distance`` (the mesh's exact projected contour, smooth at
sub-pixel scale) when the search objective is outline-based, refined by
Gauss-Newton least squares on its residuals with their analytic Jacobian
(`Problem.residuals`); other objectives by LN_BOBYQA.  When the final
objective is above ``restart_threshold`` the global stage restarts with the
next seed, up to ``restarts`` times, and the best result is kept; with
``restart_threshold="agree"`` it restarts until two searches agree on the pose.

Modules: `settings` (how to search), `problem` (the objective of one level),
`stages` (the pyramid), `strategies` (`register`: two-stage fit, shell
estimation), `polish` (covariance and polish at the optimum), `quality` (fit
flags and warnings), `rois` (regions from the bone's projection), `scoring` (a given pose's score),
`result`.
"""

from .polish import beam_directions
from .problem import Problem, points_jacobian, pose_from_x
from .quality import fit_quality
from .result import RegistrationResult
from .rois import projection_roi
from .scoring import score_pose
from .settings import RegistrationSettings, settings_from_options
from .stages import pyramid_levels
from .strategies import SHELL_THICKNESSES_MM, register

__all__ = ["RegistrationSettings", "RegistrationResult", "Problem", "register", "SHELL_THICKNESSES_MM",
           "pose_from_x", "points_jacobian", "projection_roi", "beam_directions", "fit_quality",
           "pyramid_levels", "settings_from_options", "score_pose"]

"""Shape estimation (paper Sect. III-B): fit one body shape and K poses to K depth frames.

Layers, reusable by the tracker: :mod:`.correspondences` (visibility, both-way closest
points), :mod:`.energy` (d_tau residuals, analytic Jacobians, normal equations),
:mod:`.solver` (Levenberg-Marquardt over [shape, poses], pose-only Gauss-Newton),
:mod:`.config` (:class:`FitConfig`, the ICP levels), :mod:`.clouds` (the per-frame target
clouds), :mod:`.icp` (the multiscale ICP loop), :mod:`.shape_fit` (initialisation, result,
:func:`fit_shape`), :mod:`.report`.
"""

from .correspondences import (CloudIndex, DepthRange, Pairs, VisibleSurface, find_pairs, observed_vertices,
                              vertex_face_table, visible_surface, visible_vertices)
from .energy import (TAU, Residuals, RowLayout, frame_energy, jacobian_rows, normal_equations, residuals,
                     row_layout)
from .shape_fit import DEFAULT_LEVELS, FitConfig, FitResult, FrameCloud, Level, fit_pose, fit_shape, frame_cloud
from .solver import BodyState, LMTrace, SolverSettings, lm_solve, pose_gauss_newton, total_energy

__all__ = [
    "CloudIndex", "DepthRange", "Pairs", "VisibleSurface", "find_pairs", "observed_vertices", "vertex_face_table",
    "visible_surface", "visible_vertices",
    "TAU", "Residuals", "RowLayout", "frame_energy", "jacobian_rows", "normal_equations", "residuals", "row_layout",
    "DEFAULT_LEVELS", "FitConfig", "FitResult", "FrameCloud", "Level", "fit_pose", "fit_shape", "frame_cloud",
    "BodyState", "LMTrace", "SolverSettings", "lm_solve", "pose_gauss_newton", "total_energy",
]

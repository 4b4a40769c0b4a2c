"""Evaluation (paper Sect. III-C and IV-B): joint, surface and shape errors, calibration, plots.

- :func:`joint_tracking_error`: 20 semantic joints, per-joint local offset normalisation.
- :func:`surface_tracking_error`: exact point-to-triangle distance maps, 97% quantiles.
- :func:`shape_v2v_error`: vertex-to-vertex distance after pose compensation, heads excluded.
- :func:`temporal_calibration`, :func:`rigid_transform`, :func:`calibrate`: aligning two
  recording systems in time (speed cross-correlation) and space (Kabsch).
- :mod:`torchtrack.evaluate.plots`: figures like the paper's Figs. 3, 6 and 7
  (imported on demand; it needs matplotlib).
"""

from .calibration import (Calibration, RigidTransform, TemporalCalibration, calibrate, rigid_transform,
                          shift_trajectory, speeds, temporal_calibration)
from .closest_point import (ClosestPoints, closest_point_on_triangle, closest_points_brute_force,
                            closest_points_on_mesh)
from .joint_error import JointError, joint_tracking_error, local_displacements
from .shape_error import PoseFit, ShapeError, compensate_pose, head_vertex_mask, model_head_mask, shape_v2v_error
from .surface_error import (DEFAULT_QUANTILE, SurfaceError, SurfaceFrameError, distance_map,
                            surface_error_frame, surface_tracking_error)

__all__ = [
    "Calibration", "RigidTransform", "TemporalCalibration", "calibrate", "rigid_transform",
    "shift_trajectory", "speeds", "temporal_calibration",
    "ClosestPoints", "closest_point_on_triangle", "closest_points_brute_force", "closest_points_on_mesh",
    "JointError", "joint_tracking_error", "local_displacements",
    "PoseFit", "ShapeError", "compensate_pose", "head_vertex_mask", "model_head_mask", "shape_v2v_error",
    "DEFAULT_QUANTILE", "SurfaceError", "SurfaceFrameError", "distance_map", "surface_error_frame",
    "surface_tracking_error",
]

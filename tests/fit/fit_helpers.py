"""Helpers shared by the shape-fitting tests (imported by name; no package)."""

import torch

from torchtrack.body import poses
from torchtrack.sensor.render import render_depth

# Closer than the 2.6 m benchmark camera so that the feet (which carry a weakly
# observed shape component) get enough pixels for the 0.05 std test.
NEAR_EYE, NEAR_TARGET = (0.0, -2.2, 0.8), (0.0, 0.0, 0.85)


def calibration_poses(dtype=torch.float32) -> torch.Tensor:
    """Front and back calibration poses (2, 31)."""
    return torch.cat([poses.calibration_pose("front", dtype=dtype), poses.calibration_pose("back", dtype=dtype)])


def render_frames(model, shape: torch.Tensor, camera, pose: torch.Tensor | None = None) -> list[torch.Tensor]:
    """Noise-free depth (H, W) of shape (1, S) in each pose (K, 31) (default: front and back)."""
    pose = calibration_poses(shape.dtype) if pose is None else pose
    verts = model(shape.expand(pose.shape[0], -1), pose).vertices
    return [render_depth(v, model.faces, camera).depth for v in verts]


def pitched_camera(preset: str, eye, height_z: float, border: str):
    """Camera ``preset`` at ``eye`` looking along +Y, pitched so that its bottom (``border`` =
    "bottom") or top image border passes through z = height_z at y = 0. The ray through
    image row v has elevation pitch - atan((v - cy) / fy); the border rows are H - 0.5 and -0.5."""
    import math

    from torchtrack.sensor.camera import camera_preset, look_at

    cam = camera_preset(preset)
    row = cam.height - 0.5 if border == "bottom" else -0.5
    pitch = math.atan2(height_z - eye[2], -eye[1]) + math.atan((row - cam.cy) / cam.fy)
    return camera_preset(preset, look_at(eye, (eye[0], 0.0, eye[2] - eye[1] * math.tan(pitch))))

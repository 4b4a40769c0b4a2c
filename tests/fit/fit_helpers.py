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

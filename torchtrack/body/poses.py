"""Named poses (31-DoF vectors) shared by synthesis, shape fitting and tracking."""

from __future__ import annotations

import math

import torch

from . import skeleton as sk

# Calibration pose (paper Fig. 2a): standing, arms lifted away from the torso so that
# arms and body separate in depth, legs slightly apart. Degrees per DoF.
CALIBRATION_DEGREES = {"shoulder_l_abduct": 20.0, "shoulder_r_abduct": 20.0,
                       "hip_l_abduct": 5.0, "hip_r_abduct": 5.0, "elbow_l_flex": 5.0, "elbow_r_flex": 5.0}


def rest_pose(batch: int = 1, dtype=torch.float32, device=None) -> torch.Tensor:
    """The model's rest pose (anny's A-pose): zeros (B, 31)."""
    return torch.zeros(batch, sk.NUM_DOF, dtype=dtype, device=device)


def calibration_pose(view: str = "front", translation=(0.0, 0.0, 0.0), dtype=torch.float32,
                     device=None) -> torch.Tensor:
    """The calibration pose (1, 31) facing a camera on the -Y side ("front") or turned away ("back").

    ``translation`` (3,) metres moves the pelvis from its rest position.
    """
    if view not in ("front", "back"):
        raise ValueError(f"view must be 'front' or 'back', got {view!r}")
    pose = rest_pose(1, dtype, device)
    for name, deg in CALIBRATION_DEGREES.items():
        pose[0, sk.dof_index(name)] = math.radians(deg)
    pose[0, :3] = torch.as_tensor(translation, dtype=dtype, device=device)
    if view == "back":
        pose[0, sk.dof_index("root_yaw")] = math.pi
    return pose

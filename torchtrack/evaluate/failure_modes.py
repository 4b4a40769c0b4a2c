"""Where the tracking error comes from: per-frame conditions of the true motion.

Each condition is a closed-form test on the ground-truth joints (world frame, z up, metres)
and the true camera, so a frame's label does not depend on any tracker:

* ``crouch``: the pelvis is less than ``crouch_ratio`` of the leg length above the lower
  ankle (leg length: thigh + shin of the same frame, so the test holds for any body);
* ``side_on``: the horizontal facing direction (normal of the shoulder line) is within
  ``side_on_deg`` of perpendicular to the horizontal line of sight to the pelvis;
* ``arms_at_torso``: a wrist closer than ``torso_distance`` to the torso segment
  (pelvis to upper spine): the arm lies against the body and the depth hardly separates them;
* ``fast_spin``: the facing direction turns faster than ``spin_deg_per_s``;
* ``out_of_frame``: an evaluated joint projects outside the image or lies behind the camera.

:func:`error_breakdown` then gives, per condition, the share of frames and the mean
per-frame joint error of each tracker on those frames and on the rest.

Shapes: T frames, J = 51 joints.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from collections.abc import Mapping

import numpy as np
import torch

from ..body import skeleton as sk
from ..sensor.camera import PinholeCamera

__all__ = ["FailureModeConfig", "CONDITIONS", "facing_direction", "frame_conditions", "error_breakdown"]

CONDITIONS = ("crouch", "side_on", "arms_at_torso", "fast_spin", "out_of_frame")

_J = sk.JOINT_NAMES.index


@dataclass(frozen=True)
class FailureModeConfig:
    """Thresholds of the conditions (see the module docstring)."""

    #: pelvis height above the lower ankle, as a share of the leg length, below which a frame is a crouch
    crouch_ratio: float = 0.75
    #: degrees from side-on within which the body is seen side-on
    side_on_deg: float = 30.0
    #: metres from the torso segment within which a wrist lies against the body
    torso_distance: float = 0.15
    #: degrees per second of facing-direction turn above which a frame is a fast spin
    spin_deg_per_s: float = 120.0


def _horizontal_unit(v: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 2) unit horizontal direction (zero where the vector is vertical)."""
    xy = v[..., :2]
    return xy / xy.norm(dim=-1, keepdim=True).clamp_min(1e-9)


def facing_direction(joints: torch.Tensor) -> torch.Tensor:
    """joints (T, J, 3) -> (T, 2) horizontal unit normal of the shoulder line, towards the body's
    front: the body's left is up x front, so front = left x up."""
    left = joints[:, _J("upperarm_l")] - joints[:, _J("upperarm_r")]
    normal = torch.stack((left[:, 1], -left[:, 0], torch.zeros_like(left[:, 0])), dim=-1)
    return _horizontal_unit(normal)


def _segment_distance(p: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Distance (T,) of points p (T, 3) from segments a-b (T, 3)."""
    ab = b - a
    s = ((p - a) * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-12)
    return (p - (a + s.clamp(0.0, 1.0)[:, None] * ab)).norm(dim=-1)


def _yaw_rate(facing: torch.Tensor, fps: float) -> torch.Tensor:
    """(T, 2) unit directions -> (T,) absolute turn rate in degrees per second (central differences)."""
    yaw = np.unwrap(torch.atan2(facing[:, 1], facing[:, 0]).double().numpy())
    if yaw.shape[0] < 2:
        return torch.zeros(yaw.shape[0])
    rate = np.gradient(yaw) * fps
    return torch.from_numpy(np.degrees(np.abs(rate))).float()


def frame_conditions(joints: torch.Tensor, camera: PinholeCamera, fps: float,
                     cfg: FailureModeConfig = FailureModeConfig()) -> dict[str, torch.Tensor]:
    """Ground-truth joints (T, J, 3) world, the true camera -> {condition: bool (T,)}."""
    j = joints.double().cpu()
    leg = ((j[:, _J("thigh_l")] - j[:, _J("calf_l")]).norm(dim=-1)
           + (j[:, _J("calf_l")] - j[:, _J("foot_l")]).norm(dim=-1))
    ankle_z = torch.minimum(j[:, _J("foot_l"), 2], j[:, _J("foot_r"), 2])
    crouch = (j[:, _J("pelvis"), 2] - ankle_z) < cfg.crouch_ratio * leg
    facing = facing_direction(j)
    sight = _horizontal_unit(j[:, _J("pelvis")] - camera.position.double()[None])
    side_on = (facing * sight).sum(-1).abs() < math.sin(math.radians(cfg.side_on_deg))
    torso_a, torso_b = j[:, _J("pelvis")], j[:, _J("spine_03")]
    arms = torch.zeros(j.shape[0], dtype=torch.bool)
    for hand in ("hand_l", "hand_r"):
        arms |= _segment_distance(j[:, _J(hand)], torso_a, torso_b) < cfg.torso_distance
    spin = _yaw_rate(facing, fps) > cfg.spin_deg_per_s
    proj = camera.project(j[:, list(sk.EVAL_JOINT_INDICES)].float())
    outside = ~(camera.in_image(proj.pixels) & (proj.depth > 0)).all(dim=-1)
    return {"crouch": crouch, "side_on": side_on, "arms_at_torso": arms, "fast_spin": spin,
            "out_of_frame": outside}


def error_breakdown(per_frame: Mapping[str, torch.Tensor], conditions: Mapping[str, torch.Tensor]) -> list[dict]:
    """Per-frame errors {tracker: (T,) metres} and conditions {name: bool (T,)} -> rows: condition,
    frames, share, and per tracker the mean error (mm) on the condition's frames and on the others
    (NaN where a side is empty). A first row "all" holds every frame."""
    rows = []
    total = next(iter(conditions.values())).shape[0] if conditions else next(iter(per_frame.values())).shape[0]
    items = [("all", torch.ones(total, dtype=torch.bool)), *conditions.items()]
    for name, mask in items:
        row: dict = {"condition": name, "frames": int(mask.sum()), "share": round(float(mask.float().mean()), 3)}
        for k, e in per_frame.items():
            e = torch.as_tensor(e, dtype=torch.float64)
            row[f"{k}_mm"] = round(1e3 * float(e[mask].mean()), 1) if mask.any() else float("nan")
            row[f"{k}_other_mm"] = round(1e3 * float(e[~mask].mean()), 1) if (~mask).any() else float("nan")
        rows.append(row)
    return rows

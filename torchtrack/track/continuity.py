"""Front/back ambiguity of a single depth view: the depth-reflected twin of a pose.

A depth camera sees a body's silhouette plus the depth of its visible surface. The body
reflected across the vertical plane through its pelvis perpendicular to the horizontal
line of sight has exactly the same silhouette (every point keeps its position across the
line of sight and its height; only its depth is mirrored about the pelvis). A person seen
from behind and the same person facing the camera with left and right swapped differ only
in the (noisy, few-centimetre) relief of the visible surface: nose, toes, knee and elbow
bends. Database lookup (five end effectors) and a cheap score often cannot tell them apart,
and a track started facing the wrong way stays wrong for as long as the local optimisation
explains the frame (measured on validation clips of subjects 6 and 1 that start with the back
to the camera: 14-40 frames at 200-300 mm joint error, until a database pose fits better).

:func:`depth_reflect` builds the twin in pose space: with c the heading of the line of sight
(the camera's heading for a level camera, :func:`view_heading` in general; the convention of
:func:`.features.camera_yaw`: 0 looks along +Y, positive turns towards -X), the reflection
across the vertical plane with horizontal normal d = (-sin c, cos c) is

    Refl_d = Rz(c) Rz(pi) M_x Rz(-c)

(M_x the mirror x -> -x). A rotation about +Z only adds to the root yaw (the pelvis rotation
is Rz(yaw) Rx(pitch) Ry(roll)); M_x swaps the left and right limbs and negates the rotations
about axes in its plane (:func:`.pose_sources.mirror_poses`). So the twin is the mirror image
with root yaw

    yaw' = 2 c + pi - yaw

and the same pelvis position (the plane passes through the pelvis). How the tracker uses the
twins (:class:`~.tracker_records.TrackerConfig`; the refined scores decide):

* ``reflect_init`` (on): on (re-)initialisation every hypothesis also competes as its twin, and
  the best of the other facing is refined too;
* ``rival_frames`` (10): that other-facing start is then tracked alongside by the local
  optimisation and takes over if its mean local score over those frames is lower (one frame
  hardly tells front from back, the knee and elbow bends and the feet of several frames do).
  A database pose that wins in the meantime ends the rival without a decision;
* ``reflect_lookup`` (on): while tracking, the database poses of a lookup compete as their
  twins, and with ``flip_margin`` (5 mm) a hypothesis facing more than 90 degrees away from the
  track must score that much better (:func:`flip_penalty`): a database pose of the wrong facing
  explains the silhouette as well as its twin, so the twin that keeps the facing wins;
* ``reflect_local`` (off): the twin of the local result on lookup frames.

Measured on validation subjects 1, 3 and 6 (held out of the databases; README, "Real motion"):
a wrong-facing database pose taking over in the middle of a back-to-the-camera clip was the
largest error that remained after ``reflect_init``.

Shapes: H hypotheses, 31 pose DoF.
"""

from __future__ import annotations

import math

import torch

from .pose_sources import mirror_poses

__all__ = ["depth_reflect", "facing_differs", "flip_penalty", "reflected_twins", "stream_heading",
           "view_heading", "wrap_angle"]

_YAW = 3  # root_yaw column of a pose (31,)


def wrap_angle(a: torch.Tensor) -> torch.Tensor:
    """Angles (...) radians wrapped into [-pi, pi)."""
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


def view_heading(camera_position: torch.Tensor, pelvis: torch.Tensor) -> torch.Tensor:
    """Heading (H,) radians of the horizontal line of sight from camera_position (3,) to pelvis
    positions (H, 3) (same frame; :func:`.features.camera_yaw` convention: 0 along +Y, positive
    towards -X)."""
    d = pelvis - camera_position.to(pelvis)
    return torch.atan2(-d[:, 0], d[:, 1])


def depth_reflect(poses: torch.Tensor, heading: torch.Tensor | float) -> torch.Tensor:
    """Depth-reflected twins (H, 31) of poses (H, 31) seen along heading (H,) or a float
    (radians): the mirror images (:func:`.pose_sources.mirror_poses`) with root yaw
    2 heading + pi - yaw (wrapped to within pi of the original yaw) and the same root
    translation. The twin's joints are the pose's joints reflected across the vertical plane
    through the pelvis perpendicular to the line of sight (see the module docstring)."""
    c = torch.as_tensor(heading, dtype=poses.dtype, device=poses.device).expand(poses.shape[0])
    out = mirror_poses(poses)
    out[:, :3] = poses[:, :3]
    yaw = 2 * c + math.pi - poses[:, _YAW]
    out[:, _YAW] = poses[:, _YAW] + wrap_angle(yaw - poses[:, _YAW])
    return out


def facing_differs(yaw: torch.Tensor, reference: torch.Tensor | float, threshold: float = math.pi / 2) -> torch.Tensor:
    """(H,) bool: root yaws (H,) more than ``threshold`` radians (wrapped) from ``reference``."""
    ref = torch.as_tensor(reference, dtype=yaw.dtype, device=yaw.device)
    return wrap_angle(yaw - ref).abs() > threshold


def stream_heading(obs) -> torch.Tensor:
    """Heading () radians of the line of sight from an observation's camera to its cloud centroid
    (model space)."""
    return view_heading(obs.camera_position, obs.centroid[None])[0]


def flip_penalty(yaw: torch.Tensor, reference: torch.Tensor, margin: float) -> torch.Tensor:
    """Score penalty (H,) metres: ``margin`` for hypotheses whose root yaw (H,) faces more than
    pi / 2 away from the tracked yaw reference (H,) (NaN: no track, no penalty), else 0. A turn
    of the tracked body is then followed by the local optimisation, and a database pose (or a
    depth-reflected twin) that flips the facing must explain the frame better by ``margin``."""
    flips = facing_differs(yaw, torch.nan_to_num(reference)) & torch.isfinite(reference)
    return margin * flips.to(yaw.dtype)


def reflected_twins(poses: torch.Tensor, heading: torch.Tensor | float, min_turn: float = math.pi / 2) -> torch.Tensor:
    """The depth-reflected twins (H', 31) of poses (H, 31) (:func:`depth_reflect`) that face more
    than ``min_turn`` radians away from their originals: a body seen nearly side-on has a twin
    with the same facing and its near and far limbs swapped, a swap the score was measured to
    get wrong more often than right (validation clips of subjects 6 and 1), so those are dropped
    (``min_turn`` <= 0 keeps every twin)."""
    twins = depth_reflect(poses, heading)
    return twins if min_turn <= 0 else twins[facing_differs(twins[:, _YAW], poses[:, _YAW], min_turn)]

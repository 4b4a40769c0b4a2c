"""Baak-style end-effector features for pose lookup.

A pose's feature is made of five surface points, in :data:`EFFECTOR_LABELS` order
(front-top of the head, left and right fingers, left and right toe tips): close to
where the geodesic extrema of a depth image land, since extrema lie on the surface
at the tips of the limbs. The points are taken at fixed vertices of the body mesh
(:func:`feature_vertex_ids`, chosen from the model's skin weights), posed with the
actor's own rest mesh by linear blend skinning of those few vertices only.

Feature frame. Points are expressed relative to their own horizontal centroid
(mean x and y of the five points; z stays absolute, the floor is z = 0) and rotated
by ``-yaw`` about +Z:

    f = Rz(-yaw) @ (p - (c_x, c_y, 0)),  flattened to (15,)

Using the centroid of the five points (rather than the depth cloud's centroid)
makes the origin identical on the database and the query side, whatever part of
the body the camera sees. ``yaw`` is the heading of the frame, not of the body:

* ``frame="view"`` (Baak et al.'s choice, the default): database features keep the
  poses' own heading as if seen by a camera looking along +Y (yaw 0); a query uses
  the horizontal heading of its camera (:func:`camera_yaw`). Features are then
  not yaw-invariant: the database must contain the headings it will meet, as motion
  data recorded in front of a camera does.
* ``frame="root"``: database features remove each pose's root yaw (yaw-invariant);
  a query must pass an estimate of the body's heading (e.g. the previous frame's).

Shapes: B batch, V feature vertices (5), D feature dimension (15).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from ..body import skeleton as sk
from ..body.kinematics import Kinematics
from ..errors import TorchtrackError
from .geodesic import EFFECTOR_LABELS

__all__ = ["FEATURE_VERSION", "FRAMES", "EFFECTOR_LABELS", "FeatureSet", "feature_vertex_ids", "actor_kinematics",
           "effector_points", "posed_effectors", "frame_origin", "to_frame", "features_from_points", "camera_yaw",
           "side_swap_permutations", "place_poses", "effector_joint_points"]

#: Bumped whenever feature values for the same pose change (vertex choice, frame, layout).
FEATURE_VERSION = 1
FRAMES = ("view", "root")
FEATURE_DIM = 15


class FeatureSet(NamedTuple):
    """features (B, D) in the feature frame; origin (B, 3) the frame origin (c_x, c_y, 0)
    in the world; yaw (B,) radians, the frame heading used."""

    features: torch.Tensor
    origin: torch.Tensor
    yaw: torch.Tensor


def feature_vertex_ids(model) -> torch.Tensor:
    """Vertex ids (5,) long of the feature points: head, hands (l, r), toes (l, r).

    Chosen on the model's template from skin weights, to sit where geodesic extrema of
    a depth image land (measured on rendered, noisy take-1 motion frames of the mean
    body; see the README): the head vertex farthest along (0, -0.3, 1) (front-top of
    the skull: a camera in front sees the forehead's top, rarely the crown); the vertex
    nearest to the centroid of the four fingers (the extremum of a hand wanders over the
    fingers; their centroid beat the middle fingertip by 3-9 mm of lookup error); the
    most forward (-Y) toe vertex.
    """
    W, V = model.dense_weights, model.template
    jid = sk.JOINT_NAMES.index

    def bound(names: list[str], minimum: float = 0.5) -> torch.Tensor:
        ids = torch.nonzero(W[:, [jid(n) for n in names]].sum(1) >= minimum).squeeze(1)
        if ids.numel() == 0:
            raise TorchtrackError(f"no vertex is bound to joints {names} with weight >= {minimum}")
        return ids

    head = bound(["head"], 0.9)
    d = torch.tensor([0.0, -0.3, 1.0], dtype=V.dtype, device=V.device)
    out = [head[torch.argmax(V[head] @ d)]]
    for s in ("l", "r"):
        fingers = bound([f"{f}_0{k}_{s}" for f in ("index", "middle", "ring", "pinky") for k in (1, 2, 3)])
        out.append(torch.argmin((V - V[fingers].mean(0)).norm(dim=1)))
    for s in ("l", "r"):
        toe = bound([f"ball_{s}"])
        out.append(toe[torch.argmin(V[toe, 1])])
    return torch.stack(out).to(torch.long)


def actor_kinematics(model, rest_joints: torch.Tensor, poses: torch.Tensor) -> Kinematics:
    """Global joint rotations (B, J, 3, 3) and positions (B, J, 3) for rest joints (B|1, J, 3).

    An explicit rest mesh (a benchmark actor has no coefficients) goes through
    :meth:`BodyModel.pose_joints`, the same path as ``BodyModel.pose_rest``.
    """
    rest_joints = rest_joints.expand(poses.shape[0], *rest_joints.shape[1:])
    return model.pose_joints(rest_joints, poses)


def posed_effectors(model, rest_vertices: torch.Tensor, poses: torch.Tensor,
                    vertex_ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Posed positions (B, V, 3) of vertices ``vertex_ids`` (V,) of rest meshes (B|1, P, 3)
    under poses (B, 31), and the posed joints (B, J, 3) (:meth:`BodyModel.pose_vertices`: one
    FK pass, then LBS of those V vertices only). The points equal ``model.pose_rest(rest_vertices, poses).vertices[:, vertex_ids]``.
    """
    rest_vertices = rest_vertices.to(poses)
    ids = vertex_ids.to(poses.device)
    out = model.pose_vertices(rest_vertices[:, ids], poses, ids, rest_joints=model.rest_joints(rest_vertices))
    return out.vertices, out.kinematics.positions


def effector_points(model, rest_vertices: torch.Tensor, poses: torch.Tensor,
                    vertex_ids: torch.Tensor) -> torch.Tensor:
    """Posed feature vertices (B, V, 3); see :func:`posed_effectors`."""
    return posed_effectors(model, rest_vertices, poses, vertex_ids)[0]


def effector_joint_points(joints: torch.Tensor) -> torch.Tensor:
    """The five skeleton end effectors (B, 5, 3) of joints (B, J, 3) (skeleton.END_EFFECTORS)."""
    return joints[:, [sk.JOINT_NAMES.index(n) for n in sk.END_EFFECTORS]]


def frame_origin(points: torch.Tensor) -> torch.Tensor:
    """Frame origin (B, 3): the horizontal centroid (c_x, c_y, 0) of points (B, V, 3)."""
    c = points.mean(1)
    return torch.stack([c[:, 0], c[:, 1], torch.zeros_like(c[:, 2])], 1)


def _rotz(points: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """Rotate points (B, V, 3) by yaw (B,) about +Z."""
    c, s = torch.cos(yaw)[:, None], torch.sin(yaw)[:, None]
    x, y, z = points.unbind(-1)
    return torch.stack([c * x - s * y, s * x + c * y, z], -1)


def to_frame(points: torch.Tensor, origin: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """World points (B, V, 3) -> feature frame: Rz(-yaw) @ (p - origin); origin (B, 3), yaw (B,)."""
    return _rotz(points - origin[:, None], -yaw)


def features_from_points(points: torch.Tensor, yaw: torch.Tensor | float = 0.0,
                         weights: torch.Tensor | None = None) -> FeatureSet:
    """Features (B, 15) of labelled effector points (B, 5, 3) in the frame of heading yaw (B,).

    ``weights`` (5,) scale each point's three coordinates (default all 1).
    """
    if points.ndim != 3 or points.shape[1:] != (5, 3):
        raise TorchtrackError(f"effector points must be (B, 5, 3), got {tuple(points.shape)}")
    yaw = torch.as_tensor(yaw, dtype=points.dtype, device=points.device).expand(points.shape[0])
    origin = frame_origin(points)
    local = to_frame(points, origin, yaw)
    if weights is not None:
        local = local * weights.to(local)[None, :, None]
    return FeatureSet(local.reshape(points.shape[0], -1), origin, yaw)


def camera_yaw(camera) -> float:
    """Heading (radians) of a camera's horizontal viewing direction: 0 when it looks along
    +Y (a body at yaw 0 faces it), positive turning left (towards -X)."""
    d = camera.T_cam_from_world[2, :3]  # the camera's z axis in world coordinates
    if float(d[:2].norm()) < 1e-6:
        raise TorchtrackError("camera looks straight up or down: no horizontal heading")
    return math.atan2(-float(d[0]), float(d[1]))


def side_swap_permutations(device=None) -> torch.Tensor:
    """Label permutations (4, 5) for queries with uncertain left/right: identity, hands
    swapped, feet swapped, both swapped (indices into :data:`EFFECTOR_LABELS` order)."""
    return torch.tensor([[0, 1, 2, 3, 4], [0, 2, 1, 3, 4], [0, 1, 2, 4, 3], [0, 2, 1, 4, 3]], device=device)


def place_poses(poses: torch.Tensor, rest_root: torch.Tensor, src_origin: torch.Tensor, src_yaw: torch.Tensor,
                dst_origin: torch.Tensor, dst_yaw: torch.Tensor) -> torch.Tensor:
    """Move poses (..., 31) rigidly so that their frame (src_origin (..., 3), src_yaw (...))
    lands on the frame (dst_origin, dst_yaw): rotation about +Z by dst_yaw - src_yaw about
    the origin, then translation. ``rest_root`` (3,) is the actor's rest pelvis position.

    The pelvis rotation is Rz(yaw) Rx(pitch) Ry(roll), so a rotation about the world +Z
    only adds to the yaw; the pelvis position o + t moves like any point.
    """
    d = (dst_yaw - src_yaw).to(poses)
    lead = poses.shape[:-1]
    pelvis = poses[..., :3] + rest_root.to(poses)
    moved = _rotz((pelvis - src_origin.to(poses)).reshape(-1, 1, 3), d.expand(lead).reshape(-1))
    moved = moved.reshape(*lead, 3) + dst_origin.to(poses)
    out = poses.clone()
    out[..., :3] = moved - rest_root.to(poses)
    out[..., 3] = poses[..., 3] + d
    return out

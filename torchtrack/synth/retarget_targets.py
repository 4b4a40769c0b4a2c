"""Targets for retargeting (steps 1-5 of :mod:`.retarget`): a BVH file's joint positions,
bone directions and head rotation, in our frame, scaled to the actor and resampled.

Shapes: T frames, M mapped joints, B bones.
"""

from __future__ import annotations

import logging
import math
from typing import NamedTuple

import numpy as np
import torch
from scipy.spatial.transform import Rotation, Slerp

from ..body import skeleton as sk
from ..errors import TorchtrackError
from .bvh import OURS_TO_YUP, BvhData, forward_kinematics, rest_positions
from .skeleton_maps import CMU_METRES_PER_UNIT, ResolvedMap

log = logging.getLogger(__name__)

__all__ = ["HEAD_HEIGHT_RANGE_M", "UNITS", "BuiltTargets", "SourceRest", "Targets", "build_targets", "detect_units",
           "source_rest", "unit_vectors"]


class Targets(NamedTuple):
    """Per output frame: joint positions (T, M, 3) metres (our frame), bone directions (T, B, 3),
    head rotation (T, 3, 3) or None, the source's lift (T,) metres (0 without mapped feet)."""

    positions: torch.Tensor
    directions: torch.Tensor
    head: torch.Tensor | None
    lift: torch.Tensor


class SourceRest(NamedTuple):
    """The source's rest geometry over the mapped joints, file units, our frame: bone lengths (B,),
    unit bone directions (B, 3) (used for relative bones) and joint heights (M,) above the lowest."""

    lengths: np.ndarray
    directions: np.ndarray
    heights: np.ndarray


class BuiltTargets(NamedTuple):
    """targets; scale (metres of actor per file unit); metres_per_unit of the file (nan: unknown);
    units (name, "" unknown); source_height_m (head joint above the feet, metres; nan: unknown)."""

    targets: Targets
    scale: float
    metres_per_unit: float
    units: str
    source_height_m: float


#: Candidate file units (name, metres per unit), told apart by the height of the head joint above
#: the feet, which lies in [0.9, 2.0] m for anyone from a child to a tall adult. The ranges do not
#: overlap: CMU units (about 2.2 inches) cover 16-35 units, inches 35-79, centimetres 90-200.
UNITS = (("m", 1.0), ("cm", 0.01), ("mm", 0.001), ("inch", 0.0254), ("cmu", CMU_METRES_PER_UNIT))
HEAD_HEIGHT_RANGE_M = (0.9, 2.0)


def detect_units(head_height: float) -> tuple[str, float]:
    """(name, metres per unit) of the file units in which the head joint stands ``head_height``
    above the feet; ("", nan) when no candidate of :data:`UNITS` gives a human height."""
    lo, hi = HEAD_HEIGHT_RANGE_M
    for name, mpu in UNITS:
        if lo <= head_height * mpu <= hi:
            return name, mpu
    return "", math.nan


def _indices(rmap: ResolvedMap, *prefixes: str) -> list[int]:
    return [k for k, o in enumerate(rmap.ours.tolist()) if sk.JOINT_NAMES[o].startswith(prefixes)]


def _up_axis(pos: np.ndarray, rmap: ResolvedMap) -> str:
    """The file axis (x, y or z) along which the head (or chest) is farthest from the feet, positions (T, M, 3)."""
    legs, top = _indices(rmap, "foot"), _indices(rmap, "head", "spine_03")
    if not legs or not top:
        return "y"
    axis = np.abs(np.median(pos[:, top].mean(1) - pos[:, legs].mean(1), axis=0))
    return "xyz"[int(np.argmax(axis))]


def _frame_matrix(up: str) -> np.ndarray:
    if up == "y":
        return OURS_TO_YUP.T
    if up == "z":
        return np.eye(3)
    raise TorchtrackError(f"up axis must be 'y', 'z' or 'auto', got {up!r}")


def unit_vectors(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True).clip(1e-12)


def source_rest(bvh: BvhData, rmap: ResolvedMap, pos: np.ndarray, A: np.ndarray) -> SourceRest:
    """The source's rest geometry: its zero pose (``rest_pose == "zero"``) or, for rigs whose zero
    pose is no posture (``"motion"``), bone lengths as medians over the motion pos (T, M, 3) (our
    frame), the map's rest directions and each joint's 5 % height level."""
    b = rmap.bones.numpy()
    if rmap.rest_pose == "zero":
        rest = rest_positions(bvh)[rmap.source.numpy()] @ A.T
        v = rest[b[:, 1]] - rest[b[:, 0]]
        return SourceRest(np.linalg.norm(v, axis=-1), unit_vectors(v), rest[:, 2] - rest[:, 2].min())
    lengths = np.median(np.linalg.norm(pos[:, b[:, 1]] - pos[:, b[:, 0]], axis=-1), axis=0)
    given = rmap.rest_directions.numpy()
    missing = rmap.relative.numpy() & (np.abs(given).sum(-1) == 0)
    if missing.any():
        raise TorchtrackError(f"{bvh.path or 'BVH'}: skeleton map {rmap.name!r} has rest_pose 'motion' but no "
                              f"rest direction for relative bone(s) {b[missing].tolist()}")
    heights = np.percentile(pos[..., 2], 5, axis=0)
    return SourceRest(lengths, unit_vectors(given), heights - heights.min())


def _head_height(pos: np.ndarray, rest: SourceRest, rmap: ResolvedMap) -> float:
    """Height (file units) of the head joint above the source's lowest foot joint (nan: unmapped): in the
    zero pose where that is the rest posture, else the median over the motion."""
    head, feet = _indices(rmap, "head"), _indices(rmap, "foot_", "ball_")
    if not head or not feet:
        return math.nan
    if rmap.rest_pose == "zero":
        return float(rest.heights[head[0]] - rest.heights[feet].min())
    floor = (pos[:, feet, 2] - rest.heights[feet]).min(1)
    return float(np.median(pos[:, head[0], 2] - floor))


def build_targets(bvh: BvhData, rmap: ResolvedMap, rest_joints: torch.Tensor, fps: float, up: str = "auto",
                  align_heading: bool = True, recenter: bool = True, metres_per_unit: float | None = None,
                  size: str = "actor") -> BuiltTargets:
    """Targets for our body with rest joints (51, 3), as a :class:`BuiltTargets`.

    ``size="actor"`` scales the source to the body's bone lengths; ``"source"`` keeps its metric size
    (file units times ``metres_per_unit``, detected by :func:`detect_units` when None).
    """
    pos_file, rot = forward_kinematics(bvh)
    src = rmap.source.numpy()
    A = _frame_matrix(_up_axis(pos_file[:, src], rmap) if up == "auto" else up)
    pos = pos_file[:, src] @ A.T
    rest = source_rest(bvh, rmap, pos, A)
    ours = rest_joints.double().cpu().numpy()[rmap.ours.numpy()]
    b = rmap.bones.numpy()
    len_ours = np.linalg.norm(ours[b[:, 1]] - ours[b[:, 0]], axis=-1)
    keep = rest.lengths > 1e-9 * max(1.0, rest.lengths.max())
    height = _head_height(pos, rest, rmap)
    units, mpu = detect_units(height)
    if metres_per_unit is not None:
        if units and not math.isclose(mpu, metres_per_unit, rel_tol=0.05):
            log.warning("%s: the map says %.4g m per unit, the skeleton's height suggests %s", bvh.path,
                        metres_per_unit, units)
        units = next((n for n, m in UNITS if math.isclose(m, metres_per_unit, rel_tol=1e-6)), "map")
        mpu = metres_per_unit
    if size == "actor":
        scale = float(len_ours[keep].sum() / rest.lengths[keep].sum())
    elif size == "source":
        if not mpu > 0:
            raise TorchtrackError(f"{bvh.path or 'BVH'}: size='source' needs the file's units, which could not be "
                                  f"detected (head {height:.4g} units above the feet); give metres_per_unit")
        scale = mpu
    else:
        raise TorchtrackError(f"size must be 'actor' or 'source', got {size!r}")
    pos = pos * scale
    t_src = np.arange(bvh.num_frames) * bvh.frame_time
    n_out = math.floor(t_src[-1] * fps + 1e-3) + 1 if bvh.num_frames > 1 else 1
    t = np.minimum(np.arange(n_out) / fps, t_src[-1])
    pos = _resample(t_src, t, pos) if bvh.num_frames > 1 else pos
    head = None
    if rmap.head >= 0:
        Rh = A @ rot[:, rmap.head] @ A.T
        head = Slerp(t_src, Rotation.from_matrix(Rh))(t).as_matrix() if bvh.num_frames > 1 else Rh
    if align_heading:
        yaw = _heading(pos, rmap)
        c, s = math.cos(-yaw), math.sin(-yaw)
        Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        pos = pos @ Rz.T
        head = None if head is None else Rz @ head
    if recenter:
        pos[..., :2] -= pos[0].mean(0)[:2] - ours.mean(0)[:2]
    dirs = unit_vectors(pos[:, b[:, 1]] - pos[:, b[:, 0]])
    rel = rmap.relative.numpy()
    if rel.any():
        # Rest directions are turned to each frame's heading first: the smallest rotation from a
        # forward-facing rest direction would otherwise carry the rest lean (or the foot's forward
        # direction) unchanged into a body that has turned around.
        Rz = _yaw_matrices(_headings(pos, rmap))                               # (T, 3, 3)
        turn = lambda v: np.einsum("tij,bj->tbi", Rz, v)
        our_rest = unit_vectors(ours[b[rel, 1]] - ours[b[rel, 0]])
        dirs[:, rel] = _rotate_like(turn(rest.directions[rel]), dirs[:, rel], turn(our_rest))
    dirs[:, ~keep] = 0.0
    f64 = lambda a: None if a is None else torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float64)
    targets = Targets(f64(pos), f64(dirs), f64(head), f64(_source_lift(pos, rest.heights * scale, rmap)))
    return BuiltTargets(targets, scale, mpu, units, height * mpu if mpu > 0 else math.nan)


def _resample(times_src: np.ndarray, times: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Linear interpolation of values (T_src, ...) at times (T,)."""
    i = np.clip(np.searchsorted(times_src, times, side="right") - 1, 0, len(times_src) - 2)
    w = ((times - times_src[i]) / (times_src[i + 1] - times_src[i])).reshape(-1, *([1] * (values.ndim - 1)))
    return values[i] * (1 - w) + values[i + 1] * w


def _heading(positions: np.ndarray, rmap: ResolvedMap) -> float:
    """Yaw (radians) of the left-minus-right hip (or shoulder) vector at frame 0; 0 faces -Y."""
    return float(_headings(positions[:1], rmap)[0])


def _headings(positions: np.ndarray, rmap: ResolvedMap) -> np.ndarray:
    """Yaw (T,) radians of the left-minus-right hip (or shoulder) vector of every frame; 0 faces -Y."""
    ours = rmap.ours.tolist()
    for left, right in (("thigh_l", "thigh_r"), ("upperarm_l", "upperarm_r")):
        a, b = sk.JOINT_NAMES.index(left), sk.JOINT_NAMES.index(right)
        if a in ours and b in ours:
            v = positions[:, ours.index(a)] - positions[:, ours.index(b)]
            return np.arctan2(v[:, 1], v[:, 0])
    return np.zeros(positions.shape[0])


def _yaw_matrices(yaw: np.ndarray) -> np.ndarray:
    """Rotations (T, 3, 3) about +Z by yaw (T,)."""
    c, s, z, o = np.cos(yaw), np.sin(yaw), np.zeros_like(yaw), np.ones_like(yaw)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def _source_lift(pos: np.ndarray, heights: np.ndarray, rmap: ResolvedMap) -> np.ndarray:
    """Height (T,) of the source's lowest foot joint (relative to its rest height, heights (M,)) above its 5 % level."""
    feet = _indices(rmap, "foot_", "ball_")
    if not feet:
        return np.zeros(pos.shape[0])
    clearance = (pos[:, feet, 2] - (heights[feet] - heights[feet].min())).min(1)
    return np.clip(clearance - np.percentile(clearance, 5), 0.0, None)


def _rotate_like(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Turn unit vectors c by the smallest rotations taking unit a to unit b (T, B, 3); a and c are
    (B, 3) or (T, B, 3)."""
    a = np.broadcast_to(a, b.shape)
    c = np.broadcast_to(c, b.shape)
    v = np.cross(a, b)
    cos = (a * b).sum(-1, keepdims=True)
    # Rodrigues with axis v / |v| and angle atan2(|v|, cos): R c = c cos + (v x c) + v (v . c) / (1 + cos)
    return c * cos + np.cross(v, c) + v * (v * c).sum(-1, keepdims=True) / np.clip(1.0 + cos, 1e-9, None)
